"""Phases 2 and 6: the cost's separate basins (the rotation/translation ambiguity of small
fields of view) - the basin check of the start, the minima seeded by the planar
solutions, and the points behind the camera.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional

import numpy as np

from .. import kernels
from ..epipolar import essential_design
from ..robust import MAD_GAUSS
from .model_selection import Decision
from .planar import planar_solutions
from .ransac import global_seeds, robust_cost
from .rays import PassFlows
from .refine import Fit, finish_fit, refine
from .types import MIN_GENERAL_SAMPLES


PLANAR_SEED_SAMPLES = 400  # inliers the planar solutions that seed other basins are fitted on (phase 6)


def check_basin(flows: PassFlows, omega, v, noise_floor, inlier_floor, rng, cfg):
    """Phase 2. The cost has separate basins (the rotation/translation ambiguity of small
    fields of view): the RANSAC start is refined on a subsample; when it puts many points
    behind the camera (either sign of v: the mark of a wrong basin), the best directions of
    a global search compete with it. Returns omega, v and the linear system's diagnostics
    (singular values) on the subsample."""
    rays, w, used, span = flows.rays, flows.w, flows.used, flows.span
    r = rays.residuals(omega, v)
    sigma = max(MAD_GAUSS * float(kernels.masked_abs_median(r, used)), noise_floor, 1e-12)
    cand = kernels.abs_within(r, used, max(cfg.inlier_sigmas * sigma, inlier_floor))
    idx = np.flatnonzero(cand if np.count_nonzero(cand) >= MIN_GENERAL_SAMPLES else used)
    if len(idx) > cfg.basin_samples:
        idx = rng.choice(idx, cfg.basin_samples, replace=False)
    sub = rays.subset(idx)
    ws = w[idx]
    d = slice(0, cfg.diagnostic_samples)
    # The conditioning of the linear system there (a diagnostic: singular values only).
    sv = np.linalg.svd(essential_design(sub.q[d], sub.u[d]) * np.sqrt(ws[d])[:, None], compute_uv=False)
    lam = None
    omega, v, r_s, _, _ = refine(sub, omega, v, ws, iterations=cfg.basin_iterations, robust_scale=sigma,
                                  loss="mixture", outlier_span=span)
    behind = min(kernels.behind_fractions(sub.depths(omega, v)))
    if behind > cfg.behind_fraction:
        best = (robust_cost(r_s, ws, sigma, cfg), omega, v)
        g = slice(0, cfg.global_samples)
        for om_s, v_s in global_seeds(sub.q[g], sub.u[g], ws[g], rays.perspective, sigma, cfg, n_best=1):
            om_s, v_s, r_g, _, _ = refine(sub, om_s, v_s, ws, iterations=cfg.global_iterations, robust_scale=sigma)
            cost = robust_cost(r_g, ws, sigma, cfg)
            if cost < best[0]:
                best = (cost, om_s, v_s)
        omega, v = best[1], best[2]
    return omega, v, sv, lam


@dataclass(frozen=True)
class _Basin:
    cost: float
    omega: np.ndarray
    v: np.ndarray
    inliers: np.ndarray
    covariance: Optional[np.ndarray]
    sigma: float


def planar_basins(flows: PassFlows, fit: Fit, decision: Decision, cfg, method) -> tuple[list, float]:
    """Phase 6. A nearly planar scene leaves the general model's cost with the planar twin's
    basin beside the true one (the two interpretations of Kanatani's closed form). When the
    planar model is only just rejected and the solution puts more than ``behind_fraction``
    of the inliers behind the camera, refine from both planar solutions as well; minima
    within ``basin_cost_ratio`` of the base cost are kept. Returns them and the base cost."""
    rays, w, used, span, tau = flows.rays, flows.w, flows.used, flows.span, flows.tau
    pg = decision.tests.get("planar_vs_general")
    behind = float(np.mean(fit.depth[fit.inliers] < 0)) if fit.inliers.any() else 0.0
    seeds = []  # (omega, v) starts of other basins, scene motion
    if rays.perspective and pg is not None and pg["F"] < cfg.marginal_planar_ratio * pg["critical"] \
            and behind > cfg.behind_fraction:
        # The seeds are refined on all flows below: their plane is fitted on at most
        # PLANAR_SEED_SAMPLES evenly spaced inliers.
        seed_idx = np.flatnonzero(fit.inliers)
        if len(seed_idx) > PLANAR_SEED_SAMPLES:
            seed_idx = seed_idx[np.linspace(0, len(seed_idx) - 1, PLANAR_SEED_SAMPLES).astype(int)]
        planar = planar_solutions(rays.q[seed_idx], rays.u[seed_idx], w[seed_idx], np.ones(len(seed_idx), bool), {},
                                   method, cfg)
        if planar is not None:
            seeds += [(-c.omega, -c.v) for c in planar.candidates]
    if not seeds:
        return [], np.nan
    base_cost = robust_cost(fit.r, w * used, fit.sigma, cfg)
    spread = 3 * max(float(np.sqrt(np.trace(fit.covariance[:3, :3]))) if fit.covariance is not None else 0.0, 1e-9)
    basins: list = []
    for om_0, v_0 in seeds:
        if not (np.all(np.isfinite(om_0)) and np.all(np.isfinite(v_0))):
            continue
        om_c, v_c, r_c, J_c, B_c = refine(rays, om_0, v_0, w, iterations=cfg.basin_seed_iterations,
                                           robust_scale=fit.sigma, loss="mixture", outlier_span=span)
        cost_c = robust_cost(r_c, w * used, fit.sigma, cfg)
        distinct = np.linalg.norm(om_c - fit.omega) > spread and all(
            np.linalg.norm(om_c - b.omega) > spread for b in basins)
        if distinct and cost_c <= cfg.basin_cost_ratio * base_cost:
            inl_c = used & (np.abs(r_c) <= tau)
            basin = finish_fit(rays, w, om_c, v_c, r_c, J_c, B_c, inl_c)
            basins.append(_Basin(cost_c, basin.omega, basin.v, inl_c, basin.covariance, basin.sigma))
    return basins, base_cost


def drop_behind(flows: PassFlows, fit: Fit, cfg) -> Fit:
    """Phase 7. An outlier can hide along its epipolar line, but then it implies a random
    depth, half the time a negative one: drop those (a few: without re-fitting) and re-fit."""
    rays, w, used, span, tau = flows.rays, flows.w, flows.used, flows.span, flows.tau
    front = fit.inliers & (fit.depth > 0)
    n_front, n_in = np.count_nonzero(front), np.count_nonzero(fit.inliers)
    if MIN_GENERAL_SAMPLES <= n_front and n_in - n_front <= cfg.behind_drop_fraction * n_in:
        return replace(fit, inliers=front)
    if MIN_GENERAL_SAMPLES <= n_front < n_in:
        iterations = cfg.final_iterations if len(rays) > cfg.small_sample else cfg.small_cleanup_iterations
        omega, v, r, J, B = refine(rays, fit.omega, fit.v, w * (used & (fit.depth > 0)), iterations=iterations,
                                    robust_scale=fit.sigma, loss="mixture", outlier_span=span)
        refit = finish_fit(rays, w, omega, v, r, J, B, front & (np.abs(r) <= tau))
        return replace(refit, depth=fit.depth)
    return fit
