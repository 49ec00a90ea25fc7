"""Camera angular velocity and translation direction from optical flow.

Public estimators return :class:`Egomotion` with **camera** motion in camera axes
(docs/conventions.md): ``omega`` is what a rigidly mounted gyroscope reads, ``v`` the
unit direction of the camera's own translation. Ma, Kosecka and Sastry's (omega, v) are
the scene's motion relative to the camera, the negatives of ours; the maths below
(:mod:`flowmotion.core.epipolar`) uses theirs and converts once, in ``_camera_result``.

Inputs everywhere: ``x`` (N, 2) normalized image points (or (N, 3) unit bearings with
``projection="spherical"``) and ``u`` flow at those points in the same units per unit
time. With ``dt`` given, ``x + u * dt`` is taken as the position in the next frame (a
finite displacement) and the estimators correct for the rotation's second-order terms.

References
----------
Y. Ma, J. Kosecka, S. Sastry, "Linear Differential Algorithm for Motion Recovery: A
Geometric Approach", IJCV 36(1), 2000.
K. Kanatani, "Transformation of Optical Flow by Camera Rotation", IEEE PAMI 10(2), 1988
(the planar model).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np

from ._checks import as_float_array
from .epipolar import (
    _epipolar_parts,
    depths_from_flow,
    epipolar_residuals,
    essential_design,
    project_special_symmetric,
    rotational_flow_basis,
    to_rays,
    velocities_from_special_symmetric,
)
from .lie import exp_so3, hat, log_so3
from .planar_fit import _design as _planar_design
from .planar_fit import fit_planar_flow
from .planar_motion import planar_motion_from_flow
from .robust import MAD_GAUSS, m_estimator_weights

__all__ = [
    "Egomotion",
    "STATUSES",
    "OMEGA_STATUSES",
    "DEFAULT_FOCAL_PX",
    "egomotion_linear",
    "egomotion_vehicle",
    "estimate_egomotion",
]

STATUSES = ("ok", "ambiguous", "pure_rotation", "planar", "degenerate", "failed")
OMEGA_STATUSES = ("ok", "ambiguous", "pure_rotation", "planar")  # statuses that come with an omega
DEFAULT_FOCAL_PX = 500.0  # the pixel scale assumed for pixel thresholds when none is given
MIN_GENERAL_SAMPLES = 8
FINAL_ITERATIONS = 3  # LM iterations on all flows after the subsample refinement


@dataclass(frozen=True)
class Egomotion:
    """Camera motion estimated from one flow field.

    Attributes
    ----------
    omega : ndarray (3,)
        Camera angular velocity in camera axes (OpenCV: x right, y down, z forward),
        rad per unit time of the flow. NaN when ``status`` is ``degenerate``/``failed``.
    v : ndarray (3,)
        Unit direction of the camera's own translation in camera axes; NaN where not
        observable (``pure_rotation``, ``degenerate``, ``failed``).
    status : str
        One of ``ok``, ``ambiguous``, ``pure_rotation``, ``planar``, ``degenerate``, ``failed``.
    inliers : ndarray (N,) of bool or None
    covariance : ndarray (6, 6) or None
        Covariance of ``(omega, v)``; the ``v`` block has rank 2 (tangent to the sphere)
        and is NaN where ``v`` is.
    alternatives : tuple of Egomotion
        Other solutions that explain the flow as well (e.g. the second planar solution).
    diagnostics : dict
        Method-specific numbers: singular values, eigenvalues, residuals, model scores.
    method : str
    """

    omega: np.ndarray
    v: np.ndarray
    status: str
    inliers: Optional[np.ndarray] = None
    covariance: Optional[np.ndarray] = None
    alternatives: tuple = ()
    diagnostics: dict = field(default_factory=dict)
    method: str = ""

    @property
    def ok(self) -> bool:
        """Whether ``omega`` is available (status ``ok``, ``ambiguous``, ``pure_rotation`` or ``planar``)."""
        return self.status in OMEGA_STATUSES

    @property
    def residual_rms(self) -> float:
        """RMS residual over the inliers, in the units of the flow (per unit time)."""
        return float(self.diagnostics.get("residual_rms", np.nan))


def _nan3() -> np.ndarray:
    return np.full(3, np.nan)


def _failure(status: str, n: int, method: str, message: str) -> Egomotion:
    return Egomotion(_nan3(), _nan3(), status, np.zeros(n, bool), None, (), {"message": message}, method)


def _camera_result(omega_scene, v_scene, status, inliers, covariance, diagnostics, method,
                   alternatives=()) -> Egomotion:
    """Convert Ma's scene motion (omega, v) to camera motion: the one sign change."""
    v = np.asarray(v_scene, dtype=float)
    norm = np.linalg.norm(v)
    v = -v / norm if np.isfinite(norm) and norm > 0 else _nan3()
    return Egomotion(-np.asarray(omega_scene, dtype=float), v, status, inliers, covariance,
                     tuple(alternatives), diagnostics, method)


# --------------------------------------------------------------------------- linear
def _linear_solve(A: np.ndarray):
    """Batched steps 1-3 of the four-step algorithm on designs A (..., m, 9).

    Returns scene (omega, v0) with |v0| = 1, the singular values, s's eigenvalues, |v0|
    before rescaling and v* (the translation from the special symmetric part, eq. 66).
    """
    if A.shape[-2] < 9:
        # Minimal sets (RANSAC): the null vector is the last column of the complete Q of A^T
        # (3x cheaper than a full SVD; a thin SVD would not contain it at all).
        Q, _ = np.linalg.qr(np.swapaxes(A, -1, -2), mode="complete")
        e = Q[..., :, -1]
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


def _orient_by_depth(q, u, omega, v, weights=None):
    """Remark 2: choose the sign of v that puts the (weighted) majority of points in front."""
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
    >>> est.status, bool(np.allclose(est.omega, omega_cam)), bool(np.allclose(est.v, v_cam / np.linalg.norm(v_cam)))
    ('ok', True, True)
    """
    q, uu = to_rays(x, u, projection)
    n = len(q)
    method = "linear"
    if n < MIN_GENERAL_SAMPLES:
        return _failure("degenerate", n, method, f"{n} flows; the linear algorithm needs at least 8")
    w = np.ones(n) if weights is None else as_float_array(weights, "weights").ravel()
    A = essential_design(q, uu) * np.sqrt(w)[:, None]
    omega, v0, sv, lam, vnorm, v_star = _linear_solve(A)
    if n < 9:
        sv = np.linalg.svd(A, compute_uv=False)
    diagnostics = {"singular_values": sv, "eigenvalues": lam}
    if sv[-2] <= 1e-10 * sv[0] or vnorm <= 1e-12:
        diagnostics["message"] = ("the linear system has a null space of dimension > 1 (pure rotation or "
                                  "planar scene) or no translation part")
        return Egomotion(_nan3(), _nan3(), "degenerate", np.ones(n, bool), None, (), diagnostics, method)
    v0, _ = _orient_by_depth(q, uu, omega, v0, w)
    # v* of eq. (66), oriented like v0, as a camera direction (Fig. 8 of the paper).
    diagnostics["v_star"] = -v_star * (np.sign(v_star @ v0) or 1.0)
    r = epipolar_residuals(q, uu, omega, v0, projection == "perspective")
    diagnostics["residual_rms"] = float(np.sqrt(np.mean(r * r)))
    return _camera_result(omega, v0, "ok", np.ones(n, bool), None, diagnostics, method)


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
        return _failure("degenerate", n, method, f"{n} flows; the vehicle model needs at least 3")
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
        diagnostics["message"] = "no translation part along the axis, or too few independent flows"
        return Egomotion(_nan3(), _nan3(), "degenerate", np.ones(n, bool), None, (), diagnostics, method)
    e = e / e[0]
    omega_a = np.array([-e[3], 2 * e[1], 2 * e[2]])
    omega = Ra.T @ omega_a
    v, _ = _orient_by_depth(q, uu, omega, Ra.T @ e1, w)
    r = epipolar_residuals(q, uu, omega, v, projection == "perspective")
    diagnostics["residual_rms"] = float(np.sqrt(np.mean(r * r)))
    return _camera_result(omega, v, "ok", np.ones(n, bool), None, diagnostics, method)


# --------------------------------------------------------------------------- refinement
def _tangent_basis(v: np.ndarray) -> np.ndarray:
    """Orthonormal 3x2 basis of the plane perpendicular to the unit vector v."""
    k = int(np.argmin(np.abs(v)))
    # b1 = v x e_k, b2 = v x b1 (written out: np.cross is slow on single vectors)
    e = np.zeros(3)
    e[k] = 1.0
    b1 = np.array([v[1] * e[2] - v[2] * e[1], v[2] * e[0] - v[0] * e[2], v[0] * e[1] - v[1] * e[0]])
    b1 /= np.sqrt(b1 @ b1)
    b2 = np.array([v[1] * b1[2] - v[2] * b1[1], v[2] * b1[0] - v[0] * b1[2], v[0] * b1[1] - v[1] * b1[0]])
    return np.column_stack([b1, b2])


def _residuals_and_jacobian(q, u, omega, v, perspective, qxu=None, q2=None):
    """Normalized epipolar residuals r (N,) and d r / d(omega, v) (N, 3), (N, 3).

    With ``num = v.(q x u) + (w.q)(q.v) - |q|^2 (w.v)`` and ``d = |P (v x q)|``:
    ``d num/d w = (q.v) q - |q|^2 v``, ``d num/d v = q x u + (w.q) q - |q|^2 w``.
    """
    if qxu is None:
        qxu = np.cross(q, u)
    if q2 is None:
        q2 = np.sum(q * q, axis=1)
    qv = q @ v
    qw = q @ omega
    num = qxu @ v + qw * qv - q2 * (omega @ v)
    if perspective:
        x, y = q[:, 0], q[:, 1]
        a = v[1] - v[2] * y
        b = v[2] * x - v[0]
        d = np.maximum(np.hypot(a, b), 1e-300)
        grad_d = np.empty((len(q), 3))
        grad_d[:, 0] = -b / d
        grad_d[:, 1] = a / d
        grad_d[:, 2] = (b * x - a * y) / d
    else:
        d = np.sqrt(np.maximum((v @ v) * q2 - qv * qv, 1e-300))
        grad_d = (q2[:, None] * v[None, :] - qv[:, None] * q) / d[:, None]
    r = num / d
    grad_num_v = qxu + qw[:, None] * q - q2[:, None] * omega[None, :]
    J_v = (grad_num_v - r[:, None] * grad_d) / d[:, None]
    J_w = (qv[:, None] * q - q2[:, None] * v[None, :]) / d[:, None]
    return r, J_w, J_v


def _mixture_posterior(r, state):
    """E-step of a Gaussian-inlier / uniform-outlier mixture on residuals (MLESAC).

    ``state = [sigma, inlier_fraction, outlier_density]`` is updated in place (M-step for
    sigma and the fraction); returns each residual's posterior probability of being an inlier.
    """
    sigma, eps, density = state
    g = np.exp(-0.5 * (r / sigma) ** 2) / (np.sqrt(2 * np.pi) * sigma)
    post = eps * g / (eps * g + (1 - eps) * density)
    total = post.sum()
    if total > 0:
        state[1] = float(np.clip(total / len(r), 0.05, 0.999))
        state[0] = max(float(np.sqrt(np.sum(post * r * r) / total)), sigma * 0.5)
    return post


def _refine(q, u, omega, v, weights, perspective, iterations=30, robust_scale=None, tol=1e-10,
            loss="cauchy", outlier_span=None, qxu=None, q2=None):
    """Levenberg-Marquardt on the normalized epipolar cost (75) over omega and v on S^2.

    With ``robust_scale`` the weights are re-computed each iteration with the M-estimator
    ``loss`` (IRLS); otherwise they are fixed. Returns omega, v, r, J (N, 5), B.
    """
    mu = 1e-6
    w = weights
    qxu = np.cross(q, u) if qxu is None else qxu
    q2 = np.sum(q * q, axis=1) if q2 is None else q2
    r, J_w, J_v = _residuals_and_jacobian(q, u, omega, v, perspective, qxu, q2)
    mixture = None
    if loss == "mixture":
        # Outliers: uniform over +-outlier_span (the flow's own magnitude scale).
        mixture = [robust_scale, 0.9, 1.0 / (2.0 * max(outlier_span, 3 * robust_scale))]
    for _ in range(iterations):
        if mixture is not None:
            w = weights * _mixture_posterior(r, mixture)
        elif robust_scale is not None:
            w = weights * m_estimator_weights(r / robust_scale, loss)
        B = _tangent_basis(v)
        J = np.concatenate([J_w, J_v @ B], axis=1)
        JtW = J.T * w
        H = JtW @ J
        g = JtW @ r
        cost = float(np.sum(w * r * r))
        improved = False
        for _ in range(8):
            step = -np.linalg.solve(H + mu * np.diag(np.diag(H) + 1e-30), g)
            omega_new = omega + step[:3]
            v_new = v + B @ step[3:]
            v_new /= np.linalg.norm(v_new)
            r_new, Jw_new, Jv_new = _residuals_and_jacobian(q, u, omega_new, v_new, perspective, qxu, q2)
            if np.sum(w * r_new * r_new) <= cost:
                omega, v, r, J_w, J_v = omega_new, v_new, r_new, Jw_new, Jv_new
                mu = max(mu / 10, 1e-12)
                improved = True
                break
            mu *= 10
        if not improved or np.linalg.norm(step) < tol * (1 + np.linalg.norm(omega)):
            break
    B = _tangent_basis(v)
    J = np.column_stack([J_w, J_v @ B])
    return omega, v, r, J, B


def _covariance(J, B, w, sigma):
    """Covariance (6x6) of (omega, v) from the Jacobian in (omega, tangent of v)."""
    H = (J.T * w) @ J
    H = 0.5 * (H + H.T)
    lam, V = np.linalg.eigh(H)
    if not np.all(np.isfinite(lam)) or lam[0] <= 1e-12 * max(lam[-1], 1e-300) or not np.isfinite(sigma):
        return None  # not determined to first order (a degenerate direction)
    C5 = (V / lam) @ V.T * sigma ** 2
    M = np.zeros((6, 5))
    M[:3, :3] = np.eye(3)
    M[3:, 3:] = B
    return M @ C5 @ M.T


# --------------------------------------------------------------------------- models for selection
def _fit_rotation(q, u, w, perspective):
    """Rotation-only model (scene omega) by weighted least squares; residual norms (N,).

    Perspective rotational flow: ``u = -xy w1 + (1 + x^2) w2 - y w3``,
    ``v = -(1 + y^2) w1 + xy w2 + x w3``; spherical: ``u = w x q``.
    """
    if perspective:
        x, y = q[:, 0], q[:, 1]
        G = np.empty((len(q), 2, 3))
        G[:, 0, 0] = -x * y
        G[:, 0, 1] = 1 + x * x
        G[:, 0, 2] = -y
        G[:, 1, 0] = -(1 + y * y)
        G[:, 1, 1] = x * y
        G[:, 1, 2] = x
        b = u[:, :2]
    else:
        G = rotational_flow_basis(q, perspective)
        b = u
    Gw = G * w[:, None, None]
    H = np.einsum("nki,nkj->ij", Gw, G)
    omega = np.linalg.lstsq(H, np.einsum("nki,nk->i", Gw, b), rcond=None)[0]
    res = b - G @ omega
    return omega, np.linalg.norm(res, axis=1)


def _planar_residuals(q, u, w):
    """Eight-parameter planar flow (perspective) by weighted least squares; residual norms (N,).

    Normal equations in centred, scaled coordinates: enough for model selection; the
    planar estimate itself uses :func:`fit_planar_flow`.
    """
    wsum = w.sum()
    c = (w @ q[:, :2]) / wsum
    xy = q[:, :2] - c
    s = np.sqrt(np.sum(w * np.sum(xy * xy, axis=1)) / wsum) or 1.0
    xi, eta = xy[:, 0] / s, xy[:, 1] / s
    # The family is closed under this change of coordinates, so fit it there.
    n = len(q)
    G = _planar_design(xi, eta)
    b = (u[:, :2] / s).reshape(-1)
    ww = np.repeat(w, 2)
    H = (G.T * ww) @ G
    try:
        theta = np.linalg.solve(H + 1e-12 * np.trace(H) / 8 * np.eye(8), (G.T * ww) @ b)
    except np.linalg.LinAlgError:
        return None, None
    res = (G @ theta - b).reshape(n, 2) * s
    return theta, np.hypot(res[:, 0], res[:, 1])


def _select_model(rss: dict, n: int, confidence: float, rss_floor: float = 0.0):
    """Which model explains the flows: ``rotation``, ``planar`` or ``general``.

    Counting each flow's depth as a parameter, rotation only (3 parameters, residual
    dimension 2N) is nested in the planar model (8, a linear family) which is nested in
    the general one (5 + N; with the depths eliminated its residual sum of squares is
    that of the normalized epipolar distances (75), N - 5 degrees of freedom).

    - Translation is detected when (a) rotation only is rejected against the linear
      planar family, ``F = ((RSS_rot - RSS_pl) / 5) / (RSS_pl / (2N - 8))`` above the
      F(5, 2N - 8) quantile (an exact test of nested linear models), or (b) it is rejected
      against the general model, ``F = ((RSS_rot - RSS_g) / (N + 2 + d)) / (RSS_g / (N - 5 - d))``
      above the F(N + 2 + d, N - 5 - d) quantile. Without translation the direction ``v``
      is not identified, the general fit is not regular (Davies' problem) and absorbs
      more noise than its parameter count says: ``d = min(N / 4, 2.5 sqrt(N))`` extra
      parameters, calibrated by simulation (pure rotations of random clouds, 60 degree
      field of view, N = 30 to 1000: about 1 % false detections).
    - With translation, planar is kept unless rejected against the general model,
      ``F = ((RSS_pl - RSS_g) / (N - 3)) / (RSS_g / (N - 5))`` (regular: ``v`` is identified).

    All tests at ``confidence``. The general model's residual sum of squares in the
    denominators is floored at ``rss_floor`` (the flow's precision: below it a better fit
    is no evidence). Returns the model and the statistics.
    """
    from scipy.special import fdtri  # inverse F distribution (scipy.stats' ppf is ~1000x slower)

    tests: dict = {}
    dof_g = n - 5
    if dof_g < 3 or max(rss["general"], rss_floor) <= 0:
        return "general", tests
    # rss_floor = sigma_min^2 * N: per residual dimension; the general model has N - 5 of
    # them, the planar 2N - 8 (two flow components per sample).
    rss = dict(rss)
    rss["general"] = max(rss["general"], rss_floor * dof_g / max(n, 1))
    if "planar" in rss:
        rss["planar"] = max(rss["planar"], rss["general"], rss_floor * (2 * n - 8) / max(n, 1))
    rss["rotation"] = max(rss["rotation"], rss.get("planar", rss["general"]))

    def f_test(name, num, dof_num, den, dof_den):
        F = (num / dof_num) / (den / dof_den) if den > 0 else np.inf
        tests[name] = {"F": float(F), "critical": float(fdtri(dof_num, dof_den, confidence))}
        return F > tests[name]["critical"]

    planar = "planar" in rss
    translation = False
    if planar and 2 * n > 8:
        translation |= f_test("rotation_vs_planar", rss["rotation"] - rss["planar"], 5, rss["planar"], 2 * n - 8)
    extra = min(0.25 * n, 2.5 * np.sqrt(n))
    if dof_g - extra > 2:
        translation |= f_test("rotation_vs_general", rss["rotation"] - rss["general"], n + 2 + extra,
                              rss["general"], dof_g - extra)
    if not translation:
        return "rotation", tests
    if planar and n > 3 and not f_test("planar_vs_general", rss["planar"] - rss["general"], n - 3,
                                        rss["general"], dof_g):
        return "planar", tests
    return "general", tests


# --------------------------------------------------------------------------- global search over v
def _hemisphere(n: int) -> np.ndarray:
    """Fibonacci directions covering the half sphere z >= 0 (v and -v have the same cost)."""
    k = np.arange(n) + 0.5
    z = k / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * k
    rho = np.sqrt(1.0 - z * z)
    return np.column_stack([rho * np.cos(phi), rho * np.sin(phi), z])


_GRID = _hemisphere(100)


def _best_omega(q, u, vs, w, perspective):
    """For each direction v (K, 3): the omega minimising the weighted cost (75), and the residuals.

    The normalized epipolar residual is linear in omega for fixed v (variable projection).
    """
    # Residual = (b + M omega) / d with b = v.(q x u), M = (q.v) q - |q|^2 v (see _residuals_and_jacobian).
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


def _global_seeds(q, u, w, perspective, sigma, n_best=2, separation_deg=15.0):
    """Directions of the lowest robust (Cauchy) cost on a hemisphere grid, well separated."""
    omega, r = _best_omega(q, u, _GRID, w, perspective)
    c = 2.385 * sigma
    cost = np.sum(w[None] * np.log1p((r / c) ** 2), axis=1)
    order = np.argsort(cost)
    seeds = []
    cos_sep = np.cos(np.deg2rad(separation_deg))
    for k in order:
        if all(abs(_GRID[k] @ s[1]) < cos_sep for s in seeds):
            seeds.append((omega[k], _GRID[k]))
        if len(seeds) == n_best:
            break
    return seeds


def _robust_cost(r, w, sigma):
    c = 2.385 * sigma
    return float(np.sum(w * np.log1p((r / c) ** 2)))


# --------------------------------------------------------------------------- RANSAC
def _ransac(q, u, weights, threshold, perspective, rng, confidence, max_hypotheses, score_samples=128):
    """MSAC over 8-flow linear hypotheses, vectorised by batches; returns the best (omega, v)."""
    n = len(q)
    p = weights / weights.sum()
    cumulative = np.cumsum(p)
    score_idx = np.arange(n) if n <= score_samples else rng.choice(n, score_samples, replace=False, p=p)
    qs, us = q[score_idx], u[score_idx]
    qxu_s, q2_s = np.cross(qs, us), np.sum(qs * qs, axis=1)
    best = (np.inf, None, None)
    needed = max_hypotheses
    done = 0
    batch = 32
    thr2 = threshold ** 2
    while done < min(needed, max_hypotheses):
        # Weighted sampling with replacement (a repeated flow only weakens that hypothesis).
        idx = np.minimum(np.searchsorted(cumulative, rng.random((batch, MIN_GENERAL_SAMPLES)) * cumulative[-1]), n - 1)
        A = essential_design(q[idx].reshape(-1, 3), u[idx].reshape(-1, 3)).reshape(batch, MIN_GENERAL_SAMPLES, 9)
        omega, v0 = _linear_solve(A)[:2]
        r = epipolar_residuals(qs, us, omega, v0, perspective, qxu_s, q2_s)  # (batch, S)
        cost = np.sum(np.minimum(r * r, thr2), axis=1)
        k = int(np.argmin(cost))
        if cost[k] < best[0]:
            best = (cost[k], omega[k], v0[k])
            ratio = float(np.mean(r[k] ** 2 < thr2))
            ratio = min(max(ratio, 1e-3), 1 - 1e-9)
            p_good = ratio ** MIN_GENERAL_SAMPLES
            needed = (max_hypotheses if p_good < 1e-12
                      else int(min(np.ceil(np.log(1 - confidence) / np.log1p(-p_good)), max_hypotheses)))
        done += batch
    return best[1], best[2], done


# --------------------------------------------------------------------------- default estimator
def estimate_egomotion(x, u, *, projection: str = "perspective", weights=None, dt: Optional[float] = None,
                       focal_px: Optional[float] = None, threshold_px: float = 2.0, confidence: float = 0.999,
                       max_hypotheses: int = 2000, select_model: bool = True, model_confidence: float = 0.99,
                       flow_precision_px: float = 0.05, seed: Optional[int] = 0,
                       rotation_iterations: int = 3, ambiguity_px: float = 2.0) -> Egomotion:
    """Robust, refined, degeneracy-aware camera motion from flow: flowmotion's default.

    Parameters
    ----------
    x : array_like (N, 2) normalized points, or (N, 3) unit bearings (spherical).
    u : array_like, shape of ``x``: flow per unit time.
    projection : {"perspective", "spherical"}
    weights : array_like (N,), optional
        Prior confidence of each flow (RANSAC sampling and all fits).
    dt : float, optional
        Frame interval: ``x + u * dt`` is the point's position in the next frame. The
        rotation over the frame is then removed exactly (rotational homography) and the
        remaining small motion re-estimated, ``rotation_iterations`` times, so large
        rotations per frame are not biased by the first-order flow model. ``omega`` is
        ``rotvec(R) / dt`` for the inter-frame rotation ``R``.
    focal_px : float, optional
        Focal length in pixels that pixel thresholds refer to; default
        :data:`DEFAULT_FOCAL_PX` (500 px, a typical 640-px-wide camera).
    threshold_px : float
        RANSAC inlier threshold on the epipolar distance, pixels (per unit time of ``u``).
        The final inlier threshold adapts: 3 robust sigmas of the residuals, at least
        a quarter of this.
    confidence, max_hypotheses
        Adaptive RANSAC stopping: hypotheses until the chance of having missed an
        all-inlier sample is below ``1 - confidence``.
    select_model : bool
        Model selection by nested F-tests between the general, rotation-only and planar
        models (:func:`_select_model`).
    model_confidence : float
        Confidence at which a simpler model must be rejected before the general one is used.
    flow_precision_px : float
        Floor of the noise scale in the model tests, pixels per frame (per unit time of ``u``
        when ``dt`` is not given): real flow fields have errors that are smooth and
        correlated over the image, so a residual below this precision is not evidence for
        the more complex model.
    seed : int or None
        Random seed of the sampler (reproducible by default).
    ambiguity_px : float
        A general-motion estimate is ``ambiguous`` when another local minimum of the cost
        (in ``alternatives``, robust cost within 1.5x) has an angular velocity that differs
        by more than ``ambiguity_px / focal_px`` rad per frame (``dt``; per unit time
        without it) - a rotation about an axis in the image plane that moves the image
        centre by that many pixels: the flow does not decide between them.

    Returns
    -------
    Egomotion
        ``status``: ``ok`` (general motion), ``ambiguous`` (general motion, but another
        minimum with a different rotation fits about as well: the lowest cost is returned,
        the others are in ``alternatives``), ``pure_rotation`` (``v`` NaN), ``planar``
        (Kanatani's closed form; the second solution in ``alternatives``), ``degenerate``
        (too few flows) or ``failed``. ``diagnostics``: ``residual_rms`` (inliers,
        units of ``u``), ``sigma`` (robust noise scale of the epipolar distance),
        ``model_tests`` (F statistics and critical values), ``hypotheses``, ``singular_values`` and
        ``eigenvalues`` of the linear start, ``model``.

    Notes
    -----
    1. Robust start: MSAC over hypotheses of the eight-flow linear algorithm (vectorised
       batches, adaptive count), scored on the normalized epipolar distance (75).
    2. Refinement: Levenberg-Marquardt over ``omega`` and ``v`` on the sphere minimising
       (75) - under isotropic Gaussian flow noise the exact maximum-likelihood cost with
       the depths eliminated (the residual is the distance from the measured flow to the
       line of flows the motion allows at that point) - first with Cauchy IRLS weights,
       then on the inliers. Covariance ``sigma^2 (J^T W J)^-1``.
    3. Model selection by nested F-tests. Counting each flow's depth as a parameter,
       rotation only (3 parameters) is nested in the planar model (8: rotation,
       translation, plane) which is nested in the general one (5 + N); the general
       model's residual sum of squares with the depths eliminated is that of (75) with
       N - 5 degrees of freedom. A simpler model is kept unless its extra residual is
       significant at ``model_confidence``: rotation only gives ``pure_rotation``
       (Theorem 6: ``v`` unobservable) with ``omega`` from the rotation fit; planar gives
       ``planar`` with the two solutions of Kanatani's Appendix H converted to camera
       motion, the one that keeps every sample in front of the camera first.
    4. Sign of ``v`` by positive depth (Remark 2).
    """
    q, uu = to_rays(x, u, projection)
    n = len(q)
    perspective = projection == "perspective"
    method = "estimate_egomotion"
    w = np.ones(n) if weights is None else as_float_array(weights, "weights").ravel()
    if w.shape[0] != n or np.any(w < 0) or not np.all(np.isfinite(w)):
        raise ValueError("weights must be finite, non-negative, one per flow")
    finite = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(uu), axis=1)
    w = np.where(finite, w, 0.0)
    q = np.where(finite[:, None], q, 0.0)
    uu = np.where(finite[:, None], uu, 0.0)
    if np.count_nonzero(w) < MIN_GENERAL_SAMPLES:
        return _failure("degenerate", n, method, f"{np.count_nonzero(w)} usable flows; at least 8 are needed")
    focal = DEFAULT_FOCAL_PX if focal_px is None else float(focal_px)
    if not focal > 0:
        raise ValueError("focal_px must be positive")
    if dt is not None and not (np.isfinite(dt) and dt > 0):
        raise ValueError("dt must be positive")
    rng = np.random.default_rng(seed)

    if dt is None:
        est = _estimate_velocity(q, uu, w, perspective, focal, threshold_px, confidence, max_hypotheses,
                                 select_model, model_confidence, rng, precision=flow_precision_px / focal)
        return _mark_ambiguous(replace(est, method=method), ambiguity_px / focal)

    # Finite displacements: remove the estimated inter-frame rotation exactly and
    # re-estimate the small remainder; the rotation is accumulated on SO(3).
    q2 = q + uu * dt
    if perspective:
        q2[:, 2] = 1.0
    else:
        q2 /= np.linalg.norm(q2, axis=1, keepdims=True)
    R = np.eye(3)  # scene rotation over the frame, q2 ~ R q1 + t
    est = None
    for it in range(max(1, rotation_iterations + 1)):
        q2r = q2 @ R  # R^T q2, row-wise
        if perspective:
            q2r = q2r / q2r[:, 2:3]
        else:
            q2r = q2r / np.linalg.norm(q2r, axis=1, keepdims=True)
        flow = (q2r - q) / dt
        est = _estimate_velocity(q, flow, w, perspective, focal, threshold_px, confidence, max_hypotheses,
                                 select_model, model_confidence, rng, precision=flow_precision_px / focal / dt,
                                 fixed_inliers=None if it == 0 else est.inliers)
        if not est.ok:
            break
        step = -est.omega * dt  # scene rotation vector of the remainder
        R = R @ exp_so3(step)
        # Converged once the update is below half its own uncertainty (or 1e-7 rad).
        cov = est.covariance
        spread = float(np.sqrt(np.nansum(np.diag(cov)[:3]))) * dt if cov is not None else 0.0
        if np.linalg.norm(step) < max(1e-7, 0.5 * spread):
            break
    if not est.ok:
        return replace(est, method=method)
    omega_cam = -log_so3(R) / dt
    diagnostics = dict(est.diagnostics)
    diagnostics["rotation_iterations"] = it + 1
    alternatives = tuple(replace(a, omega=-log_so3(R @ exp_so3(-(a.omega - est.omega) * dt)) / dt)
                         for a in est.alternatives)
    est = replace(est, omega=omega_cam, alternatives=alternatives, diagnostics=diagnostics, method=method)
    return _mark_ambiguous(est, ambiguity_px / focal / dt)


def _mark_ambiguous(est: Egomotion, max_gap: float) -> Egomotion:
    """Status ``ambiguous`` for a general-motion estimate with an alternative minimum whose
    angular velocity differs by more than ``max_gap`` (rad per unit time)."""
    if est.status != "ok":
        return est
    gaps = [float(np.linalg.norm(a.omega - est.omega)) for a in est.alternatives
            if a.status == "ok" and np.all(np.isfinite(a.omega))]
    if max(gaps, default=0.0) <= max_gap:
        return est
    return replace(est, status="ambiguous", diagnostics={**est.diagnostics, "omega_gap": max(gaps)})


def _estimate_velocity(q, u, w, perspective, focal, threshold_px, confidence, max_hypotheses, select_model,
                       model_confidence, rng, precision=0.0, fixed_inliers=None) -> Egomotion:
    """One differential estimate (flow per unit time) with robust start, refinement and selection."""
    n = len(q)
    method = "estimate_egomotion"
    thr = threshold_px / focal
    pre = {"qxu": np.cross(q, u), "q2": np.sum(q * q, axis=1)}  # shared by every full-data evaluation
    if fixed_inliers is not None and fixed_inliers.sum() >= MIN_GENERAL_SAMPLES:
        start_w = w * fixed_inliers
        A = essential_design(q, u) * np.sqrt(start_w)[:, None]
        omega, v, sv, lam = _linear_solve(A)[:4]
        hypotheses = 0
    else:
        omega, v, hypotheses = _ransac(q, u, w, thr, perspective, rng, confidence, max_hypotheses)
        sv = lam = None  # filled in from the subsample below
    if omega is None or not np.all(np.isfinite(omega)) or not np.all(np.isfinite(v)):
        return _failure("failed", n, method, "no usable hypothesis")
    r = epipolar_residuals(q, u, omega, v, perspective, **pre)
    used = w > 0
    sigma = max(MAD_GAUSS * float(np.median(np.abs(r[used]))), thr / 12, 1e-12)
    # Outliers are modelled as uniform over +-span, the flows' own magnitude scale.
    mags = np.linalg.norm(u[used], axis=1)
    span = float(np.partition(mags, int(0.95 * (len(mags) - 1)))[int(0.95 * (len(mags) - 1))])
    if fixed_inliers is None:
        # The cost has separate basins (the rotation/translation ambiguity of small fields
        # of view): compare the RANSAC start with the best directions of a global search,
        # each refined on a subsample, before refining the winner on all flows.
        cand = used & (np.abs(r) <= max(3 * sigma, thr))
        idx = np.flatnonzero(cand if cand.sum() >= MIN_GENERAL_SAMPLES else used)
        if len(idx) > 150:
            idx = rng.choice(idx, 150, replace=False)
        qs, us, ws = q[idx], u[idx], w[idx]
        # Diagnostics of the linear system (singular values; eigenvalues of s) on that subsample.
        sv, lam = _linear_solve(essential_design(qs[:100], us[:100]) * np.sqrt(ws[:100])[:, None])[2:4]
        omega, v, r_s, _, _ = _refine(qs, us, omega, v, ws, perspective, iterations=8, robust_scale=sigma,
                                      loss="mixture", outlier_span=span)
        # A start in the wrong basin puts many points behind the camera (either sign of v);
        # only then is the global search needed.
        depth_s = depths_from_flow(qs, us, omega, v)
        behind = min(np.mean(depth_s < 0), np.mean(depth_s > 0))
        if behind > 0.05:
            best = (_robust_cost(r_s, ws, sigma), omega, v)
            g = slice(0, 100)
            for om_s, v_s in _global_seeds(qs[g], us[g], ws[g], perspective, sigma, n_best=1):
                om_s, v_s, r_g, _, _ = _refine(qs, us, om_s, v_s, ws, perspective, iterations=6, robust_scale=sigma)
                cost = _robust_cost(r_g, ws, sigma)
                if cost < best[0]:
                    best = (cost, om_s, v_s)
            omega, v = best[1], best[2]
    # Noise scale: MAD, then the RMS of the residuals within 3 sigma (the MAD alone is
    # inflated by outliers; a Gaussian tail beyond 3 sigma holds 0.3 %).
    r = epipolar_residuals(q, u, omega, v, perspective, **pre)
    sigma = max(MAD_GAUSS * float(np.median(np.abs(r[used]))), 1e-15)
    for _ in range(3):
        core = used & (np.abs(r) <= 3 * sigma)
        if core.sum() < MIN_GENERAL_SAMPLES:
            break
        sigma = max(float(np.sqrt(np.average(r[core] ** 2, weights=w[core]))), 1e-15)
    tau = max(3.0 * sigma, thr / 4)
    inliers = used & (np.abs(r) <= tau)
    if inliers.sum() < MIN_GENERAL_SAMPLES:
        return _failure("failed", n, method, "fewer than 8 flows agree with any motion")
    omega, v, r, J, B = _refine(q, u, omega, v, w, perspective, iterations=FINAL_ITERATIONS if n > 150 else 12,
                                robust_scale=sigma, loss="mixture", outlier_span=span, **pre)
    inliers = used & (np.abs(r) <= tau)
    wi = w * inliers
    v, depth = _orient_by_depth(q, u, omega, v, wi)
    dof = max(int(inliers.sum()) - 5, 1)
    sigma = float(np.sqrt(np.sum(wi * r * r) / np.sum(wi) * inliers.sum() / dof)) if inliers.any() else np.nan
    diagnostics = {"singular_values": sv, "eigenvalues": lam, "hypotheses": hypotheses,
                   "sigma": sigma, "sigma_px": sigma * focal, "n_inliers": int(inliers.sum()),
                   "residual_rms": float(np.sqrt(np.mean(r[inliers] ** 2))), "model": "general"}
    covariance = _covariance(J, B, wi, sigma)

    basins: list = []  # other local minima of the general cost that fit about as well
    if select_model:
        n_in = int(inliers.sum())
        omega_rot, res_rot = _fit_rotation(q, u, wi, perspective)
        rss = {"general": float(np.sum(wi * r * r)), "rotation": float(np.sum(wi * res_rot ** 2))}
        if perspective:
            planar_theta, res_pl = _planar_residuals(q, u, wi)
            if planar_theta is not None:
                rss["planar"] = float(np.sum(wi * res_pl ** 2))
        model, tests = _select_model(rss, n_in, model_confidence, precision ** 2 * float(np.sum(wi)))
        diagnostics["model_tests"] = tests
        diagnostics["model"] = model
        if model == "rotation":
            cov = np.full((6, 6), np.nan)
            G = rotational_flow_basis(q, perspective)[inliers].reshape(-1, 3)
            per_axis = np.sum(res_rot[inliers] ** 2) / max(2 * n_in - 3, 1)
            try:
                cov[:3, :3] = np.linalg.inv(G.T @ G) * per_axis
            except np.linalg.LinAlgError:
                pass
            diagnostics["residual_rms"] = float(np.sqrt(np.mean(res_rot[inliers] ** 2)))
            return _camera_result(omega_rot, _nan3(), "pure_rotation", inliers, cov, diagnostics, method)
        if model == "planar":
            planar = _planar_solutions(q, u, wi, inliers, diagnostics, method)
            if planar is not None:
                # The general model's solution stays available (last alternative): where the
                # planar model is accepted for a scene that is not quite planar, it may be the
                # right one, and a caller with a history can tell.
                general = _camera_result(omega, v, "ok", inliers, covariance,
                                         {**diagnostics, "model": "general"}, method)
                return replace(planar, alternatives=(*planar.alternatives, general))
        # A nearly planar scene leaves the general model's cost with the planar twin's basin
        # beside the true one (the two interpretations of Kanatani's closed form). When the
        # planar model is only just rejected and the solution puts more than 5 % of the
        # inliers behind the camera (the mark of the wrong basin), refine from both planar
        # solutions as well; the lowest robust cost leads, close minima are alternatives.
        pg = tests.get("planar_vs_general")
        behind = float(np.mean(depth[inliers] < 0)) if inliers.any() else 0.0
        seeds = []  # (omega, v) starts of other basins, scene motion
        if perspective and pg is not None and pg["F"] < 10 * pg["critical"] and behind > 0.05:
            planar = _planar_solutions(q, u, wi, inliers, diagnostics, method)
            if planar is not None:
                seeds += [(-c.omega, -c.v) for c in (planar, *planar.alternatives)]
        base_cost = _robust_cost(r, w * used, sigma) if seeds else np.nan
        spread = 3 * max(float(np.sqrt(np.trace(covariance[:3, :3]))) if covariance is not None else 0.0, 1e-9)
        for om_0, v_0 in seeds:
            if not (np.all(np.isfinite(om_0)) and np.all(np.isfinite(v_0))):
                continue
            om_c, v_c, r_c, J_c, B_c = _refine(q, u, om_0, v_0, w, perspective, iterations=6,
                                               robust_scale=sigma, loss="mixture", outlier_span=span, **pre)
            cost_c = _robust_cost(r_c, w * used, sigma)
            distinct = np.linalg.norm(om_c - omega) > spread and all(
                np.linalg.norm(om_c - b[1]) > spread for b in basins)
            if distinct and cost_c <= 1.5 * base_cost:
                inl_c = used & (np.abs(r_c) <= tau)
                v_c, _ = _orient_by_depth(q, u, om_c, v_c, w * inl_c)
                wi_c = w * inl_c
                dof_c = max(int(inl_c.sum()) - 5, 1)
                sigma_c = float(np.sqrt(np.sum(wi_c * r_c * r_c) / max(np.sum(wi_c), 1e-300)
                                        * inl_c.sum() / dof_c))
                basins.append((cost_c, om_c, v_c, inl_c, _covariance(J_c, B_c, wi_c, sigma_c), sigma_c))
        if seeds:
            diagnostics["basin_costs"] = [base_cost] + [b[0] for b in basins]
    # General motion: an outlier can hide along its epipolar line, but then it implies a
    # random depth, half the time a negative one. Drop those and re-fit.
    front = inliers & (depth > 0)
    if MIN_GENERAL_SAMPLES <= front.sum() and inliers.sum() - front.sum() <= 0.01 * inliers.sum():
        inliers = front  # a few noisy far points: drop them, the fit stands
        diagnostics["n_inliers"] = int(inliers.sum())
    elif MIN_GENERAL_SAMPLES <= front.sum() < inliers.sum():
        omega, v, r, J, B = _refine(q, u, omega, v, w * (used & (depth > 0)), perspective, iterations=FINAL_ITERATIONS if n > 150 else 10,
                                    robust_scale=sigma, loss="mixture", outlier_span=span, **pre)
        inliers = front & (np.abs(r) <= tau)
        wi = w * inliers
        v, _ = _orient_by_depth(q, u, omega, v, wi)
        dof = max(int(inliers.sum()) - 5, 1)
        sigma = float(np.sqrt(np.sum(wi * r * r) / np.sum(wi) * inliers.sum() / dof))
        covariance = _covariance(J, B, wi, sigma)
        diagnostics.update(sigma=sigma, sigma_px=sigma * focal, n_inliers=int(inliers.sum()),
                           residual_rms=float(np.sqrt(np.mean(r[inliers] ** 2))))
    alternatives = [_camera_result(om_c, v_c, "ok", inl_c, cov_c,
                                   {"robust_cost": cost_c, "basin": "planar-seeded", "sigma": sigma_c,
                                    "sigma_px": sigma_c * focal, "n_inliers": int(inl_c.sum())},
                                   method) for cost_c, om_c, v_c, inl_c, cov_c, sigma_c in sorted(basins, key=lambda b: b[0])]
    diagnostics["robust_cost"] = diagnostics.get("basin_costs", [np.nan])[0]
    primary = _camera_result(omega, v, "ok", inliers, covariance, diagnostics, method, alternatives)
    if alternatives and alternatives[0].diagnostics["robust_cost"] < diagnostics["robust_cost"]:
        # The lowest cost leads; the others stay as alternatives for the caller (the pipeline
        # chooses by continuity among those that fit about as well).
        best = alternatives[0]
        others = (replace(primary, alternatives=()), *alternatives[1:])
        return replace(best, inliers=best.inliers, diagnostics={**diagnostics, **best.diagnostics}, alternatives=others)
    return primary


def _planar_solutions(q, u, w, inliers, diagnostics, method) -> Optional[Egomotion]:
    """Camera motion from Kanatani's closed form on a robust planar fit (normalized units)."""
    fit = fit_planar_flow(q[:, 0], q[:, 1], u[:, 0], u[:, 1], weights=w, robust="cauchy")
    if not fit.ok:
        return None
    sols = planar_motion_from_flow(fit.params)
    if sols.status == "zero_tensor" or not len(sols):
        return None
    candidates = []
    for s in sols:
        rot = s.rotation  # plane's rotation relative to the camera, about (0, 0, r)
        omega_cam = -rot
        V_over_r = -s.translation + np.array([rot[1], -rot[0], 0.0])
        g = 1.0 - s.p * q[inliers, 0] - s.q * q[inliers, 1]  # Z = r / g must be > 0
        sign = np.sign(np.sum(np.sign(g))) or 1.0
        consistent = float(np.mean(np.sign(g) == sign))
        v_cam = sign * V_over_r
        norm = np.linalg.norm(v_cam)
        candidates.append((consistent, omega_cam, v_cam / norm if norm > 0 else _nan3(), s, norm))
    candidates.sort(key=lambda c: -c[0])
    results = []
    for consistent, omega_cam, v_cam, s, speed_over_depth in candidates:
        diag = dict(diagnostics)
        diag.update({"plane_gradient": (s.p, s.q), "plane_normal": s.normal, "in_front": consistent,
                     "speed_over_depth": speed_over_depth,
                     "planar_status": sols.status, "residual_rms": fit.residual_rms})
        results.append(Egomotion(omega_cam, v_cam, "planar", inliers, None, (), diag, method))
    return replace(results[0], alternatives=tuple(results[1:]))
