"""What the estimators return and how they are configured: :class:`Status`, :class:`Egomotion`,
:class:`PlaneGeometry`, :class:`EstimatorConfig` and the conversion from Ma's scene motion
(:func:`from_scene_motion`: the one sign change, docs/conventions.md).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Optional

import numpy as np

from .._checks import check_bool, check_integer, check_real
from ..defaults import FLOW_PRECISION_PX, THRESHOLD_PX
from ..flow_error import FlowErrorModel
from ..robust import M_ESTIMATORS
from ..status_policy import DEFAULT_POLICY, StatusPolicy


class Status(StrEnum):
    """What a frame pair's estimate is (docs/conventions.md; ``str(Status.OK) == "ok"``)."""

    OK = "ok"  # general motion, omega and v
    AMBIGUOUS = "ambiguous"  # general motion, but another minimum with a different rotation fits as well
    UNCERTAIN = "uncertain"  # general motion, but omega's uncertainty is above the run's precision (weak evidence)
    PURE_ROTATION = "pure_rotation"  # no translation detected: omega, v NaN
    PLANAR = "planar"  # the flow is that of a plane: Kanatani's closed form, two solutions
    DEGENERATE = "degenerate"  # too few usable flows, or a flow that does not explain the images (noise)
    FAILED = "failed"  # no motion explains the flows
    DUPLICATE = "duplicate"  # the second frame repeats the first (a duplicated frame): nothing measured

    @property
    def has_omega(self) -> bool:
        """Whether an estimate of this status comes with an angular velocity."""
        return self in (Status.OK, Status.AMBIGUOUS, Status.UNCERTAIN, Status.PURE_ROTATION, Status.PLANAR)


STATUSES = tuple(str(s) for s in Status)


OMEGA_STATUSES = tuple(str(s) for s in Status if s.has_omega)  # statuses that come with an omega


DEFAULT_FOCAL_PX = 500.0  # the pixel scale assumed for pixel thresholds when none is given


MIN_GENERAL_SAMPLES = 8


@dataclass(frozen=True)
class PlaneGeometry:
    """The plane of a ``planar`` estimate (Kanatani's Appendix H), camera axes of frame k.

    Attributes
    ----------
    normal : ndarray (3,)
        Unit normal of the plane ``Z = r + p X + q Y`` (towards the camera's side).
    gradient : tuple (p, q)
        Its gradient; the plane meets the optical axis at depth ``r``.
    speed_over_depth : float
        ``|V| / r``: the camera's speed over the plane's depth on the optical axis (1/s).
    in_front : float
        Share of the inliers that this interpretation puts in front of the camera.
    """

    normal: np.ndarray
    gradient: tuple
    speed_over_depth: float
    in_front: float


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
    status : Status
        ``ok``, ``ambiguous``, ``pure_rotation``, ``planar``, ``degenerate`` or ``failed``.
    inliers : ndarray (N,) of bool or None
    covariance : ndarray (6, 6) or None
        Covariance of ``(omega, v)``; the ``v`` block has rank 2 (tangent to the sphere)
        and is NaN where ``v`` is.
    alternatives : tuple of Egomotion
        Other solutions that explain the flow as well (e.g. the second planar solution).
    model : str
        The model the flow was explained by: ``general``, ``rotation``, ``planar`` (empty
        for the baselines).
    robust_cost : float
        Cauchy cost of the epipolar residuals of this solution (comparable between a
        solution and its alternatives; NaN where not computed).
    sigma : float
        Robust noise scale of the epipolar distance, units of the flow.
    residual_rms : float
        RMS residual over the inliers, units of the flow (per unit time).
    plane : PlaneGeometry or None
        The plane of a planar interpretation.
    omega_gap : float
        Largest ``|omega_alt - omega|`` over the competing minima that made the estimate
        ``ambiguous`` (NaN otherwise).
    parallax_px : float
        The flow the translation explains beyond the rotation (median over the inliers, pixels
        per frame), as the model tests measured it: the evidence of
        :meth:`flowmotion.core.status_policy.StatusPolicy.parallax_needed_px` (NaN where that
        test was not made: a rotation by the F-tests alone, the baselines).
    message : str
        Why an estimate is ``degenerate`` or ``failed``.
    structure : flowmotion.core.scale.PairStructure or None
        The scene's inverse depths this solution implies (units of its step length), set by
        the pipeline's pair stage for the relative scale between pairs; None elsewhere.
    diagnostics : dict
        Method-specific numbers for a reader (singular values, eigenvalues, model tests);
        never needed to use the result.
    method : str
    """

    omega: np.ndarray
    v: np.ndarray
    status: Status
    inliers: Optional[np.ndarray] = None
    covariance: Optional[np.ndarray] = None
    alternatives: tuple = ()
    model: str = ""
    robust_cost: float = float("nan")
    sigma: float = float("nan")
    residual_rms: float = float("nan")
    plane: Optional[PlaneGeometry] = None
    omega_gap: float = float("nan")
    message: str = ""
    diagnostics: dict = field(default_factory=dict)
    method: str = ""
    structure: Optional[object] = None
    parallax_px: float = float("nan")  # last: the fields before keep their positions

    def __post_init__(self):
        object.__setattr__(self, "status", Status(self.status))

    @property
    def ok(self) -> bool:
        """Whether ``omega`` is available (status ``ok``, ``ambiguous``, ``uncertain``, ``pure_rotation`` or ``planar``)."""
        return self.status.has_omega

    @property
    def candidates(self) -> tuple:
        """This solution and its alternatives, in the estimator's order."""
        return (self, *self.alternatives)


def nan3() -> np.ndarray:
    return np.full(3, np.nan)


def egomotion_failure(status: str, n: int, method: str, message: str) -> Egomotion:
    """A ``degenerate`` or ``failed`` result for ``n`` flows: NaN motion, no inliers, the reason."""
    return Egomotion(nan3(), nan3(), status, np.zeros(n, bool), message=message, method=method)


def from_scene_motion(omega_scene, v_scene, status, **fields) -> Egomotion:
    """Camera motion from Ma's scene motion ``(omega, v)``: the one sign change.

    ``v`` is normalized (NaN when it has no direction); ``fields`` are the other
    :class:`Egomotion` attributes.
    """
    v = np.asarray(v_scene, dtype=float)
    norm = np.linalg.norm(v)
    v = -v / norm if np.isfinite(norm) and norm > 0 else nan3()
    if "alternatives" in fields:
        fields["alternatives"] = tuple(fields["alternatives"])
    return Egomotion(-np.asarray(omega_scene, dtype=float), v, status, **fields)


def omega_sigma_px(est: Egomotion, dt: float, focal_px: float) -> float:
    """The image motion that ``est``'s angular-velocity uncertainty stands for (pixels per frame).

    ``sqrt(trace(S)) * dt * focal_px`` with ``S`` the omega block of the covariance (rad^2/s^2):
    the RMS length of omega's error over the frame interval, as the displacement it causes
    near the image centre. Infinite without a covariance.
    """
    cov = est.covariance
    if cov is None:
        return float("inf")
    trace = float(np.trace(cov[:3, :3]))
    return float(np.sqrt(trace)) * dt * focal_px if np.isfinite(trace) and trace >= 0 else float("inf")


@dataclass(frozen=True)
class EstimatorConfig:
    """The settings of :func:`estimate_egomotion`, in one place: what a user tunes (the first
    group), the status rules it applies, the flow's error model, and the constants of its phases.

    Pixel quantities are per frame (per unit time of the flow when ``dt`` is not given)
    and are converted with ``focal_px``. The defaults were set by the measurements in
    docs/estimators.md and docs/accuracy.md.

    Attributes
    ----------
    threshold_px : float
        RANSAC inlier threshold on the epipolar distance, pixels per frame (per unit time
        of ``u`` when ``dt`` is not given). The final inlier threshold adapts: 3 robust
        sigmas of the residuals.
    confidence : float
        Adaptive RANSAC stopping: hypotheses until the chance of having missed an
        all-inlier sample is below ``1 - confidence``, at most ``max_hypotheses``.
    select_model : bool
        Model selection by nested F-tests between the general, rotation-only and planar
        models (:func:`flowmotion.core.status_policy.choose_model`); False: always general.
    flow_precision_px : float
        Floor of the noise scale in the model tests, pixels per frame (per unit time of ``u``
        when ``dt`` is not given): real flow fields have errors that are smooth and
        correlated over the image, so a residual below this precision is not evidence for
        the more complex model.
    seed : int or None
        Random seed of the sampler (reproducible by default; None: fresh entropy, a different
        draw each call).
    policy : StatusPolicy
        The status rules (:mod:`flowmotion.core.status_policy`): the model tests' level and
        parallax, and ``ambiguity_px`` - a general-motion estimate is ``ambiguous`` when
        another local minimum of the cost (in ``alternatives``, robust cost within
        ``basin_cost_ratio``) has an angular velocity that differs by more than
        ``ambiguity_px / focal_px`` rad per frame (``dt``; per unit time without it) - a
        rotation about an axis in the image plane that moves the image centre by that many
        pixels: the flow does not decide between them.
    flow_error : FlowErrorModel or None
        How the flow's errors are correlated over the image, and the calibration of the
        covariance (:mod:`flowmotion.core.uncertainty`; the pipeline passes its flow
        method's). The reported ``covariance`` is then the spatial sandwich
        ``kappa^2 H^-1 M H^-1`` at the final estimate. None: independent samples,
        ``sigma^2 (J^T W J)^-1``. It never changes the estimate itself.
    max_hypotheses : int
        RANSAC hypotheses at most.
    ransac_batch : int
        Minimal-sample hypotheses solved per vectorised call (phase 1).
    ransac_score_samples : int
        Flows (weighted draw) that score every hypothesis (phase 1).
    basin_samples : int
        Flows refined from the start to check its basin (phase 2).
    basin_iterations : int
        Levenberg-Marquardt iterations of that check.
    behind_fraction : float
        A solution that puts more than this share of the points behind the camera (for
        either sign of v) is in a wrong basin of the cost (phases 2 and 6).
    global_samples, global_directions, global_iterations : int
        The hemisphere search that replaces a start in a wrong basin: flows, grid
        directions and refinement iterations (phase 2).
    noise_floor_px : float
        Floor of the robust noise scale (phase 3).
    inlier_floor_px : float
        Floor of the inlier threshold ``tau = max(inlier_sigmas * sigma, inlier_floor)``.
    inlier_sigmas : float
        Inliers are within this many noise scales (phase 3).
    scale_iterations : int
        Re-estimations of the noise scale from the residuals within ``inlier_sigmas``.
    final_iterations, small_final_iterations, small_sample : int
        LM iterations on all flows (phase 4); ``small_final_iterations`` when there are at
        most ``small_sample`` flows.
    small_cleanup_iterations : int
        LM iterations of the depth cleanup (phase 7) on at most ``small_sample`` flows.
    cauchy_c : float
        Cauchy constant (in noise scales) of the robust cost that compares minima.
    basin_cost_ratio : float
        Minima within this factor of the best robust cost are alternatives (phase 6).
    marginal_planar_ratio : float
        The planar model counts as only just rejected when its F statistic is below this
        multiple of the critical value: then its two solutions seed other basins (phase 6).
    basin_seed_iterations : int
        LM iterations from each seed.
    behind_drop_fraction : float
        When at most this share of the inliers is behind the camera they are dropped
        without re-fitting (phase 7).
    diagnostic_samples : int
        Flows whose 9-column linear system gives the singular-value diagnostics.
    planar_tol : float
        Relative convergence tolerance of the robust planar fit (planar model).
    derotation_tol : float
        With ``dt``: the derotation passes stop once the remaining rotation is below this
        (rad per frame) or below half its own uncertainty.
    derotation_noise_fraction : float
        With ``dt``: the passes also stop once the first-order model's error from the
        remaining rotation, ``|rho|^2 (1 + |x|^2_max)``, is below this fraction of the flow's
        noise per frame (0: off).
    rotation_iterations : int
        With ``dt``: derotation passes after the first, at most.
    light_first_pass : bool
        With ``dt``: the first pass only finds the rotation to remove (start, basin check
        and ``coarse_iterations`` of LM on ``coarse_samples`` flows), the model is chosen
        on the derotated flow.
    coarse_samples, coarse_iterations : int
    warm_start : bool
        The passes after the first start from the previous pass's solution or from the
        linear solution on its inliers, whichever ``start_iterations`` of LM on
        ``coarse_samples`` flows fit better (else always from the linear solution).
    start_iterations : int
    reuse_decision : bool
        Keep the first pass's model for the later passes (False: every pass decides on its
        own derotated flow, as measured best).
    local_optimization : int
        RANSAC: the best this-many hypotheses are refined by iterated linear fits on the
        score samples within the threshold (LO-RANSAC; 0: off).
    """

    threshold_px: float = THRESHOLD_PX
    confidence: float = 0.999
    select_model: bool = True
    flow_precision_px: float = FLOW_PRECISION_PX
    seed: Optional[int] = 0
    policy: StatusPolicy = DEFAULT_POLICY
    flow_error: Optional[FlowErrorModel] = None
    max_hypotheses: int = 256
    ransac_batch: int = 256
    ransac_score_samples: int = 128
    basin_samples: int = 150
    basin_iterations: int = 8
    behind_fraction: float = 0.05
    global_samples: int = 100
    global_directions: int = 100
    global_iterations: int = 6
    noise_floor_px: float = 0.005
    inlier_floor_px: float = 0.015
    inlier_sigmas: float = 3.0
    scale_iterations: int = 3
    final_iterations: int = 5
    small_final_iterations: int = 12
    small_sample: int = 150
    small_cleanup_iterations: int = 10
    cauchy_c: float = M_ESTIMATORS["cauchy"]
    basin_cost_ratio: float = 1.5
    marginal_planar_ratio: float = 10.0
    basin_seed_iterations: int = 6
    behind_drop_fraction: float = 0.01
    diagnostic_samples: int = 100
    planar_tol: float = 1e-6
    derotation_tol: float = 1e-7
    derotation_noise_fraction: float = 0.01
    rotation_iterations: int = 3
    light_first_pass: bool = True
    coarse_samples: int = 500
    coarse_iterations: int = 8
    warm_start: bool = False
    start_iterations: int = 3
    reuse_decision: bool = False
    local_optimization: int = 0

    def __post_init__(self):
        if not isinstance(self.policy, StatusPolicy):
            raise TypeError(f"policy must be a flowmotion.core.status_policy.StatusPolicy, got {type(self.policy).__name__}")
        if self.flow_error is not None and not isinstance(self.flow_error, FlowErrorModel):
            raise TypeError(f"flow_error must be a flowmotion.FlowErrorModel or None, got {type(self.flow_error).__name__}")
        check_integer(self.seed, "seed", 0, optional=True)
        for name, (kind, low, high, low_open, high_open) in _CONFIG_RULES.items():
            value = getattr(self, name)
            if kind == "bool":
                check_bool(value, name)
            elif kind == "int":
                check_integer(value, name, low, high)
            else:
                check_real(value, name, low, high, lower_open=low_open, upper_open=high_open)


    def with_seed(self, seed: Optional[int]) -> "EstimatorConfig":
        """This configuration with another ``seed`` (checked); the other fields, checked when it
        was made, are not checked again (the pipeline's per-pair copy: ``replace`` re-checks
        every field, about 50 us)."""
        check_integer(seed, "seed", 0, optional=True)
        out = copy.copy(self)
        object.__setattr__(out, "seed", seed)
        return out


# EstimatorConfig's numbers and switches: kind, bounds and whether each bound is open
# (tests/test_egomotion.py checks that every field but seed, policy and flow_error has a rule).
_COUNTS = ("max_hypotheses", "ransac_batch", "ransac_score_samples", "basin_samples", "global_samples",
           "global_directions", "small_sample", "coarse_samples", "diagnostic_samples")
_ITERATIONS = ("basin_iterations", "global_iterations", "scale_iterations", "final_iterations",
               "small_final_iterations", "small_cleanup_iterations", "basin_seed_iterations", "rotation_iterations",
               "coarse_iterations", "start_iterations", "local_optimization")
_CONFIG_RULES = {
    **{name: ("int", 1, None, False, False) for name in _COUNTS},
    **{name: ("int", 0, None, False, False) for name in _ITERATIONS},
    **{name: ("bool", None, None, False, False) for name in ("select_model", "light_first_pass", "warm_start",
                                                             "reuse_decision")},
    **{name: ("real", 0.0, None, True, False) for name in ("threshold_px", "flow_precision_px", "inlier_sigmas",
                                                           "cauchy_c", "marginal_planar_ratio", "planar_tol")},
    **{name: ("real", 0.0, None, False, False) for name in ("noise_floor_px", "inlier_floor_px", "derotation_tol",
                                                            "derotation_noise_fraction")},
    **{name: ("real", 0.0, 1.0, False, False) for name in ("behind_fraction", "behind_drop_fraction")},
    "confidence": ("real", 0.0, 1.0, True, True),
    "basin_cost_ratio": ("real", 1.0, None, False, False),
}


DEFAULT_CONFIG = EstimatorConfig()


@dataclass(frozen=True)
class Units:
    """The settings of one call, with pixels per frame converted to flow units."""

    px: float  # one pixel per frame in flow units
    threshold_px: float
    precision_px: float
    confidence: float
    max_hypotheses: int
    select_model: bool
    focal: float
    policy: StatusPolicy = DEFAULT_POLICY
