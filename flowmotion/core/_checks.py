"""Shape and value checks shared by the numerical core (no I/O)."""

from __future__ import annotations

import math
import numbers
from typing import Optional

import numpy as np


def as_float_array(value, name: str) -> np.ndarray:
    """Return ``value`` as a float64 array, refusing complex or object input."""
    array = np.asarray(value, dtype=float)
    return array


def check_last_dims(array: np.ndarray, shape: tuple[int, ...], name: str) -> np.ndarray:
    """Raise ``ValueError`` unless the trailing dimensions of ``array`` equal ``shape``."""
    if array.ndim < len(shape) or tuple(array.shape[array.ndim - len(shape):]) != shape:
        want = "(..., " + ", ".join(str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {array.shape}")
    return array


def check_focal(f) -> float:
    """Return the focal length as a positive float."""
    f = float(f)
    if not np.isfinite(f) or f <= 0.0:
        raise ValueError(f"focal length f must be positive and finite, got {f}")
    return f


def check_rotation(R, name: str = "R", atol: float = 1e-6) -> np.ndarray:
    """Return ``R`` (..., 3, 3) after checking that it is a proper rotation."""
    R = check_last_dims(as_float_array(R, name), (3, 3), name)
    if R.shape == (3, 3):  # one matrix (the per-pair case): in floats, without numpy's per-call cost
        a, b, c = R.tolist()  # rows; (R^T R)_ij is column i . column j
        orth = 0.0
        for i in range(3):
            for j in range(i, 3):
                orth = max(orth, abs(a[i] * a[j] + b[i] * b[j] + c[i] * c[j] - (1.0 if i == j else 0.0)))
        det = a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) + a[2] * (b[0] * c[1] - b[1] * c[0])
        proper = orth <= atol and det > 0  # NaN fails both
    else:
        orth = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max() if R.size else 0.0
        proper = not (orth > atol or np.any(np.linalg.det(R) < 0))
    if not proper:
        raise ValueError(f"{name} must be a proper rotation matrix (R^T R = I, det R = +1)")
    return R


def _is_integer(value) -> bool:
    if type(value) is int:  # the common case first: the ABC checks below cost microseconds each
        return True
    return isinstance(value, (numbers.Integral, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_real(value) -> bool:
    if type(value) in (float, int):
        return True
    return isinstance(value, (numbers.Real, np.floating, np.integer)) and not isinstance(value, (bool, np.bool_))


def _bounds(minimum, maximum, lower_open: bool, upper_open: bool) -> str:
    low = "" if minimum is None else f"{'>' if lower_open else '>='} {minimum:g}"
    high = "" if maximum is None else f"{'<' if upper_open else '<='} {maximum:g}"
    return " and ".join(p for p in (low, high) if p)


def check_integer(value, name: str, minimum=None, maximum=None, *, optional: bool = False,
                  error: type = ValueError) -> Optional[int]:
    """``value`` as an int: an integer (Python or numpy, not a bool) within the bounds, or None
    when ``optional``. TypeError for another type, ``error`` for a value out of bounds; both
    name ``name``."""
    if value is None and optional:
        return None
    if not _is_integer(value):
        raise TypeError(f"{name} must be an integer{' or None' if optional else ''}, got {value!r} "
                        f"({type(value).__name__})")
    if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
        raise error(f"{name} must be an integer {_bounds(minimum, maximum, False, False)}, got {value!r}")
    return int(value)


def check_real(value, name: str, minimum=None, maximum=None, *, lower_open: bool = False,
               upper_open: bool = False, optional: bool = False, error: type = ValueError) -> Optional[float]:
    """``value`` as a float: a finite real number (Python or numpy, not a bool) within the
    bounds (open or closed), or None when ``optional``. TypeError for another type, ``error``
    for NaN, infinity or a value out of bounds; both name ``name``."""
    if value is None and optional:
        return None
    if not _is_real(value):
        raise TypeError(f"{name} must be a number{' or None' if optional else ''}, got {value!r} "
                        f"({type(value).__name__})")
    v = float(value)
    low_bad = minimum is not None and (v <= minimum if lower_open else v < minimum)
    high_bad = maximum is not None and (v >= maximum if upper_open else v > maximum)
    if not math.isfinite(v) or low_bad or high_bad:
        bounds = _bounds(minimum, maximum, lower_open, upper_open)
        raise error(f"{name} must be a finite number{' ' + bounds if bounds else ''}, got {value!r}")
    return v


def check_bool(value, name: str) -> bool:
    """``value`` as a bool: True or False (Python or numpy), never a truthy string or number."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False, got {value!r} ({type(value).__name__})")
    return bool(value)
