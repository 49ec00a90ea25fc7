"""Output files written as a run goes: every row is flushed, summary.json is replaced atomically."""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["MOTION_COLUMNS", "CsvWriter", "TumWriter", "write_json_atomic", "read_tum"]

MOTION_COLUMNS = [
    "frame", "t", "dt", "wx", "wy", "wz", "vx", "vy", "vz", "px", "py", "pz", "qx", "qy", "qz", "qw",
    "status", "inlier_ratio", "residual_px", "n_samples",
    # extras
    "wx_sigma", "wy_sigma", "wz_sigma", "model", "n_inliers", "sigma_px", "speed", "alternatives",
    "flow_pass", "alternative_omega_gap",
]


def _fmt(value) -> str:
    if isinstance(value, (float, np.floating)):
        return "nan" if not math.isfinite(float(value)) else repr(float(value))
    if isinstance(value, (np.integer,)):
        return str(int(value))
    return str(value)


class CsvWriter:
    """A CSV file with a fixed header, one flushed line per row (valid after any interruption)."""

    def __init__(self, path, columns: Sequence[str]):
        self.path = Path(path)
        self.columns = list(columns)
        self._fh = open(self.path, "w", newline="")
        self._writer = csv.writer(self._fh)
        self._writer.writerow(self.columns)
        self._fh.flush()

    def write(self, row: dict) -> None:
        self._writer.writerow([_fmt(row.get(c, "")) for c in self.columns])
        self._fh.flush()

    def write_many(self, rows) -> None:
        """Several rows, flushed once."""
        self._writer.writerows([[_fmt(row.get(c, "")) for c in self.columns] for row in rows])
        self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


class TumWriter:
    """``t tx ty tz qx qy qz qw`` lines (TUM RGB-D format, read by evo), flushed per pose."""

    def __init__(self, path, comment: str = ""):
        self._fh = open(path, "w")
        if comment:
            self._fh.write(f"# {comment}\n")
        self._fh.flush()

    def write(self, t: float, position, quaternion_xyzw) -> None:
        p, q = np.asarray(position, float), np.asarray(quaternion_xyzw, float)
        self._fh.write(f"{t:.6f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")
        self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj)}")


def write_json_atomic(path, data: dict) -> None:
    """Write JSON to a temporary file and rename it over ``path`` (never half-written)."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default, allow_nan=True))
    os.replace(tmp, path)


def read_tum(path) -> np.ndarray:
    """Rows ``t tx ty tz qx qy qz qw`` (N, 8) of a TUM trajectory file (comments skipped)."""
    rows = []
    with open(path) as fh:
        for line in fh:
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.replace(",", " ").split()
            if len(parts) < 8:
                raise ValueError(f"{path}: a TUM line has 8 numbers, got {len(parts)}: {line[:60]!r}")
            rows.append([float(v) for v in parts[:8]])
    return np.array(rows).reshape(-1, 8)
