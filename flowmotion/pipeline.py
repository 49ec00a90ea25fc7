"""The video pipeline: measure every pair, track in order, write as it goes.

:func:`run` is what ``flowmotion run`` calls; it can be used from a notebook too. It is a
short composition of three stages:

1. **measure** (:func:`flowmotion.measure.measure_pair`): flow, samples, region analysis
   and every candidate motion of a pair - pure, so pairs run concurrently in ``jobs``
   worker processes (:func:`flowmotion.parallel.ordered_map`), results in frame order;
2. **track** (:class:`flowmotion.track.Tracker`): the choice among candidates by
   continuity, the start-up look-ahead, scale and integration - sequential and cheap;
3. **write** (:mod:`flowmotion.sinks`): motion.csv, trajectory.tum, regions.csv, the
   recording, and summary.json - every row flushed as it is written, so an interrupted or
   failed run leaves valid files with every pair it finished.

With ``RunOptions.smooth`` a smoothing stage (:class:`flowmotion.smooth.PairSmoother`) sits
between 2 and 3: the pairs reach the writers ``smooth_lag`` pairs late with their smoothed
motion, and whatever it holds is written when the run ends, however it ends.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import shutil
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterator, NamedTuple, Optional, Union

import numpy as np

from . import __version__
from .core.evaluation import pair_rates
from .core.status_policy import StatusPolicy
from .core.trajectory import rotation_from_quaternion
from .config import DEFAULTS, SETTINGS, check as check_setting
from .calibrate import AUTO_CAMERA, FALLBACK_NOTE, auto_camera, required_camera, weak_notice
from .errors import (CameraError, FlowmotionError, Interrupted, OptionsError, OutputError, OutputExistsError,
                     SourceError, TruncatedInputError)
from .flow import FLOW_METHODS, flow_error_model
from .interrupts import raise_if_stopped
from .io.camera import Camera, quarter_turn_matrix
from .io.groundtruth import (GT_MIN_COVERAGE, GT_OFFSET_MAX_S, GroundTruthPoses, choose_match,
                              index_rate_notice, read_ground_truth)
from .io.video import MIN_SIZE_PX, Frame, SourceSpec, frame_pairs, open_source
from .io.writers import read_tum, write_json_atomic, write_text_atomic
from .measure import (ESTIMATORS, MeasureSettings, PairMeasurement, measure_pair, measure_with_settings,
                      rotation_prewarp, use_settings)
from .parallel import default_jobs, ordered_map, prestart_workers, single_threaded_numerics
from .regions import grid_regions, regions_from_masks
from .samples import FB_CHECKS
from .evaluate import EVAL_OUTPUTS
from .sinks import SINKS, STANDARD_SINKS, SinkContext, run_sinks, sink_filename
from .smooth import PairSmoother, SmoothSettings, parse_noise
from .timing import stage
from .track import ScalePolicy, Tracker

__all__ = ["RunOptions", "RunResult", "RunPlan", "OutputExistsError", "OWN_OUTPUTS", "own_outputs", "SUMMARY_FILE",
           "validate_options", "run", "plan_run", "write_run", "RunHooks", "run_policy", "measure_video",
           "ground_truth_rates", "rotation_prewarp", "ESTIMATORS", "check_run_arguments", "run_ending", "RunEnding"]

JPEG_QUALITY = 80
MAX_RECORDED_IMAGES = 300  # inputs with more frames log every n-th image (unless image_every is given)


MAX_JOBS = 256  # worker processes (each holds a copy of the measurement code: ~150 MB)
SUMMARY_FILE = "summary.json"


def own_outputs() -> tuple:
    """flowmotion's own files in a run directory, what ``--overwrite`` replaces (nothing else
    is touched): every standard sink's file (:data:`flowmotion.sinks.STANDARD_SINKS`, those
    registered since too), summary.json, and what ``eval`` writes."""
    return tuple(f for f in (sink_filename(n) for n in STANDARD_SINKS) if f) + (SUMMARY_FILE,) + EVAL_OUTPUTS


OWN_OUTPUTS = own_outputs()  # as at import; own_outputs() also counts sinks registered since
PREVIOUS_DIR = ".flowmotion-previous"  # the outputs --overwrite replaces, kept until the new run's first pair
STASH_MARKER = ".flowmotion-stash"  # inside PREVIOUS_DIR: it is flowmotion's (never a user's folder)
LOCK_INFO = ".flowmotion-lock"  # who writes the folder (pid, start, command) while the folder's lock is held
# The lock record's size: written padded to it, so that a run whose summary.json cannot be written
# (a full disk) can still write its ending over the record in place, in blocks it already has.
LOCK_RECORD_BYTES = 4096


@dataclass
class RunOptions:
    """Settings of a run (docs/pipeline.md). The settings that are not per input are
    :data:`flowmotion.config.SETTINGS`, which holds their defaults, ranges and help once (the
    command line's options of ``run`` and ``batch`` are made from it); the others (``masks``,
    ``timestamps``, ``gt``, ``overwrite``, ``jobs``, ``extra_sinks``) are the input's or the
    run's own."""

    flow: str = DEFAULTS["flow"]
    estimator: str = DEFAULTS["estimator"]  # or "linear", "heeger_jepson", "opencv" (baselines, for comparison)
    regions: str = DEFAULTS["regions"]  # "none": no region analysis
    masks: Optional[list] = None
    max_samples: int = DEFAULTS["max_samples"]
    threshold_px: float = DEFAULTS["threshold_px"]
    flow_precision_px: float = DEFAULTS["flow_precision_px"]  # noise floor of the model tests, px per frame
    fb_threshold_px: Optional[float] = DEFAULTS["fb_threshold_px"]  # px; None: the check's own (1.0 px for both built-in checks)
    fb_check: str = DEFAULTS["fb_check"]  # backward field of the forward-backward check (flowmotion.samples)
    prewarp: str = DEFAULTS["prewarp"]  # "auto": a second pass derotated by the first's estimate when it turns > prewarp_min_px; "pilot"; "off" (MeasureSettings)
    prewarp_min_px: float = DEFAULTS["prewarp_min_px"]
    ambiguity_px: float = DEFAULTS["ambiguity_px"]  # 'ambiguous': a competing minimum's rotation moves the image by more than this
    max_sigma_px: float = DEFAULTS["max_sigma_px"]  # 'uncertain': omega's uncertainty moves the image by more than this (px per frame)
    max_sigma_ratio: float = DEFAULTS["max_sigma_ratio"]  # ... or by more than this many times the run's median so far
    start: int = DEFAULTS["start"]
    end: Optional[int] = DEFAULTS["end"]
    stride: int = DEFAULTS["stride"]
    resize: Optional[tuple] = DEFAULTS["resize"]
    fps: Optional[float] = DEFAULTS["fps"]  # explicit frame rate: overrides the container's timestamps
    timestamps: Optional[list] = None
    orientation: str = DEFAULTS["orientation"]  # "sensor": frames as stored; "display": turned as the rotation tag says
    speed: Optional[float] = DEFAULTS["speed"]  # m/s; None: unit speed (up to scale)
    plane_distance: Optional[float] = DEFAULTS["plane_distance"]  # m, perpendicular distance to the dominant plane
    gt: Optional[str] = None  # TUM ground truth
    gt_match: str = DEFAULTS["gt_match"]  # poses to frames: "auto" (by time; refused if the clocks do not overlap), "timestamp", "index"
    gt_offset: float = DEFAULTS["gt_offset"]  # s added to the ground truth's times to put them on the run's clock
    gt_format: str = DEFAULTS["gt_format"]  # of gt: "tum", "kitti" (no times: matched by index), "euroc" (flowmotion.io.groundtruth)
    recording: bool = DEFAULTS["recording"]
    recording_video: bool = DEFAULTS["recording_video"]  # reference the input MP4 (H.264/VP9/AV1) instead of JPEG frames; needs FFmpeg in the viewer
    image_every: Optional[int] = DEFAULTS["image_every"]  # log every n-th frame image (default: decimate long inputs)
    overwrite: bool = False
    rescale_camera: bool = DEFAULTS["rescale_camera"]
    seed: int = DEFAULTS["seed"]
    jobs: Optional[int] = None  # pairs measured at once (default: every core); results do not depend on it
    extra_sinks: tuple = ()  # names of flowmotion.sinks.SINKS fed every tracked pair besides the standard files
    # Where the settings came from (the command line's --preset and --config file): summary.json's settings_origin
    origin: Optional[dict] = None
    # The status rules' thresholds (flowmotion.core.status_policy; None: the default policy), with
    # ambiguity_px, max_sigma_px and max_sigma_ratio above where those are not at their defaults;
    # summary.json's status_policy
    policy: Optional[StatusPolicy] = None
    # Temporal smoothing (flowmotion.smooth, docs/smoothing.md): smoothed columns in motion.csv and
    # trajectory_smoothed.tum; every file's rows are then written smooth_lag pairs late.
    smooth: bool = DEFAULTS["smooth"]
    smooth_lag: int = DEFAULTS["smooth_lag"]  # pairs
    smooth_model: str = DEFAULTS["smooth_model"]  # "constant_acceleration" or "random_walk"
    smooth_omega_noise: Optional[Union[float, str]] = DEFAULTS["smooth_omega_noise"]  # the model's unit; "auto": ML per run; None: default
    smooth_heading_noise: Optional[Union[float, str]] = DEFAULTS["smooth_heading_noise"]  # 1/s per sqrt(Hz); "auto"; None: default


@dataclass
class RunResult:
    out_dir: Path
    summary: dict
    files: dict = field(default_factory=dict)


def ground_truth_rates(path, frames: list[int], times: list[float]) -> dict:
    """Camera angular velocity (rad/s, camera axes) and translation direction per frame pair
    from a TUM ground truth whose line k is frame k: ``rotvec(R_k^T R_k+1) / dt`` and
    ``R_k^T (t_k+1 - t_k)``."""
    rows = read_tum(path)
    frames, times = np.asarray(frames, int), np.asarray(times, float)
    inside = np.flatnonzero(frames[1:] >= len(rows))
    n = int(inside[0]) if len(inside) else len(frames) - 1  # the pairs before the ground truth ends
    a, b = frames[:n], frames[1:n + 1]
    omega, v = pair_rates(rotation_from_quaternion(rows[a, 4:8]), rows[a, 1:4], rotation_from_quaternion(rows[b, 4:8]),
                          rows[b, 1:4], times[1:n + 1] - times[:n])
    return {int(k): (w, d) for k, w, d in zip(a, omega, v)}


def _own_outputs_quiet(out_dir: Path) -> list[Path]:
    """:func:`_own_outputs`, empty where the folder cannot be read."""
    try:
        return _own_outputs(out_dir)
    except OSError:
        return []


def _own_outputs(out_dir: Path, extra: tuple = ()) -> list[Path]:
    names = set(own_outputs()) | set(extra)
    return [p for p in out_dir.iterdir()
            if p.name in names or (p.name.endswith(".tmp") and p.name[:-4] in names)
            or (p.name.endswith(".tmp.png") and p.name[:-8] + ".png" in names)]


class _OutputDir:
    """The run directory, prepared so that a run never loses the previous results.

    Without ``overwrite`` the directory must be empty (or new). With it, flowmotion's own
    outputs there (:func:`own_outputs`; links are moved as links, their targets never
    touched) are moved into ``.flowmotion-previous/`` and the new run writes fresh files
    beside the user's other files. Once the new run has written its first pair the old
    outputs are deleted; a run that ends before its first pair (bad input found late, an
    interruption, a crash) puts them back.
    """

    def __init__(self, out_dir: Path, overwrite: bool, extra_names: tuple = ()):
        self.path = Path(out_dir)
        self.extra = tuple(extra_names)
        self.previous: Optional[Path] = None
        self.reclaimed: Optional[Path] = None  # a killed --overwrite run's stash, taken as this run's previous outputs
        self.created: list[Path] = []  # the folders this run made (the output folder, then its parents made)
        self.taken_over: Optional[dict] = None  # the lock record of a run that died holding the folder
        self._lock = None
        try:
            if self.path.is_symlink() and not self.path.exists():
                raise OutputError(f"output path {self.path} is a broken link")
            if self.path.exists() and not self.path.is_dir():
                raise OutputExistsError(f"output path {self.path} exists and is not a directory")
            existed = self.path.exists()
            missing, folder = [], self.path
            while not folder.exists() and not folder.is_symlink() and folder != folder.parent:
                missing.append(folder)
                folder = folder.parent
            self.path.mkdir(parents=True, exist_ok=True)
            self.created = missing
            self._lock = _FolderLock(self.path)  # one writer per folder, before anything there is judged
            self.taken_over = self._lock.stale
            if existed and any(p.name != LOCK_INFO for p in self.path.iterdir()) and not overwrite:
                note = previous_outputs_note(self.path)
                raise OutputExistsError(f"output directory {self.path} is not empty (use --overwrite)"
                                        + (f"; {note}" if note else ""))
            if not os.access(self.path, os.W_OK | os.X_OK):
                raise OutputError(f"output directory {self.path} is not writable")
            self._lock.write_record()
            stash = self.path / PREVIOUS_DIR
            own = _own_outputs(self.path, self.extra)
            if stash.is_dir() and not stash.is_symlink() and (stash / STASH_MARKER).is_file():
                # An earlier --overwrite run stopped before its first pair without restoring
                # (killed): the stash holds the last good results, the folder that run's empty files.
                for p in own:
                    p.unlink()
                self.previous = stash
                self.reclaimed = stash
            elif own:
                if stash.exists() or stash.is_symlink():  # the user's, not flowmotion's
                    raise OutputError(f"{stash} is in the way: flowmotion keeps the previous outputs there while "
                                      f"--overwrite runs; move it")
                stash.mkdir()
                (stash / STASH_MARKER).write_text("flowmotion's previous outputs, kept until the new run's first pair\n")
                for p in own:
                    os.rename(p, stash / p.name)
                self.previous = stash
        except BaseException as exc:
            self.release()
            if isinstance(exc, FileExistsError):
                raise OutputError(f"cannot prepare {self.path}: {exc.filename} exists") from None
            if isinstance(exc, OSError) and not isinstance(exc, OutputError):
                raise OutputError(f"cannot write to {self.path}: {exc.strerror or exc}") from None
            raise

    def release(self) -> None:
        """The run has ended: its lock record removed (kept where it holds the run's ending,
        :meth:`record_ending`), the folder's lock released."""
        if self._lock is not None:
            self._lock.release()
            self._lock = None
        self._remove_if_empty()

    def _remove_if_empty(self) -> None:
        """The folders this run made and wrote nothing into (a stop as it started: a signal
        before its first file) go, the output folder and the parents made for it: a run that
        wrote nothing leaves nothing. A folder the user made, or one with anything in it, stays."""
        try:
            if not self.created or any(self.path.iterdir()):
                return
        except OSError:
            return
        for folder in self.created:  # the output folder first, then up
            try:
                folder.rmdir()  # only while empty: a file put there meanwhile keeps it
            except OSError:
                return
        self.created = []

    def record_ending(self, status: str, error: Optional[str]) -> bool:
        """summary.json could not say how the run ended (a full disk): the lock record says it
        instead, and stays (:func:`recorded_ending`). Whether it could be written."""
        return self._lock is not None and self._lock.record_ending(status, error)

    def commit(self) -> None:
        """The new run has a pair: the previous outputs go."""
        if self.previous is not None:
            shutil.rmtree(self.previous, ignore_errors=True)
            self.previous = None

    def restore(self) -> bool:
        """The new run has nothing: remove its files and put the previous outputs back."""
        if self.previous is None:
            return False
        if not self.previous.is_dir():  # removed under the run (by hand): nothing to put back, nothing deleted
            self.previous = None
            return False
        for p in _own_outputs(self.path, self.extra):
            p.unlink()
        for p in self.previous.iterdir():
            if p.name != STASH_MARKER:
                os.replace(p, self.path / p.name)
        (self.previous / STASH_MARKER).unlink(missing_ok=True)
        self.previous.rmdir()
        self.previous = None
        return True


class _FolderLock:
    """One writer per output folder: an advisory lock (``flock``) on the folder itself, held
    while the run writes there, and a record of who holds it (:data:`LOCK_INFO`: pid, start,
    command) for the message a second run prints.

    The operating system releases the lock when its holder ends in any way (a crash, SIGKILL),
    so a lock is never stale; a record left by a killed run is taken over (``stale``: its
    contents, for a notice). Where the file system has no ``flock`` (some network file systems;
    Windows has no ``fcntl``) the folder is written unlocked.

    Raises
    ------
    OutputExistsError
        Another process holds the folder's lock (exit code 4).
    """

    def __init__(self, path: Path):
        self.path = path
        self.record = path / LOCK_INFO
        self.fd: Optional[int] = None
        self.stale: Optional[dict] = None
        self.written = False  # the record is this run's (a refused run leaves a dead run's record)
        self.keep = False  # the record holds the run's ending (summary.json could not): left for eval
        self.info: dict = {}  # this run's record: pid, start, command
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            return
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            who = lock_holder(path)
            raise OutputExistsError(f"output directory {path} is being written by another run ({who}); wait for "
                                    f"it to end or choose another output directory") from None
        except OSError:  # no flock here (ENOLCK, EOPNOTSUPP): unlocked, as before
            os.close(fd)
            return
        self.fd = fd
        self.stale = self._read() if self.record.exists() else None

    @classmethod
    def refuse_if_held(cls, path: Path) -> None:
        """Raise :class:`OutputExistsError` if another process holds ``path``'s lock now (a
        folder that does not exist, or cannot be opened, is for the real lock to judge)."""
        if not path.is_dir():
            return
        try:
            lock = cls(path)
        except OutputExistsError:
            raise
        except OSError:
            return
        lock.release()

    def _read(self) -> dict:
        try:
            data = json.loads(self.record.read_text())
            return data if isinstance(data, dict) else {}
        except (OSError, ValueError):
            return {}

    def write_record(self) -> None:
        if self.fd is None:
            return
        self.info = {"pid": os.getpid(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                     "command": " ".join([os.path.basename(sys.argv[0])] + sys.argv[1:]) if sys.argv else ""}
        write_text_atomic(self.record, _padded_record(self.info))
        self.written = True

    def record_ending(self, status: str, error: Optional[str]) -> bool:
        """Write the run's ending (``status``, ``error``) over this run's record, in place: the
        record's blocks are already the file's, so a full disk takes it (where the file system
        does not copy on write). The record then stays when the lock is released."""
        if self.fd is None or not self.written:
            return False
        text = _padded_record({**self.info, "ended": status, "error": error or ""})
        try:
            fd = os.open(self.record, os.O_WRONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
        except OSError:
            return False
        try:
            data, offset = memoryview(text.encode("utf-8")), 0
            while offset < len(data):
                offset += os.pwrite(fd, data[offset:], offset)
        except OSError:
            return False
        finally:
            os.close(fd)
        self.keep = True
        return True

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            if self.written and not self.keep:
                self.record.unlink(missing_ok=True)
        except OSError:  # the folder is gone or read-only now: the record goes with the lock's release
            pass
        os.close(self.fd)
        self.fd = None


def refuse_if_written(out_dir) -> None:
    """Raise :class:`OutputExistsError` (exit code 4) where a live run holds ``out_dir``'s writer
    lock now: the folder is that run's, whatever it holds (a folder that does not exist, or
    cannot be opened, is for the run's own lock to judge)."""
    _FolderLock.refuse_if_held(Path(out_dir))


def lock_holder(out_dir) -> str:
    """Who holds ``out_dir``'s writer lock, as its record says (``flowmotion pid N, started T:
    COMMAND``; ``another process`` without a record)."""
    try:
        holder = json.loads((Path(out_dir) / LOCK_INFO).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        holder = None
    if not isinstance(holder, dict) or not holder:
        return "another process"
    return (f"flowmotion pid {holder.get('pid')}, started {holder.get('started')}: "
            f"{holder.get('command', '')}").rstrip(": ")


def stashed_outputs(out_dir) -> Optional[Path]:
    """``out_dir``'s ``.flowmotion-previous/`` where it is flowmotion's (its marker inside): the
    outputs a ``--overwrite`` run moved aside and, ended before its first pair without putting
    them back (killed), left there; None otherwise."""
    stash = Path(out_dir) / PREVIOUS_DIR
    try:
        return stash if stash.is_dir() and not stash.is_symlink() and (stash / STASH_MARKER).is_file() else None
    except OSError:
        return None


def previous_outputs_note(out_dir) -> Optional[str]:
    """Where the previous outputs of ``out_dir`` are when a ``--overwrite`` run left them in
    ``.flowmotion-previous/`` (:func:`stashed_outputs`), how to put them back and what a run
    with ``--overwrite`` does with them; None when there are none."""
    import shlex

    stash = stashed_outputs(out_dir)
    if stash is None:
        return None
    def arg(path) -> str:  # a shell word, never taken for an option (a relative path may start with '-')
        text = str(path)
        return shlex.quote(f"./{text}" if text.startswith("-") else text)

    # the killed run's own files (without pairs): removed first, so that none of them is left beside
    files_beside = _own_outputs_quiet(Path(out_dir))
    theirs = sorted(p for p in files_beside if not (stash / p.name).exists())
    removed = f"rm -f {' '.join(arg(p) for p in theirs)} && " if theirs else ""
    restore = (f"{removed}mv {arg(stash)}/* {arg(Path(out_dir))}/ && rm -r {arg(stash)} && rm -f "
               f"{arg(Path(out_dir) / LOCK_INFO)}")  # and the killed run's record of its lock
    beside = "; the files beside it are that run's, without pairs" if files_beside else ""
    return (f"the previous outputs are in {stash} (a --overwrite run ended before its first pair without putting them "
            f"back: killed?{beside}): to restore them, `{restore}`; a run with --overwrite deletes them once it has "
            f"its first pair")


def _padded_record(record: dict) -> str:
    """A lock record as JSON (ASCII) padded with spaces to :data:`LOCK_RECORD_BYTES`, its error
    message and command cut to fit."""
    record = dict(record)
    for key in ("error", "command"):
        while len(json.dumps(record)) > LOCK_RECORD_BYTES - 1 and len(record.get(key) or "") > 3:
            over = len(json.dumps(record)) - (LOCK_RECORD_BYTES - 1)
            record[key] = record[key][:max(len(record[key]) - over - 3, 0)] + "..."
    text = json.dumps(record)
    return text + " " * max(LOCK_RECORD_BYTES - 1 - len(text), 0) + "\n"


def recorded_ending(out_dir) -> Optional[dict]:
    """The ending a run left in its folder's lock record where its summary.json could not be
    updated (a full disk: ``{"pid", "started", "command", "ended", "error"}``), or None."""
    try:
        data = json.loads((Path(out_dir) / LOCK_INFO).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("ended") else None


def validate_options(opts: "RunOptions", called: Optional[Callable[[str], str]] = None) -> None:
    """Every setting in range and of the right kind, before anything is read or written.

    ``called(field)`` names a setting in the messages (the command line passes its flags:
    ``--samples``, not ``max_samples``); by default the field's own name.

    Raises :class:`~flowmotion.errors.OptionsError` naming the setting.
    """
    called = called or (lambda field: field)

    def positive(name, value, upper=math.inf, allow_none=True, integer=False, lower_open=True):
        if value is None and allow_none:
            return
        ok = not isinstance(value, bool) and isinstance(value, (int, float, np.integer, np.floating))
        if ok:
            v = float(value)
            ok = math.isfinite(v) and (v > 0 if lower_open else v >= 0) and v <= upper
            ok = ok and (not integer or v == int(v))
        if not ok:
            kind = "a whole number" if integer else "a number"
            raise OptionsError(f"{called(name)} must be {kind} in {'(' if lower_open else '['}0, {upper:g}], "
                               f"got {value!r}")

    if opts.gt is not None and not isinstance(opts.gt, (str, os.PathLike)):
        raise TypeError(f"{called('gt')} must be a path (str or os.PathLike) or None, got {type(opts.gt).__name__}")
    if opts.timestamps is not None and (isinstance(opts.timestamps, (str, bytes, os.PathLike))
                                        or not hasattr(opts.timestamps, "__len__")):
        raise TypeError(f"{called('timestamps')} must be a sequence of frame times (s; "
                        f"flowmotion.io.video.read_timestamps(path) reads a file), got {type(opts.timestamps).__name__}")
    if opts.flow not in FLOW_METHODS:
        raise OptionsError(f"unknown flow method {opts.flow!r}; choose from {', '.join(FLOW_METHODS)}")
    if opts.estimator not in ESTIMATORS:
        raise OptionsError(f"unknown estimator {opts.estimator!r}; choose from {', '.join(ESTIMATORS)}")
    if opts.fb_check not in FB_CHECKS:
        raise OptionsError(f"unknown forward-backward check {opts.fb_check!r}; choose from {', '.join(FB_CHECKS)}")
    if isinstance(opts.gt_offset, bool) or not isinstance(opts.gt_offset, (int, float)) \
            or not np.isfinite(opts.gt_offset) or abs(opts.gt_offset) > GT_OFFSET_MAX_S:
        raise OptionsError(f"{called('gt_offset')} must be a finite number of seconds within +-{GT_OFFSET_MAX_S:g}, "
                           f"got {opts.gt_offset!r}")
    if not isinstance(opts.regions, str):
        raise OptionsError(f"{called('regions')} must be 'COLSxROWS' or 'none', got {opts.regions!r}")
    if opts.regions != "none" and not opts.masks:
        try:
            grid_regions(opts.regions, 64, 64)  # the spelling and the range, before anything is read
        except OptionsError as exc:
            message = str(exc)  # named by the caller's name of the setting (--regions, a manifest's regions)
            for own in ("--regions", "regions"):
                if message.startswith(own):
                    message = called("regions") + message[len(own):]
                    break
            raise OptionsError(message) from None
    for s in SETTINGS:  # numbers, flags and choices: the schema's ranges and registries (flowmotion.config)
        if s.kind in ("int", "float", "bool", "choice"):
            check_setting(s, getattr(opts, s.name), called)
    if opts.end is not None and opts.end <= opts.start:
        raise OptionsError(f"{called('end')} ({opts.end}) must be after {called('start')} ({opts.start})")
    if opts.speed and opts.plane_distance:  # two scales: which would the trajectory have?
        raise OptionsError(f"give {called('speed')} or {called('plane_distance')}, not both")
    positive("jobs", opts.jobs, MAX_JOBS, integer=True)
    for name in ("smooth_omega_noise", "smooth_heading_noise"):
        try:
            parse_noise(getattr(opts, name))
        except ValueError as exc:
            raise OptionsError(f"{called(name)} {exc}") from None
    if opts.resize is not None:
        try:
            w, h = (int(v) for v in opts.resize)
            whole = (w, h) == tuple(opts.resize)
        except (TypeError, ValueError):
            whole = False
        if not whole:
            raise OptionsError(f"{called('resize')} must be a width and a height in whole pixels, got {opts.resize!r}")
        if not (MIN_SIZE_PX <= w and MIN_SIZE_PX <= h):
            raise OptionsError(f"{called('resize')} {w}x{h} is too small: {MIN_SIZE_PX} pixels a side at least")
        if not (w <= 16384 and h <= 16384 and w * h <= 64 * 2**20):
            raise OptionsError(f"{called('resize')} {w}x{h} is too large: 16384 pixels a side and 64 MP at most")
    unknown = [n for n in opts.extra_sinks if n not in SINKS]
    if unknown:
        raise OptionsError(f"unknown sink {unknown[0]!r}; registered: {', '.join(SINKS)}")
    run_policy(opts)  # a policy of the right kind that does not disagree with the settings
    origin = opts.origin
    if origin is not None and not (isinstance(origin, dict) and set(origin) <= {"preset", "config"}
                                   and all(v is None or isinstance(v, str) for v in origin.values())):
        raise OptionsError(f"origin must be None or a dict of 'preset' and 'config' (str or None), got {origin!r}")


def summary_settings(opts: "RunOptions", policy: StatusPolicy) -> dict:
    """summary.json's ``settings``: the run's options as run, the policy's value of each
    setting that is a field of it (``RunOptions(policy=P)`` with ``max_sigma_px`` at its default
    ran with P's), JSON-ready (batch compares them before skipping a completed input)."""
    settings = {k: v for k, v in asdict(opts).items() if k not in ("masks", "timestamps", "extra_sinks", "origin",
                                                                    "policy")}
    settings.update({k: getattr(policy, k) for k in settings if hasattr(policy, k)})
    return settings


def run_policy(opts: "RunOptions") -> StatusPolicy:
    """The run's status policy: ``opts.policy`` (default
    :data:`flowmotion.core.status_policy.DEFAULT_POLICY`) with the run's settings that are its
    fields (``ambiguity_px``, ``max_sigma_px``, ``max_sigma_ratio``) where they are not at their
    defaults. Raises OptionsError for a policy of another type, or a field set in both to
    different values."""
    if opts.policy is not None and not isinstance(opts.policy, StatusPolicy):
        raise OptionsError(f"policy must be a flowmotion.StatusPolicy or None, got {type(opts.policy).__name__}")
    try:
        return StatusPolicy.from_settings(opts, base=opts.policy)
    except ValueError as exc:
        raise OptionsError(str(exc)) from None


@dataclass
class RunPlan:
    """A validated run, what :func:`plan_run` returns and :func:`write_run` carries out (and
    ``flowmotion batch`` splits into chunks): the source, the camera of the processed frames,
    the settings.

    Attributes
    ----------
    info : flowmotion.io.video.SourceInfo
    frames : iterator of Frame
        The processed frames, from the run's first.
    camera : Camera
        Intrinsics of the processed frames (after ``--orientation``, ``--resize``, an estimate).
    settings : flowmotion.measure.MeasureSettings
        What a pair's measurement depends on besides its frames.
    scale : flowmotion.track.ScalePolicy
    n_pairs : int or None
        Frame pairs the run will measure (None: the container does not say).
    image_every : int
        The recording logs every n-th frame's image.
    ground_truth : flowmotion.io.groundtruth.GroundTruthPoses or None
        ``--gt``, with the rule matching its poses to frames.
    camera_turns : int
        Clockwise quarter turns applied to the calibration given.
    calibration : flowmotion.calibrate.CameraEstimate or None
        The focal length's estimate of ``camera="auto"``.
    """

    info: object  # SourceInfo
    frames: Iterator[Frame]
    camera: Camera
    settings: MeasureSettings
    scale: ScalePolicy
    n_pairs: Optional[int]
    image_every: int
    ground_truth: Optional[GroundTruthPoses]  # --gt, with the rule matching its poses to frames
    camera_turns: int = 0  # clockwise quarter turns applied to the calibration given
    calibration: Optional[object] = None  # flowmotion.calibrate.CameraEstimate of camera="auto"

    def tracker(self) -> Tracker:
        """A new :class:`flowmotion.track.Tracker` for the run: its camera, scale and status policy."""
        return Tracker(self.camera.focal_px, self.scale, policy=self.settings.policy,
                       principal_point=(self.camera.cx, self.camera.cy),
                       flow_precision_px=self.settings.flow_precision_px)


def run_source(opts: RunOptions, fallback_fps: Optional[float]) -> SourceSpec:
    """How a run with ``opts`` reads its input (``--fps``, ``--start/--end/--stride``, ``--resize``,
    ``--timestamps``, ``--orientation``); ``fallback_fps``: the camera's frame rate, for inputs
    without a time base of their own."""
    return SourceSpec(fps=opts.fps, fallback_fps=fallback_fps, start=opts.start, end=opts.end, stride=opts.stride,
                      resize=opts.resize, timestamps=opts.timestamps, orientation=opts.orientation)


def plan_run(input_path, camera: Camera, opts: RunOptions, warn: Callable[[str], None] = lambda msg: None) -> "RunPlan":
    """Check everything that can be checked before an output is touched; the run's source,
    the camera of the processed frames and the measurement settings.

    Raises :class:`~flowmotion.errors.FlowmotionError` subclasses (options, source, camera,
    timestamps, ground truth), before any output file exists.
    """
    validate_options(opts)
    auto = isinstance(camera, str) and camera == AUTO_CAMERA
    if not auto and not isinstance(camera, Camera):
        raise CameraError(f"camera must be a flowmotion Camera (see flowmotion.io.camera.load_camera) or "
                          f"{AUTO_CAMERA!r}, got {type(camera).__name__}")
    info, frames = open_source(input_path, run_source(opts, None if auto else camera.fps))
    calibration = None
    if auto:  # the source opens (checked above): estimate the focal length from its frames
        calibration = auto_camera(input_path, fps=opts.fps, start=opts.start, end=opts.end,
                                  timestamps=opts.timestamps, orientation=opts.orientation)
        camera = required_camera(calibration, input_path)
        weak = weak_notice(calibration)
        if weak:
            warn(weak)
    camera, turns = _processed_camera(camera, info, opts, warn)
    regions = _regions(opts, info)
    n_frames = None
    if info.n_frames:
        stop = info.n_frames if opts.end is None else min(opts.end, info.n_frames)
        n_frames = max(0, (stop - opts.start + opts.stride - 1) // opts.stride)
    every, video_asset = _recording_plan(info, opts, n_frames, warn)
    settings = MeasureSettings(camera=camera, flow=opts.flow, fb_check=opts.fb_check, estimator=opts.estimator,
                               regions=tuple(regions), max_samples=opts.max_samples, threshold_px=opts.threshold_px,
                               flow_precision_px=opts.flow_precision_px, fb_threshold_px=opts.fb_threshold_px,
                               policy=run_policy(opts), prewarp=opts.prewarp,
                               prewarp_min_px=opts.prewarp_min_px, seed=opts.seed,
                               jpeg_quality=JPEG_QUALITY if (opts.recording and not video_asset) else None,
                               jpeg_every=every * opts.stride, jpeg_origin=opts.start)
    scale = _scale_policy(opts)
    gt = _planned_ground_truth(opts, info, warn)
    return RunPlan(info, frames, camera, settings, scale, None if n_frames is None else max(n_frames - 1, 0), every, gt,
                 turns, calibration)


def _processed_camera(camera: Camera, info, opts: RunOptions, warn) -> tuple:
    """The camera of the processed frames: the calibration given, turned to the processed
    orientation, rescaled to the source's size (with --rescale-camera) and to --resize; and the
    quarter turns applied. Says what it did and what it assumed."""
    if camera.fps and info.time_source == "container" and info.fps and abs(camera.fps / info.fps - 1) > 1e-3:
        warn(f"the camera file's fps ({camera.fps:g}) is not used: frame times are the container's timestamps "
             f"({info.fps:g} fps nominal); pass --fps to force a constant rate")
    given_size = (camera.width, camera.height)
    camera, turns = camera_for_orientation(camera, info)
    processed, other = ("stored", "displayed") if info.orientation == "sensor" else ("displayed", "stored")
    if turns:
        warn(f"camera {given_size[0]}x{given_size[1]}: taken as a calibration of the {other} frames of this "
             f"{info.rotation_tag_deg} degree rotation-tagged video, and turned exactly by {90 * turns} degrees to "
             f"the {processed} frames ({camera.width}x{camera.height})")
    source_size = tuple(info.source_size or (info.width, info.height))
    if (camera.width, camera.height) != source_size:
        if not opts.rescale_camera:
            turned = (f" ({given_size[0]}x{given_size[1]} as given, turned by {90 * turns} degrees to the "
                      f"{processed} frames)") if turns else ""
            raise CameraError(f"camera is {camera.width}x{camera.height}{turned} but the input is "
                              f"{source_size[0]}x{source_size[1]} (pass --rescale-camera to scale the intrinsics)")
        aspect_c, aspect_s = camera.width / max(camera.height, 1), source_size[0] / source_size[1]
        warn(f"camera intrinsics rescaled from {camera.width}x{camera.height} to {source_size[0]}x{source_size[1]}"
             + (f" (aspect ratio {aspect_c:.3f} -> {aspect_s:.3f}: fx and fy scaled differently)"
                if abs(aspect_c / aspect_s - 1) > 0.01 else ""))
        camera = camera.rescaled(*source_size)
    if opts.resize is not None:
        camera = camera.rescaled(*opts.resize)
    if camera.assumed:
        lead = "" if camera.source.startswith(FALLBACK_NOTE) else "no camera given: "
        warn(f"{lead}{camera.source} (f = {camera.focal_px:.1f} px); angles and headings are "
             f"only as good as that guess")
    return camera, turns


def _regions(opts: RunOptions, info) -> list:
    """The regions of the planar-flow analysis: the masks, a grid, or none."""
    if opts.masks:
        return regions_from_masks(opts.masks)
    if opts.regions == "none":
        return []
    return grid_regions(opts.regions, info.width, info.height)


def _recording_plan(info, opts: RunOptions, n_frames: Optional[int], warn) -> tuple:
    """The recording's image decimation (every n-th frame) and whether it references the input
    video instead of JPEG frames."""
    every = opts.image_every or max(1, (n_frames or 0) // MAX_RECORDED_IMAGES)
    video_asset = opts.recording and info.kind == "video" and _video_asset_codec(info, opts)
    if opts.recording and opts.recording_video and not video_asset:
        warn("--recording-video: the input is not an H.264, VP9 or AV1 MP4 read whole at its own size and "
             "orientation; the recording holds JPEG frames")
    elif video_asset:
        warn("--recording-video: the recording references the input video; Rerun's native viewer decodes "
             "H.264 and VP9 only with FFmpeg installed")
    return every, video_asset


def _scale_policy(opts: RunOptions) -> ScalePolicy:
    """How the trajectory's steps get their length: --speed, --plane-distance or unit speed."""
    if opts.speed:
        return ScalePolicy("speed", float(opts.speed))
    if opts.plane_distance:
        return ScalePolicy("plane_distance", float(opts.plane_distance))
    return ScalePolicy("unit")


def _planned_ground_truth(opts: RunOptions, info, warn) -> Optional[GroundTruthPoses]:
    """--gt as the run matches it to frames (by time, or by index where it has no usable times),
    on the run's clock (--gt-offset) and orientation; None without one."""
    if not opts.gt:
        return None
    gt = _ground_truth_rows(opts.gt, opts.gt_format)
    if info.quarter_turns:
        gt = turn_ground_truth(gt, quarter_turn_matrix(info.quarter_turns))
    if opts.gt_offset:
        gt = np.column_stack([gt[:, 0] + float(opts.gt_offset), gt[:, 1:]])
    timed = opts.gt_format != "kitti"  # KITTI's poses have no times: frame k is line k
    how = choose_match(gt[:, 0] if timed else None, _frame_time_range(info, opts), opts.gt_match,
                       also="--gt-offset S to put its times on the run's clock, or --timestamps with "
                            "the frames' own times")
    if how == "index" and opts.gt_offset:
        warn(f"--gt-offset {float(opts.gt_offset):g} has no effect: the poses are matched by index"
             + ("" if timed else " (KITTI poses have no times)"))
    if how == "index" and timed:
        said = index_rate_notice(gt[:, 0], _frame_interval(info, opts))
        if said:
            warn(said)
    return GroundTruthPoses(gt, how)


def _ground_truth_rows(path, fmt: str) -> np.ndarray:
    """A ground truth of any :data:`GT_FORMATS` as TUM rows ``t tx ty tz qx qy qz qw`` (KITTI's
    times: the line numbers, matched by index)."""
    from .core.trajectory import quaternion_xyzw

    traj = read_ground_truth(path, fmt)
    times = traj.times if traj.times is not None else np.arange(len(traj), dtype=float)
    return np.column_stack([times, traj.t, quaternion_xyzw(traj.R)])


def _frame_interval(info, opts: RunOptions) -> float:
    """Seconds between consecutive frames of the input (not of the pairs: a --stride does not
    change which pose is which frame's), before decoding: the --timestamps' median step over
    the run's range, else one over the frame rate (0: unknown)."""
    if opts.timestamps:
        times = np.asarray([float(x) for x in opts.timestamps[opts.start or 0:opts.end]], float)
        steps = np.diff(times)
        return float(np.median(steps)) if len(steps) else 0.0
    fps = opts.fps or info.fps
    return 1.0 / float(fps) if fps else 0.0


def _frame_time_range(info, opts: RunOptions) -> tuple:
    """The first and last frame's times as far as they are known before decoding (s): the
    --timestamps, or the frame rate and the frame count (a container's own timestamps are
    close to them). Enough to tell another clock from this one (:func:`choose_match`)."""
    start = opts.start or 0
    if opts.timestamps:
        times = [float(x) for x in opts.timestamps[start:opts.end]] or [float(opts.timestamps[0])]
        return min(times), max(times)
    fps = opts.fps or info.fps
    if not fps:
        return 0.0, float(info.duration or 0.0)
    n = opts.end if opts.end is not None else info.n_frames
    last = (n - 1) / fps if n else start / fps + float(info.duration or 0.0)
    return start / fps, max(last, start / fps)


def turn_ground_truth(rows: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """TUM rows of the stored (sensor) camera as poses of the processed camera, whose axes are
    ``p_processed = axes @ p_stored``: ``R_wc' = R_wc axes^T``, the positions unchanged."""
    from .core.trajectory import quaternion_xyzw

    out = np.array(rows, float, copy=True)
    out[:, 4:8] = quaternion_xyzw(rotation_from_quaternion(out[:, 4:8]) @ np.asarray(axes, float).T)
    return out


def camera_for_orientation(camera: Camera, info) -> tuple[Camera, int]:
    """The camera of the processed frames and the clockwise quarter turns applied to it.

    A calibration belongs to the frames as stored (the sensor's orientation) unless its size
    or, at another resolution, its aspect ratio fits only the displayed frames of a 90 or
    270 degree rotation-tagged video (a portrait calibration). It is turned exactly
    (:meth:`Camera.turned`) to the orientation processed, never rescaled for a 90 degree
    aspect swap (a calibration at another resolution is then rescaled with
    ``rescale_camera``, as any). An assumed camera and one estimated from the clip (``"auto"``)
    are made for the processed frames already.
    """
    if camera.assumed or camera.source == AUTO_CAMERA or info.kind != "video" or not info.rotation_tag_deg:
        return camera, 0  # made for the processed frames
    tag_turns = info.rotation_tag_deg // 90
    stored = tuple(info.stored_size or (info.width, info.height))
    size = (camera.width, camera.height)

    def aspect_fits(a, b) -> bool:
        return abs(a[0] * b[1] - a[1] * b[0]) <= 0.01 * a[0] * b[1]

    of_display = tag_turns % 2 == 1 and size != stored and (
        size == stored[::-1] or (aspect_fits(size, stored[::-1]) and not aspect_fits(size, stored)))
    if info.orientation == "sensor":
        turns = (-tag_turns) % 4 if of_display else 0
    else:
        turns = 0 if of_display else tag_turns
    return (camera.turned(turns) if turns else camera), turns


def time_summary(info, dts) -> dict:
    """summary.json's ``time``: where frame times came from and what the intervals were."""
    dts = np.asarray([d for d in dts if np.isfinite(d)], float)
    out = {"source": info.time_source, "nominal_fps": info.fps}
    if len(dts):
        median = float(np.median(dts))
        out.update(interval_s={"min": float(dts.min()), "median": median, "max": float(dts.max())},
                   variable_frame_rate=bool(np.any(np.abs(dts / median - 1) > 0.02)),
                   gaps=int(np.sum(dts > 1.5 * median)))
    return out


def _video_asset_codec(info, opts: RunOptions) -> bool:
    from .io.recording import VIDEO_ASSET_CODECS

    return (opts.recording_video and opts.resize is None and opts.start == 0 and opts.stride == 1
            and info.codec in VIDEO_ASSET_CODECS
            and not info.quarter_turns
            and str(info.path).lower().endswith(".mp4"))


def _pairs(frames: Iterator[Frame], first_seen: Callable[[Frame], None], timing: dict) -> Iterator[tuple]:
    """(prev, frame) for consecutive frames (:func:`flowmotion.io.video.frame_pairs`); the
    first frame goes to ``first_seen``, the reading time to ``timing["decode"]``."""
    for prev, frame, decode_s in frame_pairs(frames):
        timing["decode"] = timing.get("decode", 0.0) + decode_s
        if prev is None:
            first_seen(frame)
        else:
            yield prev, frame


def measure_video(input_path, camera: Camera, options: Optional[RunOptions] = None) -> Iterator[PairMeasurement]:
    """The measurements of every frame pair of an input, in order (no tracking, no files):
    the first stage of :func:`run` for a notebook or a custom tracker."""
    opts = options or RunOptions()
    plan = plan_run(input_path, camera, opts)
    jobs = int(opts.jobs or default_jobs())
    if jobs > 1:
        plan.settings.check_worker_processes()
    timing = {"decode": 0.0}
    with single_threaded_numerics():
        yield from _measurements(plan, lambda f: None, timing, jobs)


def _measurements(plan: "RunPlan", first_seen, timing: dict, jobs: int) -> Iterator[PairMeasurement]:
    """The pair measurements of a planned run, in order, measured by ``jobs`` worker processes
    (in this thread with one job)."""
    pairs = _pairs(plan.frames, first_seen, timing)
    if jobs <= 1:
        for prev, frame in pairs:
            yield measure_pair(prev, frame, plan.settings)
        return
    yield from ordered_map(measure_with_settings, pairs, jobs=jobs, backend="process", initializer=use_settings,
                           initargs=(plan.settings,))


def run(input_path, out_dir, camera: Camera, options: Optional[RunOptions] = None,
        progress: Optional[Callable[[int, Optional[int]], None]] = None,
        notice: Optional[Callable[[str], None]] = None) -> RunResult:
    """Estimate camera motion for every frame pair of a video or image sequence.

    Parameters
    ----------
    input_path : str or Path
        Video file, image folder or glob.
    out_dir : str or Path
        Output directory (created; refused if not empty unless ``options.overwrite``).
    camera : Camera
        Intrinsics of the input (before ``options.resize``).
    options : RunOptions
    progress : callable(done_pairs, total_pairs), optional
        Called after every written pair (``total_pairs`` None when unknown).
    notice : callable(str), optional
        Receives warnings meant for the user (also stored in summary.json).

    Returns
    -------
    RunResult with the summary (as in summary.json) and the written files.

    Raises
    ------
    OptionsError, SourceError, CameraError, TimestampsError, GroundTruthError
        Bad settings or input (flowmotion.errors), found before any output is touched.
    OutputError, OutputExistsError
        The output directory cannot be written, or is not empty without ``overwrite``.
    TruncatedInputError
        The input ended before the frames its container declares; every pair before the
        break is written and summary.json says ``truncated``.
    Interrupted, Terminated (KeyboardInterrupt)
        Stopped (SIGINT / SIGTERM under :func:`flowmotion.interrupts.stop_on_signals`);
        the files hold every pair written and summary.json says how it ended.

    With ``overwrite``, flowmotion's previous outputs in ``out_dir`` are replaced only once
    the new run has written its first pair (until then they wait in
    ``.flowmotion-previous/``); a run that ends before that leaves them as they were.
    :func:`run_ending` of the exception a run raised says which, and the pairs it wrote.

    Notes
    -----
    The rows do not depend on ``options.jobs``: every pair's measurement is seeded from
    ``options.seed`` and its frame index, and computed single-threaded.
    """
    check_run_arguments(input_path, out_dir, camera, options)
    opts = options or RunOptions()
    notices: list[str] = []
    # A folder another run is writing is refused now, not after planning: a plan can take
    # seconds (--camera auto: minutes), and a run that ended meanwhile would be replaced
    # (with --overwrite) by one the user started while it was running.
    _FolderLock.refuse_if_held(Path(out_dir))

    def warn(msg: str) -> None:
        notices.append(msg)
        if notice:
            notice(msg)

    if isinstance(opts.jobs, (int, type(None))) and not isinstance(opts.jobs, bool) and (opts.jobs or default_jobs()) > 1:
        prestart_workers()  # the workers' fork server warms up while the input is opened
    plan = plan_run(input_path, camera, opts, warn)
    cores = default_jobs()
    jobs = int(opts.jobs or cores)
    if jobs > cores:
        warn(f"--jobs {jobs} on {cores} cores: the workers share them and the run is slower than with "
             f"--jobs {cores} (each worker is single-threaded)")
    if plan.n_pairs is not None:
        jobs = max(1, min(jobs, plan.n_pairs))  # no more workers than pairs (the rows do not depend on it)
    if jobs > 1:
        plan.settings.check_worker_processes()  # before any output exists

    def stream(timing: dict):
        first: list = []
        measurements = _measurements(plan, first.append, timing, jobs)
        for m in measurements:
            if first:
                yield first.pop()
            yield m
        if first:  # a single frame: no pair
            yield first.pop()

    return write_run(plan, input_path, out_dir, opts, stream, jobs=jobs, notices=notices,
                     hooks=RunHooks(progress, notice))


def check_run_arguments(input_path, out_dir, camera, options) -> None:
    """The Python API's argument types, before anything is opened: a dict for ``options``
    failed deep inside with AttributeError, an array for ``input_path`` with "File name too
    long" and the array printed.

    Raises
    ------
    TypeError
        Naming the parameter, what it accepts and what it got.
    """
    def kind(value) -> str:
        return type(value).__name__

    for name, value in (("input_path", input_path), ("out_dir", out_dir)):
        if not isinstance(value, (str, os.PathLike)):
            raise TypeError(f"{name} must be a path (str or os.PathLike), got {kind(value)}")
    if not isinstance(camera, Camera) and not (isinstance(camera, str) and camera == AUTO_CAMERA):
        raise TypeError(f"camera must be a flowmotion Camera (flowmotion.load_camera(path), assumed_camera(w, h, hfov)) "
                        f"or {AUTO_CAMERA!r} (estimated from the clip), got {kind(camera)}")
    if options is not None and not isinstance(options, RunOptions):
        hint = " (RunOptions(**that_dict))" if isinstance(options, dict) else ""
        raise TypeError(f"options must be a RunOptions or None{hint}, got {kind(options)}")


def _covariance_summary(opts: RunOptions) -> dict:
    """How the run's covariances were made (summary.json ``covariance``)."""
    if opts.estimator != "flowmotion":
        return {"model": "none: the baseline estimators give no covariance (sigma NaN, statuses not graded)"}
    model = flow_error_model(opts.flow)
    return {"model": "spatial sandwich (Conley), flowmotion.core.uncertainty", **model.to_dict(),
            "calibrated": bool(model.calibrated_on),
            "note": "" if model.calibrated_on else f"not calibrated for {opts.flow}: dis-medium's constants"}


def write_run(plan: "RunPlan", input_path, out_dir, opts: RunOptions, stream: Callable[[dict], Iterator],
              jobs: int = 1, notices: Optional[list] = None, hooks: Optional["RunHooks"] = None) -> RunResult:
    """Track and write a planned run: the sequential half of :func:`run`, shared with
    :mod:`flowmotion.batch`.

    ``stream(timing)`` yields the run's first :class:`Frame`, then its
    :class:`PairMeasurement` objects in frame order (wherever they were measured); it may
    add seconds to ``timing``'s keys. Every file is written as the pairs come, and
    summary.json says how the run ended. ``hooks``: the caller's progress and notice callbacks
    (:class:`RunHooks`).
    """
    hooks = RunHooks() if hooks is None else hooks
    out_dir = Path(out_dir)
    notices = [] if notices is None else notices
    names = run_sinks(opts)
    extra_names = tuple(sink_filename(n) for n in opts.extra_sinks)
    raise_if_stopped()
    outdir = _OutputDir(out_dir, opts.overwrite, tuple(n for n in extra_names if n))
    try:
        writer = _RunWriter(plan, input_path, opts, outdir, names, jobs, notices, hooks)
        if outdir.taken_over is not None:
            held = outdir.taken_over
            if held.get("ended"):
                writer.say(f"{out_dir}: the last run into this folder (pid {held.get('pid', '?')}, started "
                           f"{held.get('started', '?')}) ended '{held['ended']}' without updating its summary.json "
                           f"({held.get('error') or 'a failed write'}); this run takes the folder over")
            else:
                writer.say(f"{out_dir}: a run that ended without finishing held this folder (pid "
                           f"{held.get('pid', '?')}, started {held.get('started', '?')}: killed?); this run takes it over")
        if outdir.reclaimed is not None:
            writer.say(f"{outdir.reclaimed} holds the previous outputs, left there by a --overwrite run that ended "
                       f"before its first pair (killed?): this run deletes them once it has its first pair (until "
                       f"then they stay there, and an ending before it puts them back)")
        return writer.run(stream)
    finally:
        outdir.release()


class RunHooks(NamedTuple):
    """A run's callbacks: ``progress(written, total or None)`` and ``notice(message)`` (None: not told)."""

    progress: Optional[Callable[[int, Optional[int]], None]] = None
    notice: Optional[Callable[[str], None]] = None


class _Account:
    """What summary.json counts of the written pairs: each once every sink has written it (a pair
    a sink could not write is taken back from the others: the summary never disagrees with
    motion.csv)."""

    def __init__(self, ground_truth):
        self.ground_truth = ground_truth
        self.written = 0
        self.counts: dict = {}
        self.scale_sources: dict = {}  # scale_source -> rows
        self.intervals: list = []
        self.accuracy_rows: list = []  # (first image's frame, next frame, interval s, dt s, omega, v), against --gt
        self.smoothed_rows: list = []  # the same with the smoothed omega and v (--smooth)
        self.comparable = 0  # written pairs that are not duplicates ...
        self.compared = 0  # ... and of those, the ones with both frames' poses (--gt)

    def add(self, pair) -> None:
        m, est = pair.measurement, pair.motion
        self.intervals.append(m.dt)
        poses = self.ground_truth.pair(m) if self.ground_truth is not None else None
        if str(est.status) != "duplicate":  # a duplicate frame's row has nothing to compare
            self.comparable += 1
            self.compared += poses is not None
        if poses is not None:
            self.accuracy_rows.append((poses[0], poses[1], m.interval, m.dt,
                                       est.omega if est.ok else np.full(3, np.nan), est.v))
            if pair.smoothed is not None:
                self.smoothed_rows.append(self.accuracy_rows[-1][:4] + (pair.smoothed.omega, pair.smoothed.v))
        status = str(pair.status)
        self.counts[status] = self.counts.get(status, 0) + 1
        self.scale_sources[pair.scale_source] = self.scale_sources.get(pair.scale_source, 0) + 1
        self.written += 1


class _RunWriter:
    """The sequential half of a run once its folder is locked: the sinks, the summary and
    the accounting of what was written (:func:`write_run` drives it: :meth:`run`)."""

    def __init__(self, plan: "RunPlan", input_path, opts: RunOptions, outdir: "_OutputDir", names: list, jobs: int,
                 notices: list, hooks: RunHooks):
        out_dir = outdir.path
        self.plan, self.opts, self.out_dir, self.outdir, self.names = plan, opts, out_dir, outdir, names
        self.input_path, self.notices, self.hooks = input_path, notices, hooks
        self.files = {name: out_dir / sink_filename(name) for name in names if sink_filename(name)}
        self.files["summary"] = out_dir / SUMMARY_FILE
        self.smoother = None
        if opts.smooth:
            self.smoother = PairSmoother(SmoothSettings.from_options(
                replace(opts, smooth_omega_noise=parse_noise(opts.smooth_omega_noise),
                        smooth_heading_noise=parse_noise(opts.smooth_heading_noise))))
        self.summary = _initial_summary(plan, input_path, opts, jobs, notices, self.files, self.smoother)
        self.timing = dict.fromkeys(("decode", "flow", "samples", "egomotion", "structure", "regions", "encode", "track",
                                     "write", "recording"), 0.0)
        self.per_pair: dict = {}  # stage -> seconds of every pair (a few floats per pair)
        self.account = _Account(plan.ground_truth)
        self.sinks: list = []
        self.pending: deque = deque()  # pairs ready to write: what an interruption leaves here is written in the end
        self.gt_said = False  # the matching's notice is said once, at the first frame whose line is not its index
        self.close_failure: Optional[BaseException] = None  # a sink that could not close (raised after the summary)
        self.restored = False  # the run ended before its first pair and --overwrite's previous outputs are back
        self.summary_failure: Optional[OutputError] = None  # the final summary.json could not be written
        self.written_summary_status = "running"  # what the summary.json on disk says
        self.write_failure: Optional[OutputError] = None  # a file refused a row: nothing more is written
        self.t_start = time.perf_counter()
        self.tracker = plan.tracker()

    def say(self, msg: str) -> None:
        """A notice: kept for summary.json and told to the caller."""
        self.notices.append(msg)
        if self.hooks.notice:
            self.hooks.notice(msg)

    def write_first_summary(self) -> None:
        """The first summary.json (the previous outputs restored if it cannot be written)."""
        try:
            write_json_atomic(self.files["summary"], self.summary)
        except BaseException:
            self.outdir.restore()
            raise

    def open_sinks(self) -> None:
        ctx = SinkContext(self.out_dir, self.plan.camera, self.plan.scale.meaning,
                          video_path=str(self.input_path) if self.plan.info.kind == "video" else None,
                          codec=self.plan.info.codec if _video_asset_codec(self.plan.info, self.opts) else None,
                          image_every=self.plan.image_every, ground_truth=self.plan.ground_truth,
                          smoothing=self.opts.smooth, calibration=self.plan.calibration)
        for name in self.names:
            self.sinks.append((name, SINKS[name](ctx)))
        for _, sink in self.sinks:
            if hasattr(sink, "note"):
                for msg in self.notices:
                    sink.note(msg, "WARN")

    def _check_ground_truth_times(self, m) -> None:
        """--gt: say how the poses are matched where line k is not frame k (or no pose is near):
        a video on a nominal clock drifts from the file's (KITTI: 0.3 s in 80 frames)."""
        gt = self.plan.ground_truth
        if gt is None or gt.how != "timestamp" or self.gt_said:
            return
        line = gt.line(m.index, m.t)
        if line == m.index:
            return
        self.gt_said = True
        found = (f"the nearest pose in time is pose {line} (counting poses from 0, as frames are; at "
                 f"{gt.rows[line, 0]:.3f} s)" if line >= 0 else
                 f"no pose is within {gt.tolerance:g} s")
        self.say(f"--gt is matched by time: frame {m.index} is at {m.t:.3f} s and {found}; if the frames' times "
                 f"are nominal, give --timestamps with their own, or --gt-match index if pose k of the file is "
                 f"frame k")

    def write(self, pairs) -> None:
        """Every sink's rows of ``pairs`` (and of any left pending by an interruption)."""
        self.pending.extend(pairs)
        if self.pending and not self.out_dir.is_dir():  # removed under the run: its rows would go to files no one can see
            self.pending.clear()
            raise OutputError(f"output directory {self.out_dir} was removed while the run wrote to it "
                              f"(after {self.account.written} pairs)")
        if self.write_failure is not None:  # the rows that waited (held by the tracker) cannot go either
            self.pending.clear()
            return
        if self.pending and self.account.written == 0 and self.outdir.previous is not None:
            # A stop asked for before the first row (Ctrl-C while it was measured): the previous
            # outputs are put back, not replaced by one pair (the check after each write came late).
            raise_if_stopped()
        while self.pending:
            pair = self.pending.popleft()
            self._check_ground_truth_times(pair.measurement)
            marks = []  # where each sink's file ended before this pair
            for name, sink in self.sinks:
                with stage(self.timing, "recording" if name == "recording" else "write"):
                    marks.append(sink.mark() if hasattr(sink, "mark") else None)  # a sink of its own may lack it
                    try:
                        sink.write(pair)
                    except OutputError as exc:  # a full disk: the files keep their whole rows
                        # and end at the same pair: the sinks before this one give this pair back
                        for (_, written), mark in zip(self.sinks, marks[:-1]):
                            if mark is not None and hasattr(written, "cut_back"):
                                written.cut_back(mark)
                        self.pending.clear()
                        self.write_failure = exc
                        raise
            self.account.add(pair)  # once every sink has it (the summary counts motion.csv's rows)
            if self.account.written == 1:
                self.outdir.commit()
            self.summary["frames_processed"] = self.account.written
            if self.hooks.progress:
                self.hooks.progress(self.account.written, self.plan.n_pairs)

    def _first_seen(self, frame: Frame) -> None:
        image = None
        if self.plan.settings.jpeg_quality is not None:
            import cv2

            ok, buf = cv2.imencode(".jpg", frame.gray, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            image = buf.tobytes() if ok else None
        for _, sink in self.sinks:
            sink.start(frame, image)
        if self.hooks.progress:
            self.hooks.progress(0, self.plan.n_pairs)

    def _time_pair(self, m: PairMeasurement) -> None:
        for k, v in m.timings.items():
            self.timing[k] = self.timing.get(k, 0.0) + v
            self.per_pair.setdefault(k, []).append(v)
        if m.timings:  # a pair's measurement but its flow calls
            self.per_pair.setdefault("all_but_flow", []).append(sum(v for k, v in m.timings.items() if k != "flow"))

    def consume(self, stream) -> None:
        """Track, smooth and write every item of ``stream(timing)`` (its first Frame, then the
        pairs); what the look-ahead and the smoother hold is written whatever happens."""
        with single_threaded_numerics():
            items = stream(self.timing)
            try:
                for m in items:
                    if isinstance(m, Frame):
                        self._first_seen(m)
                        continue
                    self._time_pair(m)
                    with stage(self.timing, "track"):  # the main thread's CPU (the stages below run here)
                        ready = self.tracker.push(m)
                    if self.smoother is not None:
                        with stage(self.timing, "smooth"):
                            ready = self.smoother.push(ready)
                    self.write(ready)
                    raise_if_stopped()
            finally:
                close = getattr(items, "close", None)
                if close:
                    close()
                held = self.tracker.finish()
                if self.smoother is not None:
                    held = self.smoother.push(held) + self.smoother.finish()
                self.write(held)

    def close_sinks(self, end_status: str, error_message: Optional[str]) -> tuple:
        """Close every sink (each, whatever the others do); a failure to close makes a
        completed run an error. Returns the end status and message."""
        for name, sink in self.sinks:
            try:
                with stage(self.timing, "recording" if name == "recording" else "write"):
                    sink.close()
            except Exception as exc:  # noqa: BLE001 - every other sink still closes, the summary is written
                self.close_failure = self.close_failure or exc
                if end_status == "completed":
                    end_status, error_message = "error", (str(exc) if isinstance(exc, FlowmotionError) else
                                                          f"{type(exc).__name__} closing {name}: {exc}")
        return end_status, error_message

    def finish(self, end_status: str, error_message: Optional[str]) -> None:
        """The final summary.json: how the run ended, what it wrote, its accuracy and notices."""
        summary, account, wall = self.summary, self.account, time.perf_counter() - self.t_start
        summary["status"] = end_status
        if error_message:
            summary["error"] = error_message
        summary["counts"] = account.counts
        summary["scale_sources"] = account.scale_sources
        for msg in _closing_notices(self.plan, self.opts, account, self.smoother):
            self.say(msg)
        summary["time"] = time_summary(self.plan.info, account.intervals)
        summary["timings_s"] = {k: round(v, 4) for k, v in self.timing.items()}
        summary["pair_timings_ms"] = {k: {"median": round(1000 * float(np.median(v)), 3),
                                          "p95": round(1000 * float(np.percentile(v, 95)), 3)}
                                      for k, v in self.per_pair.items() if v}
        summary["wall_s"] = round(wall, 4)
        summary["frames_processed"] = account.written
        summary["pairs_per_s"] = account.written / wall if account.written and wall > 0 else 0.0  # processing rate
        if self.plan.ground_truth is not None and account.accuracy_rows:
            summary["accuracy"] = accuracy_against(self.plan.ground_truth, account.accuracy_rows)
            if account.smoothed_rows and summary["accuracy"] is not None:
                summary["accuracy"]["smoothed"] = accuracy_against(self.plan.ground_truth, account.smoothed_rows)
        if self.smoother is not None:
            summary["smoothing"] = self.smoother.summary()
        # nothing new: the previous results are back
        self.restored = account.written == 0 and self.outdir.restore()
        if self.out_dir.is_dir() and not self.restored:
            try:
                write_json_atomic(self.files["summary"], summary)
            except OutputError as exc:  # the last one written stays (a full disk); raised by run()
                self.summary_failure = exc
                # eval and the next run read how it ended from the lock record instead (not "killed")
                self.outdir.record_ending(end_status, error_message or str(exc))
            else:
                self.written_summary_status = end_status

    def run(self, stream) -> RunResult:
        """Write the run: summary.json first, the sinks' rows as the pairs come, the final
        summary however the run ends (and the error re-raised, told what this run wrote:
        :func:`run_ending`)."""
        self.write_first_summary()
        try:
            self.open_sinks()
            self.consume(stream)
            if self.account.written < 1:
                raise SourceError(f"{self.input_path}: fewer than two frames in the selected range")
        except BaseException as exc:
            self.finish(*self.close_sinks(*_ending(exc)))
            ended = self.with_summary_failure(exc)
            ended.pairs_written, ended.previous_restored = self.account.written, self.restored
            if ended is exc:
                raise
            raise ended from None
        self.finish(*self.close_sinks("completed", None))
        if self.close_failure is not None:  # a sink could not close (the recording on a full disk)
            raise self.with_summary_failure(self.close_failure) from None
        if self.summary_failure is not None:
            raise self.summary_failure
        return RunResult(self.out_dir, self.summary, {k: str(v) for k, v in self.files.items()})

    def with_summary_failure(self, exc: BaseException) -> BaseException:
        """The error a run ends with: ``exc``, which a summary.json that could not be written
        after it does not hide (the cause, not its echo: a full disk refused a row, then the
        summary); an output error says that too, in its one line."""
        if self.summary_failure is None or not isinstance(exc, OutputError):
            return exc
        return type(exc)(f"{exc} ({SUMMARY_FILE} could not be updated either: it still says the run is "
                         f"{self.written_summary_status!r})")


def _ending(exc: BaseException) -> tuple:
    """summary.json's ``status`` and ``error`` message of a run that ``exc`` ended."""
    if isinstance(exc, KeyboardInterrupt):
        return (exc.status if isinstance(exc, Interrupted) else "interrupted"), None
    if isinstance(exc, TruncatedInputError):
        return "truncated", str(exc)
    if isinstance(exc, FlowmotionError):
        return "error", str(exc)
    return "error", f"{type(exc).__name__}: {exc}"


class RunEnding(NamedTuple):
    """What a run that ended with an exception wrote (:func:`run_ending`)."""

    pairs_written: Optional[int]  # pairs this run wrote (None: the exception came before its files were opened)
    previous_restored: bool  # --overwrite: the run wrote no pair, and the previous outputs were put back


def run_ending(exc: BaseException) -> RunEnding:
    """What the run that raised ``exc`` (from :func:`run` or :func:`write_run`) wrote: its
    pairs, and whether ``--overwrite``'s previous outputs were put back (a run that ends
    before its first pair leaves them as they were). The folder's summary.json is then the
    previous run's, whose counts are not this run's."""
    return RunEnding(getattr(exc, "pairs_written", None), bool(getattr(exc, "previous_restored", False)))


def _camera_file(camera: Camera) -> dict:
    """``{"resolved": path[#name], "sha256": ...}``: the camera file a run read, resolved (with
    the camera selected in it), and its content's hash - what batch compares before skipping a
    completed run, from any current folder; {} for an assumed or estimated camera."""
    return camera_file_identity(camera.source) if not camera.assumed else {}


def camera_file_identity(source) -> dict:
    """A camera file named ``source`` (``path`` or ``path#name``) as summary.json records it:
    ``resolved`` (the absolute path and the selection) and ``sha256`` of its bytes; {} when it
    is not a readable file."""
    path, _, name = str(source or "").partition("#")
    try:
        digest = hashlib.sha256(Path(path).read_bytes()).hexdigest() if path and os.path.isfile(path) else None
    except OSError:
        digest = None
    if digest is None:
        return {}
    return {"resolved": os.path.realpath(path) + (f"#{name}" if name else ""), "sha256": digest}


def _initial_summary(plan: "RunPlan", input_path, opts: RunOptions, jobs: int, notices: list, files: dict,
                     smoother) -> dict:
    """summary.json as a run starts (status "running" until it ends; a run killed stays so)."""
    gt = plan.ground_truth
    summary = {
        "flowmotion": __version__,
        "versions": _versions(),
        "input": {**plan.info.to_dict(), "resolved": os.path.realpath(str(input_path)), "start": opts.start,
                  "end": opts.end, "stride": opts.stride},
        "camera": {**plan.camera.to_dict(), **_camera_file(plan.camera),
                   **({"calibration": plan.calibration.to_dict()} if plan.calibration is not None else {})},
        "orientation": orientation_summary(plan),
        "time": time_summary(plan.info, []),
        "settings": summary_settings(opts, plan.settings.policy),
        **({"registered": plan.settings.registered} if plan.settings.registered else {}),
        "status_policy": asdict(plan.settings.policy),
        "settings_origin": {"preset": None, "config": None, **(opts.origin or {})},
        "covariance": _covariance_summary(opts),
        "scale": {"policy": plan.scale.policy, "meaning": plan.scale.meaning},
        **({"ground_truth": {"path": str(opts.gt), "resolved": os.path.realpath(str(opts.gt)),
                             "format": opts.gt_format, "matched_by": gt.how,
                             "offset_s": float(opts.gt_offset), "tolerance_s": gt.tolerance}} if gt is not None else {}),
        "notices": notices,
        "status": "running",  # until the run ends; a run killed (SIGKILL, power) stays "running"
        "pid": os.getpid(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "frames_processed": 0,
        "counts": {},
        "jobs": jobs,
        "timings_s": {},
        "files": {k: str(v) for k, v in files.items()},
        # where the run wrote, resolved: eval tells a copy or a moved folder from the run's own by it
        "out_dir": {"path": str(Path(files["summary"]).parent),
                    "resolved": os.path.realpath(Path(files["summary"]).parent)},
    }
    if smoother is not None:
        summary["smoothing"] = smoother.summary()
    summary["settings"]["jobs"] = jobs
    return summary


def _closing_notices(plan: "RunPlan", opts: RunOptions, account: _Account, smoother) -> list:
    """What a run says at its end about what it could not do: no plane for --plane-distance, a
    ground truth that matches few pairs, smoothing without covariances."""
    written, gt, said = account.written, plan.ground_truth, []
    if written and opts.plane_distance and not account.scale_sources.get("plane"):
        said.append(f"--plane-distance: none of the {written} pairs was planar (no dominant plane seen): no metric "
                    f"scale, the trajectory did not move (give --speed for a scale)")
    if gt is not None and written:
        if account.compared == 0:
            said.append(f"--gt: the ground truth matches none of the run's {written} pairs ({gt.how} "
                        + (f"matching: a pose within {gt.tolerance:g} s of both frames of a pair; a ground truth at "
                           f"a lower rate than the frames, or on another clock? --gt-offset S"
                           if gt.how == "timestamp" else "matching") + "): no accuracy")
        elif account.compared < GT_MIN_COVERAGE * account.comparable:
            said.append(f"--gt: the ground truth covers {account.compared} of the run's {account.comparable} pairs"
                        + (" that are not duplicates" if account.comparable < written else "")
                        + f" ({gt.how} matching): the accuracy is of those only")
    if smoother is not None and written and not smoother.counts["omega_measured"]:
        said.append("--smooth: no pair had an omega with a covariance (the baseline estimators have none): the "
                    "smoothed columns are NaN")
    return said


def accuracy_against(ground_truth: GroundTruthPoses, rows: list) -> Optional[dict]:
    """summary.json's ``accuracy``: median omega error (deg/frame, deg/s) and heading error
    (deg) of the written pairs against their ground-truth poses (rows of
    ``(pose_a, pose_b, interval s, dt s, omega, v)``, the poses matched by ``ground_truth``'s rule)."""
    from .core.evaluation import angle_between

    rows = [r for r in rows if np.all(np.isfinite(r[4]))]
    if not rows:
        return None
    ga, gb, interval, dt = (np.array([r[k] for r in rows]) for k in range(4))
    omega, v = np.array([r[4] for r in rows]), np.array([r[5] for r in rows])
    omega_gt, v_gt = pair_rates(rotation_from_quaternion(ga[:, 4:8]), ga[:, 1:4], rotation_from_quaternion(gb[:, 4:8]),
                                gb[:, 1:4], interval)
    err_s = np.degrees(np.linalg.norm(omega - omega_gt, axis=1))
    heading = angle_between(v, v_gt)  # NaN where either has no direction
    heading = heading[np.isfinite(heading)]
    return {"pairs_compared": len(rows), "matched_by": ground_truth.how,
            "omega_error_median_deg_per_frame": float(np.median(err_s * dt)),
            "omega_error_median_deg_per_s": float(np.median(err_s)),
            "heading_error_median_deg": float(np.median(heading)) if len(heading) else None}


def orientation_summary(plan: "RunPlan") -> dict:
    """summary.json's ``orientation``: the rotation tag, the orientation processed (the frame
    of omega and v, docs/conventions.md) and the turn applied to the calibration."""
    info = plan.info
    turns = info.quarter_turns
    return {"rotation_tag_deg": info.rotation_tag_deg, "processed": info.orientation,
            "frames_turned_clockwise_deg": 90 * turns, "camera_turned_clockwise_deg": 90 * plan.camera_turns,
            "stored_size": list(info.stored_size) if info.stored_size else None,
            "processed_from_stored_axes": quarter_turn_matrix(turns).tolist()}


def _versions() -> dict:
    """The versions summary.json records (from the installed distributions: importing rerun
    only for its version took 0.7-1.5 s)."""
    from importlib import metadata

    import cv2

    out = {"python": platform.python_version(), "numpy": np.__version__, "opencv": cv2.__version__}
    for key, dist in (("scipy", "scipy"), ("numba", "numba"), ("rerun", "rerun-sdk")):
        try:
            out[key] = metadata.version(dist)
        except metadata.PackageNotFoundError:  # pragma: no cover
            pass
    return {k: out[k] for k in ("python", "numpy", "scipy", "numba", "opencv", "rerun") if k in out}
