"""``flowmotion eval``: compare a run directory with ground truth and/or a gyroscope log.

Writes ``eval.json``, ``eval.md`` and PNG plots (``eval_omega.png``, ``eval_errors.png``,
``eval_trajectory.png``) into the run directory.
"""

from __future__ import annotations

import csv
import json
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple, Optional

import numpy as np

from .core.evaluation import (
    absolute_trajectory_error,
    angle_between,
    error_statistics,
    estimate_gyro_alignment,
    integrate_gyro,
    pair_rates,
    reference_rows,
    relative_pose_error,
    scale_drift,
    step_lengths,
    step_ratio_errors,
)
from .core.egomotion import OMEGA_STATUSES
from .core.trajectory import rotation_from_quaternion
from .config import DEFAULTS
from .core._checks import check_real, check_rotation
from .core._moved import moved_keywords
from .errors import GroundTruthError, OptionsError, OutputExistsError, RunFileError
from .io.groundtruth import (GT_FORMATS, GT_MATCHES, GT_MIN_COVERAGE, GT_TIME_TOLERANCE_S, choose_match, index_rate_notice,
                             match_ground_truth, read_ground_truth, read_gyro)
from .io.writers import read_tum, write_json_atomic, write_text_atomic

# What eval writes into a run directory (flowmotion.pipeline.own_outputs counts them as the run's own)
EVAL_JSON, EVAL_MD = "eval.json", "eval.md"
EVAL_PLOTS = ("eval_omega.png", "eval_errors.png", "eval_trajectory.png")
EVAL_OUTPUTS = (EVAL_JSON, EVAL_MD) + EVAL_PLOTS

__all__ = ["evaluate_run", "GroundTruthReference", "GyroReference", "parse_axes"]


def parse_axes(text: str) -> np.ndarray:
    """``"x,-y,-z"``-style mapping: camera axis i is the given signed gyro axis (a rotation)."""
    parts = [p.strip().lower() for p in text.split(",")]
    if len(parts) != 3:
        raise OptionsError(f"axis mapping needs three entries like 'x,-y,-z', got {text!r}")
    M = np.zeros((3, 3))
    for row, p in enumerate(parts):
        sign = -1.0 if p.startswith("-") else 1.0
        axis = p.lstrip("+-")
        if axis not in ("x", "y", "z"):
            raise OptionsError(f"axis mapping entries are x, y, z with an optional sign, got {p!r}")
        M[row, "xyz".index(axis)] = sign
    if abs(abs(np.linalg.det(M)) - 1) > 1e-9 or np.linalg.det(M) < 0:
        raise OptionsError(f"axis mapping {text!r} is not a rotation (a permutation with det +1)")
    return M


def _format_axes(M: np.ndarray) -> str:
    out = []
    for row in M:
        k = int(np.argmax(np.abs(row)))
        out.append(("-" if row[k] < 0 else "") + "xyz"[k])
    return ",".join(out)


MOTION_REQUIRED = ("frame", "t", "dt", "wx", "wy", "wz", "vx", "vy", "vz", "status")


def _read_motion(run_dir: Path) -> dict:
    """motion.csv's columns for the evaluation; :class:`RunFileError` naming the line for
    anything that is not what ``flowmotion run`` writes (a cut last line, a missing column)."""
    path = run_dir / "motion.csv"
    if not run_dir.is_dir():
        raise RunFileError(f"{run_dir} is not a directory (give a flowmotion run directory)")
    if not path.is_file():
        raise RunFileError(f"{run_dir} has no motion.csv (is it a flowmotion run directory?)")
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            body = list(reader)
    except (UnicodeDecodeError, csv.Error) as exc:
        raise RunFileError(f"{path}: not a motion.csv ({exc})") from None
    except OSError as exc:
        raise RunFileError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not header:
        raise RunFileError(f"{path} is empty")
    missing = [c for c in MOTION_REQUIRED if c not in header]
    if missing:
        raise RunFileError(f"{path}: no column {', '.join(missing)} (is it flowmotion's motion.csv?)")
    col = {c: header.index(c) for c in MOTION_REQUIRED}
    source_col = header.index("scale_source") if "scale_source" in header else None  # older runs have none
    reference_col = header.index("scale_reference") if "scale_reference" in header else None
    frames, numbers, statuses, sources, references = [], [], [], [], []
    for number, row in enumerate(body, 2):
        if not row:
            continue
        if len(row) != len(header):
            raise RunFileError(f"{path}, line {number}: {len(row)} fields, the header has {len(header)} "
                               f"(a cut or edited line)")
        try:
            frame = int(row[col["frame"]])
            values = [float(row[col[c]]) for c in MOTION_REQUIRED[1:-1]]
        except ValueError:
            raise RunFileError(f"{path}, line {number}: not a number where one is expected") from None
        if not (np.isfinite(values[0]) and np.isfinite(values[1]) and values[1] > 0):
            raise RunFileError(f"{path}, line {number}: t must be finite and dt positive")
        frames.append(frame)
        numbers.append(values)
        statuses.append(row[col["status"]])
        sources.append(row[source_col] if source_col is not None else "")
        try:
            references.append(int(row[reference_col]) if reference_col is not None else -1)
        except ValueError:
            raise RunFileError(f"{path}, line {number}: scale_reference is not a frame number") from None
    if not frames:
        raise RunFileError(f"{path} has no rows")
    data = np.array(numbers)
    return {"frame": np.array(frames), "t": data[:, 0], "dt": data[:, 1], "omega": data[:, 2:5],
            "v": data[:, 5:8], "status": np.array(statuses), "scale_source": np.array(sources),
            "scale_reference": np.array(references)}


CLOCK_HINT_REACH_S = 2.0  # eval looks this far (both ways) for a shift of the ground truth's times that fits far better
CLOCK_HINT_RATIO = 3.0  # and says so when the omega error median drops this many times


class _RowFrames(NamedTuple):
    """The frames and times of a run's rows: ``frames``, ``t``, ``dt`` (motion.csv), ``first``
    (the row of the last distinct image before duplicates), ``interval`` (the time since that
    image) and ``stride`` (frames between a row's two images)."""

    frames: np.ndarray
    t: np.ndarray
    dt: np.ndarray
    first: np.ndarray
    interval: np.ndarray
    stride: int


def _pair_reference(gt_traj, times, rows: _RowFrames, how, tolerance, usable) -> tuple:
    """omega and v (n, 3) of every row from ground-truth poses whose times are ``times`` (s),
    matched to the row's first image (``rows.first``) and next frame (``frames + stride``) by
    ``how``; NaN where a frame has no pose or the row is not ``usable``. Also returns the line
    of each row's own frame (-1: none)."""
    frames, t, dt, first, interval, stride = rows
    start = match_ground_truth(times, len(gt_traj), frames, t, how, tolerance)
    end = match_ground_truth(times, len(gt_traj), frames + stride, t + dt, how, tolerance)
    a, b = start[first], end
    use = (a >= 0) & (b >= 0) & (a != b) & usable
    omega_gt, v_gt = np.full((len(frames), 3), np.nan), np.full((len(frames), 3), np.nan)
    if use.any():
        omega_gt[use], v_gt[use] = pair_rates(gt_traj.R[a[use]], gt_traj.t[a[use]], gt_traj.R[b[use]],
                                              gt_traj.t[b[use]], interval[use])
    return omega_gt, v_gt, start


def _clock_hint(gt_traj, rows: _RowFrames, omega, tolerance, omega_gt) -> Optional[dict]:
    """A shift of the ground truth's times (within +-CLOCK_HINT_REACH_S, in steps of half the
    median frame interval, then refined to a tenth of it) under which omega's error median
    is CLOCK_HINT_RATIO times smaller than as matched, or None. Timestamp matching only
    covers the overlap: a reference half a second late (0.46 against 0.014 deg/frame) was
    evaluated with no more than a coverage warning."""
    have = np.all(np.isfinite(omega), axis=1)
    dt = rows.dt

    def median_at(shift):
        w, _, _ = _pair_reference(gt_traj, gt_traj.times + shift, rows, "timestamp", tolerance, have)
        use = np.all(np.isfinite(w), axis=1)
        if use.sum() < max(2, 0.5 * have.sum()):
            return np.inf
        return float(np.median(np.degrees(np.linalg.norm(omega[use] - w[use], axis=1)) * dt[use]))

    ok = have & np.all(np.isfinite(omega_gt), axis=1)
    if ok.sum() < 1 or gt_traj.times is None:
        return None
    current = float(np.median(np.degrees(np.linalg.norm(omega[ok] - omega_gt[ok], axis=1)) * dt[ok]))
    step = 0.5 * float(np.median(dt))
    if not step > 0:
        return None
    shifts = np.arange(-CLOCK_HINT_REACH_S, CLOCK_HINT_REACH_S + step / 2, step)
    medians = np.array([median_at(x) for x in shifts])
    best = int(np.argmin(medians))
    if not np.isfinite(medians[best]):
        return None
    fine = shifts[best] + np.arange(-step, step + step / 20, step / 5)
    fine_medians = np.array([median_at(x) for x in fine])
    # Nearest-pose matching within the tolerance makes the minimum flat: its middle.
    flat = fine[fine_medians <= 1.01 * fine_medians.min()]
    shift = float(np.median(flat))
    median = median_at(shift)
    if abs(shift) <= tolerance or not median * CLOCK_HINT_RATIO < current:
        return None
    return {"offset_s": round(shift, 4), "median_deg": median, "current_deg": current, "ratio": current / median}


GYRO_BIAS_MIN_PAIRS = 10  # pairs with both rates below which no gyroscope bias is measured
GYRO_BIAS_Z = 4.0  # a bias this many standard errors from zero is said


def gyro_bias_estimate(w_gyro: np.ndarray, omega: np.ndarray, status) -> Optional[dict]:
    """The gyroscope's constant bias against the estimates: the median of ``w_gyro - omega``
    over the `ok` and `pure_rotation` pairs with both (rad/s, camera axes), with its standard
    error (1.2533 x 1.4826 MAD / sqrt(n): the median's, for Gaussian scatter), or None with
    fewer than GYRO_BIAS_MIN_PAIRS.

    A MEMS gyroscope reads ``omega + b + noise`` with a bias ``b`` of hundredths to tenths of a
    degree per second that drifts slowly; against a camera whose ω errors are thousandths of a
    degree per frame it shows as every pair's error leaning one way, and the pairs' σ cannot
    cover it. It is a property of the reference (or, if the estimates lean, theirs: the test
    here cannot tell which; against ground-truth poses there is no such term)."""
    use = (np.all(np.isfinite(w_gyro), axis=1) & np.all(np.isfinite(omega), axis=1)
           & np.isin(np.asarray(status), ("ok", "pure_rotation")))
    if use.sum() < GYRO_BIAS_MIN_PAIRS:
        return None
    d = w_gyro[use] - omega[use]
    b = np.median(d, axis=0)
    se = 1.2533 * 1.4826 * np.median(np.abs(d - b), axis=0) / np.sqrt(use.sum())
    z = np.abs(b) / np.maximum(se, 1e-300)
    return {"rad_s": b.tolist(), "sigma_rad_s": se.tolist(), "pairs": int(use.sum()), "z_max": float(z.max()),
            "significant": bool(z.max() > GYRO_BIAS_Z)}


def _run_stride(summary: dict, frames: np.ndarray) -> int:
    """The run's ``--stride`` from its summary.json, or, where it does not say (missing or
    unreadable), from motion.csv's frames: the commonest step between consecutive rows (a
    strided run's rows are frames 0, N, 2N, ...)."""
    try:
        settings = summary.get("settings") or {}
        given = settings.get("stride") or (summary.get("input") or {}).get("stride")
        if given:
            return max(int(given), 1)
    except (TypeError, ValueError, AttributeError):
        pass
    steps = np.diff(np.asarray(frames, int))
    steps = steps[steps > 0]
    if not len(steps):
        return 1
    values, counts = np.unique(steps, return_counts=True)
    return max(int(values[np.argmax(counts)]), 1)


def _run_ending_warning(result: dict) -> Optional[str]:
    """The warning about a run that did not complete (its summary.json's ``status``, and for
    ``running`` whether its process lives: ``run_process``): it covers part of the input."""
    status, n = result.get("run_status"), result["pairs"]
    pairs = f"{n} pair" if n == 1 else f"{n} pairs"
    if status in (None, "completed"):
        return None
    ended = result.get("run_ended")
    if ended:  # it ended, but could not update its summary.json (a full disk): its lock record says how
        return (f"the run failed on a write ({ended.get('error') or ended.get('status')}); its summary.json could "
                f"not be updated and still says 'running': {pairs} evaluated, not the whole input")
    if result.get("run_process") == "copy":  # a copy of a folder, taken while its run wrote there
        original, pid, ended = result.get("run_original"), result.get("run_pid"), result.get("run_original_status")
        if ended is None:
            return (f"this folder is a copy of {original}, which the run that wrote it (pid {pid}) is still writing "
                    f"(no run holds this folder's lock; that one holds the original's): {pairs} evaluated, "
                    f"the copy's, not the whole input; evaluate {original} when its run ends")
        return (f"this folder is a copy of {original} taken while its run (pid {pid}) wrote there; that run has "
                f"ended since ({ended!r}): {pairs} evaluated, the copy's, not the whole input; evaluate "
                f"{original}")
    if result.get("run_process") == "moved":
        alive = (f"; its process (pid {result.get('run_pid')}) is alive: it may still be writing that folder where it "
                 f"was moved" if result.get("run_pid_alive") else "")
        return (f"this folder is a copy (or a move) of {result.get('run_original')}, taken while its run wrote there, "
                f"and that folder is gone or holds another run now{alive}: how the run ended is unknown: {pairs} "
                f"evaluated, not the whole input")
    if result.get("run_process") == "gone":
        return (f"the run was killed (its summary.json says 'running' but its process is gone: SIGKILL, a crash or "
                f"a power loss): {pairs} evaluated, not the whole input")
    if result.get("run_process") == "alive":
        return f"the run is still running: {pairs} evaluated so far, not the whole input"
    error = result.get("run_error")
    said = f" ({error})" if error else ""
    return f"the run's summary.json says {status!r}{said}: {pairs} evaluated, not the whole input"


def _pid_alive(pid) -> bool:
    """Whether a process of that pid lives here (someone's: a pid reused since counts)."""
    if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, OverflowError):  # OverflowError: no pid that large (a damaged summary)
        return False
    except OSError:
        return True  # someone else's process (PermissionError)
    return True


def _recorded_out_dir(summary: dict) -> Optional[str]:
    """The folder a run wrote, resolved, as its summary.json records it (None in summaries from
    before it did)."""
    out_dir = summary.get("out_dir")
    resolved = out_dir.get("resolved") if isinstance(out_dir, dict) else None
    return resolved if isinstance(resolved, str) and os.path.isabs(resolved) else None


def _moved_from(summary: dict, run_dir: Path) -> Optional[str]:
    """Where the run wrote, where that is not ``run_dir`` (a copy, or the folder moved): its
    summary's recorded folder; None where it is ``run_dir`` or not recorded."""
    recorded = _recorded_out_dir(summary)
    try:
        return recorded if recorded is not None and Path(recorded) != run_dir.resolve() else None
    except (OSError, RuntimeError):
        return None


def _copied_from(summary: dict, run_dir: Path) -> Optional[dict]:
    """The folder a "running" ``summary`` (of ``run_dir``) was copied from, where it can be
    found and is that run's own: its summary.json has the same ``pid`` and ``started`` (a pid
    reused since by another program, or another run, is not taken for it). Its ``files`` name
    it: as given (absolute), or relative to the run's working directory (``/proc/PID/cwd`` while
    the process lives), to eval's, or beside the copy. ``{"original", "pid", "status"}`` with
    ``status`` None while the original's lock is held (its run writes it), else the status its
    summary ended with (``running`` with no lock held there: killed too); None when no such
    folder is found."""
    pid, started, files = summary.get("pid"), summary.get("started"), summary.get("files")
    written = files.get("summary") if isinstance(files, dict) else None
    if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0 or not isinstance(written, str) or not written:
        return None
    recorded = _recorded_out_dir(summary)
    if recorded is not None:  # the run said where it wrote (since 2026-12-25)
        written = str(Path(recorded) / "summary.json")
    bases = [Path("/")] if Path(written).is_absolute() else [Path(f"/proc/{pid}/cwd"), Path.cwd(), run_dir.parent]
    try:
        own = (run_dir / "summary.json").resolve()
    except (OSError, RuntimeError):
        return None
    for base in bases:
        try:
            path = (base / written).resolve(strict=True)
            if path == own or path.is_symlink():
                continue
            other = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, RuntimeError, ValueError):
            continue
        if not isinstance(other, dict) or other.get("pid") != pid or other.get("started") != started:
            continue
        locked = _folder_locked(path.parent)
        if locked:
            return {"original": str(path.parent), "pid": pid, "status": None}
        if other.get("status") == "running":  # no lock held there either: that run was killed, as the copy says
            return {"original": str(path.parent), "pid": pid, "status": "running"}
        return {"original": str(path.parent), "pid": pid, "status": other.get("status")}
    return None


def _process_state(pid, run_dir: Path) -> str:
    """``alive``, ``gone`` or ``unknown``: whether the process that wrote a "running" summary
    still runs. A run holds its folder's lock (``flock``, docs/pipeline.md) while it writes: a
    lock nobody holds proves the run gone whatever its pid (a pid reused since, a folder copied
    from another machine); where the file system has no ``flock``, this machine's process table
    (a pid reused since is counted alive)."""
    held = _folder_locked(run_dir)
    if held is not None:
        return "alive" if held else "gone"
    if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
        return "unknown"
    return "alive" if _pid_alive(pid) else "gone"  # someone else's process with that pid: not provably gone


def _folder_locked(run_dir: Path) -> Optional[bool]:
    """Whether a process holds ``run_dir``'s writer lock (None: no ``flock`` there)."""
    import errno
    import fcntl

    try:
        fd = os.open(run_dir, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)  # released at once: a run starting now is not kept out
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    except OSError as exc:
        return True if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES) else None
    finally:
        os.close(fd)


GYRO_MAX_OFFSET_S = 0.5  # the automatic time offset's search: +- this
GYRO_MIN_CORRELATION = 0.5  # below: the log and the estimates do not agree (a warning)


def _processed_axes(run_dir: Path) -> Optional[np.ndarray]:
    """The run's ``orientation.processed_from_stored_axes`` (summary.json) when it is not the
    identity (frames turned by ``--orientation display``), else None."""
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        axes = np.asarray(summary["orientation"]["processed_from_stored_axes"], float)
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return None if axes.shape != (3, 3) or np.allclose(axes, np.eye(3)) else axes


@dataclass(frozen=True)
class GroundTruthReference:
    """A ground-truth trajectory to compare a run with, and how its poses meet the run's frames.

    Attributes
    ----------
    path : str
        The trajectory file.
    format : {"tum", "kitti", "euroc"}
    match : {"auto", "timestamp", "index"}
        ``auto``: by time (index for a file without times; time ranges that do not overlap are
        refused); ``timestamp``; ``index`` (line k is frame k).
    tolerance : float
        Seconds, for matching by time.
    offset : float
        Seconds added to the ground truth's times to put them on the run's clock (run time =
        ground-truth time + offset), as ``run --gt-offset``.
    camera_from_body : array_like (3, 3), optional
        The rotation from the ground truth's body frame to the camera's (poses of a body, not the
        camera): ``R_world_camera = R_world_body camera_from_body^T``
        (:func:`flowmotion.io.groundtruth.read_ground_truth`).
    """

    path: str
    format: str = DEFAULTS["gt_format"]
    match: str = DEFAULTS["gt_match"]
    tolerance: float = GT_TIME_TOLERANCE_S
    offset: float = DEFAULTS["gt_offset"]
    camera_from_body: Optional[tuple] = None

    def __post_init__(self):
        if not isinstance(self.path, (str, os.PathLike)) or not str(self.path):
            raise OptionsError(f"the ground truth's path must be a file name, got {self.path!r}")
        if self.format not in GT_FORMATS:
            raise OptionsError(f"format must be one of {', '.join(GT_FORMATS)} (--gt-format), got {self.format!r}")
        if self.match not in GT_MATCHES:
            raise OptionsError(f"match must be one of {', '.join(GT_MATCHES)} (--gt-match), got {self.match!r}")
        check_real(self.tolerance, "tolerance (--tolerance, s)", 0.0, error=OptionsError)
        check_real(self.offset, "offset (--gt-offset, s)", error=OptionsError)
        if self.camera_from_body is not None:
            rotation = np.asarray(self.camera_from_body, dtype=float)
            if rotation.shape != (3, 3):
                raise OptionsError(f"camera_from_body must be a 3x3 rotation, got shape {rotation.shape}")
            check_rotation(rotation, "camera_from_body")
            object.__setattr__(self, "camera_from_body", tuple(map(tuple, rotation.tolist())))


@dataclass(frozen=True)
class GyroReference:
    """A gyroscope log to compare a run's angular velocity with.

    Attributes
    ----------
    path : str
        CSV ``t, wx, wy, wz`` (s, rad/s).
    axes : str
        ``"auto"`` or a mapping like ``"x,-y,-z"`` (camera axis from gyro axis).
    offset : "auto" or float
        Seconds (gyro time = camera time - offset), or found by correlation.
    bias : "none", "auto" or three numbers
        ``"none"`` (measured, reported in eval.json and warned about when significant, not
        removed), ``"auto"`` (the measured bias subtracted from the gyroscope) or three numbers
        (rad/s, camera axes) to subtract (:func:`gyro_bias_estimate`).
    """

    path: str
    axes: str = "auto"
    offset: object = "auto"
    bias: object = "none"

    def __post_init__(self):
        if not isinstance(self.path, (str, os.PathLike)) or not str(self.path):
            raise OptionsError(f"the gyroscope log's path must be a file name, got {self.path!r}")
        if not isinstance(self.axes, str):
            raise TypeError(f"axes must be 'auto' or a mapping like 'x,-y,-z' (--gyro-axes), got {self.axes!r}")
        if self.offset != "auto":
            check_real(self.offset, "offset (--gyro-offset, s; or 'auto')", error=OptionsError)
        if isinstance(self.bias, str):
            if self.bias not in ("none", "auto"):
                raise OptionsError(f"bias must be 'none', 'auto' or three numbers (rad/s), got {self.bias!r}")
        else:
            try:
                values = [check_real(b, "bias (rad/s)", error=OptionsError) for b in self.bias]
            except TypeError:
                raise OptionsError(f"bias must be 'none', 'auto' or three numbers (rad/s), got {self.bias!r}") from None
            if len(values) != 3:
                raise OptionsError(f"bias must be three numbers (rad/s, camera axes), got {len(values)}")
            object.__setattr__(self, "bias", tuple(values))


@moved_keywords({**{k: f"gt=GroundTruthReference(path, {v}=...)" for k, v in (
    ("gt_format", "format"), ("match", "match"), ("tolerance", "tolerance"), ("gt_offset", "offset"),
    ("camera_from_body", "camera_from_body"))},
    **{k: f"gyro=GyroReference(path, {v}=...)" for k, v in (("gyro_axes", "axes"), ("gyro_offset", "offset"),
                                                             ("gyro_bias", "bias"))}})
def evaluate_run(run_dir, *, gt=None, gyro=None, plots: bool = True) -> dict:
    """Compare a run with ground-truth poses and/or a gyroscope log; write eval.json/md and plots.

    Parameters
    ----------
    run_dir : the ``flowmotion run`` output directory
    gt : GroundTruthReference or path, optional
        The ground truth and how it is matched (a path: a TUM file, matched by time).
    gyro : GyroReference or path, optional
        The gyroscope log, its axes, time offset and bias (a path: all found from the data).
    plots : bool
        Also write the plots (PNG) beside eval.json.

    Returns
    -------
    dict, as written to eval.json.
    """
    gt = GroundTruthReference(gt) if isinstance(gt, (str, os.PathLike)) else gt
    gyro = GyroReference(gyro) if isinstance(gyro, (str, os.PathLike)) else gyro
    for given, kind in ((gt, GroundTruthReference), (gyro, GyroReference)):
        if given is not None and not isinstance(given, kind):
            raise TypeError(f"expected a path or a flowmotion.evaluate.{kind.__name__}, got {type(given).__name__}")
    run_dir = Path(run_dir)
    lock = _EvalLock(run_dir)  # a live run's folder is refused: its eval.* would be stale when it ends
    try:
        try:
            ev = _Evaluation(run_dir, locked=lock.held)
        except RunFileError as exc:  # no rows: a --overwrite run killed before its first pair? Say where the previous are
            from .pipeline import previous_outputs_note

            note = previous_outputs_note(run_dir) if run_dir.is_dir() else None
            if note is None:
                raise
            raise RunFileError(f"{exc}; {note}") from None
        if gt is not None:
            ev.against_ground_truth(gt)
        if gyro is not None:
            ev.against_gyroscope(gyro)
        if not ev.references:
            raise OptionsError("nothing to compare with: give --gt and/or --gyro")
        ev.check_coverage()
        per_pair = ev.omega_errors()
        aligned = ev.trajectory_errors(gt.tolerance if gt is not None else GT_TIME_TOLERANCE_S)
        write_json_atomic(ev.run_dir / EVAL_JSON, ev.result)
        write_text_atomic(ev.run_dir / EVAL_MD, _markdown(ev.result))
        if plots:
            heading = angle_between(ev.v, ev.references["ground truth"][1]) if "ground truth" in ev.references else None
            _plots(ev.run_dir, ev.t, ev.omega, per_pair, ev.status, aligned, heading)
    finally:
        lock.release()
    return ev.result


class _EvalLock:
    """eval holds the run folder's writer lock (``flock``, the one a run holds while it writes:
    docs/pipeline.md) while it reads the run and writes eval.*: a folder a live run holds is
    refused, and no run starts writing there meanwhile. ``held``: the lock is eval's (None: no
    ``flock`` on this file system, or no folder: unlocked, as before).

    Raises
    ------
    OutputExistsError
        A live run (or another eval) holds the folder (exit 4).
    """

    def __init__(self, run_dir: Path):
        import fcntl

        self.fd: Optional[int] = None
        self.held: Optional[bool] = None
        try:
            fd = os.open(run_dir, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | getattr(os, "O_CLOEXEC", 0))
        except OSError:
            return  # not a folder: _Evaluation says so
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            from .pipeline import lock_holder

            raise OutputExistsError(f"{run_dir} is being written by a live run ({lock_holder(run_dir)}): evaluate it "
                                    f"when the run has ended (eval.* of a run still being written would be stale "
                                    f"when it ends)") from None
        except OSError:  # no flock here: unlocked, the run's pid decides (_process_state)
            os.close(fd)
            return
        self.fd, self.held = fd, True

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


class _Evaluation:
    """One run's rows and what :func:`evaluate_run` compares them with: the references (name ->
    (omega, v or None) per pair), the result as eval.json will hold it, and its warnings."""

    def __init__(self, run_dir: Path, locked: Optional[bool] = None):
        self.run_dir = run_dir
        self.motion = motion = _read_motion(run_dir)
        self.frames, self.t, self.dt, self.omega, self.v, self.status = (
            motion[k] for k in ("frame", "t", "dt", "omega", "v", "status"))
        status = self.status
        n = self.n = len(self.frames)
        result = self.result = {"run": str(run_dir), "pairs": n,
                                "counts": {s: int((status == s).sum()) for s in sorted(set(status))}}
        warnings = self.warnings = []  # said on stderr by the CLI, kept in eval.json
        try:  # how the run ended (an interrupted or killed run covers part of the input)
            run_summary = json.loads((run_dir / "summary.json").read_text())
            if not isinstance(run_summary, dict):
                raise ValueError("not a JSON object")
            result["run_status"] = run_summary.get("status")
            if isinstance(run_summary.get("error"), str) and run_summary["error"]:
                result["run_error"] = run_summary["error"]
        except (OSError, ValueError) as exc:
            run_summary, result["run_status"] = {}, None
            why = ("is missing" if isinstance(exc, FileNotFoundError)
                   else f"cannot be read ({getattr(exc, 'strerror', None) or exc})")
            warnings.append(f"{run_dir / 'summary.json'} {why}: how the run ended and its orientation are unknown "
                            f"(taken as completed and the sensor's; its --stride is read from motion.csv's frames)")
        # Frames between a pair's two images (--stride): the second image of the row at frame k is
        # frame k + stride, and its "per frame" errors are per pair of frames that far apart.
        self.stride = _run_stride(run_summary, self.frames)
        result["frames_per_pair"] = self.stride
        if result["run_status"] == "running":  # still running, or killed (SIGKILL, a crash: it could not say)
            # eval holds the folder's lock (locked): no run holds it, the one that wrote this is gone
            result["run_process"] = "gone" if locked else _process_state(run_summary.get("pid"), run_dir)
            copied = _copied_from(run_summary, run_dir) if result["run_process"] == "gone" else None
            if copied is not None and copied["status"] == "running":
                pass  # a copy of a folder whose run was killed: killed, as the copy's own summary says
            elif copied is not None:  # a copy of a folder its run wrote (review: it said "killed")
                result.update(run_process="copy", run_pid=copied["pid"], run_original=copied["original"],
                              run_original_status=copied["status"])
            elif result["run_process"] == "gone" and (moved := _moved_from(run_summary, run_dir)):
                # not the folder the run wrote, and that one is gone or another run's: its end is unknown
                result.update(run_process="moved", run_original=moved, run_pid=run_summary.get("pid"),
                              run_pid_alive=_pid_alive(run_summary.get("pid")))
            from .pipeline import recorded_ending  # (pipeline imports this module)

            ended = recorded_ending(run_dir) if result["run_process"] != "alive" else None
            if ended is not None and ended.get("pid") == run_summary.get("pid"):  # that run's own ending
                result["run_ended"] = {"status": ended.get("ended"), "error": ended.get("error", "")}
        ending = _run_ending_warning(result)
        if ending:
            warnings.append(ending)
        from .pipeline import previous_outputs_note

        note = previous_outputs_note(run_dir) if result.get("run_process") != "alive" else None
        if note:  # these rows are a --overwrite run's that was killed; the ones before it are aside
            warnings.append(note)
        self.no_answer = ~np.all(np.isfinite(self.omega), axis=1)
        result["no_omega_share"] = float(self.no_answer.mean())
        self.references: dict = {}
        self.gt_traj = None

    def against_ground_truth(self, reference: GroundTruthReference) -> None:
        """The ground truth's omega and heading per pair (matched by time or index), and a hint
        where its times fit far better shifted."""
        gt, gt_format, camera_from_body, gt_offset, match, tolerance = (
            reference.path, reference.format, reference.camera_from_body, reference.offset, reference.match,
            reference.tolerance)
        frames, t, dt, omega, status, n, stride = self.frames, self.t, self.dt, self.omega, self.status, self.n, \
            self.stride
        result, warnings = self.result, self.warnings
        gt_traj = read_ground_truth(gt, gt_format, camera_from_body)
        if gt_offset and gt_traj.times is not None:
            gt_traj = replace(gt_traj, times=gt_traj.times + float(gt_offset))
            result["ground_truth_offset_s"] = float(gt_offset)
        axes = _processed_axes(self.run_dir)
        if axes is not None:  # a run in display orientation: the ground truth is of the stored camera
            gt_traj = replace(gt_traj, R=gt_traj.R @ axes.T)
            result["ground_truth_turned"] = axes.tolist()
        self.gt_traj = gt_traj
        how = choose_match(gt_traj.times, (float(t.min()), float((t + dt).max())) if n else (0.0, 0.0), match)
        if how == "index":
            said = index_rate_notice(gt_traj.times, float(np.median(dt)) / stride if n else 0.0)
            if said:
                warnings.append(said)
            if gt_offset:
                warnings.append(f"--gt-offset {float(gt_offset):g} has no effect: the poses are matched by index")
        # A row after duplicate rows measures the motion since the last distinct image (its
        # omega is over that whole time, docs/conventions.md "Frame times"): compare it so.
        first = np.arange(n)
        for k in range(1, n):
            if status[k - 1] == "duplicate" and frames[k - 1] == frames[k] - stride:
                first[k] = first[k - 1]
        elapsed = np.concatenate([[0.0], np.cumsum(dt)])
        interval = elapsed[np.arange(n) + 1] - elapsed[first]  # dt, and the duplicates' before it
        rows = _RowFrames(frames, t, dt, first, interval, stride)
        omega_gt, v_gt, idx0 = _pair_reference(gt_traj, gt_traj.times, rows, how, tolerance, status != "duplicate")
        if not np.any(np.all(np.isfinite(omega_gt), axis=1)):
            raise GroundTruthError(f"{gt}: no frame pair of the run matches the ground truth "
                                   f"({how} matching{f', tolerance {tolerance:g} s' if how == 'timestamp' else ''}; "
                                   f"run t {t.min():.3f}-{(t + dt).max():.3f} s, frames {frames.min()}-{frames.max() + 1}; "
                                   f"ground truth {len(gt_traj)} poses"
                                   + (f", t {gt_traj.times.min():.3f}-{gt_traj.times.max():.3f} s)"
                                      if gt_traj.times is not None else ")"))
        self.references["ground truth"] = (omega_gt, v_gt)
        result["ground_truth"] = {"path": str(gt), "format": gt_format, "match": how, "matched": int((idx0 >= 0).sum())}
        if how == "timestamp":
            hint = _clock_hint(gt_traj, rows, omega, tolerance, omega_gt)
            if hint is not None:
                result["ground_truth"]["better_offset_s"] = hint["offset_s"]
                per = "deg/frame" if stride == 1 else f"deg per pair of frames {stride} apart"
                warnings.append(f"the ground truth fits the estimates {hint['ratio']:.0f}x better (omega error median "
                                f"{hint['median_deg']:.4f} against {hint['current_deg']:.4f} {per}) with its times "
                                f"shifted by {hint['offset_s']:+.3f} s: are its clock and the video's apart? "
                                f"(--gt-offset {float(gt_offset) + hint['offset_s']:g})")

    def against_gyroscope(self, reference: GyroReference) -> None:
        """The gyroscope's omega per pair, its axes and time offset given or found, its bias
        measured (and subtracted when asked)."""
        gyro, gyro_axes, gyro_offset, gyro_bias = reference.path, reference.axes, reference.offset, reference.bias
        t, dt, omega, status, warnings = self.t, self.dt, self.omega, self.status, self.warnings
        tg, wg = read_gyro(gyro)
        times = np.append(t, t[-1] + dt[-1])
        info = {"path": str(gyro)}
        reach = GYRO_MAX_OFFSET_S if gyro_offset == "auto" else abs(float(gyro_offset))
        shift = 0.0 if gyro_offset == "auto" else float(gyro_offset)
        if times[0] - shift > tg[-1] + reach or times[-1] - shift < tg[0] - reach:
            unit = " (nanoseconds? the log's times are in seconds)" if tg[-1] > 1e12 else ""
            raise GroundTruthError(f"{gyro}: the gyroscope's times ({tg[0]:.6g} to {tg[-1]:.6g} s) and the run's "
                                   f"({times[0]:.3f} to {times[-1]:.3f} s) do not overlap{unit}: give the log on the "
                                   f"video's clock, or --gyro-offset SECONDS")
        if gyro_axes == "auto" or gyro_offset == "auto":
            est = estimate_gyro_alignment(tg, wg, times, omega, max_offset=GYRO_MAX_OFFSET_S)
            if not np.isfinite(est["correlation"]):
                raise GroundTruthError(f"{gyro}: too few frame intervals inside the gyroscope log to align it "
                                       f"(times {tg[0]:.6g} to {tg[-1]:.6g} s, the run's {times[0]:.3f} to "
                                       f"{times[-1]:.3f} s)")
            info["estimated"] = {"axes": _format_axes(est["axis_map"]), "offset_s": est["offset"],
                                 "correlation": est["correlation"]}
            if gyro_offset == "auto" and abs(est["offset"]) >= GYRO_MAX_OFFSET_S - 1e-9:
                warnings.append(f"--gyro: the time offset found, {est['offset']:+.3f} s, is at the search's bound "
                                f"(+-{GYRO_MAX_OFFSET_S} s): the clocks are probably further apart; give "
                                f"--gyro-offset SECONDS")
            if est["correlation"] < GYRO_MIN_CORRELATION:
                warnings.append(f"--gyro: the log correlates {est['correlation']:.2f} with the estimates at its best "
                                f"axes and offset (below {GYRO_MIN_CORRELATION}): a wrong log, clock or unit? The "
                                f"numbers against it are not to be trusted")
        M = est["axis_map"] if gyro_axes == "auto" else parse_axes(gyro_axes)
        off = est["offset"] if gyro_offset == "auto" else float(gyro_offset)
        rot = integrate_gyro(tg, wg, t, t + dt, axis_map=M, offset=off)
        info.update({"axes": _format_axes(M), "offset_s": off})
        w_gyro = rot / dt[:, None]
        bias = gyro_bias_estimate(w_gyro, omega, status)
        info["bias_measured"] = bias
        if gyro_bias == "auto" and bias is not None:
            w_gyro = w_gyro - np.asarray(bias["rad_s"])
            info["bias_subtracted_rad_s"] = bias["rad_s"]
        elif gyro_bias not in ("none", "auto"):
            given = np.asarray(gyro_bias, float).reshape(3)
            w_gyro = w_gyro - given
            info["bias_subtracted_rad_s"] = given.tolist()
        elif bias is not None and bias["significant"]:
            warnings.append("--gyro: the gyroscope reads (" + ", ".join(f"{np.degrees(b):+.3f}" for b in bias["rad_s"])
                            + ") deg/s more than the estimates on average, "
                            + f"{bias['z_max']:.0f} sigma from zero: a gyroscope bias? (--gyro-bias auto subtracts it)")
        self.references["gyroscope"] = (w_gyro, None)
        self.result["gyroscope"] = info

    def check_coverage(self) -> None:
        """Refuse a reference that covers no pair, warn about one that covers few; refuse a run
        without any omega."""
        status, n, result, warnings = self.status, self.n, self.result, self.warnings
        # Coverage of the pairs there is something to compare (a duplicate frame's row has no omega).
        comparable = status != "duplicate"
        n_comparable = int(comparable.sum())
        for name, (w_ref, _) in self.references.items():
            covered = int(np.sum(np.all(np.isfinite(w_ref), axis=1) & comparable))
            if covered == 0:
                raise GroundTruthError(f"the {name} covers none of the run's {n} pairs")
            if covered < GT_MIN_COVERAGE * n_comparable:
                warnings.append(f"the {name} covers {covered} of the run's {n_comparable} pairs"
                                + (" that are not duplicates" if n_comparable < n else "")
                                + ": the statistics are of those only")
        result["warnings"] = warnings
        if self.no_answer.all():
            raise RunFileError(f"{self.run_dir / 'motion.csv'}: no pair has an estimate of omega (statuses: "
                               + ", ".join(f"{k} {v}" for k, v in result["counts"].items()) + "); nothing to evaluate")

    def omega_errors(self) -> dict:
        """The omega (and heading) error statistics against every reference; returns name ->
        (reference omega, error deg/s) per pair for the plots."""
        omega, v, dt, status, result = self.omega, self.v, self.dt, self.status, self.result
        per_pair = {}
        for name, (w_ref, v_ref) in self.references.items():
            err_s = np.degrees(np.linalg.norm(omega - w_ref, axis=1))
            err_f = err_s * dt
            entry = {"omega_error_deg_per_s": error_statistics(err_s, status),
                     "omega_error_deg_per_frame": error_statistics(err_f, status)}
            med = entry["omega_error_deg_per_frame"]["all"]["median"]
            ok_status = status == "ok"
            entry["ok_frames_above_5x_median"] = int(np.sum(ok_status & (err_f > 5 * med))) if np.isfinite(med) else 0
            if v_ref is not None:
                ang = angle_between(v, v_ref)
                entry["direction_error_deg"] = error_statistics(ang, status)
                entry["sign_flips"] = int(np.sum(ang > 90))
                entry["direction_compared"] = int(np.sum(np.isfinite(ang)))
            result[name.replace(" ", "_")] = {**result.get(name.replace(" ", "_"), {}), **entry}
            per_pair[name] = (w_ref, err_s)
        return per_pair

    def trajectory_errors(self, tolerance: float):
        """RPE, ATE after Sim(3) and the scale's statistics of trajectory.tum against the ground
        truth; returns (aligned positions, true positions, times) for the plots, or None."""
        gt_traj, frames, stride, motion, result = self.gt_traj, self.frames, self.stride, self.motion, self.result
        if gt_traj is None or not (self.run_dir / "trajectory.tum").is_file():
            return None
        est = read_tum(self.run_dir / "trajectory.tum")
        est_frames = np.concatenate([frames[:1], frames + stride])[: len(est)]
        idx = match_ground_truth(gt_traj.times, len(gt_traj), est_frames, est[:, 0], result["ground_truth"]["match"],
                                 tolerance)
        ok = idx >= 0
        aligned = None
        moves = ok.sum() >= 3 and float(np.ptp(gt_traj.t[idx[ok]], axis=0).max()) > 1e-9
        if ok.sum() >= 3 and not moves:
            result["ate_sim3"] = {"n": int(ok.sum()), "note": "no translation in the ground truth: nothing to align"}
        if ok.sum() >= 3 and moves:
            R_est = rotation_from_quaternion(est[ok, 4:8])
            rpe = relative_pose_error(R_est, est[ok, 1:4], gt_traj.R[idx[ok]], gt_traj.t[idx[ok]])
            ate = absolute_trajectory_error(est[ok, 1:4], gt_traj.t[idx[ok]], with_scale=True)
            result["rpe"] = {"rotation_deg": error_statistics(rpe["rotation_deg"])["all"],
                             "direction_deg": error_statistics(rpe["direction_deg"])["all"]}
            aligned_est = ate.get("aligned")
            ape = np.linalg.norm(aligned_est - gt_traj.t[idx[ok]], axis=1) if aligned_est is not None else None
            result["ate_sim3"] = {**(error_statistics(ape)["all"] if ape is not None else {}),
                                  **{k: ate[k] for k in ("rmse", "mean", "median", "max", "scale", "n")}}
            aligned = (aligned_est, gt_traj.t[idx[ok]], est[ok, 0])
            result["scale"] = _scale_statistics(est[:, 1:4], np.where(ok[:, None], gt_traj.t[np.maximum(idx, 0)],
                                                                       np.nan), ate, motion["scale_source"],
                                                reference_rows(motion["frame"], motion["scale_reference"]))
        return aligned


def _scale_statistics(est_positions, gt_positions, ate: dict, sources, reference_rows=None) -> dict:
    """How the trajectory's scale holds along it: the path length, ATE as a share of it, the
    scale drift (each step's length after the Sim(3) scale over the true one, minus 1) and the
    error of the step-length ratios where the run measured them (``scale_source`` ratio; to
    the row ``scale_reference`` names)."""
    gt_steps = step_lengths(gt_positions)
    path = float(np.nansum(gt_steps))
    drift = scale_drift(est_positions, gt_positions, ate["scale"])
    est_steps = step_lengths(est_positions)
    n = min(len(est_steps), len(gt_steps))
    reference = None if reference_rows is None or len(reference_rows) < n else np.asarray(reference_rows)[:n]
    ratio_errors = step_ratio_errors(est_steps[:n], gt_steps[:n], reference)
    sources = np.asarray(sources)
    out = {"path_length": path, "ate_rmse_share_of_path": ate["rmse"] / path if path > 0 else float("nan"),
           "drift": error_statistics(drift)["all"],
           "sources": {str(k): int(np.sum(sources == k)) for k in sorted(set(sources.tolist())) if k}}
    if len(sources) == len(ratio_errors) + 1:  # step k's ratio to step k - 1 is row k's
        measured = ratio_errors[sources[1:] == "ratio"]
        finite = measured[np.isfinite(measured)]
        out["ratio_error"] = {"n": int(len(finite)),
                              "median_abs": float(np.median(np.abs(finite))) if len(finite) else float("nan"),
                              "mean": float(np.mean(finite)) if len(finite) else float("nan")}
    return out


def _savefig(fig, path: Path) -> None:
    """Save a plot beside its temporary name and rename it over ``path`` (never through a link)."""
    import os

    tmp = path.with_name(path.stem + ".tmp.png")
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    fig.savefig(tmp, dpi=80)
    os.replace(tmp, path)


def statistics_rows(res: dict) -> list[tuple[str, str, dict]]:
    """(quantity, unit, statistics) of every error an evaluation measured, in the order of
    its table (the rows ``flowmotion eval`` prints, evo's columns)."""
    rows = []
    for ref in ("ground_truth", "gyroscope"):
        r = res.get(ref) or {}
        against = "" if ref == "ground_truth" else " (gyroscope)"
        per_pair = res.get("frames_per_pair", 1)
        for key, label, unit in (("omega_error_deg_per_frame", "ω error",
                                  "°/frame" if per_pair == 1 else f"°/pair ({per_pair} fr)"),
                                 ("omega_error_deg_per_s", "ω error", "°/s"),
                                 ("direction_error_deg", "heading error", "°")):
            if key in r and r[key]["all"]["n"]:
                rows.append((label + against, unit, r[key]["all"]))
    if "ate_sim3" in res and "sse" in res["ate_sim3"] and "scale" in res["ate_sim3"]:
        rows.append(("APE after Sim(3)", "gt units", res["ate_sim3"]))
    if "rpe" in res:
        rows.append(("RPE rotation (1 pair)", "°", res["rpe"]["rotation_deg"]))
        if res["rpe"]["direction_deg"]["n"]:
            rows.append(("RPE direction (1 pair)", "°", res["rpe"]["direction_deg"]))
    if "scale" in res and res["scale"]["drift"]["n"]:
        rows.append(("scale drift (step/true - 1)", "1", res["scale"]["drift"]))
    return rows


def scale_summary(res: dict) -> str:
    """One line on the trajectory's scale (empty without ``res["scale"]``): the path, ATE as a
    share of it, the step-ratio errors where the run measured them, the scale sources."""
    sc = res.get("scale")
    if not sc:
        return ""
    text = f"trajectory: path {sc['path_length']:.4g} gt units, ATE {100 * sc['ate_rmse_share_of_path']:.2f} % of it"
    ratio = sc.get("ratio_error")
    if ratio and ratio["n"]:
        text += (f"; step-length ratios measured on {ratio['n']} pairs: median error {100 * ratio['median_abs']:.2f} %, "
                 f"mean (bias) {100 * ratio['mean']:+.3f} %")
    if sc["sources"]:
        text += "; scale_source " + ", ".join(f"{k} {v}" for k, v in sc["sources"].items())
    return text


def statistics_table(res: dict, markdown: bool = False) -> str:
    """The evo-style statistics table (``rmse mean median std min max sse n``)."""
    from .core.evaluation import STATISTICS

    rows = statistics_rows(res)
    head = ["quantity", "unit", *STATISTICS, "n"]
    body = [[q, u, *(f"{st[k]:.4g}" for k in STATISTICS), str(st["n"])] for q, u, st in rows]
    if markdown:
        return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
                         + ["| " + " | ".join(r) + " |" for r in body])
    widths = [max(len(x[i]) for x in [head] + body) for i in range(len(head))]
    fmt = lambda r: "  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))  # noqa: E731
    return "\n".join([fmt(head)] + [fmt(r) for r in body])


def _markdown(res: dict) -> str:
    lines = [f"# Evaluation of {res['run']}", "", f"{res['pairs']} frame pairs; statuses: "
             + ", ".join(f"{k} {v}" for k, v in res["counts"].items())
             + f"; without ω: {100 * res['no_omega_share']:.1f} %."
             + (f" **The run did not complete** (summary.json: `{res['run_status']}`): these pairs are part of "
                f"the input." if res.get("run_status") not in (None, "completed") else ""), "",
             "## Statistics", "", statistics_table(res, markdown=True), ""]
    for ref in ("ground_truth", "gyroscope"):
        if ref not in res or "omega_error_deg_per_frame" not in res[ref]:
            continue
        r = res[ref]
        lines += [f"## Against the {ref.replace('_', ' ')}, by status", "",
                  "| quantity | status | n | median | RMS | p95 | max |", "|---|---|---|---|---|---|---|"]
        per_frame = "°/frame" if res.get("frames_per_pair", 1) == 1 else f"°/pair of frames {res['frames_per_pair']} apart"
        for key, label in (("omega_error_deg_per_frame", f"ω error {per_frame}"), ("omega_error_deg_per_s", "ω error °/s"),
                           ("direction_error_deg", "heading error °")):
            if key not in r:
                continue
            groups = {"all": r[key]["all"], **r[key].get("by_status", {})}
            for g, st in groups.items():
                lines.append(f"| {label} | {g} | {st['n']} | {st['median']:.4f} | {st['rms']:.4f} | {st['p95']:.4f} | "
                             f"{st['max']:.4f} |")
        if "sign_flips" in r:
            lines.append(f"\nHeading sign flips (> 90°): {r['sign_flips']} of {r['direction_compared']}.")
        lines.append(f"`ok` frames with ω error above 5 × the median: {r['ok_frames_above_5x_median']}.")
        if ref == "gyroscope":
            lines.append(f"Gyroscope axes `{r['axes']}`, offset {r['offset_s']:.4f} s"
                         + (f" (estimated: correlation {r['estimated']['correlation']:.3f})" if "estimated" in r else "") + ".")
        lines.append("")
    if "ate_sim3" in res and "note" in res["ate_sim3"]:
        lines += ["## Trajectory", "", f"APE: n/a ({res['ate_sim3']['note']}).", ""]
    elif "ate_sim3" in res:
        lines += ["## Trajectory", "",
                  f"APE after Sim(3) alignment of the estimate to the ground truth (Umeyama; a monocular run "
                  f"has no scale): scale {res['ate_sim3']['scale']:.4f}; RPE over one pair: the rotation and the "
                  f"translation direction (scale-free).", ""]
        if scale_summary(res):
            lines += [scale_summary(res)[0].upper() + scale_summary(res)[1:] + ". Scale drift: each step's length "
                      "after the Sim(3) scale over the true one, minus 1 (docs/trajectory.md).", ""]
    lines += ["Plots: `eval_omega.png` (ω against the references), `eval_errors.png` (histograms of the ω and "
              "heading errors), `eval_trajectory.png` (the aligned trajectories coloured by APE, errors over time).",
              ""]
    return "\n".join(lines)


def _plots(run_dir, t, omega, per_pair, status, aligned, heading=None):
    """eval_omega.png, eval_errors.png, eval_trajectory.png: rates in °/s, angles in °,
    positions in the ground truth's units."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for k, ax in enumerate(axes):
        # as in the recording: the estimate a line, the references dots
        ax.plot(t, np.degrees(omega[:, k]), "-", color="tab:blue", lw=1.5, label="flowmotion")
        for j, (name, (w_ref, _)) in enumerate(per_pair.items()):
            ax.plot(t, np.degrees(w_ref[:, k]), ".", color=("k", "tab:orange")[j % 2], ms=3, label=name)
        bad = ~np.isin(status, OMEGA_STATUSES)
        if bad.any():
            ax.plot(t[bad], np.zeros(bad.sum()), "rx", label="no ω (status)")
        ax.set_ylabel(f"ω{'xyz'[k]} (°/s)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="best")
    axes[0].set_title("camera angular velocity, camera axes")
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    _savefig(fig, run_dir / EVAL_PLOTS[0])
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, (_, err_s) in per_pair.items():
        e = err_s[np.isfinite(err_s)]
        if len(e):
            axes[0].hist(e, bins=30, alpha=0.6, label=name)
    axes[0].set_xlabel("ω error |ω − ω_ref| (°/s)")
    axes[0].set_ylabel("frame pairs")
    axes[0].set_title("angular velocity error")
    axes[0].legend(fontsize=8)
    if heading is not None and np.isfinite(heading).any():
        axes[1].hist(heading[np.isfinite(heading)], bins=30, color="tab:orange", alpha=0.8, label="ground truth")
        axes[1].legend(fontsize=8)
    else:
        axes[1].text(0.5, 0.5, "no heading reference", ha="center", va="center", transform=axes[1].transAxes)
    axes[1].set_xlabel("heading error (°)")
    axes[1].set_ylabel("frame pairs")
    axes[1].set_title("translation direction error")
    fig.tight_layout()
    _savefig(fig, run_dir / EVAL_PLOTS[1])
    plt.close(fig)

    fig, axes = plt.subplots(2, 2, figsize=(11, 8), layout="constrained")
    if aligned is not None and aligned[0] is not None:
        est, gt, times = aligned
        ape = np.linalg.norm(est - gt, axis=1)
        for ax, (i, j, lab) in zip(axes[0], ((0, 1, ("x", "y")), (0, 2, ("x", "z")))):
            ax.plot(gt[:, i], gt[:, j], "-", lw=4, color="0.6", alpha=0.6, label="ground truth", zorder=1)
            sc = ax.scatter(est[:, i], est[:, j], c=ape, s=8, cmap="viridis", label="flowmotion (Sim(3)-aligned)",
                            zorder=2)
            ax.set_xlabel(f"{lab[0]} (ground-truth units)")
            ax.set_ylabel(f"{lab[1]} (ground-truth units)")
            ax.set_title(f"trajectory, {lab[0]}–{lab[1]}")
            ax.axis("equal")
            ax.grid(alpha=0.3)
        fig.colorbar(sc, ax=axes[0].tolist(), label="APE (ground-truth units)")
        axes[0][0].legend(fontsize=8, loc="best")
        axes[1][0].plot(times, ape, "-", color="tab:purple")
        axes[1][0].set_xlabel("time (s)")
        axes[1][0].set_ylabel("APE (ground-truth units)")
        axes[1][0].set_title("position error over time (after Sim(3) alignment)")
        axes[1][0].grid(alpha=0.3)
    else:
        for ax in axes[0]:
            ax.text(0.5, 0.5, "no trajectory to align", ha="center", va="center", transform=ax.transAxes)
        axes[1][0].axis("off")
    for name, (_, err_s) in per_pair.items():
        axes[1][1].plot(t, err_s, ".", ms=3, label=name)
    axes[1][1].set_xlabel("time (s)")
    axes[1][1].set_ylabel("ω error (°/s)")
    axes[1][1].set_title("angular velocity error over time")
    axes[1][1].legend(fontsize=8)
    axes[1][1].grid(alpha=0.3)
    _savefig(fig, run_dir / EVAL_PLOTS[2])
    plt.close(fig)
