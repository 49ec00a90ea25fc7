"""Phase 5: which model explains the flows (rotation, planar, general), by nested F-tests on
the inliers' residuals and the parallax test, and the pure-rotation result.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import kernels
from ..epipolar import rotational_flow_basis
from ..planar_fit import PLANAR_MOMENT_MAPS
from .rays import as_weights, fit_rotation, kernel_columns, rms, rotation_design, vec3
from .refine import Fit
from .types import Egomotion, Status, Units, from_scene_motion, nan3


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


@dataclass(frozen=True)
class Decision:
    """The model chosen on the first pass (phase 5) and its test statistics."""

    model: str
    tests: dict


def decide_model(q, u, wi, fit: Fit, perspective, units: Units, statistics=None):
    """Phase 5: the nested F-tests of :func:`_select_model` on the inliers, and the
    parallax test (``statistics``: :func:`kernels.model_statistics` of the fit, when already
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
    model, tests = _select_model(rss, n_in, units.model_confidence, precision ** 2 * float(np.sum(wi)))
    if model != "rotation" and units.min_parallax_precisions > 0:
        # Effect size: the flow the translation explains must exceed the flow's precision.
        # Coarse-to-fine flow errs smoothly (tenths of a pixel on a rotation's displacement)
        # and a translation soaks such an error up, significantly by the F-tests, whose
        # samples are not independent.
        parallax_px = float(parallax) / units.px
        needed = units.min_parallax_precisions * units.precision_px
        tests["parallax"] = {"px": parallax_px, "needed_px": needed}
        if parallax_px < needed:
            model = "rotation"
    return Decision(model, tests), (omega_rot, res_rot)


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
