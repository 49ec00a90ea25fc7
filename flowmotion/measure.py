"""The pure per-pair stage: flow, samples, region analysis and every candidate motion of one
frame pair.

:func:`measure_pair` depends only on the two frames, the camera and the settings (random
sampling is seeded from the run's seed and the pair's frame index), so pairs can be
measured in any order, on any thread, process or machine, and give the same result. The
choice among the candidates needs the neighbouring pairs and is the tracker's
(:mod:`flowmotion.track`).

Per pair:

1. contrast stretch of dark or flat frames (one gain for both);
2. the backward field (second frame to first) of the forward-backward check (default DIS
   ultrafast, :mod:`flowmotion.samples`);
3. one pass of the chosen flow method, samples weighted by the forward-backward error, and
   the ego-motion on them (:func:`flowmotion.estimate_egomotion` or a baseline), with every
   competing solution kept in ``alternatives``;
4. ``prewarp="auto"`` (default): when that estimate's rotation moves the image by more than
   ``prewarp_min_px`` and every competing minimum agrees on it, a second pass on the pair
   derotated by it - the second frame resampled by ``K R^T K^-1``, so that the flow only has
   the translation and the estimate's error left to find - kept when it fits its flow at
   least as well. ``prewarp="pilot"`` instead derotates the pair up front by a *pilot*
   estimate from the backward field alone: always one pass, less accurate (docs/accuracy.md);
5. Kanatani's analysis of every region, in one batched fit;
6. optionally the second frame JPEG-encoded for the recording.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Optional

import numpy as np

from .config import DEFAULTS
from .timing import stage
from .core.egomotion import DEFAULT_CONFIG, Egomotion, EstimatorConfig, Status, egomotion_failure, estimate_egomotion, omega_sigma_px
from .core.status_policy import DEFAULT_POLICY, StatusPolicy
from .core.lie import exp_so3
from .core.scale import (BRIDGE_MAX_DEPTH_CHANGE, PairStructure, StructureSolution, cell_centres_px, pair_structure,
                         rotation_transport)
from .flow import (FLOW_METHODS, FlowMethod, added_flow_method, create_flow, flow_error_model, grey_statistics,
                   install_flow_method, stretch_contrast)
from .io.camera import Camera
from .io.video import Frame
from .regions import RegionAnalysis, analyse_regions
from .samples import (FB_CHECKS, FlowSamples, Sampler, backward_field_method,
                      photometric_agreement, warp_second_frame)
from .errors import OptionsError, SourceError, TimestampsError

__all__ = ["MeasureSettings", "PairMeasurement", "measure_pair", "measure_with_settings", "use_settings",
           "ESTIMATORS", "register_estimator",
           "rotation_prewarp", "derotation_warp", "PREWARP_AGREEMENT_PX", "PILOT_SAMPLES"]

PREWARP_AGREEMENT_PX = 4.0  # competing minima of the pilot must predict the derotation warp to within this (px)
REFINE_AGREEMENT_PX = 2.0  # --prewarp auto: the same for a first pass's estimate
PREWARP_MODES = ("auto", "pilot", "off")
# --prewarp auto also derotates a pair whose translation explains less than this much flow
# (median over the inliers, px per frame), when its rotation moves the image by at least
# WEAK_PARALLAX_MIN_ROTATION_PX: that pass decides whether the translation is real.
WEAK_PARALLAX_PX = 0.5
WEAK_PARALLAX_MIN_ROTATION_PX = 1.0
PILOT_SAMPLES = 400  # correspondences of the pilot estimate (from the backward field)
PILOT_FLOW = "dis-ultrafast"  # the pilot estimate's flow method (its backward field)
# The pilot only predicts the rotation to warp by (a few pixels of error are the flow's to
# find) and whether competing minima disagree: fewer hypotheses and passes than a pair's
# own estimate.
PILOT_CONFIG = EstimatorConfig(max_hypotheses=128, local_optimization=2, rotation_iterations=1,
                               light_first_pass=True, warm_start=True, final_iterations=4)


# --------------------------------------------------------------------------- estimators
def estimator_config(s: "MeasureSettings", seed: int, pilot: bool = False) -> EstimatorConfig:
    """The run's estimator configuration (:attr:`MeasureSettings.estimator_base`, or the pilot's)
    with a pair's ``seed``."""
    return (s.pilot_base if pilot else s.estimator_base).with_seed(seed)


def _run_estimator_config(s: "MeasureSettings", base: EstimatorConfig, covariance: bool) -> EstimatorConfig:
    """``base`` with the run's estimator settings and status policy and, with ``covariance``, the
    flow method's error model (:func:`flowmotion.flow.flow_error_model`)."""
    return replace(base, threshold_px=s.threshold_px, flow_precision_px=s.flow_precision_px, seed=s.seed,
                   policy=s.policy, flow_error=flow_error_model(s.flow) if covariance else None)


def _flowmotion(x, u, dt, weights, focal_px, s: "MeasureSettings", seed, start=None) -> Egomotion:
    return estimate_egomotion(x, u, dt=dt, weights=weights, focal_px=focal_px, config=estimator_config(s, seed),
                              start=start)


def _linear(x, u, dt, weights, focal_px, s, seed, start=None) -> Egomotion:
    from .core.egomotion import egomotion_linear

    return egomotion_linear(x, u)


def _heeger_jepson(x, u, dt, weights, focal_px, s, seed, start=None) -> Egomotion:
    from .core.baselines import egomotion_heeger_jepson

    return egomotion_heeger_jepson(x, u)


def _opencv(x, u, dt, weights, focal_px, s, seed, start=None) -> Egomotion:
    from .core.baselines import egomotion_opencv

    return egomotion_opencv(x, u, dt=dt, focal_px=focal_px, threshold_px=s.threshold_px)


# name -> f(x, u, dt, weights, focal_px, settings, seed, start=None) -> Egomotion (camera motion, per
# second); ``start``: the pair's estimate from a first pass, for a second, derotated one
ESTIMATORS: dict[str, Callable] = {"flowmotion": _flowmotion, "linear": _linear, "heeger_jepson": _heeger_jepson,
                                   "opencv": _opencv}


_BUILT_IN_ESTIMATORS = dict(ESTIMATORS)  # the estimators every process has once flowmotion.measure is imported


def register_estimator(name: str, estimator: Callable) -> None:
    """Add an estimator ``f(x, u, dt, weights, focal_px, settings, seed, start=None) -> Egomotion``."""
    if not isinstance(name, str) or not name.strip():
        raise TypeError(f"name must be a non-empty string, got {name!r}")
    if not callable(estimator):
        raise TypeError(f"estimator must be a callable, got {estimator!r}")
    ESTIMATORS[name] = estimator


def _added_estimator(name: str) -> Optional[tuple]:
    """``(name, estimator)`` when ``name`` was registered after flowmotion was imported (what a
    worker process does not have), else None."""
    estimator = ESTIMATORS.get(name)
    return None if estimator is None or _BUILT_IN_ESTIMATORS.get(name) is estimator else (name, estimator)


# --------------------------------------------------------------------------- settings and result
@dataclass(frozen=True)
class MeasureSettings:
    """Everything a pair's measurement depends on besides its two frames (picklable).

    Attributes
    ----------
    camera : Camera
        Intrinsics of the frames as they are measured (after any resize).
    flow : str
        Flow method (:data:`flowmotion.flow.FLOW_METHODS`).
    fb_check : str
        Forward-backward check (:data:`flowmotion.samples.FB_CHECKS`).
    estimator : str
        :data:`ESTIMATORS` key.
    regions : tuple of Region
    max_samples, threshold_px, flow_precision_px, fb_threshold_px
        As in :class:`flowmotion.RunOptions` (``fb_threshold_px`` None: the check's own).
    policy : StatusPolicy
        The status rules (:mod:`flowmotion.core.status_policy`; ``--ambiguity-px`` is its field):
        the pair stage's duplicate and photometric tests, the estimator's, and the doubt that
        makes an escalating check measure again.
    prewarp : {"auto", "pilot", "off"}
        ``auto``: a pass on the frames as they are and, when its estimate's rotation moves the
        image by more than ``prewarp_min_px``, a second on the pair derotated by it (kept when
        it fits at least as well); ``pilot``: always one pass, on the pair derotated by the
        pilot estimate of the backward field (faster on fast turns, less accurate:
        docs/accuracy.md); ``off``: one pass on the frames as they are.
    prewarp_min_px : float
    seed : int
    jpeg_quality : int or None
        Encode the second frame for the recording at this quality (None: no image).
    jpeg_every, jpeg_origin : int
        Only frames whose index is ``jpeg_origin`` plus a multiple of ``jpeg_every``.
    estimator_base, pilot_base
        Not given: the estimator's configuration for this run's settings (:func:`estimator_config`
        adds a pair's seed), and the pilot estimate's.
    added_flow, added_estimator
        Not given: the flow method's and the estimator's registry entries when they were
        registered in this process after flowmotion was imported
        (:func:`flowmotion.flow.register_flow_method`, :func:`register_estimator`), so that a
        worker process (``--jobs N``, a Dask worker) that unpickles these settings measures with
        them too (:func:`measure_pair` installs them there). Their functions must pickle: a
        function defined at the top level of an importable module does, by reference (the
        workers import that module); Dask pickles a ``__main__`` function or a closure by value.
    """

    camera: Camera
    flow: str = DEFAULTS["flow"]
    fb_check: str = DEFAULTS["fb_check"]
    estimator: str = DEFAULTS["estimator"]
    regions: tuple = ()
    max_samples: int = DEFAULTS["max_samples"]
    threshold_px: float = DEFAULTS["threshold_px"]
    flow_precision_px: float = DEFAULTS["flow_precision_px"]
    fb_threshold_px: Optional[float] = None
    policy: StatusPolicy = DEFAULT_POLICY
    prewarp: str = DEFAULTS["prewarp"]
    prewarp_min_px: float = DEFAULTS["prewarp_min_px"]
    seed: int = DEFAULTS["seed"]
    jpeg_quality: Optional[int] = None
    jpeg_every: int = 1
    jpeg_origin: int = 0
    added_flow: Optional[FlowMethod] = field(default=None, init=False, repr=False, compare=False)
    added_estimator: Optional[tuple] = field(default=None, init=False, repr=False, compare=False)
    estimator_base: Optional[EstimatorConfig] = field(default=None, init=False, repr=False, compare=False)
    pilot_base: Optional[EstimatorConfig] = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.flow not in FLOW_METHODS:
            raise OptionsError(f"unknown flow method {self.flow!r}; choose from {', '.join(FLOW_METHODS)}")
        backward_field_method(self.fb_check, self.flow)  # raises for an unknown check
        if self.estimator not in ESTIMATORS:
            raise OptionsError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {self.estimator!r}")
        if self.prewarp not in PREWARP_MODES:
            raise OptionsError(f"prewarp must be one of {', '.join(PREWARP_MODES)}, got {self.prewarp!r}")
        if not isinstance(self.policy, StatusPolicy):
            raise OptionsError(f"policy must be a StatusPolicy, got {type(self.policy).__name__}")
        object.__setattr__(self, "added_flow", added_flow_method(self.flow))
        object.__setattr__(self, "added_estimator", _added_estimator(self.estimator))
        # made once per run, not per pair (each EstimatorConfig checks its fields)
        object.__setattr__(self, "estimator_base", _run_estimator_config(self, DEFAULT_CONFIG, covariance=True))
        object.__setattr__(self, "pilot_base", _run_estimator_config(self, PILOT_CONFIG, covariance=False))

    def _added_functions(self) -> list:
        return _added_functions(self.flow, self.estimator, self.added_flow, self.added_estimator)

    @property
    def registered(self) -> dict:
        """The flow method and estimator registered after import, as ``module.name`` of their
        functions (summary.json's ``registered``): {} with the built-in ones."""
        return {key: _function_name(function) for key, _, function, _, _ in self._added_functions()}

    def imported_functions(self) -> list:
        """``(what, module, qualname)`` of the added functions that pickle by reference (defined
        at the top level of a module, not ``__main__``): what a Dask worker must be able to
        import (:func:`flowmotion.batch.run_batch` checks it)."""
        return [(what, module, name) for _, what, _, module, name in self._added_functions()
                if _by_reference(module, name)]

    def check_worker_processes(self) -> None:
        """Raise :class:`~flowmotion.errors.OptionsError` unless worker processes started from
        flowmotion's fork server (``--jobs N``) can load the added flow method and estimator:
        they unpickle a function by its module and name, so it must be defined at the top
        level of an importable module - not in the script run as ``__main__`` (which the
        workers do not run), nor inside a function, nor a lambda. (Dask pickles such
        functions by value; a function of a module by reference: a cluster's workers must
        import that module, docs/extending.md.)"""
        for _, what, function, module, name in self._added_functions():
            if not _by_reference(module, name):
                where = "the script run as __main__" if module == "__main__" else f"{module}: {name or function!r}"
                raise OptionsError(f"the {what} is defined in {where}: --jobs N worker processes cannot load it; "
                                   f"define it at the top level of an importable module, or measure with --jobs 1 "
                                   f"(RunOptions(jobs=1))")


def registered_names(flow: str, estimator: str) -> dict:
    """What a run with flow method ``flow`` and estimator ``estimator`` records as summary.json's
    ``registered`` in this process now (:attr:`MeasureSettings.registered`): batch compares it
    with a completed run's before skipping it (the same name may be another function)."""
    added = _added_functions(flow, estimator, added_flow_method(flow), _added_estimator(estimator))
    return {key: _function_name(function) for key, _, function, _, _ in added}


def _added_functions(flow: str, estimator: str, added_flow: Optional[FlowMethod], added_estimator: Optional[tuple]) -> list:
    """``(key, what, function, module, qualname)`` of an added flow method's factory and an added
    estimator (none for built-in ones)."""
    out = []
    for key, what, function in (("flow", f"flow method {flow!r}", added_flow.factory if added_flow else None),
                                ("estimator", f"estimator {estimator!r}", added_estimator[1] if added_estimator else None)):
        if function is not None:
            out.append((key, what, function, getattr(function, "__module__", None), getattr(function, "__qualname__", "")))
    return out


def _function_name(function) -> str:
    return f"{getattr(function, '__module__', None)}.{getattr(function, '__qualname__', '') or repr(function)}"


def _by_reference(module: Optional[str], qualname: str) -> bool:
    """Whether a function of ``module`` named ``qualname`` pickles by its name (a top-level
    function of an importable module) rather than not at all or by value."""
    return module not in (None, "__main__") and bool(qualname) and "<" not in qualname


@dataclass(frozen=True)
class PairMeasurement:
    """What one frame pair k -> k+1 shows, before any choice that needs other pairs.

    Attributes
    ----------
    index, next_index : int
        Input frame numbers of the pair's first and second frame.
    t, dt : float
        Time of the first frame and the interval to the second, s.
    samples : FlowSamples
        Pixel positions, displacements (pixels per frame, in the second frame's own pixels
        even when the flow was measured on a pre-warped pair) and weights.
    estimate : Egomotion
        Camera motion per second, with every competing solution in ``alternatives``.
    regions : RegionAnalysis
    flow_pass : int
        1: flow measured on the frames as they are; 2: on the pair derotated by the pilot.
    pilot_omega : ndarray (3,)
        The pilot estimate's angular velocity (rad/s; NaN without a pilot).
    image : bytes or None
        The second frame as JPEG (for the recording).
    timings : dict
        CPU seconds of the measuring thread spent in ``flow`` (all flow calls, the pre-warp's
        resampling included), ``samples``, ``egomotion`` (the pilot included), ``regions``
        (the photometric check included), ``encode``.
    """

    index: int
    next_index: int
    t: float
    dt: float
    samples: FlowSamples
    estimate: Egomotion
    regions: RegionAnalysis
    flow_pass: int = 1
    pilot_omega: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    image: Optional[bytes] = None
    timings: dict = field(default_factory=dict)
    content_dt: Optional[float] = None  # s between the images compared, when the first frame repeats earlier ones
    content_index: Optional[int] = None  # the frame whose image the first frame repeats (then)
    fb_check: str = ""  # the forward-backward check the estimate was made with (an escalating check's own or its full one)
    saturated_share: float = 0.0  # the larger share of the two frames' pixels at 255 (StatusPolicy.max_saturated_share)
    grey_levels: float = 255.0  # the smaller of the two frames' 0.5-99.5 percentile ranges (StatusPolicy.min_grey_levels)

    @property
    def interval(self) -> float:
        """Seconds of camera motion the pair's flow shows: ``dt``, or more when its first
        frame duplicates the frames before it (:meth:`retimed`)."""
        return self.dt if self.content_dt is None else self.content_dt

    @property
    def first_image_index(self) -> int:
        """The frame the pair's first image was taken at: ``index``, or the frame that a
        duplicated first frame repeats (:meth:`retimed`)."""
        return self.index if self.content_index is None else self.content_index

    def retimed(self, content_dt: float, content_index: Optional[int] = None) -> "PairMeasurement":
        """The measurement of a pair whose first image was taken ``content_dt`` s before the
        second (its first frame repeats earlier ones): every rate (angular velocity, flow
        parameters, residuals per second, their covariance) scaled by ``dt / content_dt``;
        pixel quantities and the heading stay. ``dt`` (the rows' interval) stays."""

        scale = self.dt / content_dt
        return replace(self, estimate=retime_egomotion(self.estimate, scale), regions=self.regions.retimed(scale),
                       pilot_omega=self.pilot_omega * scale, content_dt=float(content_dt),
                       content_index=content_index)


def retime_egomotion(est: Egomotion, scale: float) -> Egomotion:
    """``est`` with its rates multiplied by ``scale`` (the flow's time unit changed):
    ``omega``, the omega rows and columns of the covariance, ``sigma``, ``residual_rms``, the
    plane's speed over depth, the alternatives'; the unit heading is unchanged."""

    cov = est.covariance
    if cov is not None:
        S = np.diag([scale] * 3 + [1.0] * 3)
        cov = S @ cov @ S
    plane = est.plane
    if plane is not None:
        plane = replace(plane, speed_over_depth=plane.speed_over_depth * scale)
    return replace(est, omega=est.omega * scale, covariance=cov, sigma=est.sigma * scale,
                   residual_rms=est.residual_rms * scale, plane=plane, omega_gap=est.omega_gap * scale,
                   alternatives=tuple(retime_egomotion(a, scale) for a in est.alternatives))


# --------------------------------------------------------------------------- the pre-warp
def rotation_prewarp(camera: Camera, omega, dt: float, min_px: float = DEFAULTS["prewarp_min_px"]) -> Optional[np.ndarray]:
    """The homography ``K R^T K^-1`` (pixels of the first frame to the second) of the camera
    rotation ``R = exp(omega dt)`` (``omega``: camera angular velocity, rad/s), or None when
    there is no prediction or it moves no image corner or the centre by more than ``min_px``
    pixels (then the flow method is run on the frames as they are). Lens distortion is
    ignored: the warp is only a prediction that the flow then corrects."""
    if omega is None or not np.all(np.isfinite(omega)):
        return None
    K = camera.K
    H = K @ exp_so3(np.asarray(omega, float) * dt).T @ np.linalg.inv(K)
    w, h = camera.width, camera.height
    pts = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1], [camera.cx, camera.cy, 1]], float)
    moved = pts @ H.T
    if np.any(moved[:, 2] <= 0):
        return None
    shift = np.linalg.norm(moved[:, :2] / moved[:, 2:3] - pts[:, :2], axis=1)
    return H if float(shift.max()) > min_px else None


def derotation_warp(camera: Camera, est: Egomotion, dt: float, min_px: float,
                    agreement_px: float = PREWARP_AGREEMENT_PX) -> Optional[np.ndarray]:
    """The pre-warp for the flow pass, or None: only for a rotation that moves the image by
    more than ``min_px`` and that every competing minimum (``est.alternatives``) predicts to
    within ``agreement_px`` (a warp by a wrong basin's rotation would bias the flow towards
    it)."""
    if not est.ok:
        return None
    H = rotation_prewarp(camera, est.omega, dt, min_px)
    if H is None:
        return None
    corners = np.array([[0, 0, 1], [camera.width - 1, 0, 1], [0, camera.height - 1, 1],
                        [camera.width - 1, camera.height - 1, 1]], float)

    def moved(M):
        p = corners @ M.T
        return p[:, :2] / p[:, 2:3]

    for alt in est.alternatives:
        if not np.all(np.isfinite(alt.omega)):
            continue
        Ha = rotation_prewarp(camera, alt.omega, dt, 0.0)
        if Ha is None or np.max(np.linalg.norm(moved(Ha) - moved(H), axis=1)) > agreement_px:
            return None
    return H


def _cpu() -> float:
    """The measuring thread's CPU time (s): a measurement runs on one thread (OpenCV limited to
    it), so its stage times are what each stage costs, whatever else the machine runs."""
    return time.thread_time()


# --------------------------------------------------------------------------- per-thread state
_local = threading.local()


def _flow_methods_used(settings: MeasureSettings) -> tuple:
    """The flow methods a pair's measurement may call: its own, its check's backward field (and
    the escalation's), the pilot's."""
    checks = (settings.fb_check, FB_CHECKS[settings.fb_check].escalate)
    backward = tuple(backward_field_method(c, settings.flow) for c in checks if c is not None)
    return (settings.flow, PILOT_FLOW) + backward


def _state(settings: MeasureSettings, width: int, height: int) -> dict:
    """Flow method instances, the sampler and the normalized sampling grid, per thread."""
    cache = getattr(_local, "cache", None)
    if cache is None:
        cache = _local.cache = {}
    cam = settings.camera
    # the registry's entries too, not only their names: a method registered again under a name
    # (a built-in's replaced) must not find the instances made by the one before
    key = (settings.flow, settings.fb_check, width, height, settings.max_samples, settings.fb_threshold_px,
           cam.model, cam.K.tobytes(), cam.dist.tobytes(),
           tuple(FLOW_METHODS.get(name) for name in _flow_methods_used(settings)))
    state = cache.get(key)
    if state is None:
        if len(cache) > 8:
            cache.clear()
        flows = {settings.flow: create_flow(settings.flow)}  # one instance per method, shared

        def check_state(name: str) -> dict:
            check = FB_CHECKS[name]
            threshold = check.threshold_px if settings.fb_threshold_px is None else settings.fb_threshold_px
            backward = backward_field_method(name, settings.flow)
            if backward is not None and backward not in flows:
                flows[backward] = create_flow(backward)
            # named by the backward field it checks against (what motion.csv's fb_check says)
            return {"name": check.backward_method or "none",
                    "sampler": Sampler(width, height, settings.max_samples, threshold, check.scale_px),
                    "backward": None if backward is None else flows[backward], "backward_name": backward}

        primary = check_state(settings.fb_check)
        escalate = FB_CHECKS[settings.fb_check].escalate
        state = cache[key] = {
            "flow": flows[settings.flow],
            "check": primary,
            "escalation": None if escalate is None else check_state(escalate),
            "pilot": create_flow(PILOT_FLOW),
            "grid_normalized": cam.normalize(primary["sampler"].grid)
            if FLOW_METHODS[settings.flow].kind == "dense" else None,
            "cell_centres_normalized": cam.normalize(cell_centres_px(width, height)),
        }
    return state


def in_doubt(est: Egomotion, dt: float, focal_px: float, policy: StatusPolicy = DEFAULT_POLICY) -> bool:
    """Whether a pair's estimate leaves its motion in doubt, so that an escalating
    forward-backward check measures it again with its full check: no motion found, or an
    angular velocity known to less than the policy's ``max_sigma_px`` of image motion (what
    the tracker calls ``uncertain``) - :func:`doubt_rank` in :data:`ESCALATE_RANKS`."""
    return doubt_rank(est, dt, focal_px, policy) in ESCALATE_RANKS


# The doubts an escalating check measures again: an uncertain omega, no motion found. Not a
# competing minimum (rank 2): measured again, ambiguous pairs came out 'ok' with the truth
# outside their 95 % ellipsoid (TartanAir: 47 of 57 'ok' pairs inside, against 47 of 55).
ESCALATE_RANKS = (1, 3)


def _larger_covariance(est: Egomotion, other: Egomotion) -> Egomotion:
    """``est`` with ``other``'s covariance where that is the larger in omega (trace)."""
    a, b = est.covariance, other.covariance
    if b is None or (a is not None and np.trace(a[:3, :3]) >= np.trace(b[:3, :3])):
        return est

    return replace(est, covariance=b)


def doubt_rank(est: Egomotion, dt: float, focal_px: float, policy: StatusPolicy = DEFAULT_POLICY) -> int:
    """How much doubt an estimate leaves about the flow (0: none): 1 an angular velocity known
    to less than ``policy.max_sigma_px`` of image motion, 2 ``ambiguous``, 3 no motion found
    (``failed``, ``degenerate``). A ``planar`` estimate is a model with two interpretations,
    which the tracker chooses between by continuity: no doubt about the flow (measured:
    escalating planar pairs of the fast turn replaced the general alternative the tracker had
    chosen, RMS 0.008 -> 0.020 deg/frame)."""
    if est.status in (Status.FAILED, Status.DEGENERATE):
        return 3
    if est.status == Status.AMBIGUOUS:
        return 2
    if est.status == Status.OK and omega_sigma_px(est, dt, focal_px) > policy.max_sigma_px:
        return 1
    return 0


_WORKER_SETTINGS: Optional["MeasureSettings"] = None


def use_settings(settings: "MeasureSettings") -> None:
    """Make ``settings`` the ones :func:`measure_with_settings` uses (once per worker)."""
    global _WORKER_SETTINGS
    _WORKER_SETTINGS = settings


def measure_with_settings(prev: Frame, frame: Frame) -> "PairMeasurement":
    """:func:`measure_pair` with the settings of :func:`use_settings` (a worker's task: the
    settings travel once per worker, the frames once per pair)."""
    if _WORKER_SETTINGS is None:
        raise RuntimeError("measure_with_settings before use_settings")
    return measure_pair(prev, frame, _WORKER_SETTINGS)


def mean_difference(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute difference of two gray frames of one size, gray levels."""
    import cv2

    return cv2.norm(a, b, cv2.NORM_L1) / a.size


def is_duplicate(a: np.ndarray, b: np.ndarray, mean_diff: Optional[float] = None,
                 policy: StatusPolicy = DEFAULT_POLICY) -> bool:
    """Whether gray frame ``b`` repeats ``a`` (a duplicated frame, as constant-rate re-encodes
    of variable-rate footage insert): :meth:`StatusPolicy.is_duplicate` of the mean difference
    (``mean_diff``, computed when not given) and the largest. A lossy re-encode's duplicate is
    told by its flow instead (:func:`measure_pair`)."""
    import cv2

    if a.shape != b.shape:
        return False
    mean_diff = mean_difference(a, b) if mean_diff is None else mean_diff
    return policy.is_duplicate(mean_diff, cv2.norm(a, b, cv2.NORM_INF))


def _recording_image(frame: Frame, settings: MeasureSettings) -> Optional[bytes]:
    """The second frame as JPEG when the recording takes this frame's image."""
    import cv2

    if settings.jpeg_quality is None or (frame.index - settings.jpeg_origin) % max(settings.jpeg_every, 1):
        return None
    ok, buf = cv2.imencode(".jpg", frame.gray, [cv2.IMWRITE_JPEG_QUALITY, int(settings.jpeg_quality)])
    return buf.tobytes() if ok else None


def _subset(samples: FlowSamples, keep: np.ndarray) -> FlowSamples:
    return FlowSamples(samples.points[keep], samples.displacement[keep], samples.weights[keep], samples.fb_error[keep],
                       None if samples.grid_index is None else samples.grid_index[keep])


def _normalized_flow(camera: Camera, samples: FlowSamples, dt: float, first: Optional[np.ndarray] = None):
    x1 = camera.normalize(samples.points) if first is None else first
    x2 = camera.normalize(samples.points + samples.displacement)
    return x1, (x2 - x1) / dt


def with_structure(est: Egomotion, samples: FlowSamples, x1: np.ndarray, u: np.ndarray, dt: float,
                   camera: Camera, image_size: tuple, centres_normalized: Optional[np.ndarray] = None) -> Egomotion:
    """``est`` and each of its alternatives with the inverse depths its motion gives the
    samples (:func:`flowmotion.core.scale.pair_structure`; inliers only): what the pair can say
    alone about its scale, for the tracker to compare with the next pair. A solution without
    a heading (pure rotation) or whose step barely changes the depths also gets where its
    rotation takes each cell (:func:`flowmotion.core.scale.rotation_transport`: the tracker
    carries the depths before it across it); failures are returned as they are.
    ``centres_normalized``: the cells' centres in normalized coordinates (computed when not
    given)."""

    if not est.ok or len(samples) < 8:
        return est
    x2 = x1 + u * dt
    focal_px = camera.focal_px
    if centres_normalized is None:
        centres_normalized = camera.normalize(cell_centres_px(*image_size))

    def transport(c: Egomotion):
        return rotation_transport(centres_normalized, exp_so3(c.omega * dt), camera.pixels, image_size)

    def one(c: Egomotion) -> Egomotion:
        if not np.all(np.isfinite(c.omega)):
            return c
        if not np.all(np.isfinite(c.v)):  # no translation: only the rotation's transport
            return replace(c, structure=PairStructure.without_depths(image_size, transport(c)))
        usable = c.inliers if c.inliers is not None and len(c.inliers) == len(x1) else est.inliers
        if usable is None or len(usable) != len(x1):
            usable = None
        with_cov = c if c.covariance is not None else est  # an alternative without one: the pair's
        rotation_px = omega_sigma_px(with_cov, dt, focal_px)  # inf without a covariance: no such term
        rotation_px = rotation_px if np.isfinite(rotation_px) else 0.0
        trace_v = float(np.trace(with_cov.covariance[3:, 3:])) if with_cov.covariance is not None else float("nan")
        heading = np.sqrt(trace_v) if np.isfinite(trace_v) and trace_v >= 0 else 0.0
        solution = StructureSolution(exp_so3(c.omega * dt), c.v, usable, rotation_px, heading)
        structure = pair_structure(samples.points, samples.displacement, x1, x2, solution, focal_px, image_size)
        if not structure.median_inverse_depth >= BRIDGE_MAX_DEPTH_CHANGE:  # NaN too: no depths
            structure = replace(structure, transport=transport(c))
        return replace(c, structure=structure)

    return replace(one(est), alternatives=tuple(one(a) for a in est.alternatives))


def warm_up() -> float:
    """Measure one small synthetic pair, so that every compiled kernel of a default
    measurement is loaded (or, on a machine's first run, compiled) now: the workers' fork
    server calls this once and each worker forked from it starts warm. Returns the seconds it
    took."""
    from .io.camera import Camera
    from .regions import grid_regions

    t0 = _cpu()
    rng = np.random.default_rng(0)
    w, h = 128, 96
    texture = (rng.random((h // 4 + 2, w // 4 + 2)) * 255).astype(np.uint8)
    import cv2

    big = cv2.resize(texture, (w + 8, h + 8), interpolation=cv2.INTER_CUBIC)
    first, second = big[4:4 + h, 4:4 + w].copy(), big[3:3 + h, 5:5 + w].copy()  # a small shift
    camera = Camera(K=np.array([[100.0, 0, w / 2], [0, 100.0, h / 2], [0, 0, 1]]), dist=np.zeros(5), width=w,
                    height=h)
    settings = MeasureSettings(camera=camera, regions=tuple(grid_regions("2x2", w, h)), max_samples=400)
    measure_pair(Frame(0, 0.0, first), Frame(1, 0.1, second), settings)
    return _cpu() - t0


# --------------------------------------------------------------------------- the stage
def saturated_share(gray: np.ndarray) -> float:
    """The share of a grey frame's pixels at 255: saturated, their texture lost (0 to 1)."""
    return grey_statistics(gray)[0]


def grey_levels(gray: np.ndarray) -> float:
    """The grey levels a frame's texture spans: its 0.5-99.5 percentile range (of 255)."""
    _, lo, hi = grey_statistics(gray)
    return float(hi - lo)


def _dense_field(field, shape: tuple, method: str) -> np.ndarray:
    """A dense flow method's output as float32 (H, W, 2), refused in one line otherwise (a user's
    method returning another shape gave a numba typing error of forty lines)."""
    array = np.asarray(field, dtype=np.float32) if isinstance(field, np.ndarray) else None
    if array is None or array.shape != (*shape[:2], 2):
        got = f"shape {np.shape(field)}" if isinstance(field, np.ndarray) else type(field).__name__
        raise OptionsError(f"flow method {method!r} returned {got}; a dense method returns the displacement of "
                           f"every pixel, float32 of shape {(*shape[:2], 2)} (docs/extending.md)")
    return array


def _install_additions(settings: MeasureSettings) -> None:
    """In a worker process: the flow method and estimator registered where the settings were made
    (no-ops where they are already the registry's)."""
    if settings.added_flow is not None:
        install_flow_method(settings.added_flow)
    if settings.added_estimator is not None and ESTIMATORS.get(settings.added_estimator[0]) is not settings.added_estimator[1]:
        ESTIMATORS[settings.added_estimator[0]] = settings.added_estimator[1]


def measure_pair(prev: Frame, frame: Frame, settings: MeasureSettings) -> PairMeasurement:
    """Measure one frame pair (pure: the result depends only on the arguments).

    Parameters
    ----------
    prev, frame : Frame
        The pair's first and second frame (gray, the size of ``settings.camera``).
    settings : MeasureSettings

    Returns
    -------
    PairMeasurement

    Raises
    ------
    ValueError
        Frames of different sizes, or a time that does not increase.
    """
    import cv2

    cv2.setNumThreads(1)  # parallelism is across pairs; a measurement must not depend on thread counts
    _install_additions(settings)
    dt = frame.time - prev.time
    if not dt > 0:
        raise TimestampsError(f"frame {frame.index}: time does not increase ({prev.time} -> {frame.time})")
    if prev.gray.shape != frame.gray.shape:
        raise SourceError(f"frame {frame.index}: size {frame.gray.shape[::-1]} differs from frame {prev.index}'s "
                         f"{prev.gray.shape[::-1]}")
    difference = mean_difference(prev.gray, frame.gray)  # once per pair: the exact and the re-encoded test
    if is_duplicate(prev.gray, frame.gray, difference, settings.policy):
        return _duplicate_measurement(prev, frame, settings, dt)
    pair = _PairPasses(prev, frame, settings, dt)
    samples, x1, u, est, flow_pass_no, pilot_omega, check_used = pair.measure()
    timings, policy, cam = pair.timings, settings.policy, settings.camera
    with stage(timings, "egomotion"):  # the estimate's status the images give (the photometric check)
        est = _judged_by_images(est, samples, pair, difference, policy)
    with stage(timings, "structure"):  # the scene's depths each solution implies (the tracker's relative scale)
        est = with_structure(est, samples, x1, u, dt, cam, pair.size, pair.state["cell_centres_normalized"])
    with stage(timings, "regions"):
        regions = analyse_regions(settings.regions, samples.points, x1, u, samples.weights, dt, cam.focal_px,
                                  policy.min_region_samples) if settings.regions else RegionAnalysis.empty()
    with stage(timings, "encode"):  # the image for the recording
        image = _recording_image(frame, settings)
    return PairMeasurement(prev.index, frame.index, prev.time, dt, samples, est, regions, flow_pass_no,
                           pilot_omega, image, timings, fb_check=check_used, saturated_share=pair.saturated,
                           grey_levels=pair.levels)


def _duplicate_measurement(prev: Frame, frame: Frame, settings: MeasureSettings, dt: float) -> PairMeasurement:
    """A pair whose second frame repeats the first: status ``duplicate``, nothing measured."""
    est = egomotion_failure(Status.DUPLICATE, 0, "measure_pair",
                            f"frame {frame.index} repeats frame {prev.index} (a duplicated frame)")
    regions = analyse_regions(settings.regions, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)),
                              np.zeros(0), dt, settings.camera.focal_px, settings.policy.min_region_samples) \
        if settings.regions else RegionAnalysis.empty()
    return PairMeasurement(prev.index, frame.index, prev.time, dt, FlowSamples.empty(), est, regions, 0,
                           np.full(3, np.nan), _recording_image(frame, settings), {})


def _judged_by_images(est: Egomotion, samples: FlowSamples, pair: "_PairPasses", difference: float,
                      policy: StatusPolicy) -> Egomotion:
    """The estimate, or the status the images give it: ``duplicate`` for a lossy re-encode's
    repeated frame (no sample moved), ``degenerate`` where the flow does not explain the images."""
    if policy.may_be_reencoded_duplicate(difference) and len(samples) >= 8:
        # A lossy re-encode's duplicate differs by its compression noise: the flow says it is
        # the same image (no sample moved), where a still camera's sensor noise moves pixels.
        motion = np.linalg.norm(samples.displacement, axis=1)
        if policy.is_reencoded_duplicate(float(np.median(motion)), float(np.percentile(motion, 95))):
            est = egomotion_failure(Status.DUPLICATE, len(samples), "measure_pair",
                                    f"frame {pair.frame.index} repeats frame {pair.prev.index} (a duplicated frame, "
                                    f"re-encoded: no flow)")
    agreement = photometric_agreement(pair.a, pair.b, samples.points, samples.displacement) if est.ok \
        else float("nan")
    unexplained = policy.flow_explains_images(agreement) if est.ok else None
    if unexplained:
        # Frames of noise (a dark sensor, a lens cap, snow): the solver's smoothness makes a
        # flow that agrees with itself forwards and backwards but matches nothing.
        est = egomotion_failure(Status.DEGENERATE, len(samples), "measure_pair", unexplained)
    return est


class _PairPasses:
    """The flow passes of one frame pair, what :func:`measure_pair` measures with: the frames as
    measured (contrast stretched), the first frame's texture, what a check measured that
    another reuses (the forward flows, the warped frames of each pre-warp) and the timings.

    :meth:`measure` is one forward-backward check's passes, measured again with the full check
    where an escalating check leaves the motion in doubt."""

    def __init__(self, prev: Frame, frame: Frame, settings: MeasureSettings, dt: float):
        h, w = prev.gray.shape
        self.prev, self.frame, self.settings, self.dt, self.size = prev, frame, settings, dt, (w, h)
        self.state = _state(settings, w, h)
        self.timings = dict.fromkeys(("flow", "samples", "egomotion", "structure", "regions", "encode"), 0.0)
        self.seed = settings.seed + frame.index
        with stage(self.timings, "flow"):
            # One histogram per frame, before any stretch: the evidence for the status and the stretch's range.
            (sat_prev, lo_prev, hi_prev), (sat_next, lo_next, hi_next) = grey_statistics(prev.gray), \
                grey_statistics(frame.gray)
            self.saturated, self.levels = max(sat_prev, sat_next), min(hi_prev - lo_prev, hi_next - lo_next)
            self.a, self.b = stretch_contrast(prev.gray, frame.gray, prev_levels=(lo_prev, hi_prev))
            self.dense = FLOW_METHODS[settings.flow].kind == "dense"
        # The first frame's texture at the sampling grid: the same for every flow pass of the pair.
        with stage(self.timings, "samples"):
            self.texture = self.state["check"]["sampler"].grid_texture(self.a) if self.dense else None
        self.forward_of: dict = {}
        self.warped_of: dict = {}

    def measure(self) -> tuple:
        """Samples, flows, estimate, flow pass, pilot omega and the check used, after escalation."""
        state, dt, cam, policy = self.state, self.dt, self.settings.camera, self.settings.policy
        measured = self.with_check(state["check"])
        check_used = state["check"]["name"]
        if state["escalation"] is not None and in_doubt(measured[3], dt, cam.focal_px, policy):
            # Measured again with the full check (the forward flows reused), kept where it leaves
            # less doubt (kept on ties too, it was measured worse: the slider's RMS 0.37 -> 0.68
            # deg/frame over three seeds, its planar twin's basin chosen more often).
            again = self.with_check(state["escalation"])
            rank = doubt_rank(measured[3], dt, cam.focal_px, policy)
            if doubt_rank(again[3], dt, cam.focal_px, policy) < rank:
                if rank == 1:
                    # The cheap check left omega uncertain (its covariance above max_sigma_px): that
                    # is the flow's evidence, which weighting it differently does not add to. The
                    # full check's estimate is kept with the larger of the two covariances, so the
                    # pair stays as uncertain as it was (measured: pairs escalated for it and made
                    # 'ok' by their own covariance had the truth inside their 95 % ellipsoid for
                    # 78 % of them, against 94 % of the others; 3 seeds, every sequence).
                    again = again[:3] + (_larger_covariance(again[3], measured[3]),) + again[4:]
                measured, check_used = again, state["escalation"]["name"]
        return measured + (check_used,)

    def warped(self, H):
        key = H.tobytes()
        if key not in self.warped_of:
            self.warped_of[key] = warp_second_frame(self.b, H)
        return self.warped_of[key]

    def with_check(self, check: dict) -> tuple:
        """The pair's passes with one forward-backward check: the backward field, the pilot
        (``prewarp="pilot"``), the flow pass and (``auto``) the derotated second pass.
        Returns the samples, flows, estimate, flow pass number and pilot omega."""
        settings, dt, cam, a, b = self.settings, self.dt, self.settings.camera, self.a, self.b
        # Each check draws the same samples from the same random stream.
        rng = np.random.default_rng((settings.seed, self.prev.index, 1))
        with stage(self.timings, "flow"):
            backward = _dense_field(check["backward"](b, a), a.shape, check["backward_name"]) \
                if check["backward"] is not None else None
        # 3. the pre-warp: from the pilot estimate (pilot), or from a first pass (auto)
        H = None
        pilot_omega = np.full(3, np.nan)
        if settings.prewarp == "pilot":
            H, pilot_omega = self.pilot_prewarp(backward, check["sampler"])
        # 4. the flow pass (auto: a second one on the pair derotated by the first's estimate,
        # kept when it fits its flow at least as well)
        samples, x1, u, est = self.flow_pass(check, backward, rng, H)
        flow_pass_no = 2 if H is not None else 1
        if settings.prewarp == "auto":
            H2 = derotation_warp(cam, est, dt, settings.prewarp_min_px, REFINE_AGREEMENT_PX)
            # Weak parallax: a translation that explains less than WEAK_PARALLAX_PX of flow may be
            # the flow's own error (coarse-to-fine flow errs smoothly, by tenths of a pixel, on a
            # rotation's displacement, and a translation soaks that up): the derotated pair, whose
            # flow is far more precise, decides whether there is any.
            weak = H2 is None and est.status in (Status.OK, Status.AMBIGUOUS) \
                and est.parallax_px < WEAK_PARALLAX_PX
            if weak:
                H2 = derotation_warp(cam, est, dt, WEAK_PARALLAX_MIN_ROTATION_PX, REFINE_AGREEMENT_PX)
            if H2 is not None:
                # derotated by the first estimate, and started from it
                second = self.flow_pass(check, backward, rng, H2, start=est)
                if second[3].ok and (second[3].residual_rms <= est.residual_rms
                                     or (weak and second[3].status == Status.PURE_ROTATION)):
                    samples, x1, u, est = second
                    flow_pass_no = 2
        return samples, x1, u, est, flow_pass_no, pilot_omega

    def pilot_prewarp(self, backward, sampler: Sampler):
        """``prewarp="pilot"``: the pilot estimate from the backward field alone (400 samples) and
        the derotation warp it predicts (None when the pair does not turn by ``prewarp_min_px``);
        returns ``(H, pilot omega)``."""
        a, b, state, settings, index, dt, seed, timings = (self.a, self.b, self.state, self.settings, self.prev.index,
                                                           self.dt, self.seed, self.timings)
        cam = settings.camera
        with stage(timings, "flow"):
            pilot_field = backward if backward is not None else np.asarray(state["pilot"](b, a), dtype=np.float32)
        with stage(timings, "egomotion"):
            # Its own random stream: the flow pass draws the same samples with and without a pilot.
            pilot_rng = np.random.default_rng((settings.seed, index, 2))
            p_prev, p_curr = sampler.pilot(b, pilot_field, pilot_rng, PILOT_SAMPLES)
            # A rotation that moves the image by more than prewarp_min_px shows as flow that
            # large: without any, there is nothing to derotate and no pilot estimate to make.
            moving = len(p_prev) >= 8 and float(np.percentile(np.linalg.norm(p_curr - p_prev, axis=1), 99)) \
                > settings.prewarp_min_px
            H, pilot_omega = None, np.full(3, np.nan)
            if moving:
                x1p, x2p = cam.normalize(p_prev), cam.normalize(p_curr)
                seen = np.isfinite(x1p).all(axis=1) & np.isfinite(x2p).all(axis=1)
                x1p, x2p = x1p[seen], x2p[seen]
                pilot = estimate_egomotion(x1p, (x2p - x1p) / dt, dt=dt, focal_px=cam.focal_px,
                                           config=estimator_config(settings, seed, pilot=True))
                if pilot.ok:
                    pilot_omega = pilot.omega
                    H = derotation_warp(cam, pilot, dt, settings.prewarp_min_px, PREWARP_AGREEMENT_PX)
        return H, pilot_omega

    def flow_pass(self, check: dict, backward, rng, H, start=None) -> tuple:
        """One pass of the flow method on the pair (the second frame warped by ``H``): samples
        checked against the backward field of that same pair, and the estimate (started from
        ``start``, an estimate of the pair from another pass, when given)."""
        settings, cam, sampler, a = self.settings, self.settings.camera, check["sampler"], self.a
        with stage(self.timings, "flow"):
            target, valid, back = self.b, None, backward
            if H is not None:
                target, valid = self.warped(H)
                if check["backward"] is not None:  # the check sees the same small residual motion
                    back = _dense_field(check["backward"](target, a), a.shape, check["backward_name"])
            key = None if H is None else H.tobytes()
            if key not in self.forward_of:
                flow = self.state["flow"]
                self.forward_of[key] = _dense_field(flow(a, target), a.shape, settings.flow) if self.dense \
                    else flow(a, target, settings.max_samples)
            forward = self.forward_of[key]
        with stage(self.timings, "samples"):
            if self.dense:
                samples = sampler.dense(a, forward, back, rng, prewarp=H, valid=valid, texture=self.texture)
            else:
                p0, p1, ok = forward
                samples = sampler.sparse(target, a, p0, p1, ok, prewarp=H, valid=valid)
        with stage(self.timings, "egomotion"):
            first = self.state["grid_normalized"][samples.grid_index] if samples.grid_index is not None else None
            x1, u = _normalized_flow(cam, samples, self.dt, first)
            seen = np.isfinite(x1).all(axis=1) & np.isfinite(u).all(axis=1)
            if not seen.all():  # a fisheye's pixels beyond 90 degrees off the axis have no X/Z
                samples = _subset(samples, seen)
                x1, u = x1[seen], u[seen]
            if len(x1) >= 8:
                est = ESTIMATORS[settings.estimator](x1, u, self.dt, samples.weights, cam.focal_px, settings,
                                                     self.seed, start=start)
            else:
                est = egomotion_failure(Status.DEGENERATE, len(x1), "estimate_egomotion",
                                        f"only {len(x1)} flow samples (texture? exposure?)")
        return samples, x1, u, est

