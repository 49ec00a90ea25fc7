"""Ground-truth trajectories (TUM, KITTI, EuRoC) and gyroscope logs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..core.trajectory import rotation_from_quaternion
from ..errors import GroundTruthError

__all__ = ["Trajectory", "GroundTruthError", "read_ground_truth", "read_gyro", "GT_FORMATS", "GT_MATCHES",
           "GT_TIME_TOLERANCE_S", "GT_MIN_COVERAGE", "choose_match", "match_ground_truth", "GroundTruthPoses"]

GT_FORMATS = ("tum", "kitti", "euroc")
GT_OFFSET_MAX_S = 1e10  # --gt-offset's bound (s): a Unix epoch (1.3e9 s) and centuries more, numbers a message can print
# How ground-truth poses are matched to frames, one rule for run --gt, its recording, batch and
# eval (docs/conventions.md "Ground truth"): by time by default.
GT_MATCHES = ("auto", "timestamp", "index")
GT_TIME_TOLERANCE_S = 0.02  # a frame takes the nearest pose within this, s
GT_MIN_COVERAGE = 0.9  # a ground truth covering fewer of the run's pairs than this share: said


def choose_match(gt_times: Optional[np.ndarray], run_range: tuple, match: str = "auto",
                 flag: str = "--gt-match", also: str = "--gt-offset S to put its times on the run's clock") -> str:
    """``timestamp`` or ``index``: how a ground truth is matched to a run's frames.

    ``auto`` matches by time where the file has times that overlap the run's ``(first, last)``
    frame times, by index where it has none (KITTI poses); times that do not overlap (another
    clock) are refused with both ranges, naming ``flag index`` and the other ways out (``also``) -
    pairing line k with frame k there reported the wrong poses' numbers without a word
    (0.33 deg/frame against 0.012).
    """
    if match not in GT_MATCHES:
        raise GroundTruthError(f"{flag} must be one of {', '.join(GT_MATCHES)}, got {match!r}")
    if match == "index":
        return "index"
    if gt_times is None or not len(gt_times):
        if match == "timestamp":
            raise GroundTruthError(f"the ground truth has no timestamps: use {flag} index")
        return "index"
    if match == "timestamp":
        return "timestamp"
    first, last = float(run_range[0]), float(run_range[1])
    if first <= gt_times.max() + GT_TIME_TOLERANCE_S and last >= gt_times.min() - GT_TIME_TOLERANCE_S:
        return "timestamp"
    raise GroundTruthError(
        f"the ground truth's times ({gt_times.min():.3f} to {gt_times.max():.3f} s) and the run's "
        f"({first:.3f} to {last:.3f} s) do not overlap: another clock? Give {flag} index to pair "
        f"ground-truth line k with frame k, or {also}")


def index_rate_notice(gt_times: Optional[np.ndarray], frame_interval_s: float, flag: str = "--gt-match index"
                      ) -> Optional[str]:
    """What to say when poses are paired with frames by index but the file's own times say
    its poses come at another rate than the frames (a 60 Hz motion capture against a 30 fps
    video: pose k is not frame k, 0.42 deg/frame reported against a true 0.014), or None.
    Rates within 10 % of each other (a nominal clock's drift) say nothing."""
    if gt_times is None or len(gt_times) < 3 or not frame_interval_s or not frame_interval_s > 0:
        return None
    pose_interval = float(np.median(np.diff(gt_times)))
    if not pose_interval > 0 or abs(pose_interval / frame_interval_s - 1.0) <= 0.1:
        return None
    return (f"{flag}: the ground truth's poses are {pose_interval:.4g} s apart and the frames "
            f"{frame_interval_s:.4g} s: pose k is probably not frame k (match by time: --gt-match auto)")


def match_ground_truth(gt_times: Optional[np.ndarray], gt_len: int, frames, times, how: str,
                       tolerance: float = GT_TIME_TOLERANCE_S) -> np.ndarray:
    """The ground-truth line of every frame, or -1: line ``frame`` (``how="index"``), or the
    nearest pose in time within ``tolerance`` s (``"timestamp"``, ``gt_times`` increasing).

    Parameters
    ----------
    gt_times : ndarray (M,) or None
    gt_len : int
        Lines of the ground truth (M).
    frames, times : array_like (n,)
        The frames' indices and times (s, the run's clock).
    how : ``"index"`` or ``"timestamp"`` (:func:`choose_match`)
    """
    frames = np.asarray(frames, int)
    if how == "index":
        return np.where((frames >= 0) & (frames < gt_len), frames, -1)
    times = np.asarray(times, float)
    if gt_times is None or not len(gt_times):
        return np.full(len(frames), -1)
    if len(gt_times) == 1:
        return np.where(np.abs(times - gt_times[0]) <= tolerance, 0, -1)
    pos = np.clip(np.searchsorted(gt_times, times), 1, len(gt_times) - 1)
    nearest = np.where(np.abs(times - gt_times[pos - 1]) <= np.abs(gt_times[pos] - times), pos - 1, pos)
    return np.where(np.abs(gt_times[nearest] - times) <= tolerance, nearest, -1)


class GroundTruthPoses:
    """TUM rows (M, 8) with the rule matching them to frames: what ``run --gt``'s accuracy and
    recording read.

    Parameters
    ----------
    rows : ndarray (M, 8)
        ``t tx ty tz qx qy qz qw``, camera-to-world (docs/conventions.md).
    how : ``"timestamp"`` or ``"index"`` (:func:`choose_match`)
    tolerance : float
        s, for ``timestamp``.
    """

    def __init__(self, rows: np.ndarray, how: str, tolerance: float = GT_TIME_TOLERANCE_S):
        self.rows = np.asarray(rows, float)
        self.how = how
        self.tolerance = float(tolerance)

    def __len__(self) -> int:
        return len(self.rows)

    def lines(self, frames, times) -> np.ndarray:
        """The ground-truth line of every frame (at its time, s), or -1."""
        return match_ground_truth(self.rows[:, 0], len(self.rows), frames, times, self.how, self.tolerance)

    def line(self, frame: int, t: float) -> int:
        """The ground-truth line of a frame at time ``t`` (s), or -1."""
        return int(self.lines([frame], [t])[0])

    def pose(self, frame: int, t: float) -> Optional[np.ndarray]:
        """The row (8,) of a frame, or None."""
        k = self.line(frame, t)
        return self.rows[k] if k >= 0 else None

    def pair(self, m) -> Optional[tuple]:
        """The rows of a pair's two images (its first image, the duplicates' before it
        included, and the next one; :class:`flowmotion.measure.PairMeasurement`), or None."""
        t_next = m.t + m.dt
        a, b = self.line(m.first_image_index, t_next - m.interval), self.line(m.next_index, t_next)
        return (self.rows[a], self.rows[b]) if a >= 0 and b >= 0 and a != b else None


@dataclass(frozen=True)
class Trajectory:
    """Camera-to-world poses: ``R`` (N, 3, 3), ``t`` (N, 3), ``times`` (N,) s or None (index only)."""

    R: np.ndarray
    t: np.ndarray
    times: Optional[np.ndarray]
    format: str

    def __len__(self) -> int:
        return len(self.t)


def _numbers(path: Path, delimiter=None) -> np.ndarray:
    from .textfile import read_text

    rows = []
    for number, line in enumerate(read_text(path, GroundTruthError, "numbers per line").splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#") or s[0].isalpha():
            continue
        parts = s.replace(",", " ").split() if delimiter is None else s.split(delimiter)
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise GroundTruthError(f"{path}, line {number}: not a number in {s[:60]!r}") from None
        if not all(np.isfinite(values)):
            raise GroundTruthError(f"{path}, line {number}: numbers must be finite")
        rows.append(values)
    if not rows:
        raise GroundTruthError(f"{path}: no data lines")
    width = min(len(r) for r in rows)
    if width != max(len(r) for r in rows):
        number = next(i for i, r in enumerate(rows) if len(r) == width)
        raise GroundTruthError(f"{path}: data line {number + 1} has {width} numbers, others {max(len(r) for r in rows)} "
                               f"(cut or mixed lines?)")
    return np.array(rows)


def _commas(path: Path) -> bool:
    """Whether the file's first data line separates its numbers by commas (a CSV)."""
    from .textfile import read_text

    for line in read_text(path, GroundTruthError, "numbers per line").splitlines():
        s = line.strip()
        if s and not s.startswith("#") and not s[0].isalpha():
            return "," in s
    return False


def _nanoseconds(times: np.ndarray) -> bool:
    """Times that read as EuRoC's nanoseconds: whole numbers, consecutive ones at least 1 us apart."""
    if not np.all(times == np.round(times)):
        return False
    steps = np.diff(times)
    return len(steps) == 0 or float(np.median(steps)) >= 1e3


def _unit_rows(q: np.ndarray) -> bool:
    return bool(len(q)) and bool(np.all(np.abs(np.linalg.norm(q, axis=1) - 1.0) < 1e-3))


def _rotations(data: np.ndarray) -> bool:
    """12 numbers a line whose 3x3 part is a rotation on every line (KITTI's [R|t])."""
    if data.shape[1] != 12:
        return False
    R = data[:, :12].reshape(-1, 3, 4)[:, :, :3]
    return bool(np.all(np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2)) < 1e-3)
                and np.all(np.linalg.det(R) > 0))


def _looks_like(data: np.ndarray, commas: bool, fmt: str) -> str:
    """What a file that is not ``fmt`` looks like, said for its refusal (a file read as
    another format gave wrong poses or a misleading message): "" when nothing clear."""
    width = data.shape[1]
    if width == 4:
        return "4 numbers a line: a gyroscope log (t, wx, wy, wz)? give it as --gyro"
    if fmt != "euroc" and commas and width >= 8 and _nanoseconds(data[:, 0]) and _unit_rows(data[:, 4:8]):
        return ("looks like EuRoC's state CSV (a nanosecond timestamp, the position, the quaternion w x y z): use "
                "--gt-format euroc")
    if fmt != "kitti" and _rotations(data) and not (fmt == "euroc" and _nanoseconds(data[:, 0])):
        return "looks like KITTI poses (12 numbers a line, a 3x4 [R|t]): use --gt-format kitti"
    if fmt != "tum" and width == 8 and not commas and not _nanoseconds(data[:, 0]) and _unit_rows(data[:, 4:8]) \
            and (len(data) < 2 or np.all(np.diff(data[:, 0]) > 0)):
        return "looks like TUM (t tx ty tz qx qy qz qw, times in seconds): use --gt-format tum"
    return ""


def _check_quaternions(path: Path, q: np.ndarray) -> None:
    scale = np.max(np.abs(q), axis=1)  # the largest component first: a huge quaternion's norm overflows
    norms = scale * np.linalg.norm(q / np.where(scale > 0, scale, 1.0)[:, None], axis=1)
    if np.any(norms < 1e-6):
        raise GroundTruthError(f"{path}: pose {int(np.argmax(norms < 1e-6))} has a zero quaternion")


def read_ground_truth(path, fmt: str = "tum", camera_from_body: Optional[np.ndarray] = None) -> Trajectory:
    """Read camera-to-world poses.

    Parameters
    ----------
    path : file
    fmt : {"tum", "kitti", "euroc"}
        ``tum``: ``t tx ty tz qx qy qz qw`` (camera-to-world, OpenCV camera axes, as in
        ../shared/data). ``kitti``: 12 numbers per line, the row-major 3x4 camera-to-world
        matrix of the left camera, frame k on line k (no times). ``euroc``: the state CSV
        (``timestamp [ns], p_RS_R_x, p_RS_R_y, p_RS_R_z, q_RS_w, q_RS_x, q_RS_y, q_RS_z, ...``),
        poses of the body (IMU) frame.
    camera_from_body : (3, 3), optional
        Rotation from the ground truth's body axes to the camera's (OpenCV) axes:
        ``R_world_camera = R_world_body camera_from_body^T`` (e.g. EuRoC's ``T_BS`` rotation transposed).
    """
    path = Path(path)
    if fmt not in GT_FORMATS:
        raise GroundTruthError(f"ground-truth format must be one of {GT_FORMATS}, got {fmt!r}")
    if path.is_dir():
        raise GroundTruthError(f"{path} is a folder, not a file (ground truth: {fmt} poses)")
    if not path.exists():
        raise GroundTruthError(f"ground truth not found: {path}")
    if not path.is_file():
        raise GroundTruthError(f"{path} is not a regular file (a pipe or a device?); give a file (ground truth: "
                               f"{fmt} poses)")
    if fmt == "tum":  # one TUM reader (run --gt, eval and the run's own trajectory.tum)
        from .writers import read_tum

        data = read_tum(path)
        _check_quaternions(path, data[:, 4:8])
        times, t, R = data[:, 0], data[:, 1:4], rotation_from_quaternion(data[:, 4:8])
        if camera_from_body is not None:
            R = R @ np.asarray(camera_from_body, float).T
        return Trajectory(R, t, times, fmt)
    data = _numbers(path)
    looks = _looks_like(data, _commas(path), fmt)
    if fmt == "kitti":
        if data.shape[1] != 12:
            hint = (f"; {looks}" if looks else
                    "; 8, a TUM line (t tx ty tz qx qy qz qw): use --gt-format tum" if data.shape[1] == 8 else
                    "; 13, a time and a pose? KITTI's times are in their own times.txt (--timestamps)"
                    if data.shape[1] == 13 else "")
            raise GroundTruthError(f"{path}: KITTI lines have exactly 12 numbers (3x4 [R|t]), these have "
                                   f"{data.shape[1]}{hint}")
        P = data[:, :12].reshape(-1, 3, 4)
        times, t, R = None, P[:, :, 3], P[:, :, :3]
        off = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
        if np.any(off > 1e-3) or np.any(np.linalg.det(R) < 0):
            k = int(np.argmax((off > 1e-3) | (np.linalg.det(R) < 0)))
            raise GroundTruthError(f"{path}: pose {k} is not a rotation and translation (KITTI: 3x4 [R|t] per line)")
    else:
        if data.shape[1] < 8:
            raise GroundTruthError(f"{path}: EuRoC state lines have at least 8 numbers" + (f"; {looks}" if looks else ""))
        if looks:  # TUM's seconds or KITTI's matrices are no EuRoC states (read as such: wrong times and poses)
            raise GroundTruthError(f"{path}: not EuRoC's state CSV (a nanosecond timestamp, then the position and "
                                   f"the quaternion w x y z, by commas): it {looks}" if looks.startswith("looks")
                                   else f"{path}: {looks}")
        times = data[:, 0] * 1e-9
        if np.any(np.diff(data[:, 0]) <= 0):
            k = int(np.argmax(np.diff(data[:, 0]) <= 0)) + 1
            raise GroundTruthError(f"{path}: data line {k + 1}'s timestamp is not after the line before's "
                                   f"(EuRoC times increase, one state per time)")
        t = data[:, 1:4]
        q_wxyz = data[:, 4:8]
        _check_quaternions(path, q_wxyz)
        R = rotation_from_quaternion(np.column_stack([q_wxyz[:, 1:], q_wxyz[:, :1]]))
    if camera_from_body is not None:
        R = R @ np.asarray(camera_from_body, float).T
    return Trajectory(R, t, times, fmt)


def read_gyro(path) -> tuple[np.ndarray, np.ndarray]:
    """Gyroscope log: CSV (or whitespace) columns ``t, wx, wy, wz`` in s and rad/s; a header
    line is skipped. Times are sorted and must increase."""
    path = Path(path)
    if not path.is_file():
        raise GroundTruthError(f"gyroscope log not found: {path}")
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            sample = fh.read(2048)
    except OSError as exc:
        raise GroundTruthError(f"cannot read {path}: {exc.strerror or exc}") from None
    delimiter = "," if "," in sample else None
    data = _numbers(path, delimiter=delimiter) if delimiter else _numbers(path)
    if data.shape[1] < 4:
        raise GroundTruthError(f"{path}: a gyroscope line has t, wx, wy, wz")
    if len(data) < 2:
        raise GroundTruthError(f"{path}: {len(data)} gyroscope sample; integrating over frame intervals needs "
                               f"at least 2")
    order = np.argsort(data[:, 0], kind="stable")
    data = data[order]
    if np.any(np.diff(data[:, 0]) <= 0):
        raise GroundTruthError(f"{path}: gyroscope times must increase")
    return data[:, 0], data[:, 1:4]
