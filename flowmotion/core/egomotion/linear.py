"""The linear differential epipolar algorithm (Ma, Kosecka & Sastry 2000, section 3: the
special symmetric matrix from the 9-column system), its vehicle-motion variant, and the
depth-sign test that orients v.
"""

from __future__ import annotations

import numpy as np

from .. import kernels
from .._checks import as_float_array
from ..epipolar import (
    depths_from_flow,
    epipolar_residuals,
    essential_design,
    project_special_symmetric,
    to_rays,
    velocities_from_special_symmetric,
)
from ..lie import exp_so3
from .rays import Rays, as_weights
from .types import Egomotion, MIN_GENERAL_SAMPLES, Status, egomotion_failure, from_scene_motion, nan3


# --------------------------------------------------------------------------- linear
def _null_vectors(A: np.ndarray) -> np.ndarray:
    """Unit null vectors (..., n) of m x n systems A (..., m, n), m < n: the last column of
    the complete Q of A^T, applied as Householder reflectors (``qr(mode="raw")``) to e_n
    rather than formed (half the cost of ``mode="complete"`` for RANSAC's batches)."""
    shape = A.shape
    At = np.swapaxes(A.reshape(-1, shape[-2], shape[-1]), -1, -2)  # (B, n, m)
    h, tau = np.linalg.qr(At, mode="raw")  # h: (B, m, n), reflector k is (0.., 1, h[k, k+1:])
    b, m, n = h.shape
    e = np.zeros((b, n))
    e[:, -1] = 1.0
    for k in range(m - 1, -1, -1):
        ek = e[:, k] + np.einsum("bi,bi->b", h[:, k, k + 1:], e[:, k + 1:])  # v_k . e
        f = tau[:, k] * ek
        e[:, k] -= f
        e[:, k + 1:] -= f[:, None] * h[:, k, k + 1:]
    return e.reshape(shape[:-2] + (n,))


def linear_solve(A: np.ndarray):
    """Batched steps 1-3 of the four-step algorithm on designs A (..., m, 9).

    Returns scene (omega, v0) with |v0| = 1, the singular values, s's eigenvalues, |v0|
    before rescaling and v* (the translation from the special symmetric part, eq. 66).
    """
    if A.shape[-2] < 9:
        # Minimal sets (RANSAC): the null vector is the last column of the complete Q of A^T
        # (a thin SVD would not contain it at all), here Q e_9 from the Householder reflectors.
        e = _null_vectors(A)
        sv = np.full(A.shape[:-2] + (A.shape[-2],), np.nan)
    else:
        _, sv, Vt = np.linalg.svd(A, full_matrices=False)
        e = Vt[..., -1, :]
    v0 = e[..., :3]
    norm = np.linalg.norm(v0, axis=-1, keepdims=True)
    e = e / np.where(norm > 0, norm, 1.0)
    v0 = e[..., :3]
    s1, s2, s3, s4, s5, s6 = (e[..., k] for k in range(3, 9))
    s = np.stack([np.stack([s1, s2, s3], -1), np.stack([s2, s4, s5], -1), np.stack([s3, s5, s6], -1)], -2)
    sigma, V1, lam = project_special_symmetric(s)
    omegas, vs = velocities_from_special_symmetric(sigma, V1)
    best = np.argmax(np.einsum("...ki,...i->...k", vs, v0), axis=-1)  # eq. (66)
    omega = np.take_along_axis(omegas, best[..., None, None], axis=-2)[..., 0, :]
    v_star = np.take_along_axis(vs, best[..., None, None], axis=-2)[..., 0, :]
    return omega, v0, sv, lam, norm[..., 0], v_star


def linear_start(rays: "Rays", w):
    """The four-step linear solution (scene omega, v0, singular values, eigenvalues) of the
    flows weighted ``w`` (perspective: one compiled pass, :func:`kernels.linear_motion`)."""
    if rays.perspective:
        omega, v0, sv, lam, ok = kernels.linear_motion(rays.x, rays.y, rays.u1, rays.u2, as_weights(w))
        return (omega, v0, sv, lam) if ok else (np.full(3, np.nan), np.full(3, np.nan), sv, lam)
    return linear_solve(essential_design(rays.q, rays.u) * np.sqrt(w)[:, None])[:4]


def orient_by_depth(q, u, omega, v, weights=None):
    """Remark 2: the sign of ``v`` (scene convention) that puts the (weighted) majority of
    points in front of the camera; returns ``(v, depths)``.

    Parameters
    ----------
    q, u : ndarray (N, 3)
        Rays and flows (:func:`flowmotion.core.epipolar.to_rays`).
    omega, v : ndarray (3,)
        Scene motion (Ma's convention).
    weights : ndarray (N,), optional
    """
    lam = depths_from_flow(q, u, omega, v)
    w = np.ones(len(lam)) if weights is None else weights
    return (v, lam) if np.sum(w * np.sign(lam)) >= 0 else (-v, -lam)


def egomotion_linear(x, u, projection: str = "perspective", weights=None) -> Egomotion:
    """Ma-Kosecka-Sastry four-step linear algorithm, eq. (49)-(67).

    Parameters
    ----------
    x : array_like (N, 2) normalized points, or (N, 3) unit bearings (spherical).
    u : array_like, shape of ``x``: flow per unit time.
    projection : {"perspective", "spherical"}
    weights : array_like (N,), optional
        Row weights of the linear system (e.g. flow confidence).

    Returns
    -------
    Egomotion
        Camera motion; ``v`` is ``v0`` of step 2 (eq. 67), oriented by positive depth
        (Remark 2). ``diagnostics``: ``singular_values`` of the N x 9 system,
        ``eigenvalues`` of its symmetric part, ``v_star`` (the camera direction from
        the special symmetric part, eq. 66), ``residual_rms``.

    Notes
    -----
    1. ``e`` = right singular vector of the smallest singular value of ``A`` (eq. 50-53,
       61), rescaled so that ``|v0| = 1`` (footnote 4).
    2. ``s`` projected onto the special symmetric space (Theorem 5, eq. 63) after the
       clamps of Remark 1.
    3. The four velocities of eq. (64)-(65); 4. the one with ``v* . v0`` largest (66).
    Needs N >= 8 flows in general position with depth variation; status ``degenerate``
    when the null space of ``A`` is not one-dimensional (pure rotation, Theorem 6, or a
    planar scene).

    Examples
    --------
    >>> import numpy as np
    >>> from flowmotion import egomotion_linear
    >>> rng = np.random.default_rng(0)
    >>> X = np.column_stack([rng.uniform(-1, 1, (40, 2)), np.ones(40)]) * rng.uniform(2, 8, (40, 1))
    >>> omega_cam, v_cam = np.array([0.01, -0.02, 0.005]), np.array([0.3, 0.0, 1.0])
    >>> Xdot = -np.cross(omega_cam, X) - v_cam          # static scene, moving camera
    >>> x = X[:, :2] / X[:, 2:]
    >>> u = (Xdot[:, :2] - x * Xdot[:, 2:]) / X[:, 2:]
    >>> est = egomotion_linear(x, u)
    >>> str(est.status), bool(np.allclose(est.omega, omega_cam)), bool(np.allclose(est.v, v_cam / np.linalg.norm(v_cam)))
    ('ok', True, True)
    """
    q, uu = to_rays(x, u, projection)
    n = len(q)
    method = "linear"
    if n < MIN_GENERAL_SAMPLES:
        return egomotion_failure("degenerate", n, method, f"{n} flows; the linear algorithm needs at least 8")
    w = np.ones(n) if weights is None else as_float_array(weights, "weights").ravel()
    A = essential_design(q, uu) * np.sqrt(w)[:, None]
    omega, v0, sv, lam, vnorm, v_star = linear_solve(A)
    if n < 9:
        sv = np.linalg.svd(A, compute_uv=False)
    diagnostics = {"singular_values": sv, "eigenvalues": lam}
    if sv[-2] <= 1e-10 * sv[0] or vnorm <= 1e-12:
        return Egomotion(nan3(), nan3(), Status.DEGENERATE, np.ones(n, bool), diagnostics=diagnostics, method=method,
                         message="the linear system has a null space of dimension > 1 (pure rotation or "
                                 "planar scene) or no translation part")
    v0, _ = orient_by_depth(q, uu, omega, v0, w)
    # v* of eq. (66), oriented like v0, as a camera direction (Fig. 8 of the paper).
    diagnostics["v_star"] = -v_star * (np.sign(v_star @ v0) or 1.0)
    r = epipolar_residuals(q, uu, omega, v0, projection == "perspective")
    return from_scene_motion(omega, v0, Status.OK, inliers=np.ones(n, bool), residual_rms=float(np.sqrt(np.mean(r * r))),
                             diagnostics=diagnostics, method=method)


# --------------------------------------------------------------------------- vehicle
def egomotion_vehicle(x, u, axis=(0.0, 0.0, 1.0), projection: str = "perspective", weights=None) -> Egomotion:
    """Nonholonomic variant of the aircraft example, eq. (70)-(71): translation along a known axis.

    Parameters
    ----------
    x, u, projection, weights
        As in :func:`egomotion_linear`.
    axis : array_like (3,)
        Direction of the camera's travel in camera axes (e.g. ``(0, 0, 1)`` for a camera
        looking along the vehicle's forward axis; the paper's aircraft uses its x axis).

    Returns
    -------
    Egomotion
        ``v = +-axis`` (sign by positive depth), ``omega`` from the four-parameter system;
        needs at least 3 flows.

    Notes
    -----
    In coordinates where the axis is ``e1`` the scene velocity is ``(v1, 0, 0)`` and
    ``s1 = s5 = 0``, ``s4 = s6``; the constraint is ``a . e = 0`` with
    ``e = (v1, s2, s3, s4)`` and ``a = (u3 y - u2 z, 2xy, 2xz, y^2 + z^2)`` (71). Then
    ``omega = (-s4, 2 s2, 2 s3) / v1`` (scene convention).
    """
    q, uu = to_rays(x, u, projection)
    n = len(q)
    method = "vehicle"
    axis = as_float_array(axis, "axis").ravel()
    if axis.shape != (3,) or not np.linalg.norm(axis) > 0:
        raise ValueError("axis must be a non-zero 3-vector")
    axis = axis / np.linalg.norm(axis)
    if n < 3:
        return egomotion_failure("degenerate", n, method, f"{n} flows; the vehicle model needs at least 3")
    # Rotation Ra with Ra @ axis = e1; work with q' = Ra q, u' = Ra u.
    e1 = np.array([1.0, 0.0, 0.0])
    c = np.cross(axis, e1)
    sn, cs = np.linalg.norm(c), float(axis @ e1)
    Ra = exp_so3(c / sn * np.arctan2(sn, cs)) if sn > 1e-12 else (np.eye(3) if cs > 0 else np.diag([-1.0, -1.0, 1.0]))
    qa, ua = q @ Ra.T, uu @ Ra.T
    x_, y_, z_ = qa[:, 0], qa[:, 1], qa[:, 2]
    A = np.column_stack([ua[:, 2] * y_ - ua[:, 1] * z_, 2 * x_ * y_, 2 * x_ * z_, y_ * y_ + z_ * z_])
    w = np.ones(n) if weights is None else as_float_array(weights, "weights").ravel()
    _, sv, Vt = np.linalg.svd(A * np.sqrt(w)[:, None], full_matrices=n < 4)  # null vector of 3 x 4
    e = Vt[-1]
    diagnostics = {"singular_values": sv}
    if abs(e[0]) < 1e-12 or (len(sv) == 4 and sv[-2] <= 1e-10 * sv[0]):
        return Egomotion(nan3(), nan3(), Status.DEGENERATE, np.ones(n, bool), diagnostics=diagnostics, method=method,
                         message="no translation part along the axis, or too few independent flows")
    e = e / e[0]
    omega_a = np.array([-e[3], 2 * e[1], 2 * e[2]])
    omega = Ra.T @ omega_a
    v, _ = orient_by_depth(q, uu, omega, Ra.T @ e1, w)
    r = epipolar_residuals(q, uu, omega, v, projection == "perspective")
    return from_scene_motion(omega, v, Status.OK, inliers=np.ones(n, bool), residual_rms=float(np.sqrt(np.mean(r * r))),
                             diagnostics=diagnostics, method=method)
