"""Least-squares and robust (IRLS) fits of Kanatani's eight-parameter planar flow.

The eight-parameter family is the image of linear vector fields ``dm/dt = M m`` on
rays ``m = (x/f, y/f, 1)``. It is closed under affine changes of image coordinates:
in centred and scaled coordinates ``m~ = H^-1 m`` the same flow has matrix
``M~ = H^-1 M H``. So we fit in coordinates centred on the samples and scaled to unit
spread (where the design matrix is well conditioned) and map the result back exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ._checks import as_float_array, check_focal
from .planar_flow import PlanarFlow, flow_matrix, planar_flow_field, planar_flow_from_matrix
from .robust import M_ESTIMATORS, m_estimator_weights, robust_scale_2d

__all__ = ["PlanarFit", "fit_planar_flow", "MIN_PLANAR_SAMPLES"]

MIN_PLANAR_SAMPLES = 4  # 2 equations per sample, 8 unknowns


@dataclass(frozen=True)
class PlanarFit:
    """Result of :func:`fit_planar_flow`.

    Attributes
    ----------
    params : PlanarFlow
        Fitted flow parameters (units of the fit's ``f``); NaN when ``status`` is
        ``"too_few"`` or ``"degenerate"``.
    status : str
        ``"ok"``; ``"too_few"`` (fewer than 4 samples with positive weight);
        ``"degenerate"`` (samples do not determine the eight parameters: collinear,
        coincident); ``"ill_conditioned"`` (determined, but the parameters are
        extrapolated from a region too small or too far from the principal point
        to be trusted: ``condition`` above ``max_condition``).
    residual_rms : float
        RMS norm of the 2-D flow residual over inliers, units of ``u``.
    scale : float
        Robust per-axis noise sigma of the residual (units of ``u``).
    weights : ndarray (N,)
        Final sample weights (prior weight times M-estimator weight).
    inliers : ndarray (N,) of bool
        Samples with residual norm <= 3 * scale (all weighted samples when not robust).
    covariance : ndarray (8, 8)
        Covariance of the parameters, ``scale^2 (G^T W G)^-1``.
    condition : float
        Condition number of the column-equilibrated design matrix in the fit's units.
    n_samples, n_inliers, iterations : int
    message : str
    """

    params: PlanarFlow
    status: str
    residual_rms: float
    scale: float
    weights: np.ndarray
    inliers: np.ndarray
    covariance: np.ndarray
    condition: float
    n_samples: int
    n_inliers: int
    iterations: int
    message: str = ""

    @property
    def ok(self) -> bool:
        """True when the parameters are determined (status ``ok`` or ``ill_conditioned``)."""
        return self.status in ("ok", "ill_conditioned")


def _design(xi: np.ndarray, eta: np.ndarray) -> np.ndarray:
    """Design matrix (2N, 8) of eq. (3.1) with f = 1: rows for u then v of each sample."""
    n = xi.shape[0]
    G = np.zeros((n, 2, 8))
    G[:, 0, 0] = 1.0
    G[:, 1, 1] = 1.0
    G[:, 0, 2] = xi
    G[:, 0, 3] = eta
    G[:, 1, 4] = xi
    G[:, 1, 5] = eta
    G[:, 0, 6] = xi * xi
    G[:, 0, 7] = xi * eta
    G[:, 1, 6] = xi * eta
    G[:, 1, 7] = eta * eta
    return G.reshape(2 * n, 8)


def _conditioning_map(cx: float, cy: float, s: float, f: float) -> np.ndarray:
    """The 8x8 matrix L with params(f) = L @ params~ for ``x = cx + s xi``, ``u = s u~``."""
    H = np.array([[s / f, 0.0, cx / f], [0.0, s / f, cy / f], [0.0, 0.0, 1.0]])
    Hinv = np.linalg.inv(H)
    basis_matrices = flow_matrix(np.eye(8), 1.0)
    return planar_flow_from_matrix(H @ basis_matrices @ Hinv, f).as_array().T


def _weighted_solve(G: np.ndarray, b: np.ndarray, w: np.ndarray):
    """Solve min sum w (G theta - b)^2 by SVD; return theta, singular values, V, s^-1."""
    sw = np.sqrt(np.repeat(w, 2))
    U, sv, Vt = np.linalg.svd(G * sw[:, None], full_matrices=False)
    inv = np.where(sv > sv[0] * 1e-12, 1.0 / np.where(sv > 0, sv, 1.0), 0.0)
    theta = Vt.T @ (inv * (U.T @ (b * sw)))
    return theta, sv, Vt, inv


def fit_planar_flow(x, y, u, v, weights=None, f: float = 1.0, robust: Optional[str] = None, *,
                    max_iter: int = 30, tol: float = 1e-10, max_condition: float = 1e8,
                    min_scale: float = 0.0) -> PlanarFit:
    """Fit the eight planar-flow parameters (Kanatani eq. 3.1) to flow samples.

    Parameters
    ----------
    x, y : array_like (N,)
        Sample positions relative to the principal point, units of ``f``.
    u, v : array_like (N,)
        Flow at the samples, units of ``x`` per second (or per frame: the parameters
        then come out per frame).
    weights : array_like (N,), optional
        Non-negative prior weights (e.g. flow confidence); default 1.
    f : float
        Focal length in the units of ``x`` (1 for normalized coordinates).
    robust : {None, "huber", "cauchy", "tukey"}
        None: weighted linear least squares. Otherwise iteratively reweighted least
        squares with that M-estimator; the residual scale is re-estimated each
        iteration from the median residual norm (:func:`robust_scale_2d`). Tukey's
        redescending estimator is started from the Huber solution.
    max_iter, tol
        IRLS iteration limit and relative parameter-change tolerance.
    max_condition : float
        Above this condition number the result is flagged ``ill_conditioned``.
    min_scale : float
        Floor for the robust scale (units of ``u``), e.g. the flow's quantization.

    Returns
    -------
    PlanarFit

    Notes
    -----
    With ``xi = (x - cx)/s``, ``eta = (y - cy)/s`` (weighted centroid, RMS spread) the
    flow ``u~ = u/s`` is again an eight-parameter flow with f = 1, whose matrix is
    ``M~ = H^-1 M H``, ``H = [[s/f, 0, cx/f], [0, s/f, cy/f], [0, 0, 1]]``. The fit is
    solved by SVD in those coordinates and mapped back exactly, so pixel and
    normalized fits agree to rounding (tests/test_planar_fit.py).

    Examples
    --------
    >>> import numpy as np
    >>> from flowmotion import PlanarFlow, planar_flow_field, fit_planar_flow
    >>> true = PlanarFlow(0.1, -0.2, 0.01, 0.02, -0.03, 0.04, 0.05, -0.06)
    >>> x, y = np.meshgrid(np.linspace(-0.5, 0.5, 9), np.linspace(-0.4, 0.4, 7))
    >>> u, v = planar_flow_field(true, x.ravel(), y.ravel())
    >>> fit = fit_planar_flow(x.ravel(), y.ravel(), u, v)
    >>> bool(np.allclose(fit.params.as_array(), true.as_array())), fit.status
    (True, 'ok')
    """
    f = check_focal(f)
    x, y, u, v = (as_float_array(a, n).ravel() for a, n in ((x, "x"), (y, "y"), (u, "u"), (v, "v")))
    n = x.shape[0]
    if not (y.shape[0] == n and u.shape[0] == n and v.shape[0] == n):
        raise ValueError(f"x, y, u, v must have the same length, got {x.size}, {y.size}, {u.size}, {v.size}")
    prior = np.ones(n) if weights is None else as_float_array(weights, "weights").ravel()
    if prior.shape[0] != n:
        raise ValueError(f"weights must have length {n}, got {prior.shape[0]}")
    if np.any(prior < 0) or not np.all(np.isfinite(prior)):
        raise ValueError("weights must be finite and non-negative")
    if robust is not None and robust not in M_ESTIMATORS:
        raise ValueError(f"robust must be None or one of {sorted(M_ESTIMATORS)}, got {robust!r}")
    finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(u) & np.isfinite(v)
    prior = np.where(finite, prior, 0.0)
    x, y, u, v = (np.where(finite, a, 0.0) for a in (x, y, u, v))

    def failed(status: str, message: str, condition: float = np.inf) -> PlanarFit:
        nan = np.full(8, np.nan)
        return PlanarFit(PlanarFlow.from_array(nan), status, np.nan, np.nan, prior.copy(),
                         np.zeros(n, bool), np.full((8, 8), np.nan), condition, n, 0, 0, message)

    used = prior > 0
    if used.sum() < MIN_PLANAR_SAMPLES:
        return failed("too_few", f"{int(used.sum())} weighted samples; the eight-parameter flow needs "
                                 f"at least {MIN_PLANAR_SAMPLES}")
    wsum = prior.sum()
    cx = float(prior @ x / wsum)
    cy = float(prior @ y / wsum)
    s = float(np.sqrt((prior @ ((x - cx) ** 2 + (y - cy) ** 2)) / (2 * wsum)))
    if not s > 1e-12 * f:
        return failed("degenerate", "all samples coincide")
    xi, eta = (x - cx) / s, (y - cy) / s
    G = _design(xi, eta)
    b = np.stack([u / s, v / s], axis=1).ravel()
    L = _conditioning_map(cx, cy, s, f)

    theta, sv, Vt, inv = _weighted_solve(G, b, prior)
    if sv[-1] <= sv[0] * 1e-9:
        return failed("degenerate", "samples do not determine the eight parameters "
                                    "(collinear or too few distinct points)", float(sv[0] / max(sv[-1], 1e-300)))

    weights_now = prior.copy()
    iterations = 0
    scale = np.nan
    if robust is not None:
        schedule = (["huber"] * 3 if robust == "tukey" else []) + [robust] * max_iter
        for kind in schedule:
            iterations += 1
            res = (G @ theta - b).reshape(n, 2)
            rnorm = np.hypot(res[:, 0], res[:, 1]) * s
            scale = max(robust_scale_2d(rnorm, prior), min_scale, 1e-12 * (np.abs(b).max() * s + 1e-300))
            weights_now = prior * m_estimator_weights(rnorm / scale, kind)
            if (weights_now > 0).sum() < MIN_PLANAR_SAMPLES:
                return failed("too_few", "robust weighting left fewer than 4 samples")
            new_theta, sv, Vt, inv = _weighted_solve(G, b, weights_now)
            change = np.linalg.norm(new_theta - theta) / max(np.linalg.norm(theta), 1e-300)
            theta = new_theta
            if kind == robust and change < tol:
                break
        if sv[-1] <= sv[0] * 1e-9:
            return failed("degenerate", "the inliers do not determine the eight parameters")

    params = L @ theta
    ru, rv = planar_flow_field(params, x, y, f)
    rnorm = np.hypot(u - ru, v - rv)
    if robust is not None:
        # The median is biased upwards by the outliers; refine the scale from the RMS of
        # the samples within 3 sigma (a Rayleigh tail beyond 3 sigma holds only 1.1 %).
        scale = max(robust_scale_2d(rnorm, prior), min_scale)
        for _ in range(3):
            inliers = (prior > 0) & (rnorm <= 3.0 * scale)
            if inliers.sum() < MIN_PLANAR_SAMPLES:
                break
            scale = max(float(np.sqrt(np.mean(rnorm[inliers] ** 2) / 2.0)), min_scale)
        inliers = (prior > 0) & (rnorm <= 3.0 * scale)
    else:
        dof = max(2 * int(used.sum()) - 8, 1)
        # sum of squared 2-D residual norms over (2N - 8) degrees of freedom
        scale = float(np.sqrt((prior * rnorm ** 2).sum() / wsum * used.sum() / dof))
        inliers = prior > 0
    n_in = int(inliers.sum())
    residual_rms = float(np.sqrt(np.mean(rnorm[inliers] ** 2))) if n_in else np.nan
    # Covariance of theta~ (units of u~ = u/s) -> of params.
    cov_t = (Vt.T * inv ** 2) @ Vt * (scale / s) ** 2
    covariance = L @ cov_t @ L.T
    # Conditioning of the problem in the caller's units (equilibrated columns).
    Gorig = G @ np.linalg.pinv(L) * s
    sw = np.sqrt(np.repeat(weights_now, 2))[:, None]
    Ge = Gorig * sw
    norms = np.linalg.norm(Ge, axis=0)
    sve = np.linalg.svd(Ge / np.where(norms > 0, norms, 1.0), compute_uv=False)
    condition = float(sve[0] / max(sve[-1], 1e-300))
    status, message = "ok", ""
    if condition > max_condition:
        status = "ill_conditioned"
        message = (f"condition number {condition:.3g} > {max_condition:.3g}: the region is too small "
                   "or too far from the principal point for all eight parameters")
    return PlanarFit(PlanarFlow.from_array(params), status, residual_rms, float(scale), weights_now,
                     inliers, covariance, condition, n, n_in, iterations, message)
