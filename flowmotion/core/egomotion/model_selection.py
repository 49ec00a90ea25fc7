"""Phase 5: the evidence for which model explains the flows (rotation, planar, general) - the
residual sums of the three models on the inliers and the translation's parallax - for the
status policy's tests (:func:`flowmotion.core.status_policy.choose_model`), and the
pure-rotation result.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import kernels
from ..epipolar import rotational_flow_basis
from ..planar_fit import PLANAR_MOMENT_MAPS
from ..status_policy import ModelEvidence, choose_model
from .rays import as_weights, fit_rotation, kernel_columns, rms, rotation_design, vec3
from .refine import Fit
from .types import Egomotion, Status, Units, from_scene_motion, nan3


@dataclass(frozen=True)
class Decision:
    """The model chosen on the first pass (phase 5) and its test statistics."""

    model: str
    tests: dict
    parallax_px: float = float("nan")  # the parallax test's measurement (NaN where it was not made)


def decide_model(q, u, wi, fit: Fit, perspective, units: Units, statistics=None):
    """Phase 5: the evidence for the model tests on the inliers (residual sums of the three
    models, the translation's parallax), decided by
    :func:`flowmotion.core.status_policy.choose_model` (``statistics``: :func:`kernels.model_statistics` of the fit, when already
    computed). Returns the decision and the rotation-only fit (scene omega, residual norms)
    that the tests made."""
    n_in = int(np.count_nonzero(fit.inliers))
    wi = as_weights(wi)
    if perspective:
        if statistics is None:
            statistics = kernels.model_statistics(*kernel_columns(q, u), wi, fit.r, vec3(fit.omega), fit.inliers,
                                                  *PLANAR_MOMENT_MAPS)
        rss_general, omega_rot, res_rot, rss_rotation, _, rss_planar, planar_ok, parallax = statistics
        rss = {"general": float(rss_general), "rotation": float(rss_rotation)}
        if planar_ok:
            rss["planar"] = float(rss_planar)
    else:
        omega_rot, res_rot = fit_rotation(q, u, wi, perspective)
        rss = {"general": float(wi @ (fit.r * fit.r)), "rotation": float(wi @ (res_rot * res_rot))}
        G, b = rotation_design(q, u, perspective)
        left = np.linalg.norm(b - G @ fit.omega, axis=1)
        parallax = float(np.median(left[fit.inliers])) if fit.inliers.any() else 0.0
    precision = units.precision_px * units.px
    evidence = ModelEvidence(n_inliers=n_in, rss_general=rss["general"], rss_rotation=rss["rotation"],
                             rss_planar=rss.get("planar"), rss_floor=precision ** 2 * float(np.sum(wi)),
                             parallax_px=float(parallax) / units.px, flow_precision_px=units.precision_px)
    model, tests = choose_model(evidence, units.policy)
    parallax_tested = tests.get("parallax", {}).get("px", float("nan"))
    return Decision(model, tests, parallax_tested), (omega_rot, res_rot)


def rotation_result(q, inliers, omega_rot, res_rot, perspective, diagnostics, common) -> Egomotion:
    """A ``pure_rotation`` estimate from the rotation-only fit, with its covariance."""
    n_in = int(inliers.sum())
    cov = np.full((6, 6), np.nan)
    G = rotational_flow_basis(q[inliers], perspective).reshape(-1, 3)
    per_axis = np.sum(res_rot[inliers] ** 2) / max(2 * n_in - 3, 1)
    try:
        cov[:3, :3] = np.linalg.inv(G.T @ G) * per_axis
    except np.linalg.LinAlgError:
        pass
    fields = {**common, "model": "rotation", "residual_rms": rms(res_rot, inliers)}
    return from_scene_motion(omega_rot, nan3(), Status.PURE_ROTATION, inliers=inliers, covariance=cov,
                             diagnostics=diagnostics, **fields)
