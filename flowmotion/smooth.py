"""The optional smoothing stage (``--smooth``): tracked pairs in, the same pairs out ``lag``
pairs later with their smoothed motion attached.

Between the tracker and the writers (:func:`flowmotion.pipeline.write_run`): every pair's
angular velocity and heading, with their covariance blocks, go into a fixed-lag
Kalman/RTS smoother each (:class:`flowmotion.core.smoothing.FixedLagSmoother`); a pair
leaves with :attr:`TrackedPair.smoothed` once ``lag`` later pairs have arrived, and
:meth:`PairSmoother.finish` (the end of the input, an interruption, an error) releases
the rest, smoothed with everything seen. The raw motion is never changed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Optional, Union

import numpy as np

from .config import DEFAULTS, setting
from .core.egomotion import Status
from .core.smoothing import (DISAGREEMENT_CHI2, HEADING_NOISE_GRID, JERK_NOISE_GRID, MODELS, OMEGA_NOISE_GRID,
                             FixedLagSmoother, SmoothedStep, measurement_chi2)
from .track import TrackedPair

__all__ = ["SmoothedMotion", "SmoothSettings", "PairSmoother", "DEFAULT_MODEL", "DEFAULT_LAG", "DEFAULT_OMEGA_NOISE",
           "DEFAULT_HEADING_NOISE", "MAX_LAG", "pair_time"]

# Chosen by measurement (docs/smoothing.md, benchmarks/smoothing.py): the constant-angular-
# acceleration model had the higher likelihood summed over the sequences and the smaller
# omega error at the maximum-likelihood noise. Omega's process noise is the run's own maximum
# likelihood: a fixed value (the median of the sequences' ML values, 0.13 rad/s^3/sqrt(Hz))
# made KITTI 28 % and TUM 39 % worse than raw, "auto" is no worse than raw on any sequence.
# The heading's fixed value is no worse than raw on every sequence, "auto" is (KITTI's RMS
# +11 %, TartanAir's median +12 %).
DEFAULT_MODEL = DEFAULTS["smooth_model"]
DEFAULT_OMEGA_NOISE = DEFAULTS["smooth_omega_noise"]  # or a number: rad/s^3 (random_walk: rad/s^2) per sqrt(Hz)
DEFAULT_HEADING_NOISE = DEFAULTS["smooth_heading_noise"]  # 1/s per sqrt(Hz)
DEFAULT_LAG = DEFAULTS["smooth_lag"]  # pairs: the fixed-lag values within 1 sigma of the whole-run smoother on every sequence
MAX_LAG = int(setting("smooth_lag").maximum)
NOISE_UNITS = {"constant_acceleration": "rad/s^3/sqrt(Hz) (angular jerk)",
               "random_walk": "rad/s^2/sqrt(Hz) (angular acceleration)"}
HEADING_NOISE_UNIT = "1/s/sqrt(Hz) (rate of change of the unit heading)"


@dataclass(frozen=True)
class SmoothedMotion:
    """A pair's smoothed motion (camera motion, camera axes of the pair's first frame).

    Attributes
    ----------
    omega : ndarray (3,)
        Smoothed angular velocity, rad/s (NaN when no pair of the run had one).
    omega_covariance : ndarray (3, 3)
        (rad/s)^2.
    omega_measured : bool
        The pair's own omega was used (False: predicted from the other pairs: no omega, or
        no covariance - the baseline estimators give none).
    v : ndarray (3,)
        Smoothed unit heading (NaN when no pair had one).
    v_covariance : ndarray (3, 3)
        In the tangent plane of ``v``.
    v_measured : bool
        The pair's own heading was used (False for ``pure_rotation`` pairs, among others).
    lag : int
        Later pairs the values were smoothed with.
    omega_chi2, v_chi2 : float
        The pair's own omega (heading) against its smoothed value, in units of their joint
        uncertainty (:func:`flowmotion.core.smoothing.measurement_chi2`: chi-square with 3
        (2) degrees of freedom when the covariances are honest); NaN when not measured.
    """

    omega: np.ndarray
    omega_covariance: np.ndarray
    omega_measured: bool
    v: np.ndarray
    v_covariance: np.ndarray
    v_measured: bool
    lag: int
    omega_chi2: float = math.nan
    v_chi2: float = math.nan

    @property
    def disagrees(self) -> bool:
        """The smoothed value is further from the pair's own measurement than their joint σ
        allows (omega's or the heading's chi-square above its 0.999 quantile,
        :data:`~flowmotion.core.smoothing.DISAGREEMENT_CHI2`)."""
        return bool(self.omega_chi2 > DISAGREEMENT_CHI2[3] or self.v_chi2 > DISAGREEMENT_CHI2[2])

    @property
    def omega_sigma(self) -> np.ndarray:
        """rad/s per axis."""
        return np.sqrt(np.clip(np.diag(self.omega_covariance), 0, None))

    @property
    def v_sigma_deg(self) -> float:
        """The heading's angular standard deviation, degrees (sqrt of the tangent covariance's trace)."""
        return float(np.degrees(np.sqrt(max(float(np.trace(self.v_covariance)), 0.0))))


@dataclass(frozen=True)
class SmoothSettings:
    """What the smoothing stage runs with (``RunOptions.smooth_*``).

    Attributes
    ----------
    lag : int
        Pairs a row waits for later pairs (the rows of every file are written this late).
    model : str
        ``constant_acceleration`` or ``random_walk`` (:func:`flowmotion.core.smoothing.process_model`).
    omega_noise : float or "auto"
        Process noise of omega in the model's unit (:data:`NOISE_UNITS`); ``auto``: the
        maximum-likelihood value over :data:`~flowmotion.core.smoothing.JERK_NOISE_GRID`
        (or ``OMEGA_NOISE_GRID``), estimated from the pairs seen so far.
    heading_noise : float or "auto"
        Of the heading, 1/s per sqrt(Hz); ``auto`` over ``HEADING_NOISE_GRID``.
    """

    lag: int = DEFAULT_LAG
    model: str = DEFAULT_MODEL
    omega_noise: Union[float, str] = DEFAULT_OMEGA_NOISE
    heading_noise: Union[float, str] = DEFAULT_HEADING_NOISE

    @classmethod
    def from_options(cls, opts) -> "SmoothSettings":
        model = opts.smooth_model
        omega = opts.smooth_omega_noise if opts.smooth_omega_noise is not None else DEFAULT_OMEGA_NOISE
        heading = opts.smooth_heading_noise if opts.smooth_heading_noise is not None else DEFAULT_HEADING_NOISE
        return cls(int(opts.smooth_lag), model, omega, heading)

    def omega_grid(self) -> np.ndarray:
        if self.omega_noise == "auto":
            return JERK_NOISE_GRID if self.model == "constant_acceleration" else OMEGA_NOISE_GRID
        return np.array([float(self.omega_noise)])

    def heading_grid(self) -> np.ndarray:
        return HEADING_NOISE_GRID if self.heading_noise == "auto" else np.array([float(self.heading_noise)])


MAX_NOISE = 1e6  # a process noise this large means no smoothing at all; beyond it the filter's algebra overflows


def parse_noise(value) -> Union[float, str, None]:
    """A noise option: None, ``"auto"`` or a positive number up to :data:`MAX_NOISE` (as a number or its text)."""
    if value is None or value == "auto":
        return value
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    if isinstance(value, bool) or not (math.isfinite(number) and 0 < number <= MAX_NOISE):
        raise ValueError(f"must be a positive number up to {MAX_NOISE:g} or 'auto', got {value!r}")
    return number


def pair_time(pair: TrackedPair) -> float:
    """The time a pair's motion is taken at: the middle of its row's interval, s."""
    m = pair.measurement
    return float(m.t + 0.5 * m.dt)


def _measurements(pair: TrackedPair):
    est = pair.motion
    cov = est.covariance
    omega = est.omega if est.ok else np.full(3, np.nan)
    v = est.v if est.status != Status.PURE_ROTATION else np.full(3, np.nan)  # no heading to speak of
    if cov is None or np.shape(cov) != (6, 6):
        return omega, None, v, None
    cov = np.asarray(cov, float)
    return omega, cov[:3, :3], v, cov[3:, 3:]


def _chi2(step: SmoothedStep, y, covariance, heading: bool) -> float:
    """:func:`measurement_chi2` of one pair's measurement (NaN when the smoother did not use it)."""
    if not step.measured or covariance is None:
        return math.nan
    return float(measurement_chi2(y[None], covariance[None], step.mean[None], step.covariance[None], heading)[0])


class PairSmoother:
    """The smoothing stage: ``push(pairs)`` and ``finish()`` return tracked pairs with
    ``smoothed`` set, in frame order, each ``lag`` pairs after it came in (fewer at the end).

    Parameters
    ----------
    settings : SmoothSettings
    """

    def __init__(self, settings: SmoothSettings):
        if settings.model not in MODELS:
            raise ValueError(f"smooth model must be one of {', '.join(MODELS)}, got {settings.model!r}")
        self.settings = settings
        self._omega = FixedLagSmoother(settings.lag, settings.omega_grid(), settings.model)
        self._heading = FixedLagSmoother(settings.lag, settings.heading_grid(), heading=True)
        self._held: list[TrackedPair] = []
        self.counts = {"pairs": 0, "omega_measured": 0, "heading_measured": 0, "disagreeing": 0}
        self._used = {"omega": [], "heading": []}  # noise used per emitted pair

    def push(self, pairs) -> list[TrackedPair]:
        out = []
        for pair in pairs:
            t = pair_time(pair)
            omega, omega_cov, v, v_cov = _measurements(pair)
            self._held.append(pair)
            out += self._attach(self._omega.push(t, omega, omega_cov), self._heading.push(t, v, v_cov))
        return out

    def finish(self) -> list[TrackedPair]:
        """The pairs still waiting, smoothed with every pair seen."""
        return self._attach(self._omega.finish(), self._heading.finish())

    def _attach(self, omegas: list[SmoothedStep], headings: list[SmoothedStep]) -> list[TrackedPair]:
        out = []
        for w, h in zip(omegas, headings):  # the two smoothers emit the same steps
            pair = self._held.pop(0)
            omega, omega_cov, v, v_cov = _measurements(pair)
            omega_chi2 = _chi2(w, omega, omega_cov, heading=False)
            v_chi2 = _chi2(h, v, v_cov, heading=True)
            smoothed = SmoothedMotion(w.mean, w.covariance, w.measured, h.mean, h.covariance, h.measured, w.lag,
                                      omega_chi2, v_chi2)
            self.counts["pairs"] += 1
            self.counts["disagreeing"] += int(smoothed.disagrees)
            self.counts["omega_measured"] += int(w.measured)
            self.counts["heading_measured"] += int(h.measured)
            self._used["omega"].append(w.noise)
            self._used["heading"].append(h.noise)
            out.append(replace(pair, smoothed=smoothed))
        return out

    def summary(self) -> dict:
        """summary.json's ``smoothing``: the settings, the noise values used (with ``auto``:
        the maximum-likelihood value over every pair, and the range used as the estimate
        settled), the pairs measured and predicted."""
        s = self.settings

        def noise(kind: str, setting, smoother: FixedLagSmoother, unit: str) -> dict:
            used = self._used[kind]
            out = {"setting": setting, "unit": unit}
            if setting == "auto":
                out["maximum_likelihood"] = smoother.best_noise if smoother.has_noise_estimate else None
                out["grid"] = [float(smoother.noise[0]), float(smoother.noise[-1]), len(smoother.noise)]
                out["used_min"] = min(used) if used else None
                out["used_max"] = max(used) if used else None
            return out

        return {"method": "Kalman filter + fixed-lag Rauch-Tung-Striebel smoother (flowmotion.core.smoothing)",
                "model": s.model, "lag_pairs": s.lag,
                "omega_noise": noise("omega", s.omega_noise, self._omega, NOISE_UNITS[s.model]),
                "heading_noise": noise("heading", s.heading_noise, self._heading, HEADING_NOISE_UNIT),
                "pairs": self.counts["pairs"], "pairs_omega_measured": self.counts["omega_measured"],
                "pairs_heading_measured": self.counts["heading_measured"],
                "pairs_disagreeing": self.counts["disagreeing"],
                "disagreement": (f"smooth_disagrees: the pair's own omega or heading is further from its smoothed "
                                 f"value than chi-square's 0.999 quantile ({DISAGREEMENT_CHI2[3]:.2f} for omega, "
                                 f"{DISAGREEMENT_CHI2[2]:.2f} for the heading)"),
                "time_of_pair": "t + dt/2 (s)", "files": ["motion.csv (columns *_smooth*)", "trajectory_smoothed.tum"]}


def integrate_smoothed(pair: TrackedPair, R_wc: np.ndarray, t_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The next pose of the smoothed trajectory, with the integration of ``trajectory.tum``
    (:func:`flowmotion.core.trajectory.integrate_step`): smoothed omega over the pair's
    interval, translation along the smoothed heading at the pair's speed. ``duplicate``
    pairs add nothing (the next pair's interval covers their time, as in the raw
    trajectory), ``pure_rotation`` pairs no translation (none was detected)."""
    from .core.trajectory import integrate_step

    s: Optional[SmoothedMotion] = pair.smoothed
    status = pair.motion.status
    if s is None or status == Status.DUPLICATE:
        return R_wc, t_wc
    v = s.v if status != Status.PURE_ROTATION else np.full(3, np.nan)
    return integrate_step(R_wc, t_wc, s.omega, v, pair.measurement.interval, pair.speed)
