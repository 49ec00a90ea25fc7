"""Trajectory integration on SO(3) x R^3 from per-frame camera motion (pure numpy)."""

from __future__ import annotations

import numpy as np

from ._checks import as_float_array, check_last_dims
from .lie import exp_so3

__all__ = ["integrate_step", "quaternion_xyzw", "rotation_from_quaternion"]


def integrate_step(R_wc: np.ndarray, t_wc: np.ndarray, omega, v, dt: float, speed: float):
    """Pose of the next frame from the current camera-to-world pose and the frame's motion.

    Parameters
    ----------
    R_wc, t_wc : ndarray (3, 3), (3,)
        Camera-to-world pose of frame k.
    omega : array_like (3,)
        Camera angular velocity in camera axes of frame k, rad/s (NaN: no rotation known,
        the orientation is held).
    v : array_like (3,)
        Unit direction of the camera's translation in camera axes of frame k (NaN: no
        translation).
    dt : float
        Frame interval, s.
    speed : float
        Translation per second along ``v`` (1 for unit speed, up to scale).

    Returns
    -------
    R_next, t_next : the camera-to-world pose of frame k + 1.

    Notes
    -----
    Exact on SO(3): ``R_{k+1} = R_k exp(hat(omega) dt)``; the translation over the frame is
    ``R_k v speed dt`` (the direction is measured in frame k).
    """
    omega = check_last_dims(as_float_array(omega, "omega"), (3,), "omega")
    v = check_last_dims(as_float_array(v, "v"), (3,), "v")
    R_next = R_wc @ exp_so3(omega * dt) if np.all(np.isfinite(omega)) else R_wc.copy()
    step = R_wc @ v * speed * dt if (np.all(np.isfinite(v)) and np.isfinite(speed)) else np.zeros(3)
    return R_next, t_wc + step


def quaternion_xyzw(R) -> np.ndarray:
    """Unit quaternion (x, y, z, w), Hamilton, scalar last (TUM), of rotation matrices (..., 3, 3)."""
    from scipy.spatial.transform import Rotation

    R = check_last_dims(as_float_array(R, "R"), (3, 3), "R")
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape(R.shape[:-2] + (4,))


def rotation_from_quaternion(q) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4) in (x, y, z, w) order."""
    from scipy.spatial.transform import Rotation

    q = check_last_dims(as_float_array(q, "q"), (4,), "q")
    # Divided by the largest component first: the norm of (0, 0, 0, 1e154) overflows.
    scale = np.max(np.abs(q), axis=-1, keepdims=True)
    q = q / np.where(scale > 0, scale, 1.0)
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))
