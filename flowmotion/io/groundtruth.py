"""Ground-truth trajectories (TUM, KITTI, EuRoC) and gyroscope logs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..core.trajectory import rotation_from_quaternion
from ..errors import GroundTruthError

__all__ = ["Trajectory", "GroundTruthError", "read_ground_truth", "read_gyro", "GT_FORMATS"]

GT_FORMATS = ("tum", "kitti", "euroc")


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
    if not path.is_file():
        raise GroundTruthError(f"ground truth not found: {path}")
    if fmt == "tum":  # one TUM reader (run --gt, eval and the run's own trajectory.tum)
        from .writers import read_tum

        data = read_tum(path)
        _check_quaternions(path, data[:, 4:8])
        times, t, R = data[:, 0], data[:, 1:4], rotation_from_quaternion(data[:, 4:8])
        if camera_from_body is not None:
            R = R @ np.asarray(camera_from_body, float).T
        return Trajectory(R, t, times, fmt)
    data = _numbers(path)
    if fmt == "kitti":
        if data.shape[1] < 12:
            raise GroundTruthError(f"{path}: KITTI lines have 12 numbers (3x4 pose)")
        P = data[:, :12].reshape(-1, 3, 4)
        times, t, R = None, P[:, :, 3], P[:, :, :3]
        off = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
        if np.any(off > 1e-3) or np.any(np.linalg.det(R) < 0):
            k = int(np.argmax((off > 1e-3) | (np.linalg.det(R) < 0)))
            raise GroundTruthError(f"{path}: pose {k} is not a rotation and translation (KITTI: 3x4 [R|t] per line)")
    else:
        if data.shape[1] < 8:
            raise GroundTruthError(f"{path}: EuRoC state lines have at least 8 numbers")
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
