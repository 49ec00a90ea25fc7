"""SO(3) helpers: hat/vee, exponential and logarithm maps (batched, pure numpy).

All functions are vectorised over leading dimensions. Rotation vectors are in
radians; ``exp_so3(w)`` is the rotation by ``|w|`` about ``w / |w|``
(right-handed), i.e. ``R = I + sin(t) K + (1 - cos(t)) K^2`` (Rodrigues).
"""

from __future__ import annotations

import numpy as np

from ._checks import as_float_array, check_last_dims

__all__ = ["hat", "vee", "exp_so3", "log_so3"]


def hat(w) -> np.ndarray:
    """Skew-symmetric matrix of ``w``: ``hat(w) @ x == cross(w, x)``.

    Parameters
    ----------
    w : array_like, shape (..., 3)

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    w = check_last_dims(as_float_array(w, "w"), (3,), "w")
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1] = -w[..., 2]
    out[..., 0, 2] = w[..., 1]
    out[..., 1, 0] = w[..., 2]
    out[..., 1, 2] = -w[..., 0]
    out[..., 2, 0] = -w[..., 1]
    out[..., 2, 1] = w[..., 0]
    return out


def vee(W) -> np.ndarray:
    """Inverse of :func:`hat` applied to the antisymmetric part of ``W`` (..., 3, 3) -> (..., 3)."""
    W = check_last_dims(as_float_array(W, "W"), (3, 3), "W")
    return 0.5 * np.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]],
        axis=-1,
    )


def exp_so3(w) -> np.ndarray:
    """Rotation matrix of rotation vector ``w`` (..., 3) in radians -> (..., 3, 3)."""
    w = check_last_dims(as_float_array(w, "w"), (3,), "w")
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = hat(w)
    small = theta < 1e-4
    t2 = theta * theta
    # Taylor series below 1e-4 rad keeps full double precision.
    a = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(theta) / np.where(small, 1.0, theta))
    b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0,
                 (1.0 - np.cos(theta)) / np.where(small, 1.0, t2))
    return np.eye(3) + a * K + b * (K @ K)


def log_so3(R) -> np.ndarray:
    """Rotation vector (..., 3), radians in [0, pi], of rotation matrices ``R`` (..., 3, 3).

    Uses scipy's quaternion route, which is accurate near 0 and near pi.
    """
    from scipy.spatial.transform import Rotation

    R = check_last_dims(as_float_array(R, "R"), (3, 3), "R")
    flat = R.reshape(-1, 3, 3)
    vec = Rotation.from_matrix(flat).as_rotvec() if flat.shape[0] else np.zeros((0, 3))
    return vec.reshape(R.shape[:-2] + (3,))
