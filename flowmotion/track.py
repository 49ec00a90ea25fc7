"""The sequential stage: what needs the history of a run.

Pair measurements (:mod:`flowmotion.measure`) arrive in frame order; :class:`Tracker`
chooses among each pair's candidate motions by continuity with the previous pair (camera
motion is smooth), holds the first pairs of a run until a later pair can choose for them
(start-up look-ahead), applies the scale policy and integrates the trajectory. It is
small, cheap and deterministic: the same measurements give the same track.

Continuity (:func:`choose_by_continuity`): among solutions that fit about as well
(robust cost within ``CONTINUITY_COST_RATIO`` of the best), the one that departs least
from the previous pair's motion, ``|d omega| f dt / CONTINUITY_OMEGA_PX + heading change /
HEADING_SCALE_DEG``; for a planar pair right after a planar pair, the plane that continues
the previous plane.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, replace
from typing import NamedTuple, Optional

import numpy as np

from .core.defaults import FLOW_PRECISION_PX
from .core.egomotion import Egomotion, Status, omega_sigma_px
from .core.lie import exp_so3
from .core.scale import PairStructure, StepRatio, step_ratio, transported, weighted_median
from .core.status_policy import DEFAULT_POLICY, StatusPolicy, UncertaintyEvidence
from .core.trajectory import integrate_step
from .core.uncertainty import hidden_translation_covariance
from .measure import PairMeasurement

__all__ = ["Tracker", "TrackedPair", "MotionHistory", "ScalePolicy", "choose_by_continuity", "LOOKAHEAD_PAIRS",
           "omega_sigma_px", "grade_by_uncertainty", "CONTINUITY_COST_RATIO", "CONTINUITY_OMEGA_PX", "HEADING_SCALE_DEG",
           "SCALE_SOURCES", "SCALE_STATUSES", "MAX_RATIO_LOG_SIGMA"]

CONTINUITY_COST_RATIO = 1.5  # minima within this factor of the best cost compete on continuity
# A rotation difference that moves the image by CONTINUITY_OMEGA_PX counts as much as a heading
# change of HEADING_SCALE_DEG (measured: 3, 10, 30 deg and rotation alone on the real
# sequences; 30 was best or equal on each, docs/accuracy.md).
CONTINUITY_OMEGA_PX = 2.0  # continuity's unit of rotation difference, px (not the status policy's ambiguity_px)
HEADING_SCALE_DEG = 30.0
UNRESOLVED = "unresolved"  # diagnostics["chosen_by"] of a planar pair chosen without anything to choose by
SCALE_SOURCES = ("ratio", "held", "speed", "plane")
# Statuses whose chosen motion's depths carry the scale (planar ones when their interpretation was chosen)
SCALE_STATUSES = (Status.OK, Status.UNCERTAIN, Status.AMBIGUOUS, Status.PLANAR)
MAX_RATIO_LOG_SIGMA = 0.1  # a step ratio known worse than this (relative, 1 sigma) is not used: the speed is held
LOOKAHEAD_PAIRS = 3  # pairs at the start of a run held until a later pair can choose among their solutions
def grade_by_uncertainty(est: Egomotion, dt: float, focal_px: float, policy: StatusPolicy = DEFAULT_POLICY,
                         typical_sigma_px: float = float("nan"), saturated_share: float = 0.0,
                         grey_levels: float = 255.0) -> Egomotion:
    """``ok`` only where the policy's tests of omega's uncertainty pass
    (:meth:`flowmotion.core.status_policy.StatusPolicy.uncertain_because`: known to
    ``max_sigma_px`` of image motion, to ``max_sigma_ratio`` times ``typical_sigma_px``, the
    run's median so far (NaN: no such test), from at least ``min_ok_inliers`` flows spanning at
    least ``min_ok_patches`` independent patches of the flow's error, on frames saturated over
    at most ``max_saturated_share`` of their pixels (``saturated_share``) and spanning at least
    ``min_grey_levels`` grey levels (``grey_levels``)); else ``uncertain``.

    ``uncertain`` keeps omega, v and the covariance: the evidence (few or poorly spread
    samples, flow that fits badly, a short baseline of texture) does not pin the motion down
    to the precision ``ok`` promises. Other statuses, and estimates without a covariance (the
    baseline estimators), are returned unchanged.
    """
    if est.status != Status.OK or est.covariance is None:  # without a covariance (baselines) nothing is stated
        return est
    evidence = UncertaintyEvidence(
        sigma_px=omega_sigma_px(est, dt, focal_px), typical_sigma_px=typical_sigma_px,
        n_inliers=int(np.count_nonzero(est.inliers)) if est.inliers is not None else 0,
        effective_patches=est.diagnostics.get("effective_patches") if est.diagnostics else None,
        saturated_share=saturated_share, grey_levels=grey_levels)
    why = policy.uncertain_because(evidence)
    return est if why is None else replace(est, status=Status.UNCERTAIN, message=why)


@dataclass(frozen=True)
class MotionHistory:
    """What the previous pairs say about the next one: the last omega and heading, and the
    last plane when the last pair was planar."""

    omega: Optional[np.ndarray] = None
    v: Optional[np.ndarray] = None
    normal: Optional[np.ndarray] = None

    def after(self, est: Egomotion) -> "MotionHistory":
        """The history once ``est`` is the chosen motion of the next pair."""
        if not est.ok:
            return replace(self, normal=None)
        v = est.v if np.all(np.isfinite(est.v)) else self.v
        normal = est.plane.normal if est.status == Status.PLANAR and est.plane is not None else None
        return MotionHistory(est.omega, v, normal)


def _departure(c: Egomotion, last_omega, last_v, omega_scale: float) -> float:
    """How far a candidate departs from the previous pair's motion: |omega - omega_last| in
    units of ``omega_scale`` (rad/s) plus the angle between the headings in units of
    HEADING_SCALE_DEG (when both are known). Infinite for a candidate without an omega."""
    if not np.all(np.isfinite(c.omega)):
        return np.inf
    d = float(np.linalg.norm(c.omega - last_omega)) / omega_scale
    if last_v is not None and np.all(np.isfinite(last_v)) and np.all(np.isfinite(c.v)):
        d += float(np.degrees(np.arccos(np.clip(c.v @ last_v, -1.0, 1.0)))) / HEADING_SCALE_DEG
    return d


def _with_alternatives(chosen: Egomotion, candidates) -> Egomotion:
    others = tuple(replace(c, alternatives=()) for c in candidates if c is not chosen)
    return replace(chosen, alternatives=others)


def choose_by_continuity(est: Egomotion, history: MotionHistory, dt: float, focal_px: float) -> Egomotion:
    """The candidate of ``est`` (it or one of its alternatives) that continues ``history``.

    Parameters
    ----------
    est : Egomotion
        A pair's estimate with its alternatives (camera motion per second).
    history : MotionHistory
    dt : float
        The pair's interval, s.
    focal_px : float

    Returns
    -------
    Egomotion
        The chosen solution with the others as its alternatives. A general-motion pair
        keeps its status (``ambiguous`` stays ``ambiguous``: the flow alone did not
        decide), its residual and covariance when the chosen minimum has none. Unchanged
        when there is nothing to choose or no history to choose by.
    """
    scale = CONTINUITY_OMEGA_PX / (focal_px * dt)  # a rotation difference that moves the image by CONTINUITY_OMEGA_PX
    if not est.alternatives:
        return est
    candidates = est.candidates
    if est.status == Status.PLANAR:
        planar = [c for c in candidates if c.status == Status.PLANAR]
        if history.normal is not None:
            def angle(c):
                n_pred = exp_so3(np.nan_to_num(c.omega) * dt).T @ history.normal  # the plane's normal, new frame
                return -abs(float(c.plane.normal @ n_pred)) if c.plane is not None else 0.0
            chosen, by = min(planar, key=angle), "plane continuity"
        elif history.omega is not None:
            chosen, by = min(candidates, key=lambda c: _departure(c, history.omega, history.v, scale)), "continuity"
        else:
            # Nothing to choose by: the flow's two planar interpretations stay unresolved.
            chosen, by = candidates[0], UNRESOLVED
        chosen = _with_alternatives(chosen, candidates)
        return replace(chosen, diagnostics={**chosen.diagnostics, "chosen_by": by})
    if est.status not in (Status.OK, Status.AMBIGUOUS) or history.omega is None:
        return est
    # Nearly planar scenes: several minima fit about as well; only those within
    # CONTINUITY_COST_RATIO of the best robust cost compete.
    costs = np.array([c.robust_cost for c in candidates])
    if np.any(np.isfinite(costs)):
        best = np.nanmin(costs)
        competing = [c for c, k in zip(candidates, costs) if not np.isfinite(k) or k <= CONTINUITY_COST_RATIO * best]
    else:
        competing = list(candidates)
    chosen = min(competing, key=lambda c: _departure(c, history.omega, history.v, scale))
    if chosen is est:
        return est
    others = tuple(replace(c, alternatives=()) for c in candidates if c is not chosen)
    covariance = chosen.covariance if chosen.covariance is not None else est.covariance
    return replace(chosen, status=est.status, covariance=covariance, residual_rms=est.residual_rms,
                   omega_gap=est.omega_gap, diagnostics={**est.diagnostics, "chosen_by": "continuity"},
                   alternatives=others)


@dataclass(frozen=True)
class ScalePolicy:
    """How translation gets a length: ``unit`` (1 per second, up to scale), ``speed``
    (metres at ``value`` m/s) or ``plane_distance`` (metres from the dominant plane at a
    perpendicular distance of ``value`` m: in planar pairs Kanatani's translation over depth
    times the plane's depth on the optical axis; other pairs keep the last speed, and
    before the first planar pair nothing moves)."""

    policy: str = "unit"
    value: Optional[float] = None

    def initial_speed(self) -> float:
        return {"unit": 1.0, "speed": float(self.value or 0.0), "plane_distance": np.nan}[self.policy]

    def plane_speed(self, est: Egomotion) -> Optional[float]:
        """The speed (m/s) a ``planar`` pair's plane gives with ``plane_distance``; None otherwise."""
        if self.policy != "plane_distance" or est.status != Status.PLANAR or est.plane is None:
            return None
        p, q = est.plane.gradient
        r = self.value * np.sqrt(1 + p * p + q * q)
        return float(est.plane.speed_over_depth * r)

    @property
    def meaning(self) -> str:
        return {"unit": "translation up to scale: the first moving pair at unit speed (1 per second), the others "
                        "by the ratios of consecutive steps",
                "speed": f"metres: the first moving pair at {self.value} m/s, the others by the ratios of "
                         f"consecutive steps",
                "plane_distance": f"metres, from the dominant plane at {self.value} m (the ratios of consecutive "
                                  f"steps between planar pairs)"}[self.policy]


class _Anchor(NamedTuple):
    """The depths the chain compares the next pair with: ``structure``'s second-frame cells
    are those of frame ``frame``, in units of ``step``, the length of the step of the pair
    starting at frame ``pair`` (the row a ratio to them is relative to)."""

    structure: PairStructure
    frame: int
    step: float
    pair: int


class _SeenDepths(NamedTuple):
    """Depths of frame ``frame`` (``structure``'s second-frame cells) in units of the step of
    the last pair that moved, whose interval was ``interval`` seconds."""

    structure: PairStructure
    frame: int
    interval: float
    moved: PairStructure  # the moving pair's own structure (its median stands for the cells not known)
    moved_until: float  # s: the end of the last moving pair (the time of frame ``frame`` when it was made)


def _last_depths(last: Optional[_SeenDepths], m: PairMeasurement, est: Egomotion,
                 policy: StatusPolicy) -> Optional[_SeenDepths]:
    """:attr:`Tracker.last_depths` after pair ``m`` with chosen motion ``est``: its own depths
    when it is ``ok`` and moved (any step, however short), the previous ones carried through
    its rotation when it only rotated, unchanged over a duplicated frame, else none (the
    depths of an ``uncertain``, ``ambiguous`` or ``planar`` pair are not evidence enough: on
    the ECD slider they would have made 16 of 42 right pure rotations ``uncertain``)."""
    if est.status == Status.DUPLICATE:
        return last
    structure = est.structure if est.ok and est.diagnostics.get("chosen_by") != UNRESOLVED else None
    if structure is None:
        return None
    if est.status == Status.OK and np.all(np.isfinite(est.v)) \
            and policy.depths_hold_hidden_translation(len(structure.second_cells)):
        return _SeenDepths(structure, m.next_index, m.interval, structure, m.t + m.dt)
    if last is not None and last.frame == m.first_image_index and structure.transport is not None:
        return last._replace(structure=transported(last.structure, structure.transport), frame=m.next_index)
    return None


@dataclass(frozen=True)
class TrackedPair:
    """A pair with its chosen motion and the pose it leads to.

    Attributes
    ----------
    measurement : PairMeasurement
    motion : Egomotion
        The chosen candidate (camera motion per second; the others in ``alternatives``).
    R_wc, t_wc : ndarray (3, 3), (3,)
        Camera-to-world pose of the pair's second frame (world = the first camera).
    speed : float
        The speed used for this step (scale policy and step ratios), per second.
    scale_source : str
        Where the step's length comes from (:data:`SCALE_SOURCES`): ``ratio`` (the reference
        step's times the ratio measured from the frame the two pairs share), ``held`` (the
        last speed, kept: no ratio was observable), ``speed`` (the run's given or unit speed:
        the steps before and at the first pair with a measured translation), ``plane`` (the
        dominant plane's distance, ``--plane-distance``).
    scale_ratio : flowmotion.core.scale.StepRatio or None
        The measured ratio of this step to the anchor's (also when not used: its message says
        why); the anchor is the previous pair, or the last one before pairs that only rotated
        or barely moved (:meth:`Tracker._scale`).
    scale_reference : int or None
        The first frame of the pair whose step ``scale_ratio`` is relative to.
    smoothed : flowmotion.smooth.SmoothedMotion or None
        The smoothed motion, set by the smoothing stage (``--smooth``); None without it.
    """

    measurement: PairMeasurement
    motion: Egomotion
    R_wc: np.ndarray
    t_wc: np.ndarray
    speed: float
    scale_source: str = "speed"
    scale_ratio: Optional[StepRatio] = None
    scale_reference: Optional[int] = None
    smoothed: Optional[object] = None

    @property
    def status(self) -> Status:
        return self.motion.status


class Tracker:
    """Chooses, scales and integrates pair measurements in frame order.

    ``push(measurement)`` returns the pairs ready to write (in order); ``finish()`` releases
    what is held. Pairs are written at most :data:`LOOKAHEAD_PAIRS` late, and only at the
    start of a run: the first pairs with several solutions (before any pair with an omega
    has been released) wait for a pair with an omega and a single solution, whose motion
    then chooses for them, backwards (camera motion is as smooth backwards as forwards).
    When none comes within the limit (or the input ends), the held pairs are chosen
    forwards from the first, as continuity does everywhere else.

    Parameters
    ----------
    focal_px : float
        Focal length of the measured frames, pixels.
    scale : ScalePolicy
        How the trajectory's steps get their length.
    lookahead : int
        Pairs held at the start of a run, at most.
    policy : StatusPolicy
        The status rules the tracker applies (``uncertain``: omega's uncertainty, the run's
        median of it, the hidden translation of a pure rotation; docs/status.md).
    principal_point : (2,) pixels, optional
        Where the optical axis meets the image (None: the middle of each pair's samples).
    flow_precision_px : float
        The estimator's ``flow_precision_px``: with the policy's ``min_parallax_precisions`` the
        least translation flow a pair would have shown (what can hide in a pure rotation).

    Examples
    --------
    >>> tracker = Tracker(focal_px=500.0)
    >>> tracker.finish()
    []
    """

    def __init__(self, focal_px: float, scale: ScalePolicy = ScalePolicy(), lookahead: int = LOOKAHEAD_PAIRS,
                 policy: StatusPolicy = DEFAULT_POLICY, principal_point: Optional[tuple] = None,
                 flow_precision_px: float = FLOW_PRECISION_PX):
        if not isinstance(policy, StatusPolicy):
            raise TypeError(f"policy must be a flowmotion.StatusPolicy, got {type(policy).__name__}")
        if isinstance(flow_precision_px, bool) or not (isinstance(flow_precision_px, (int, float, np.number))
                                                       and math.isfinite(flow_precision_px) and flow_precision_px >= 0):
            raise ValueError(f"flow_precision_px must be a finite number >= 0, got {flow_precision_px!r}")
        self.focal_px = float(focal_px)
        # pixel position of the optical axis (None: the middle of each pair's samples) and the
        # flow beyond a rotation that a pair's fit would have taken for a translation (pixels)
        self.principal_point = None if principal_point is None else np.asarray(principal_point, float)
        self.parallax_px = policy.parallax_needed_px(flow_precision_px)
        self.policy = policy
        # omega uncertainty (px per frame) of the general-motion pairs so far, kept sorted: its
        # median is read every pair (np.median of the whole list would be quadratic in length)
        self.sigmas_px: list[float] = []
        self._nan_sigmas = 0  # pairs without one (no covariance): the median is then NaN, as np.median's
        self.scale = scale
        self.lookahead = int(lookahead)
        self.history = MotionHistory()
        self.held: list[PairMeasurement] = []
        self.started = False
        self.R_wc = np.eye(3)
        self.t_wc = np.zeros(3)
        self.speed = scale.initial_speed()
        self.anchored = False  # a pair with a translation has been integrated: later steps are ratios or held
        self.anchor: Optional[_Anchor] = None  # what the next pair's depths are compared with (:meth:`_scale`)
        # the depths of the last pair that moved, carried through the rotations since (what a
        # pure rotation's hidden translation is measured against: _hidden_translation)
        self.last_depths: Optional[_SeenDepths] = None
        self.repeated_s = 0.0  # seconds of duplicated frames since the last distinct image
        self.repeated_from = 0  # that image's frame

    def push(self, m: PairMeasurement) -> list[TrackedPair]:
        if m.estimate.status == Status.DUPLICATE:
            if not self.repeated_s:
                self.repeated_from = m.index  # the last distinct image
            self.repeated_s += m.dt
        elif self.repeated_s:
            # The first frame repeats earlier ones: the flow shows the motion since the last
            # distinct image, over the duplicates' time as well.
            m = m.retimed(m.dt + self.repeated_s, self.repeated_from)
            self.repeated_s = 0.0
        est = m.estimate
        if not self.started and est.ok and est.alternatives and len(self.held) < self.lookahead:
            self.held.append(m)
            return []
        return self._release(self.held + [m])

    def finish(self) -> list[TrackedPair]:
        """Release the held pairs (end of the input, an interruption or an error)."""
        return self._release(self.held)

    def _release(self, ready: list[PairMeasurement]) -> list[TrackedPair]:
        self.held = []
        if not ready:
            return []
        if not self.started:
            chosen = self._start(ready)
        else:
            chosen = []
            for m in ready:
                est = choose_by_continuity(m.estimate, self.history, m.interval, self.focal_px)
                self.history = self.history.after(est)
                chosen.append(est)
        out = [self._integrate(m, est) for m, est in zip(ready, chosen)]
        self.started = self.started or any(est.ok for est in chosen)
        return out

    def _start(self, ready: list[PairMeasurement]) -> list[Egomotion]:
        last = ready[-1].estimate
        if last.ok and not last.alternatives:
            # A single solution decides for the held pairs, backwards.
            chosen = [last]
            anchor = MotionHistory(last.omega, last.v if np.all(np.isfinite(last.v)) else None)
            for m in reversed(ready[:-1]):
                est = choose_by_continuity(m.estimate, anchor, m.interval, self.focal_px)
                chosen.insert(0, est)
                anchor = MotionHistory(est.omega, est.v if np.all(np.isfinite(est.v)) else None)
        else:
            chosen = []
            forward = MotionHistory()
            for m in ready:
                est = choose_by_continuity(m.estimate, forward, m.interval, self.focal_px)
                forward = forward.after(est)
                chosen.append(est)
        for est in chosen:
            self.history = self.history.after(est)
        return chosen

    def _typical_sigma_px(self) -> float:
        """The median of :attr:`sigmas_px` (NaN before the policy's ``relative_sigma_pairs`` pairs, or
        when a pair had none)."""
        n = len(self.sigmas_px)
        if not self.policy.typical_sigma_ready(n + self._nan_sigmas) or self._nan_sigmas:
            return float("nan")
        return self.sigmas_px[n // 2] if n % 2 else (self.sigmas_px[n // 2 - 1] + self.sigmas_px[n // 2]) / 2

    def _integrate(self, m: PairMeasurement, est: Egomotion) -> TrackedPair:
        typical = self._typical_sigma_px()
        general = est.status == Status.OK
        est = grade_by_uncertainty(est, m.interval, self.focal_px, self.policy, typical,
                                   saturated_share=m.saturated_share, grey_levels=m.grey_levels)
        est = self._hidden_translation(m, est)
        if general:
            sigma = omega_sigma_px(est, m.interval, self.focal_px)
            if math.isnan(sigma):
                self._nan_sigmas += 1
            else:
                bisect.insort(self.sigmas_px, sigma)
        self.last_depths = _last_depths(self.last_depths, m, est, self.policy)
        source, ratio, reference = self._scale(m, est)
        omega = est.omega if est.ok else np.full(3, np.nan)
        self.R_wc, self.t_wc = integrate_step(self.R_wc, self.t_wc, omega, est.v, m.interval, self.speed)
        return TrackedPair(m, est, self.R_wc, self.t_wc, self.speed, source, ratio, reference)

    def _hidden_translation(self, m: PairMeasurement, est: Egomotion) -> Egomotion:
        """A pure rotation seen after a pair that moved: its covariance gains what a
        continuing translation could hide in its omega
        (:func:`flowmotion.core.uncertainty.hidden_translation_covariance`, on the depths of
        :attr:`last_depths` at the pair's first frame, the last moving pair's step continuing
        over this pair's interval), and the pair is ``uncertain`` when that moves the image by
        more than ``max_sigma_px``. Without such depths (the run has not moved yet, or a pair
        between had none) the rotation's own covariance stands."""
        seen_before = self.last_depths
        if est.status != Status.PURE_ROTATION or est.covariance is None or est.inliers is None \
                or seen_before is None or seen_before.frame != m.first_image_index:
            return est
        # Only while the camera moved a moment ago (a step does not stop at once); after that a
        # stop is as likely as a hidden step, and the rotation's own covariance stands.
        if not self.policy.hidden_translation_carries(m.t - seen_before.moved_until):
            return est
        continuing = m.interval / seen_before.interval
        structure = seen_before.structure
        points = m.samples.points[est.inliers]
        cells = (points[:, 1] // structure.cell_px).astype(np.int64) * structure.columns \
            + (points[:, 0] // structure.cell_px).astype(np.int64)
        order = np.argsort(structure.second_cells)
        known = structure.second_cells[order]
        at = np.clip(np.searchsorted(known, cells), 0, max(len(known) - 1, 0))
        seen = (known[at] == cells) if len(known) else np.zeros(len(cells), bool)
        centre = self.principal_point if self.principal_point is not None else \
            (points.min(axis=0) + points.max(axis=0)) / 2
        if not (np.isfinite(continuing) and continuing > 0):
            return est
        typical = weighted_median(seen_before.moved.second_log_inverse_depth.astype(float),
                                  seen_before.moved.second_weights.astype(float))  # only for a pure rotation
        log_inverse_depth = np.where(seen, structure.second_log_inverse_depth[order][at] if len(known) else 0.0,
                                     typical)
        inverse_depth = np.exp(log_inverse_depth.astype(float)) * continuing
        rays = (points - centre) / self.focal_px
        hidden = hidden_translation_covariance(rays, inverse_depth, self.parallax_px, self.focal_px)
        cov = est.covariance.copy()
        cov[:3, :3] += hidden / m.interval ** 2
        est = replace(est, covariance=cov)
        hidden_px = float(np.sqrt(np.trace(hidden))) * self.focal_px
        why = self.policy.hidden_translation_because(omega_sigma_px(est, m.interval, self.focal_px), hidden_px)
        return est if why is None else replace(est, status=Status.UNCERTAIN, message=why)

    def _scale(self, m: PairMeasurement, est: Egomotion) -> tuple:
        """Set :attr:`speed` for the pair's step; returns its ``scale_source``, the measured
        :class:`StepRatio` (None when there was nothing to compare) and the first frame of the
        pair whose step the ratio is to (None without a ratio).

        The anchor (:attr:`anchor`: the depths of the last frame whose step length the chain
        knows, in units of that step) is compared with the pair's first-frame depths. A pair
        that only rotates, or whose step changes the depths by less than
        :data:`flowmotion.core.scale.BRIDGE_MAX_DEPTH_CHANGE`, carries the anchor through its
        rotation to its second frame (its own tiny step, whose depths are mostly noise, never
        becomes the anchor: a near-stop or a pause to turn does not break the chain); any other
        pair makes its own second frame the anchor."""
        moving = est.ok and bool(np.all(np.isfinite(est.v)))
        structure = est.structure if est.ok and est.status in SCALE_STATUSES + (Status.PURE_ROTATION,) \
            and est.diagnostics.get("chosen_by") != UNRESOLVED else None
        depths = structure is not None and moving and structure.n_samples > 0
        ratio, reference = None, None
        anchor = self.anchor
        if depths and anchor is not None and anchor.frame == m.first_image_index:
            ratio, reference = step_ratio(anchor.structure, structure), anchor.pair
        plane_speed = self.scale.plane_speed(est)
        if plane_speed is not None:
            self.speed, source = plane_speed, "plane"
        elif ratio is not None and np.isfinite(ratio.ratio) and ratio.log_sigma <= MAX_RATIO_LOG_SIGMA \
                and anchor.step > 0:
            self.speed, source = ratio.ratio * anchor.step / m.interval, "ratio"
        else:
            source = "held" if self.anchored else "speed"
        if est.status == Status.DUPLICATE:
            return source, ratio, reference  # nothing seen: the next pair compares with the anchor as it is
        step = self.speed * m.interval if moving else 0.0
        if moving and not self.anchored and m.content_dt is not None:
            # The first moving pair follows duplicated frames: its interval spans them, and the
            # given speed over it is a step of unknown length (a camera that waited still looks
            # the same): the chain's unit is set by the next pair, over its own interval.
            self.anchor = None
            return source, ratio, reference
        if moving:
            self.anchored = True
        bridge = structure is not None and structure.transport is not None
        if bridge and anchor is not None and anchor.frame == m.first_image_index:
            self.anchor = anchor._replace(structure=transported(anchor.structure, structure.transport),
                                          frame=m.next_index)
        elif depths and np.isfinite(step) and step > 0:
            self.anchor = _Anchor(structure, m.next_index, step, m.index)
        else:
            self.anchor = None
        return source, ratio, reference