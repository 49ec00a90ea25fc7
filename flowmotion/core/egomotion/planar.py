"""The planar model: Kanatani's closed-form solutions of an eight-parameter planar flow (two
interpretations) as camera motion, with their covariances.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Optional

import numpy as np

from .. import kernels
from ..planar_fit import PlanarFitOptions, fit_planar_flow, planar_design
from ..planar_flow import params_array
from ..uncertainty import FlowErrorModel, inflate_heading, sandwich_covariance
from .rays import Rays
from .types import Egomotion, EstimatorConfig, PlaneGeometry, Status


def _planar_candidates(q, inliers, params) -> list:
    """Kanatani's solutions (Appendix H) of planar-flow ``params`` as camera motion:
    ``(share of the inliers in front, omega, unit v, gradient (p, q), |V| / r)``, most
    consistent first, and the solutions' status (:func:`kernels.planar_candidates`)."""
    count, consistent, omegas, vs, norms, gradients, code = kernels.planar_candidates(
        np.ascontiguousarray(q[inliers, 0]), np.ascontiguousarray(q[inliers, 1]),
        np.ascontiguousarray(params_array(params), dtype=np.float64))
    status = _PLANAR_MOTION_STATUS[int(code)]
    return [(float(consistent[k]), omegas[k], vs[k], (float(gradients[k, 0]), float(gradients[k, 1])),
             float(norms[k])) for k in range(count)], status


_PLANAR_MOTION_STATUS = {kernels.PLANAR_MOTION_OK: "ok", kernels.PLANAR_MOTION_ZERO_TENSOR: "zero_tensor",
                         kernels.PLANAR_MOTION_REPEATED: "repeated_root", kernels.PLANAR_MOTION_COINCIDENT: "coincident",
                         kernels.PLANAR_MOTION_AT_INFINITY: "one_at_infinity"}


def planar_covariances(rays: Rays, w, focal, model: FlowErrorModel, inliers, solutions, cfg):
    """Covariances (6x6) of planar solutions (camera ``(omega, v)`` pairs): the spatial
    sandwich of the eight planar-flow parameters, propagated through Kanatani's closed form
    by central differences (each perturbed solution matched to its own by omega)."""
    if not rays.perspective:
        return [None] * len(solutions)
    q, u = rays.q, rays.u
    wi = w * inliers
    fit = fit_planar_flow(q[:, 0], q[:, 1], u[:, 0], u[:, 1], weights=wi, robust="cauchy",
                          options=PlanarFitOptions(tol=cfg.planar_tol))
    if not fit.ok:
        return [None] * len(solutions)
    theta = fit.params.as_array()
    G = planar_design(q[:, 0], q[:, 1]).reshape(len(q), 2, 8)
    fw = fit.weights
    res = u[:, :2] - G @ theta
    Gw = G * fw[:, None, None]
    C8 = sandwich_covariance(np.einsum("nki,nkj->ij", Gw, G), np.einsum("nki,nk->ni", Gw, res), q[:, :2] * focal,
                             model)
    if C8 is None:
        return [None] * len(solutions)
    steps = 1e-3 * np.sqrt(np.clip(np.diag(C8), 1e-300, None))
    covs = []
    for omega0, v0 in solutions:
        J = np.zeros((6, 8))
        ok = True
        for k in range(8):
            ends = []
            for sign in (1.0, -1.0):
                th = theta.copy()
                th[k] += sign * steps[k]
                cands = _planar_candidates(q, inliers, th)[0]
                if not cands:
                    ok = False
                    break
                c = min(cands, key=lambda c: float(np.linalg.norm(c[1] - omega0)))
                v = c[2] if float(c[2] @ v0) >= 0 else -c[2]
                ends.append(np.concatenate([c[1], v]))
            if not ok:
                break
            J[:, k] = (ends[0] - ends[1]) / (2 * steps[k])
        covs.append(inflate_heading(J @ C8 @ J.T, model) if ok and np.all(np.isfinite(J)) else None)
    return covs


def planar_solutions(q, u, w, inliers, diagnostics, method, cfg: EstimatorConfig) -> Optional[Egomotion]:
    """Camera motion from Kanatani's closed form on a robust planar fit (normalized units)."""
    fit = fit_planar_flow(q[:, 0], q[:, 1], u[:, 0], u[:, 1], weights=w, robust="cauchy",
                          options=PlanarFitOptions(tol=cfg.planar_tol))
    if not fit.ok:
        return None
    candidates, planar_status = _planar_candidates(q, inliers, fit.params)
    if not candidates:
        return None
    results = []
    for consistent, omega_cam, v_cam, (p, q_), speed_over_depth in candidates:
        normal = np.array([-p, -q_, 1.0])
        plane = PlaneGeometry(normal / np.linalg.norm(normal), (p, q_), float(speed_over_depth), consistent)
        results.append(Egomotion(omega_cam, v_cam, Status.PLANAR, inliers, None, (), model="planar",
                                 residual_rms=fit.residual_rms, plane=plane,
                                 diagnostics={**diagnostics, "planar_status": planar_status}, method=method))
    return replace(results[0], alternatives=tuple(results[1:]))
