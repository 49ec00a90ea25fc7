"""Levenberg-Marquardt refinement of the normalized epipolar distance (75) under a robust loss,
its scale and its sandwich covariance (phases 3-4 of :func:`estimate_egomotion`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from .. import kernels
from ..robust import MAD_GAUSS, m_estimator_weights
from .linear import orient_by_depth
from .rays import PassFlows, Rays, as_weights, tangent_basis, vec3
from .types import EstimatorConfig, MIN_GENERAL_SAMPLES


_LOSS_CODES = {"cauchy": kernels.LOSS_CAUCHY, "huber": kernels.LOSS_HUBER, "tukey": kernels.LOSS_TUKEY,
               "mixture": kernels.LOSS_MIXTURE}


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
        state[1] = min(max(float(total) / len(r), 0.05), 0.999)
        state[0] = max(float(np.sqrt(np.sum(post * r * r) / total)), sigma * 0.5)
    return post


REFINE_TOL = 1e-10  # LM stops once its step is below this, relative to 1 + |omega|


def refine(rays: Rays, omega, v, weights, iterations=30, robust_scale=None, loss="cauchy", outlier_span=None):
    """Levenberg-Marquardt on the normalized epipolar cost (75) over omega and v on S^2.

    With ``robust_scale`` the weights are re-computed each iteration with the M-estimator
    ``loss`` (IRLS, or ``"mixture"``: MLESAC posteriors); otherwise they are fixed.
    Returns omega, v, r, J (5, N) in (omega, tangent of v), B (the tangent basis).
    Perspective rays: :func:`flowmotion.core.kernels.refine`; spherical: numpy.
    """
    if rays.perspective:
        code = kernels.LOSS_FIXED if robust_scale is None else _LOSS_CODES[loss]
        return kernels.refine(rays.x, rays.y, rays.u1, rays.u2, vec3(omega), vec3(v), as_weights(weights),
                              int(iterations), code, 0.0 if robust_scale is None else float(robust_scale),
                              0.0 if outlier_span is None else float(outlier_span), REFINE_TOL)
    mu = 1e-6
    w = weights
    r, J6 = rays.residuals_and_jacobian(omega, v)
    mixture = None
    if loss == "mixture":
        # Outliers: uniform over +-outlier_span (the flow's own magnitude scale).
        mixture = [robust_scale, 0.9, 1.0 / (2.0 * max(outlier_span, 3 * robust_scale))]
    eye = np.eye(5)
    for _ in range(iterations):
        if mixture is not None:
            w = weights * _mixture_posterior(r, mixture)
        elif robust_scale is not None:
            w = weights * m_estimator_weights(r / robust_scale, loss)
        B = tangent_basis(v)
        J = np.concatenate([J6[:3], B.T @ J6[3:]], axis=0)
        JW = J * w
        H = JW @ J.T
        g = JW @ r
        cost = float(w @ (r * r))
        improved = False
        for _ in range(8):
            step = -np.linalg.solve(H + mu * (np.diag(H) + 1e-30) * eye, g)
            omega_new = omega + step[:3]
            v_new = v + B @ step[3:]
            v_new /= np.sqrt(v_new @ v_new)
            r_new, J6_new = rays.residuals_and_jacobian(omega_new, v_new)
            if w @ (r_new * r_new) <= cost:
                omega, v, r, J6 = omega_new, v_new, r_new, J6_new
                mu = max(mu / 10, 1e-12)
                improved = True
                break
            mu *= 10
        if not improved or np.sqrt(step @ step) < REFINE_TOL * (1 + np.sqrt(omega @ omega)):
            break
    B = tangent_basis(v)
    J = np.concatenate([J6[:3], B.T @ J6[3:]], axis=0)
    return omega, v, r, J, B


def _covariance(J, B, w, sigma):
    """Covariance (6x6) of (omega, v) from the Jacobian J (5, N) in (omega, tangent of v)."""
    H = kernels.weighted_normal(np.ascontiguousarray(J), as_weights(w))
    lam, V = np.linalg.eigh(H)
    if not np.all(np.isfinite(lam)) or lam[0] <= 1e-12 * max(lam[-1], 1e-300) or not np.isfinite(sigma):
        return None  # not determined to first order (a degenerate direction)
    C5 = (V / lam) @ V.T * sigma ** 2
    M = np.zeros((6, 5))
    M[:3, :3] = np.eye(3)
    M[3:, 3:] = B
    return M @ C5 @ M.T


@dataclass
class Fit:
    """A general-model solution on all flows (scene convention) during the phases."""

    omega: np.ndarray
    v: np.ndarray
    r: np.ndarray
    J: np.ndarray
    B: np.ndarray
    inliers: np.ndarray
    depth: np.ndarray
    sigma: float
    covariance: Optional[np.ndarray]


def noise_scale(r, used, w, cfg: EstimatorConfig) -> float:
    """MAD, then the RMS of the residuals within ``inlier_sigmas`` (the MAD alone is
    inflated by outliers; a Gaussian tail beyond 3 sigma holds 0.3 %)."""
    return float(kernels.noise_scale(r, used, as_weights(w), MAD_GAUSS, float(cfg.inlier_sigmas),
                                     int(cfg.scale_iterations), MIN_GENERAL_SAMPLES))


def refine_general(flows: PassFlows, omega, v, sigma, iterations) -> Fit:
    """Phase 4: mixture-weighted LM on all flows, inliers, orientation, noise and covariance."""
    rays, w = flows.rays, flows.w
    omega, v, r, J, B = refine(rays, omega, v, w, iterations=iterations, robust_scale=sigma, loss="mixture",
                                outlier_span=flows.span)
    return finish_fit(rays, w, omega, v, r, J, B, kernels.abs_within(r, flows.used, flows.tau))


def finish_fit(rays: Rays, w, omega, v, r, J, B, inliers) -> Fit:
    """A solution's orientation by depth (Remark 2), inliers' noise scale and covariance."""
    if rays.perspective:
        v, depth, sigma, cov, ok = kernels.finish_fit(rays.x, rays.y, rays.u1, rays.u2, as_weights(w), vec3(omega),
                                                      vec3(v), r, np.ascontiguousarray(J), B, inliers)
        return Fit(omega, v, r, J, B, inliers, depth, float(sigma), cov if ok else None)
    wi = w * inliers
    v, depth = orient_by_depth(rays.q, rays.u, omega, v, wi)
    n_in = np.count_nonzero(inliers)
    dof = max(n_in - 5, 1)
    sigma = float(np.sqrt((wi @ (r * r)) / max(np.sum(wi), 1e-300) * n_in / dof)) if n_in else np.nan
    return Fit(omega, v, r, J, B, inliers, depth, sigma, _covariance(J, B, wi, sigma))
