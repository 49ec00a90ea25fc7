"""The differential epipolar constraint and the differential essential matrix
(Ma, Kosecka, Sastry 1999/2000), vectorised.

Internally, and in every function of this module, (omega, v) are in **Ma's convention**:
scene points move relative to the camera as ``dq/dt = hat(omega) q + v`` (eq. 19). The
camera's own angular velocity is ``-omega`` and its velocity ``-v``; the public
estimators in :mod:`flowmotion.core.egomotion` convert at their boundary.

Image points are rays ``q`` (N, 3): ``(x, y, 1)`` for perspective projection, unit
vectors for spherical projection; flows ``u`` (N, 3) with ``u3 = 0`` for perspective,
tangent to the sphere for spherical projection.

References
----------
Y. Ma, J. Kosecka, S. Sastry, "Linear Differential Algorithm for Motion Recovery: A
Geometric Approach", IJCV 36(1), 2000 (technical report version of March 1999).
"""

from __future__ import annotations

import numpy as np

from ._checks import as_float_array
from .lie import hat

__all__ = [
    "to_rays",
    "essential_design",
    "project_special_symmetric",
    "velocities_from_special_symmetric",
    "special_symmetric",
    "epipolar_residuals",
    "depths_from_flow",
    "rotational_flow_basis",
    "best_omega_for_directions",
    "eigh_symmetric_3x3",
]

PROJECTIONS = ("perspective", "spherical")


def to_rays(x, u, projection: str = "perspective") -> tuple[np.ndarray, np.ndarray]:
    """Check and lift image points and flows to rays ``q`` (N, 3) and flows ``u`` (N, 3).

    Parameters
    ----------
    x : array_like (N, 2) normalized image points, or (N, 3) unit bearings (spherical).
    u : array_like, same shape as ``x``: flow per unit time in the same units.
    projection : {"perspective", "spherical"}
    """
    if projection not in PROJECTIONS:
        raise ValueError(f"projection must be one of {PROJECTIONS}, got {projection!r}")
    x = as_float_array(x, "x")
    u = as_float_array(u, "u")
    if x.ndim != 2 or x.shape[1] not in (2, 3):
        raise ValueError(f"x must have shape (N, 2) or (N, 3), got {x.shape}")
    if u.shape != x.shape:
        raise ValueError(f"u must have the shape of x {x.shape}, got {u.shape}")
    if projection == "perspective":
        if x.shape[1] != 2:
            raise ValueError("perspective projection takes (N, 2) normalized points")
        n = x.shape[0]
        return np.column_stack([x, np.ones(n)]), np.column_stack([u, np.zeros(n)])
    if x.shape[1] != 3:
        raise ValueError("spherical projection takes (N, 3) unit bearings")
    norms = np.linalg.norm(x, axis=1, keepdims=True)
    if np.any(np.abs(norms - 1.0) > 1e-6):
        raise ValueError("spherical bearings must be unit vectors")
    q = x / norms
    # Keep only the tangential part of the flow (the radial part is not image motion).
    u = u - np.sum(u * q, axis=1, keepdims=True) * q
    return q, u


def essential_design(q: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Rows ``a`` of eq. (50), shape (N, 9), with ``a . e = 0`` (51) for the essential vector
    ``e = (v1, v2, v3, s1, s2, s3, s4, s5, s6)`` (49)."""
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    u1, u2, u3 = u[:, 0], u[:, 1], u[:, 2]
    return np.column_stack([u3 * y - u2 * z, u1 * z - u3 * x, u2 * x - u1 * y,
                            x * x, 2 * x * y, 2 * x * z, y * y, 2 * y * z, z * z])


def special_symmetric(omega, v) -> np.ndarray:
    """``s = (hat(omega) hat(v) + hat(v) hat(omega)) / 2`` (29), batched (..., 3, 3)."""
    W, V = hat(omega), hat(v)
    return 0.5 * (W @ V + V @ W)


def project_special_symmetric(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Theorem 5 with Remark 1: the nearest special symmetric matrix, batched.

    Parameters
    ----------
    s : ndarray (..., 3, 3) symmetric

    Returns
    -------
    sigma : ndarray (..., 3)
        ``sigma1 >= sigma2 >= sigma3`` with ``sigma2 = sigma1 + sigma3`` (eq. 54/63),
        from the eigenvalues clamped by Remark 1 (``lambda1 >= 0``, ``lambda3 <= 0``).
    V1 : ndarray (..., 3, 3)
        Eigenvectors (columns, descending eigenvalues), a proper rotation.
    eigenvalues : ndarray (..., 3)
        The unclamped eigenvalues, descending (a diagnostic).
    """
    if s.ndim > 2 and s.shape[0] >= CLOSED_FORM_BATCH:
        lam, V1 = eigh_symmetric_3x3(s)  # RANSAC batches: vectorised closed form
    else:
        lam, V1 = np.linalg.eigh(s)
        lam = lam[..., ::-1]
        V1 = V1[..., ::-1]
    V1 = V1 * np.where(np.linalg.det(V1) < 0, -1.0, 1.0)[..., None, None]
    l1 = np.maximum(lam[..., 0], 0.0)
    l2 = lam[..., 1]
    l3 = np.minimum(lam[..., 2], 0.0)
    sigma = np.stack([(2 * l1 + l2 - l3) / 3, (l1 + 2 * l2 + l3) / 3, (2 * l3 + l2 - l1) / 3], axis=-1)
    return sigma, V1, lam


CLOSED_FORM_BATCH = 64  # batches at least this large use the closed-form 3x3 eigensolver


def eigh_symmetric_3x3(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (descending) and orthonormal eigenvectors (columns) of symmetric 3x3
    matrices ``A`` (..., 3, 3), vectorised in closed form (trigonometric solution of the
    characteristic cubic; eigenvectors from cross products of the rows of ``A - lambda I``).

    Agrees with ``numpy.linalg.eigh`` to ~1e-14 for distinct eigenvalues; for (nearly)
    repeated ones the eigenvectors are any orthonormal basis of their space.
    """
    a00, a11, a22 = A[..., 0, 0], A[..., 1, 1], A[..., 2, 2]
    a01, a02, a12 = A[..., 0, 1], A[..., 0, 2], A[..., 1, 2]
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = np.sqrt((b00 ** 2 + b11 ** 2 + b22 ** 2 + 2.0 * (a01 ** 2 + a02 ** 2 + a12 ** 2)) / 6.0)
    safe = np.where(p > 0, p, 1.0)
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    phi = np.arccos(np.clip(det / (2.0 * safe ** 3), -1.0, 1.0)) / 3.0
    l1 = q + 2.0 * p * np.cos(phi)
    l3 = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    lam = np.stack([l1, 3.0 * q - l1 - l3, l3], axis=-1)

    def vector(eigenvalue):
        M = A - eigenvalue[..., None, None] * np.eye(3)
        c = np.stack([np.cross(M[..., 0, :], M[..., 1, :]), np.cross(M[..., 0, :], M[..., 2, :]),
                      np.cross(M[..., 1, :], M[..., 2, :])], axis=-2)
        n = np.einsum("...ki,...ki->...k", c, c)
        k = np.argmax(n, axis=-1)
        v = np.take_along_axis(c, k[..., None, None], axis=-2)[..., 0, :]
        return v / np.sqrt(np.maximum(np.take_along_axis(n, k[..., None], axis=-1), 1e-300))

    v1 = vector(l1)
    v3 = vector(l3)
    v3 = v3 - np.einsum("...i,...i->...", v3, v1)[..., None] * v1
    v3 = v3 / np.maximum(np.linalg.norm(v3, axis=-1, keepdims=True), 1e-300)
    return lam, np.stack([v1, np.cross(v3, v1), v3], axis=-1)


def _rot_y(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    out = np.zeros(np.shape(theta) + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 2] = s
    out[..., 1, 1] = 1.0
    out[..., 2, 0] = -s
    out[..., 2, 2] = c
    return out


def velocities_from_special_symmetric(sigma: np.ndarray, V1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The four velocities of eq. (64)-(65) for a special symmetric ``V1 diag(sigma) V1^T``.

    Returns
    -------
    omegas : ndarray (..., 4, 3)
    vs : ndarray (..., 4, 3), unit vectors

    Notes
    -----
    ``lambda = sigma1 - sigma3``, ``theta = arccos(-sigma2 / lambda)``,
    ``V = V1 R_Y^T(theta/2 - pi/2)``, ``U = -V R_Y(theta)``. Since
    ``U R_Z(+-pi/2) diag(l, l, 0) U^T = +- l det(U) hat(U e3)``, eq. (65) reads
    ``(omega, v) = +-(l det(U) U e3, V e3)`` and ``+-(l V e3, det(U) U e3)`` (one sign for
    both members of a pair), which is what is computed.
    """
    lam = sigma[..., 0] - sigma[..., 2]
    ratio = np.where(lam > 0, -sigma[..., 1] / np.where(lam > 0, lam, 1.0), 0.0)
    theta = np.arccos(np.clip(ratio, -1.0, 1.0))
    V = V1 @ np.swapaxes(_rot_y(theta / 2 - np.pi / 2), -1, -2)
    U = -V @ _rot_y(theta)
    u3 = U[..., :, 2] * np.linalg.det(U)[..., None]
    v3 = V[..., :, 2]
    lam = lam[..., None]
    omegas = np.stack([lam * u3, -lam * u3, lam * v3, -lam * v3], axis=-2)
    vs = np.stack([v3, -v3, u3, -u3], axis=-2)
    return omegas, vs


def rotational_flow_basis(q: np.ndarray, perspective: bool = True) -> np.ndarray:
    """Matrices ``Brot`` (N, 3, 3) with rotational flow ``u_rot = Brot @ omega`` (scene omega).

    ``u = w x q - (w x q)_3 q`` for perspective rays (``q3 = 1``), ``u = w x q`` for
    spherical ones; both are ``P(q) (-hat(q)) w``.
    """
    Hq = -hat(q)  # w x q = -q x w
    if not perspective:
        return Hq
    return Hq - q[:, :, None] * Hq[:, 2:3, :]


def _epipolar_parts(q, u, omega, v, perspective, qxu=None, q2=None):
    """Numerator and denominator of (75), batched over leading dims of omega/v (..., 3).

    ``u . (v x q) = v . (q x u)`` and ``q^T hat(w) hat(v) q = (w . q)(q . v) - |q|^2 (w . v)``,
    so both are dot products (no per-point cross products of the unknowns).
    """
    qxu = np.cross(q, u) if qxu is None else qxu
    qv = v @ q.T  # (..., N)
    qw = omega @ q.T
    q2 = np.sum(q * q, axis=1) if q2 is None else q2
    num = v @ qxu.T + qw * qv - q2 * np.sum(omega * v, axis=-1)[..., None]
    if perspective:
        x, y = q[:, 0], q[:, 1]
        v1, v2, v3 = v[..., 0:1], v[..., 1:2], v[..., 2:3]
        den = np.hypot(v2 - v3 * y, v3 * x - v1)
    else:
        den = np.sqrt(np.maximum(np.sum(v * v, axis=-1)[..., None] * q2 - qv * qv, 0.0))
    return num, den


def epipolar_residuals(q: np.ndarray, u: np.ndarray, omega: np.ndarray, v: np.ndarray,
                       perspective: bool = True, qxu=None, q2=None) -> np.ndarray:
    """Normalized epipolar residuals, eq. (75) before squaring: (..., N).

    ``r_i = (u_i . (v x q_i) + q_i^T hat(omega) hat(v) q_i) / |P (v x q_i)|`` with ``P``
    dropping the third component (perspective) or the identity (spherical). Under
    isotropic Gaussian flow noise this is exactly the signed distance, in flow units,
    from the measured flow to the line of flows that (omega, v) allow at ``q_i`` for
    some depth: summing its squares is the maximum-likelihood cost with the depths
    eliminated. ``omega`` and ``v`` may carry leading batch dimensions (..., 3).
    ``qxu = q x u`` and ``q2 = |q|^2`` may be passed precomputed.
    """
    omega = np.asarray(omega, dtype=float)
    v = np.asarray(v, dtype=float)
    num, den = _epipolar_parts(q, u, omega, v, perspective, qxu, q2)
    return num / np.maximum(den, 1e-300)


def depths_from_flow(q: np.ndarray, u: np.ndarray, omega: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Depth ``lambda_i`` (q3 for perspective, range for spherical) up to the scale of ``v``:
    ``lambda (u - w x q) x q = v x q`` solved in least squares per point (Remark 2)."""
    lhs = np.cross(u - np.cross(omega, q), q)
    rhs = np.cross(v, q)
    den = np.sum(lhs * lhs, axis=-1)
    return np.sum(lhs * rhs, axis=-1) / np.maximum(den, 1e-300)


def best_omega_for_directions(q: np.ndarray, u: np.ndarray, vs: np.ndarray, w: np.ndarray,
                              perspective: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """For each direction ``v`` (K, 3): the ``omega`` minimising the weighted cost (75), and the residuals.

    The normalized epipolar residual is linear in ``omega`` for fixed ``v`` (variable
    projection): ``r = (b + M omega) / d`` with ``b = v . (q x u)``,
    ``M = (q . v) q - |q|^2 v`` (Ma's convention, like everything in this module).

    Parameters
    ----------
    q, u : ndarray (N, 3)
    vs : ndarray (K, 3) unit directions
    w : ndarray (N,) weights

    Returns
    -------
    omega : ndarray (K, 3)
    r : ndarray (K, N) residuals at that omega
    """
    num0, d = _epipolar_parts(q, u, np.zeros_like(vs), vs, perspective)  # (K, N)
    d = np.maximum(d, 1e-300)
    b = num0 / d
    qv = vs @ q.T  # (K, N)
    q2 = np.sum(q * q, axis=1)
    M = (qv[..., None] * q[None] - q2[None, :, None] * vs[:, None, :]) / d[..., None]  # (K, N, 3)
    Mw = M * w[None, :, None]
    H = np.matmul(np.swapaxes(Mw, 1, 2), M) + 1e-18 * np.eye(3)
    g = np.matmul(np.swapaxes(Mw, 1, 2), b[..., None])
    omega = -np.linalg.solve(H, g)[..., 0]
    r = b + np.matmul(M, omega[..., None])[..., 0]
    return omega, r
