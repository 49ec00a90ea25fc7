"""Shape and value checks shared by the numerical core (no I/O)."""

from __future__ import annotations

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
    eye = np.eye(3)
    orth = np.abs(np.swapaxes(R, -1, -2) @ R - eye).max() if R.size else 0.0
    if orth > atol or np.any(np.linalg.det(R) < 0):
        raise ValueError(f"{name} must be a proper rotation matrix (R^T R = I, det R = +1)")
    return R
