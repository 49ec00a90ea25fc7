"""Start states: RANSAC over minimal samples of the linear system (phase 1), the global search
over translation directions, and the choice among start states of a derotation pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import kernels
from ..epipolar import best_omega_for_directions, epipolar_residuals, essential_design
from ..robust import MAD_GAUSS
from .linear import linear_solve, linear_start
from .rays import Rays, as_weights, kernel_columns, vec3
from .refine import refine
from .types import MIN_GENERAL_SAMPLES, EstimatorConfig, Units


# --------------------------------------------------------------------------- global search over v
def _hemisphere(n: int) -> np.ndarray:
    """Fibonacci directions covering the half sphere z >= 0 (v and -v have the same cost)."""
    k = np.arange(n) + 0.5
    z = k / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * k
    rho = np.sqrt(1.0 - z * z)
    return np.column_stack([rho * np.cos(phi), rho * np.sin(phi), z])


_GRIDS: dict = {}


def global_seeds(q, u, w, perspective, sigma, cfg: EstimatorConfig, n_best=1, separation_deg=15.0):
    """Directions of the lowest robust (Cauchy) cost on a hemisphere grid, well separated."""
    grid = _GRIDS.get(cfg.global_directions)
    if grid is None:
        grid = _GRIDS[cfg.global_directions] = _hemisphere(cfg.global_directions)
    c = cfg.cauchy_c * sigma
    if perspective:
        omega, cost = kernels.global_costs(*kernel_columns(q, u), as_weights(w), grid, float(c))
    else:
        omega, r = best_omega_for_directions(q, u, grid, w, perspective)
        cost = np.sum(w[None] * np.log1p((r / c) ** 2), axis=1)
    order = np.argsort(cost, kind="stable")
    seeds = []
    cos_sep = np.cos(np.deg2rad(separation_deg))
    for k in order:
        if all(abs(grid[k] @ s[1]) < cos_sep for s in seeds):
            seeds.append((omega[k], grid[k]))
        if len(seeds) == n_best:
            break
    return seeds


def robust_cost(r, w, sigma, cfg: EstimatorConfig):
    """Cauchy cost ``sum w log(1 + (r / c sigma)^2)`` of residuals that compares minima."""
    return float(kernels.cauchy_cost(r, as_weights(w), float(cfg.cauchy_c * sigma)))


# --------------------------------------------------------------------------- RANSAC
def ransac_start(rays: Rays, weights, threshold, rng, units: Units, cfg: EstimatorConfig):
    """MSAC over 8-flow linear hypotheses, in batches; returns the best (omega, v).

    Each batch draws ``cfg.ransac_batch`` minimal samples (weighted, with replacement: a
    repeated flow only weakens that hypothesis), solves them by the linear algorithm and
    scores them on ``cfg.ransac_score_samples`` flows by ``sum min(r^2, threshold^2)`` of the
    residuals (75) (perspective rays: one compiled pass, :func:`kernels.ransac_batch`). The
    count adapts: hypotheses until the chance of having missed an all-inlier sample is below
    ``1 - units.confidence`` (at most ``units.max_hypotheses``). With
    ``cfg.local_optimization = k`` the k best hypotheses are then
    refined by iterated linear fits on the score samples within the threshold (LO-RANSAC,
    Chum et al. 2003).
    """
    q, u, perspective = rays.q, rays.u, rays.perspective
    confidence, max_hypotheses = units.confidence, units.max_hypotheses
    n = len(q)
    p = weights / weights.sum()
    cumulative = np.cumsum(p)
    score_idx = (np.arange(n) if n <= cfg.ransac_score_samples
                 else rng.choice(n, cfg.ransac_score_samples, replace=False, p=p))
    qs, us = q[score_idx], u[score_idx]
    thr2 = threshold ** 2
    if perspective:
        columns, score_columns = kernel_columns(q, u), kernel_columns(qs, us)

        def squared_residuals(om, v):
            return kernels.epipolar_residuals(*score_columns, vec3(om), vec3(v)) ** 2

        def hypotheses(draws):
            return kernels.ransac_batch(*columns, cumulative, draws, *score_columns, thr2)
    else:
        qxu, q2 = np.cross(qs, us), np.sum(qs * qs, axis=1)

        def squared_residuals(om, v):
            return epipolar_residuals(qs, us, om, v, False, qxu, q2) ** 2

        def hypotheses(draws):
            idx = np.minimum(np.searchsorted(cumulative, draws * cumulative[-1]), n - 1)
            A = essential_design(q[idx].reshape(-1, 3), u[idx].reshape(-1, 3)).reshape(len(draws), -1, 9)
            om, v0 = linear_solve(A)[:2]
            r2 = epipolar_residuals(qs, us, om, v0, False, qxu, q2) ** 2
            cost = np.sum(np.minimum(r2, thr2), axis=1)
            return om, v0, np.where(np.isfinite(cost), cost, np.inf), np.mean(r2 < thr2, axis=1)

    best = (np.inf, None, None)
    pool: list = []  # (cost, omega, v) of the best hypotheses, for local optimization
    keep = int(cfg.local_optimization)
    needed = max_hypotheses
    done = 0
    batch = cfg.ransac_batch
    while done < min(needed, max_hypotheses):
        omega, v0, cost, inside = hypotheses(rng.random((batch, MIN_GENERAL_SAMPLES)))
        k = int(np.argmin(cost))
        if keep:
            top = np.argsort(cost)[:keep]
            pool = sorted(pool + [(float(cost[j]), omega[j], v0[j]) for j in top], key=lambda c: c[0])[:keep]
        if cost[k] < best[0]:
            best = (cost[k], omega[k], v0[k])
            ratio = min(max(float(inside[k]), 1e-3), 1 - 1e-9)
            p_good = ratio ** MIN_GENERAL_SAMPLES
            needed = (max_hypotheses if p_good < 1e-12
                      else int(min(np.ceil(np.log(1 - confidence) / np.log1p(-p_good)), max_hypotheses)))
        done += batch
    for cost0, om, v in pool:
        for _ in range(3):
            inl = squared_residuals(om, v) < thr2
            if np.count_nonzero(inl) < MIN_GENERAL_SAMPLES + 1:
                break
            om_new, v_new = linear_solve(essential_design(qs[inl], us[inl]))[:2]
            c_new = float(np.sum(np.minimum(squared_residuals(om_new, v_new), thr2)))
            if not c_new < cost0:
                break
            cost0, om, v = c_new, om_new, v_new
        if cost0 < best[0]:
            best = (cost0, om, v)
    return best[1], best[2], done


def choose_start(rays: "Rays", w, used, start: "WarmStart", cfg: EstimatorConfig, rng):
    """Of the warm start and the linear restart, the one a short LM refinement on a
    subsample fits better (Cauchy cost): a warm start keeps the previous basin, the linear
    solution of the derotated flow can leave a wrong one (fast turns)."""
    candidates = [(start.omega, start.v)]
    if np.count_nonzero(start.inliers) >= MIN_GENERAL_SAMPLES:
        om, v = linear_start(rays, w * start.inliers)[:2]
        if np.all(np.isfinite(om)) and np.all(np.isfinite(v)):
            candidates.append((om, v))
    if len(candidates) == 1:
        return candidates[0]
    sub = np.flatnonzero(used)
    if len(sub) > cfg.coarse_samples:
        sub = np.sort(rng.choice(sub, cfg.coarse_samples, replace=False))
    rs, ws = rays.subset(sub), w[sub]
    r0 = rs.residuals(*candidates[0])
    sigma = max(MAD_GAUSS * float(np.median(np.abs(r0))), 1e-15)
    best = None
    for om, v in candidates:
        om, v, r, _, _ = refine(rs, om, v, ws, iterations=cfg.start_iterations, robust_scale=sigma)
        cost = robust_cost(r, ws, sigma, cfg)
        if best is None or cost < best[0]:
            best = (cost, om, v)
    return best[1], best[2]


# --------------------------------------------------------------------------- start states
# What a pass starts from, one object each (``initial`` -> scene omega, v, the linear system's
# singular values and lambda where it was solved, and the RANSAC hypotheses drawn).
@dataclass(frozen=True)
class WarmStart:
    """Start a derotation pass from the previous pass's solution (scene omega, v in the newly
    derotated frame) or from the linear solution on its inliers, whichever a short refinement
    fits better (:func:`choose_start`)."""

    omega: np.ndarray
    v: np.ndarray
    inliers: np.ndarray

    def initial(self, rays: "Rays", w, units: Units, cfg: EstimatorConfig, rng) -> tuple:
        return (*choose_start(rays, w, w > 0, self, cfg, rng), None, None, 0)


@dataclass(frozen=True)
class GivenMotion:
    """Start from a scene motion as it is (another pass's estimate of the same pair)."""

    omega: np.ndarray
    v: np.ndarray

    def initial(self, rays: "Rays", w, units: Units, cfg: EstimatorConfig, rng) -> tuple:
        return self.omega, self.v, None, None, 0


@dataclass(frozen=True)
class LinearOnInliers:
    """Start from the linear solution on a previous pass's inliers (RANSAC with fewer than 8)."""

    inliers: np.ndarray

    def initial(self, rays: "Rays", w, units: Units, cfg: EstimatorConfig, rng) -> tuple:
        if np.count_nonzero(self.inliers) < MIN_GENERAL_SAMPLES:
            return RansacStart().initial(rays, w, units, cfg, rng)
        return (*linear_start(rays, w * self.inliers), 0)


@dataclass(frozen=True)
class RansacStart:
    """Start from MSAC over 8-flow linear hypotheses (:func:`ransac_start`); the only start
    whose result the basin check examines (it counts its hypotheses)."""

    def initial(self, rays: "Rays", w, units: Units, cfg: EstimatorConfig, rng) -> tuple:
        # The RANSAC threshold is in pixels per unit time of u (the estimator's documented
        # unit: per second in the pipeline, where 2 px/s is 0.067 px per frame at 30 fps - a
        # narrow consensus among the most precise flows, which the accuracy depends on).
        omega, v, hypotheses = ransac_start(rays, w, units.threshold_px / units.focal, rng, units, cfg)
        return omega, v, None, None, hypotheses
