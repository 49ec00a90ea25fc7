"""Covariances of the chosen solution and its alternatives under the flow's error model
(:mod:`flowmotion.core.uncertainty`), and the ``ambiguous`` mark.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Optional

import numpy as np

from .. import kernels
from ..status_policy import StatusPolicy
from ..uncertainty import FlowErrorModel, effective_patches, inflate_heading, sandwich_covariance, sandwich_from_parts
from .planar import planar_covariances
from .rays import Rays, as_weights, kernel_columns, rotation_design, tangent_basis
from .types import Egomotion, EstimatorConfig, Status


def _general_covariance(rays: Rays, w, focal, model: FlowErrorModel, omega, v, inliers):
    """Spatial sandwich covariance (6x6) of a general-motion estimate (camera convention)."""
    q, u, perspective = rays.q, rays.u, rays.perspective
    omega_s, v_s = -np.asarray(omega, float), -np.asarray(v, float)  # scene motion
    wi = as_weights(w * inliers)
    if perspective:
        H, meat, n_scored, B = kernels.general_sandwich(*kernel_columns(q, u), wi, omega_s, v_s,
                                                         np.ascontiguousarray(q[:, 0] * focal),
                                                         np.ascontiguousarray(q[:, 1] * focal),
                                                         float(model.correlation_px), float(model.cell_px))
        C5 = sandwich_from_parts(H, meat, int(n_scored), model)
    else:
        r, J6 = rays.residuals_and_jacobian(omega_s, v_s)
        B = tangent_basis(v_s)
        J = np.ascontiguousarray(np.concatenate([J6[:3], B.T @ J6[3:]], axis=0))
        H, scores = kernels.gauss_newton_parts(J, wi, r)
        C5 = sandwich_covariance(H, scores, q[:, :2] * focal, model)
    if C5 is None:
        return None
    M = np.zeros((6, 5))
    M[:3, :3] = np.eye(3)
    M[3:, 3:] = B
    return inflate_heading(M @ C5 @ M.T, model)


def _rotation_covariance(rays: Rays, w, focal, model: FlowErrorModel, omega, inliers):
    """Spatial sandwich covariance (6x6, NaN outside the omega block) of a rotation-only fit."""
    q, u, perspective = rays.q, rays.u, rays.perspective
    G, b = rotation_design(q, u, perspective)
    wi = w * inliers
    res = b - G @ -np.asarray(omega, float)  # the fit is in scene convention
    Gw = G * wi[:, None, None]
    C3 = sandwich_covariance(np.einsum("nki,nkj->ij", Gw, G), np.einsum("nki,nk->ni", Gw, res),
                             q[:, :2] * focal, model)
    cov = np.full((6, 6), np.nan)
    if C3 is not None:
        cov[:3, :3] = C3
    return cov


def with_flow_error(est: Egomotion, rays: Rays, w, focal, model: Optional[FlowErrorModel], cfg: EstimatorConfig,
                    policy: StatusPolicy) -> Egomotion:
    """``est`` and its alternatives with the covariance of :mod:`flowmotion.core.uncertainty`
    (``rays.u``: the flow the estimate was made on; with ``dt``, the last pass's derotated
    flow); ``uncertain`` without a covariance where the policy finds too few independent
    patches of the flow's error (:meth:`StatusPolicy.covariance_untold`)."""
    if model is None:
        return est
    q = rays.q
    planar = {}
    if est.status == Status.PLANAR:  # the planar solutions share one planar fit
        solutions = [e for e in est.candidates if e.status == Status.PLANAR]
        covs = planar_covariances(rays, w, focal, model, est.inliers, [(e.omega, e.v) for e in solutions], cfg)
        planar = {id(e): c for e, c in zip(solutions, covs)}

    def covariance_of(e: Egomotion) -> Egomotion:
        if id(e) in planar:
            return replace(e, covariance=planar[id(e)])
        if not e.ok or not np.all(np.isfinite(e.omega)):
            return e
        if e.status == Status.PURE_ROTATION:
            return replace(e, covariance=_rotation_covariance(rays, w, focal, model, e.omega, e.inliers))
        if e.status == Status.PLANAR or not np.all(np.isfinite(e.v)):
            return e
        return replace(e, covariance=_general_covariance(rays, w, focal, model, e.omega, e.v, e.inliers))

    def report(e: Egomotion) -> Egomotion:
        e = covariance_of(e)
        if e.covariance is None or e.inliers is None or model.correlation_px <= 0:
            return e
        # Too few independent patches for the residuals to show the error: no covariance (it
        # collapses: the scores sum to zero), no ok (StatusPolicy.min_effective_patches).
        scored = (np.asarray(w, float) * np.asarray(e.inliers, float)) > 0
        patches = effective_patches(q[scored, :2] * focal, model.correlation_px, model.cell_px)
        diagnostics = {**e.diagnostics, "effective_patches": patches}
        if not policy.covariance_untold(patches):
            return replace(e, diagnostics=diagnostics)
        why = (f"the flows span {patches:.1f} independent {model.correlation_px:g}-px patches of the flow's error, "
               f"fewer than {policy.min_effective_patches:g}: no covariance can be told from their residuals"
               + ("" if e.status == Status.OK else f", nor a model ({e.status})"))
        # The model tests (pure rotation, planar: nested F tests on the residuals) count
        # independent residuals as the covariance does: at 32x32 (1.2 patches) 79 of 89 pairs
        # were `planar` at 24x the clean clip's omega error. Not stated, like ok.
        stated = (Status.OK, Status.PLANAR, Status.PURE_ROTATION)
        return replace(e, covariance=None, diagnostics=diagnostics, message=why,
                       status=Status.UNCERTAIN if e.status in stated else e.status)

    return replace(report(est), alternatives=tuple(report(a) for a in est.alternatives))


def mark_ambiguous(est: Egomotion, px: float, policy: StatusPolicy) -> Egomotion:
    """Status ``ambiguous`` for a general-motion estimate with an alternative minimum whose
    angular velocity differs by more than the policy's ``ambiguity_px`` (``px``: one pixel per
    frame in rad per unit time)."""
    if est.status != Status.OK:
        return est
    gaps = [float(np.linalg.norm(a.omega - est.omega)) for a in est.alternatives
            if a.status == Status.OK and np.all(np.isfinite(a.omega))]
    if not policy.is_ambiguous(max(gaps, default=0.0) / px):
        return est
    return replace(est, status=Status.AMBIGUOUS, omega_gap=max(gaps))
