"""Independent ground truth for the tests: 3-D geometry, projection and finite differences.

Nothing here uses flowmotion's formulas: points are placed in 3-D, moved rigidly,
projected with x = f X / Z (Kanatani eq. 2.1) and differentiated numerically.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

H = 1e-5  # time step of the central difference (s); error O(H^2)


def random_rotation(rng, max_angle: float = np.pi) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return Rotation.from_rotvec(axis * rng.uniform(0, max_angle)).as_matrix()


def plane_points(p, q, r, x, y, f=1.0, R=np.eye(3)):
    """3-D points (N, 3), first-camera frame, of the plane Z = pX + qY + r seen at image
    points (x, y) of a camera rotated by R (its coordinates are R^T X)."""
    d = np.stack([np.asarray(x) / f, np.asarray(y) / f, np.ones_like(np.asarray(x, float))], axis=-1) @ R.T
    lam = r / (d[:, 2] - p * d[:, 0] - q * d[:, 1])
    return lam[:, None] * d


def rigid_motion(X0, translation, rotation, centre, t):
    """Points at time t of a rigid motion with velocity `translation` at `centre`,
    angular velocity `rotation` about it."""
    Rt = Rotation.from_rotvec(np.asarray(rotation) * t).as_matrix()
    return centre + np.asarray(translation) * t + (X0 - centre) @ Rt.T


def project(X, f=1.0):
    return f * X[:, 0] / X[:, 2], f * X[:, 1] / X[:, 2]


def plane_flow(p, q, r, translation, rotation, x, y, f=1.0, R=np.eye(3)):
    """Flow at image points (x, y) of camera rotated by R, of the plane moving with
    (translation at (0, 0, r), rotation about it) in the first camera's frame."""
    X0 = plane_points(p, q, r, x, y, f, R)
    centre = np.array([0.0, 0.0, r])
    Xp = rigid_motion(X0, translation, rotation, centre, H) @ R
    Xm = rigid_motion(X0, translation, rotation, centre, -H) @ R
    xp, yp = project(Xp, f)
    xm, ym = project(Xm, f)
    return (xp - xm) / (2 * H), (yp - ym) / (2 * H)


def linear_field_flow(M, x, y, f=1.0, depth=2.0):
    """Flow of points moving by dX/dt = M X (M in (x/f, y/f, 1) coordinates), at image points."""
    X0 = depth * np.stack([np.asarray(x) / f, np.asarray(y) / f, np.ones_like(np.asarray(x, float))], axis=-1)
    from scipy.linalg import expm

    Xp = X0 @ expm(M * H).T
    Xm = X0 @ expm(-M * H).T
    xp, yp = project(Xp, f)
    xm, ym = project(Xm, f)
    return (xp - xm) / (2 * H), (yp - ym) / (2 * H)


def camera_rotation_flow(camera_omega, x, y, f=1.0, depth=3.0):
    """Flow of a static scene seen by a camera rotating with angular velocity camera_omega
    (rad/s, camera axes): scene points move by -omega x X relative to the camera."""
    X0 = depth * np.stack([np.asarray(x) / f, np.asarray(y) / f, np.ones_like(np.asarray(x, float))], axis=-1)
    Rp = Rotation.from_rotvec(-np.asarray(camera_omega) * H).as_matrix()
    xp, yp = project(X0 @ Rp.T, f)
    xm, ym = project(X0 @ Rp, f)
    return (xp - xm) / (2 * H), (yp - ym) / (2 * H)


def random_plane_motion(rng, tilt=0.6):
    p, q = rng.uniform(-tilt, tilt, size=2)
    r = rng.uniform(2.0, 6.0)
    return p, q, r, rng.normal(size=3), rng.normal(size=3) * 0.5


def image_grid(n=7, half=0.4, f=1.0):
    x, y = np.meshgrid(np.linspace(-half, half, n), np.linspace(-half, half, n))
    return x.ravel() * f, y.ravel() * f


# --------------------------------------------------------------------------- camera motion in a static scene
def point_cloud(rng, n, depth=(2.0, 8.0), half_fov=0.5):
    """Points (n, 3) in front of the camera, inside a square field of view."""
    xy = rng.uniform(-np.tan(half_fov), np.tan(half_fov), (n, 2))
    Z = rng.uniform(*depth, n)
    return np.column_stack([xy * Z[:, None], Z])


def camera_motion_positions(X, camera_omega, camera_velocity, t):
    """Coordinates at time t, in the moving camera's frame, of static points X (frame at t = 0).

    The camera turns with constant angular velocity camera_omega (rad/s, its own axes)
    and moves with constant velocity camera_velocity (its axes at t = 0)."""
    Rc = Rotation.from_rotvec(np.asarray(camera_omega) * t).as_matrix()  # camera-to-initial
    centre = np.asarray(camera_velocity) * t
    return (X - centre) @ Rc  # Rc^T (X - c), row-wise


def instantaneous_flow(X, camera_omega, camera_velocity, spherical=False):
    """Image points and flow (central differences) of static points seen by a moving camera."""
    Xp = camera_motion_positions(X, camera_omega, camera_velocity, H)
    Xm = camera_motion_positions(X, camera_omega, camera_velocity, -H)
    if spherical:
        proj = lambda P: P / np.linalg.norm(P, axis=1, keepdims=True)  # noqa: E731
    else:
        proj = lambda P: P[:, :2] / P[:, 2:3]  # noqa: E731
    return proj(X), (proj(Xp) - proj(Xm)) / (2 * H)


def frame_displacement(X, camera_rotation, camera_translation):
    """Normalized points in frame k and their displacement to frame k+1 for a camera that
    turns by the rotation vector camera_rotation and moves by camera_translation (frame-k axes)."""
    Rc = Rotation.from_rotvec(camera_rotation).as_matrix()
    X2 = (X - np.asarray(camera_translation)) @ Rc
    x1 = X[:, :2] / X[:, 2:3]
    x2 = X2[:, :2] / X2[:, 2:3]
    return x1, x2 - x1
