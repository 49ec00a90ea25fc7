"""The robust estimator, :func:`estimate_egomotion`: the phases of one derotation pass and the
passes.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Optional

import numpy as np

from .. import kernels
from .._checks import as_float_array, check_real
from .._moved import into, moved_keywords
from ..epipolar import to_rays
from ..planar_fit import PLANAR_MOMENT_MAPS
from ..robust import MAD_GAUSS
from .basins import check_basin, drop_behind, planar_basins
from .covariance import mark_ambiguous, with_flow_error
from .model_selection import Decision, decide_model, rotation_result
from .planar import planar_solutions
from .ransac import GivenMotion, LinearOnInliers, RansacStart, WarmStart
from .rays import PassFlows, Rays, as_weights, fit_rotation, flow_span, rms, rotation_matrix, vec3
from .refine import Fit, noise_scale, refine, refine_general
from .types import (DEFAULT_CONFIG, DEFAULT_FOCAL_PX, MIN_GENERAL_SAMPLES, Egomotion, EstimatorConfig, Status, Units,
                    egomotion_failure, from_scene_motion)


METHOD = "estimate_egomotion"  # Egomotion.method of this estimator's results


# --------------------------------------------------------------------------- default estimator
@moved_keywords(into("EstimatorConfig", ("threshold_px", "confidence", "max_hypotheses", "select_model",
                                          "flow_precision_px", "seed", "rotation_iterations", "policy", "flow_error"),
                      "config"))
def estimate_egomotion(x, u, *, projection: str = "perspective", weights=None, dt: Optional[float] = None,
                       focal_px: Optional[float] = None, config: EstimatorConfig = DEFAULT_CONFIG,
                       start: Optional[Egomotion] = None) -> Egomotion:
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
        remaining small motion re-estimated, up to ``config.rotation_iterations`` times (with the
        model chosen on the first pass), so large rotations per frame are not biased by
        the first-order flow model. ``omega`` is ``rotvec(R) / dt`` for the inter-frame
        rotation ``R``.
    focal_px : float, optional
        Focal length in pixels that pixel thresholds refer to; default
        :data:`DEFAULT_FOCAL_PX` (500 px, a typical 640-px-wide camera).
    config : EstimatorConfig
        Its settings (:class:`EstimatorConfig`): the inlier threshold, RANSAC's confidence and
        hypotheses, model selection and its noise floor, the seed, the status policy, the
        flow's error model for the covariance, and the constants of the phases.
    start : Egomotion, optional
        With ``dt``: an estimate of the same motion from other flow of the same pair (the
        pipeline's first pass before a derotated second one). The flow is derotated by its
        rotation at once and the first pass starts from it: no RANSAC, no basin check.

    Returns
    -------
    Egomotion
        ``status``: ``ok`` (general motion), ``ambiguous`` (general motion, but another
        minimum with a different rotation fits about as well: the lowest cost is returned,
        the others are in ``alternatives``), ``pure_rotation`` (``v`` NaN), ``planar``
        (Kanatani's closed form; the second solution and the general model's solution in
        ``alternatives``, the plane in ``plane``), ``degenerate`` (too few flows) or
        ``failed``. ``model``, ``robust_cost``, ``sigma`` (robust noise scale of the
        epipolar distance), ``residual_rms`` (inliers, units of ``u``). ``diagnostics``:
        ``model_tests`` (F statistics and critical values), ``hypotheses``,
        ``singular_values`` of the linear system on the start's subsample, ``rotation_iterations``.

    Notes
    -----
    The phases (constants in :class:`EstimatorConfig`):

    1. Robust start: MSAC over hypotheses of the eight-flow linear algorithm (vectorised
       batches, adaptive count), scored on the normalized epipolar distance (75).
    2. Basin check: the start refined on a subsample; if it puts more than 5 % of the
       points behind the camera, a hemisphere search over ``v`` (``omega`` solved in
       closed form per direction) competes with it.
    3. Noise scale (MAD, then the RMS within 3 sigma) and inliers.
    4. Refinement: Levenberg-Marquardt over ``omega`` and ``v`` on the sphere minimising
       (75) - under isotropic Gaussian flow noise the exact maximum-likelihood cost with
       the depths eliminated (the residual is the distance from the measured flow to the
       line of flows the motion allows at that point) - with mixture-model (MLESAC)
       weights. Covariance ``sigma^2 (J^T W J)^-1`` (with ``flow_error``: the spatial
       sandwich of :mod:`flowmotion.core.uncertainty`, once, at the final estimate).
    5. Model selection by nested F-tests. Counting each flow's depth as a parameter,
       rotation only (3 parameters) is nested in the planar model (8: rotation,
       translation, plane) which is nested in the general one (5 + N); the general
       model's residual sum of squares with the depths eliminated is that of (75) with
       N - 5 degrees of freedom. A simpler model is kept unless its extra residual is
       significant at ``policy.model_confidence``: rotation only gives ``pure_rotation``
       (Theorem 6: ``v`` unobservable) with ``omega`` from the rotation fit; planar gives
       ``planar`` with the two solutions of Kanatani's Appendix H converted to camera
       motion, the one that keeps every sample in front of the camera first.
    6. Basins: when the planar model is only just rejected and the solution puts points
       behind the camera, refinement from both planar solutions as well; minima within
       1.5x of the best robust cost are ``alternatives``.
    7. Depth cleanup: flows that imply a negative depth are dropped and the fit redone.
    Sign of ``v`` by positive depth (Remark 2).
    """
    if not isinstance(config, EstimatorConfig):
        raise TypeError(f"config must be a flowmotion.EstimatorConfig, got {type(config).__name__}")
    if start is not None and not isinstance(start, Egomotion):
        raise TypeError(f"start must be an Egomotion (a first pass's estimate) or None, got {type(start).__name__}")
    focal_given = check_real(focal_px, "focal_px", 0.0, lower_open=True, optional=True)
    cfg, policy, flow_error = config, config.policy, config.flow_error
    q, uu = to_rays(x, u, projection)
    n = len(q)
    perspective = projection == "perspective"
    method = METHOD
    w = np.ones(n) if weights is None else as_float_array(weights, "weights").ravel()
    if w.shape[0] != n or np.any(w < 0) or not np.all(np.isfinite(w)):
        raise ValueError("weights must be finite, non-negative, one per flow")
    finite = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(uu), axis=1)
    w = np.where(finite, w, 0.0)
    q = np.where(finite[:, None], q, 0.0)
    uu = np.where(finite[:, None], uu, 0.0)
    if np.count_nonzero(w) < MIN_GENERAL_SAMPLES:
        return egomotion_failure("degenerate", n, method, f"{np.count_nonzero(w)} usable flows; at least 8 are needed")
    focal = DEFAULT_FOCAL_PX if focal_given is None else focal_given
    if dt is not None and not (np.isfinite(dt) and dt > 0):
        raise ValueError("dt must be positive")
    rng = np.random.default_rng(cfg.seed)
    frame = 1.0 if dt is None else float(dt)
    units = Units(px=1.0 / (focal * frame), threshold_px=cfg.threshold_px, precision_px=cfg.flow_precision_px,
                  confidence=cfg.confidence, max_hypotheses=int(cfg.max_hypotheses), select_model=cfg.select_model,
                  focal=focal, policy=policy)

    if dt is None:
        est = _velocity_estimate(Rays(q, uu, perspective), w, units, cfg, rng)[0]
        est = with_flow_error(est, Rays(q, uu, perspective), w, focal, flow_error, cfg, policy)
        return mark_ambiguous(replace(est, method=method), units.px, policy)

    # Finite displacements: the passes remove the estimated inter-frame rotation exactly.
    est, R, flow = _derotation_passes(Rays(q, uu, perspective), w, units, cfg, rng, float(dt), start)
    if not est.ok:
        return replace(est, method=method)
    est = with_flow_error(est, Rays(q, flow, perspective), w, focal, flow_error, cfg, policy)
    omega_cam = -kernels.rotation_vector(R) / dt
    alternatives = tuple(replace(a, omega=-kernels.rotation_vector(R @ rotation_matrix(-(a.omega - est.omega) * dt)) / dt)
                         for a in est.alternatives)
    est = replace(est, omega=omega_cam, alternatives=alternatives, method=method)
    return mark_ambiguous(est, units.px, policy)


def _derotation_passes(rays: Rays, w, units: Units, cfg: EstimatorConfig, rng, dt: float,
                       start: Optional[Egomotion]) -> tuple:
    """With ``dt``: the passes of :func:`estimate_egomotion` on finite displacements. Each
    removes the rotation estimated so far exactly (accumulated on SO(3)) and re-estimates the
    small remainder, until it is below its own uncertainty, ``cfg.derotation_tol`` or what the
    first-order model's error makes negligible (at most ``cfg.rotation_iterations`` passes after
    the first). Returns the last pass's estimate (its diagnostics with ``rotation_iterations``),
    the scene rotation over the frame and the last derotated flow."""
    q, uu, perspective = rays.q, rays.u, rays.perspective
    rotation_iterations = cfg.rotation_iterations
    # The first pass chooses the model; the later passes refine within it.
    q2 = q + uu * dt
    if perspective:
        q2[:, 2] = 1.0
    else:
        q2 /= np.linalg.norm(q2, axis=1, keepdims=True)
    R = np.eye(3)  # scene rotation over the frame, q2 ~ R q1 + t
    reach = 1.0 + float(np.max(np.einsum("ij,ij->i", q[:, :2], q[:, :2]))) if perspective else 1.0
    est = None
    decision = None
    given = start if start is not None and start.ok and np.all(np.isfinite(start.omega)) else None
    start = None
    if given is not None:
        R = rotation_matrix(-given.omega * dt)
        v_given = -given.v if np.all(np.isfinite(given.v)) else None
        start = GivenMotion(np.zeros(3), v_given) if v_given is not None else None
    if perspective:
        x1, y1, x2, y2 = (np.ascontiguousarray(a) for a in (q[:, 0], q[:, 1], q2[:, 0], q2[:, 1]))
        flow = np.zeros_like(q)
    for it in range(max(1, rotation_iterations + 1)):
        if perspective:  # R^T q2, back on the image plane
            flow[:, 0], flow[:, 1] = kernels.derotated_flow(x1, y1, x2, y2, R, float(dt))
        else:
            q2r = q2 @ R  # R^T q2, row-wise
            flow = (q2r / np.linalg.norm(q2r, axis=1, keepdims=True) - q) / dt
        # Every pass chooses the model again on its own derotated flow (choosing once, on
        # the first pass, was measured worse: docs/estimators.md). With light_first_pass
        # the first pass only finds the rotation to remove, on a subsample.
        light = cfg.light_first_pass and it == 0 and rotation_iterations > 0 and given is None
        est, decision = _velocity_estimate(Rays(q, flow, perspective), w, units, cfg, rng,
                                           decision=decision if cfg.reuse_decision else None,
                                           start=start, light=light)
        if not est.ok:
            break
        step = -est.omega * dt  # scene rotation vector of the remainder
        R = R @ rotation_matrix(step)
        if cfg.warm_start and np.all(np.isfinite(est.v)):
            # The next pass starts where this one ended (no remaining rotation, the
            # translation direction seen from the newly derotated frame), or from the linear
            # solution on this pass's inliers, whichever a short refinement fits better.
            start = WarmStart(np.zeros(3), rotation_matrix(step).T @ -est.v, est.inliers)
        else:
            start = LinearOnInliers(est.inliers)  # the linear solution on these flows
        # Converged once the update is below half its own uncertainty, below
        # derotation_tol, or so small that the first-order model's error from it,
        # |rho|^2 (1 + |x|^2), is a small fraction of the flow's noise per frame.
        cov = est.covariance
        spread = float(np.sqrt(np.nansum(np.diag(cov)[:3]))) * dt if cov is not None else 0.0
        noise = est.sigma * dt if np.isfinite(est.sigma) else 0.0
        second_order = np.sqrt(cfg.derotation_noise_fraction * noise / reach)
        if not light and np.linalg.norm(step) < max(cfg.derotation_tol, 0.5 * spread, second_order):
            break
    if est.ok:
        est = replace(est, diagnostics={**est.diagnostics, "rotation_iterations": it + 1})
    return est, R, flow


def _velocity_estimate(rays: Rays, w, units: Units, cfg: EstimatorConfig, rng, decision=None, start=None,
                       light=False):
    """One differential estimate (flow per unit time of ``u``): the phases of
    :func:`estimate_egomotion`. With ``decision`` the model is not chosen again; ``start``
    (a start state of :mod:`.ransac`: ``WarmStart``, ``GivenMotion``, ``LinearOnInliers``;
    None: ``RansacStart``) replaces the robust start, and the basin check with it; ``light``
    stops after phase 4, refined on at most ``cfg.coarse_samples`` flows. Returns the
    estimate and the model decision."""
    q, u, perspective = rays.q, rays.u, rays.perspective
    n = len(q)
    method = METHOD
    noise_floor = cfg.noise_floor_px * units.px
    inlier_floor = cfg.inlier_floor_px * units.px
    used = w > 0

    # 1. Robust start (RANSAC unless the pass is given a start state).
    omega, v, sv, lam, hypotheses = (start if start is not None else RansacStart()).initial(rays, w, units, cfg, rng)
    if omega is None or not np.all(np.isfinite(omega)) or not np.all(np.isfinite(v)):
        return egomotion_failure("failed", n, method, "no usable hypothesis"), decision
    # Outliers are modelled as uniform over +-span, the flows' own magnitude scale.
    span = float(kernels.flow_span(np.ascontiguousarray(u[:, 0]), np.ascontiguousarray(u[:, 1]), used, 0.95)) \
        if perspective else flow_span(u, used)

    flows = PassFlows(rays, w, used, span)
    # 2. Basin check on a subsample.
    if hypotheses:
        omega, v, sv, lam = check_basin(flows, omega, v, noise_floor, inlier_floor, rng, cfg)

    diagnostics = {"hypotheses": hypotheses}
    if sv is not None:
        diagnostics["singular_values"] = sv
    iterations = cfg.final_iterations if n > cfg.small_sample else cfg.small_final_iterations
    statistics = None
    if perspective and not light:
        # 3-5 (noise scale, inliers, refinement on all flows, the model tests' sums) in one
        # compiled pass.
        (agree, sigma, tau, omega_f, v_f, r_f, J_f, B_f, inliers_f, depth_f, sigma_f, cov_f, cov_ok, rms_f,
         statistics) = kernels.general_pass(rays.x, rays.y, rays.u1, rays.u2, as_weights(w), used, vec3(omega),
                                            vec3(v), float(cfg.inlier_sigmas), int(cfg.scale_iterations),
                                            float(inlier_floor), int(iterations), float(span), MIN_GENERAL_SAMPLES,
                                            MAD_GAUSS, *PLANAR_MOMENT_MAPS)
        if not agree:
            return egomotion_failure("failed", n, method, "fewer than 8 flows agree with any motion"), decision
        fit = Fit(omega_f, v_f, r_f, J_f, B_f, inliers_f, depth_f, float(sigma_f), cov_f if cov_ok else None)
        common = {"model": "general", "sigma": fit.sigma, "residual_rms": float(rms_f), "method": method}
        return _after_general_fit(replace(flows, tau=tau), fit, units, cfg, diagnostics, common, decision, statistics)

    # 3. Noise scale and inliers.
    r = rays.residuals(omega, v)
    sigma = noise_scale(r, used, w, cfg)
    tau = max(cfg.inlier_sigmas * sigma, inlier_floor)
    if np.count_nonzero(used & (np.abs(r) <= tau)) < MIN_GENERAL_SAMPLES:
        return egomotion_failure("failed", n, method, "fewer than 8 flows agree with any motion"), decision

    # 4. Refinement on all flows (a light pass: on a subsample).
    if light:
        sub = np.flatnonzero(used)
        if len(sub) > cfg.coarse_samples:
            sub = np.sort(rng.choice(sub, cfg.coarse_samples, replace=False))
        rays_s = rays.subset(sub)
        omega, v, r_s, J, B = refine(rays_s, omega, v, w[sub], iterations=cfg.coarse_iterations, robust_scale=sigma,
                                      loss="mixture", outlier_span=span)
        return from_scene_motion(omega, v, Status.OK, inliers=used & (np.abs(rays.residuals(omega, v)) <= tau),
                                 model="general", method=method, diagnostics=diagnostics), decision
    flows = replace(flows, tau=tau)
    fit = refine_general(flows, omega, v, sigma, iterations)
    common = {"model": "general", "sigma": fit.sigma, "residual_rms": rms(fit.r, fit.inliers), "method": method}
    return _after_general_fit(flows, fit, units, cfg, diagnostics, common, decision, statistics)


def _after_general_fit(flows: PassFlows, fit: "Fit", units, cfg, diagnostics, common, decision, statistics):
    """Phases 5-7 after the general model's fit on all flows: model selection (from the
    statistics of :func:`kernels.general_pass` where given), the planar and rotation
    results, other basins, the depth cleanup; returns the estimate and the decision."""
    rays, w, method = flows.rays, flows.w, METHOD
    q, u, perspective = rays.q, rays.u, rays.perspective
    wi = w * fit.inliers
    omega_rot = res_rot = None
    if units.select_model and decision is None:
        decision, (omega_rot, res_rot) = decide_model(q, u, wi, fit, perspective, units, statistics)
    elif decision is None:
        decision = Decision("general", {})
    if decision.tests:
        diagnostics["model_tests"] = decision.tests
    common["parallax_px"] = decision.parallax_px
    if decision.model == "rotation":
        if omega_rot is None:
            omega_rot, res_rot = fit_rotation(q, u, wi, perspective)
        return rotation_result(q, fit.inliers, omega_rot, res_rot, perspective, diagnostics, common), decision
    if decision.model == "planar":
        planar = planar_solutions(q, u, wi, fit.inliers, diagnostics, method, cfg)
        if planar is not None:
            # The general model's solution stays available (last alternative): where the
            # planar model is accepted for a scene that is not quite planar, it may be the
            # right one, and a caller with a history can tell.
            general = from_scene_motion(fit.omega, fit.v, Status.OK, inliers=fit.inliers, covariance=fit.covariance,
                                        diagnostics=diagnostics, **common)
            return replace(planar, alternatives=(*planar.alternatives, general)), decision

    # 6. Other basins of the general cost (nearly planar scenes).
    basins, base_cost = planar_basins(flows, fit, decision, cfg, method)

    # 7. Depth cleanup.
    fit = drop_behind(flows, fit, cfg)
    common.update(sigma=fit.sigma, residual_rms=rms(fit.r, fit.inliers))

    # Assemble: the lowest robust cost leads; the others stay as alternatives for the
    # caller (the pipeline chooses by continuity among those that fit about as well).
    alternatives = [from_scene_motion(b.omega, b.v, Status.OK, inliers=b.inliers, covariance=b.covariance,
                                      model="general", robust_cost=b.cost, sigma=b.sigma, method=method,
                                      diagnostics={"basin": "planar-seeded"})
                    for b in sorted(basins, key=lambda b: b.cost)]
    if basins:
        diagnostics["basin_costs"] = [base_cost] + [b.cost for b in basins]
    primary = from_scene_motion(fit.omega, fit.v, Status.OK, inliers=fit.inliers, covariance=fit.covariance,
                                alternatives=alternatives, robust_cost=base_cost, diagnostics=diagnostics, **common)
    if alternatives and alternatives[0].robust_cost < base_cost:
        best = alternatives[0]
        others = (replace(primary, alternatives=()), *alternatives[1:])
        return replace(best, residual_rms=primary.residual_rms, diagnostics={**diagnostics, "basin": "planar-seeded"},
                       alternatives=others, parallax_px=decision.parallax_px), decision
    return primary, decision
