"""Output files written as a run goes: every row is flushed, summary.json is replaced atomically."""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..errors import GroundTruthError, OutputError

__all__ = ["MOTION_COLUMNS", "MOTION_AXES", "COVARIANCE_COLUMNS", "SMOOTH_COLUMNS", "CsvWriter", "TumWriter", "LineFile",
           "write_json_atomic", "write_text_atomic", "read_tum", "create_new"]

MOTION_COLUMNS = [
    "frame", "t", "dt", "wx", "wy", "wz", "vx", "vy", "vz", "px", "py", "pz", "qx", "qy", "qz", "qw",
    "status", "inlier_ratio", "residual_px", "n_samples",
    # extras
    "wx_sigma", "wy_sigma", "wz_sigma", "model", "n_inliers", "sigma_px", "speed", "alternatives",
    "flow_pass", "alternative_omega_gap", "fb_check", "scale_source", "scale_ratio", "scale_ratio_sigma", "scale_reference",
]
MOTION_AXES = ("wx", "wy", "wz", "vx", "vy", "vz")
# covariance.csv: the upper triangle of each pair's 6x6 covariance of (omega, v), row by row
COVARIANCE_COLUMNS = ["frame", "t", "status"] + [f"c_{a}_{b}" for i, a in enumerate(MOTION_AXES)
                                                  for b in MOTION_AXES[i:]]
# appended to MOTION_COLUMNS with --smooth only (docs/conventions.md, docs/smoothing.md)
SMOOTH_COLUMNS = [
    "wx_smooth", "wy_smooth", "wz_smooth", "wx_smooth_sigma", "wy_smooth_sigma", "wz_smooth_sigma",
    "omega_smooth_measured", "vx_smooth", "vy_smooth", "vz_smooth", "v_smooth_sigma_deg", "v_smooth_measured",
    "omega_smooth_chi2", "v_smooth_chi2", "smooth_disagrees",
]


def create_new(path, mode: str = "w", newline=None, buffering: int = -1):
    """Open a new file for writing, never through a link: a file or link already at ``path``
    is refused (the run directory was prepared for this run, see flowmotion.pipeline).
    ``buffering`` as :func:`open`'s (0: unbuffered, binary modes only)."""
    path = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags, 0o666)
    except FileExistsError:
        raise OutputError(f"{path} appeared while the run was starting (another run in the same folder?)") from None
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None
    return os.fdopen(fd, mode, buffering=buffering, newline=newline)


def _fmt(value) -> str:
    """A CSV cell: floats as their shortest round-trip repr ("nan" for NaN and infinities),
    integers and strings as they print."""
    kind = type(value)
    if kind is float or kind is np.float64:  # most cells: the checks below cost more than the repr
        value = float(value)
        return repr(value) if value - value == 0.0 else "nan"
    if kind is int or kind is str:
        return str(value)
    if isinstance(value, (float, np.floating)):
        return "nan" if not math.isfinite(float(value)) else repr(float(value))
    if isinstance(value, (np.integer,)):
        return str(int(value))
    return str(value)


class LineFile:
    """A new file written in whole lines, never left with part of one.

    Each :meth:`write` goes to the operating system at once (nothing waits in a buffer for a
    later flush or close to write, or to fail), and one it refuses part-way (a full disk, a
    quota) is cut back to the file's size before it: the file keeps its whole lines so far.
    The refusal is an :class:`~flowmotion.errors.OutputError` naming the file (``cannot write
    DIR/regions.csv: No space left on device``), and so is every later write.
    """

    def __init__(self, path):
        self.path = Path(path)
        self._fh = create_new(self.path, "wb", buffering=0)
        self._size = 0  # bytes of whole lines written
        self._failed: Optional[str] = None

    def write(self, text: str) -> None:
        """Append ``text`` (whole lines)."""
        if self._failed is not None:
            raise OutputError(self._failed)
        data = text.encode("utf-8")
        view = memoryview(data)
        try:
            while view:
                view = view[self._fh.write(view):]
        except OSError as exc:
            self._failed = f"cannot write {self.path}: {exc.strerror or exc}"
            try:
                os.ftruncate(self._fh.fileno(), self._size)  # shrinking needs no space
            except OSError:
                pass
            raise OutputError(self._failed) from None
        self._size += len(data)

    def mark(self) -> int:
        """Where the file ends now (bytes of whole lines), for :meth:`cut_back`."""
        return self._size

    def cut_back(self, mark: int) -> None:
        """Shrink the file back to ``mark`` (a :meth:`mark` of it): the lines since then go
        (shrinking needs no space; an error here is ignored, the file keeps whole lines)."""
        if self._fh.closed or mark >= self._size:
            return
        try:
            os.ftruncate(self._fh.fileno(), mark)
            self._size = mark
        except OSError:
            pass

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


class CsvWriter:
    """A CSV file with a fixed header, each row written as it comes (:class:`LineFile`: whole
    rows after any interruption, and after a write the disk refused)."""

    def __init__(self, path, columns: Sequence[str]):
        self.path = Path(path)
        self.columns = list(columns)
        self._file = LineFile(self.path)
        self._write([self.columns])

    def _write(self, rows) -> None:
        text = io.StringIO()
        csv.writer(text).writerows(rows)
        self._file.write(text.getvalue())

    def write(self, row: dict) -> None:
        self._write([[_fmt(row.get(c, "")) for c in self.columns]])

    def write_many(self, rows) -> None:
        """Several rows, written at once."""
        self._write([[_fmt(row.get(c, "")) for c in self.columns] for row in rows])

    def mark(self) -> int:
        return self._file.mark()

    def cut_back(self, mark: int) -> None:
        self._file.cut_back(mark)

    def close(self) -> None:
        self._file.close()


class TumWriter:
    """``t tx ty tz qx qy qz qw`` lines (TUM RGB-D format, read by evo), written per pose
    (:class:`LineFile`)."""

    def __init__(self, path, comment: str = ""):
        self._file = LineFile(path)
        if comment:
            self._file.write(f"# {comment}\n")

    def write(self, t: float, position, quaternion_xyzw) -> None:
        p, q = np.asarray(position, float), np.asarray(quaternion_xyzw, float)
        self._file.write(f"{t:.6f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")

    def mark(self) -> int:
        return self._file.mark()

    def cut_back(self, mark: int) -> None:
        self._file.cut_back(mark)

    def close(self) -> None:
        self._file.close()


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj)}")


def write_json_atomic(path, data: dict) -> None:
    """Write JSON to a temporary file and rename it over ``path`` (never half-written:
    :func:`write_text_atomic`)."""
    write_text_atomic(path, json.dumps(data, indent=2, default=_json_default, allow_nan=True))


def write_text_atomic(path, text: str) -> None:
    """Write ``text`` to ``PATH.tmp`` and rename it over ``path``: ``path`` is the old file or
    the new one, never part of either. A write that fails (a full disk) leaves ``path`` as it
    was and removes its temporary file. Raises OutputError naming ``path``."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    created = False
    try:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        with create_new(tmp, "w", newline="") as fh:  # the text as it is (a CSV's own line ends)
            created = True
            fh.write(text)
        os.replace(tmp, path)  # replaces a link at ``path`` itself, never its target
    except OSError as exc:
        if created:  # ours, however much of it was written
            try:
                tmp.unlink()
            except OSError:
                pass
        if isinstance(exc, OutputError):  # the temporary file refused: the file meant is ``path``
            raise OutputError(str(exc).replace(f"cannot write {tmp}:", f"cannot write {path}:", 1)) from None
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None


def _not_tum(path, number: int, parts: list, commas: bool) -> str:
    """Why a line is not TUM, naming the format it looks like (a KITTI or EuRoC file passed
    as TUM was read, and gave heading errors of 160 degrees)."""
    where = f"{path}, line {number}"
    if len(parts) == 4:
        return f"{where}: 4 fields: a gyroscope log (t, wx, wy, wz)? give it as --gyro (TUM: t tx ty tz qx qy qz qw)"
    if commas:
        looks = " (EuRoC's state CSV? use --gt-format euroc)" if len(parts) >= 8 else ""
        return f"{where}: TUM lines are numbers separated by spaces, this one by commas{looks}"
    if len(parts) == 12:
        return f"{where}: 12 numbers, a KITTI pose (3x4 [R|t]); use --gt-format kitti"
    return f"{where}: a TUM line has exactly 8 numbers (t tx ty tz qx qy qz qw), got {len(parts)}"


def read_tum(path) -> np.ndarray:
    """Rows ``t tx ty tz qx qy qz qw`` (N, 8) of a TUM trajectory file (comments skipped).

    Raises :class:`GroundTruthError` for a file that is missing or not text, a line that is
    not exactly 8 finite numbers separated by spaces (the format it looks like named: KITTI's
    12 numbers, EuRoC's commas), a quaternion of zero length, or a time that is not after the
    line before's (line numbers named).
    """
    from .textfile import read_text

    rows = []
    last = None
    for number, line in enumerate(read_text(path, GroundTruthError, "TUM: t tx ty tz qx qy qz qw per line")
                                  .splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        commas = "," in line
        parts = line.replace(",", " ").split()
        if commas or len(parts) != 8:
            raise GroundTruthError(_not_tum(path, number, parts, commas))
        try:
            values = [float(v) for v in parts]
        except ValueError:
            raise GroundTruthError(f"{path}, line {number}: not a number in {line[:60]!r}") from None
        if not all(math.isfinite(v) for v in values) or sum(v * v for v in values[4:8]) < 1e-12:
            raise GroundTruthError(f"{path}, line {number}: numbers must be finite and the quaternion non-zero")
        if last is not None and not values[0] > last[1]:
            raise GroundTruthError(f"{path}, line {number}: time {values[0]!r} is not after line {last[0]}'s "
                                   f"({last[1]!r}): TUM times increase, one pose per time")
        last = (number, values[0])
        rows.append(values)
    if not rows:
        raise GroundTruthError(f"{path}: no poses (TUM: t tx ty tz qx qy qz qw per line)")
    return np.array(rows).reshape(-1, 8)
