"""Temporal smoothing of per-pair angular velocity and heading (pure numpy, no I/O).

A linear Kalman filter with a Rauch-Tung-Striebel (RTS) backward pass over a sequence of
per-pair measurements, each with its own covariance, at irregular times: the batch
smoother (:func:`smooth_omega`, :func:`smooth_heading`), the filter's marginal likelihood
for choosing the process noise (:func:`log_likelihood`, :func:`fit_noise`) and a fixed-lag
variant that takes pairs one at a time (:class:`FixedLagSmoother`).

Everything is vectorised over a leading axis of process-noise values, so a grid of noise
values is filtered in one pass (the maximum-likelihood fit, ``noise="auto"`` of the
pipeline).

Units (docs/conventions.md): times in s; angular velocity in rad/s (the camera's, camera
axes); heading a unit vector (camera axes, dimensionless).

References
----------
H. E. Rauch, F. Tung, C. T. Striebel, "Maximum likelihood estimates of linear dynamic
systems", AIAA Journal 3(8), 1445-1450, 1965.
S. Särkkä, *Bayesian Filtering and Smoothing*, Cambridge University Press, 2013
(Kalman filter: Sec. 4.3; energy function / marginal likelihood: Sec. 12.3; RTS: Sec. 8.2;
the Wiener-velocity and Wiener-acceleration models: Sec. 2.4 and 4.3).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ._checks import as_float_array, check_last_dims

__all__ = ["MODELS", "OMEGA_NOISE_GRID", "HEADING_NOISE_GRID", "JERK_NOISE_GRID", "Smoothed", "KalmanResult",
           "valid_measurements", "process_model", "kalman_filter", "rts_smoother", "smooth_omega",
           "smooth_heading", "normalize_heading", "log_likelihood", "fit_noise", "NoiseFit", "FixedLagSmoother",
           "SmoothedStep", "measurement_chi2", "DISAGREEMENT_PROBABILITY", "DISAGREEMENT_CHI2"]

MODELS = ("random_walk", "constant_acceleration")
OMEGA_PRIOR_SIGMA = 10.0  # rad/s: the diffuse prior of omega (and rad/s^2 of the angular acceleration)
HEADING_PRIOR_SIGMA = 1.0  # per axis of the heading, about a prior mean of zero
LOG2PI = float(np.log(2.0 * np.pi))
# Grids of the maximum-likelihood fit, 8 values per decade (steps of 33 %; the likelihood is
# much flatter than that near its maximum):
OMEGA_NOISE_GRID = 10.0 ** np.arange(-4.0, 2.0 + 1e-9, 0.125)  # rad/s^2 per sqrt(Hz), random walk
JERK_NOISE_GRID = 10.0 ** np.arange(-3.0, 4.0 + 1e-9, 0.125)  # rad/s^3 per sqrt(Hz), constant acceleration
HEADING_NOISE_GRID = 10.0 ** np.arange(-4.0, 1.0 + 1e-9, 0.125)  # 1/sqrt(s) (rad/s per sqrt(Hz))
# A measurement disagrees with its smoothed value beyond this upper-tail probability of the
# chi-square law of its residual (measurement_chi2); the quantiles, per degree of freedom, are
# scipy.stats.chi2.ppf(1 - 0.001, dof) (tests/test_smoothing.py checks them):
DISAGREEMENT_PROBABILITY = 0.001
DISAGREEMENT_CHI2 = {3: 16.266236196238129, 2: 13.815510557964274}
_RESIDUAL_FLOOR = 1e-2  # eigenvalues of the residual covariance, whitened by the measurement's, floored at this


# --------------------------------------------------------------------------- checks
def _times(t) -> np.ndarray:
    t = as_float_array(t, "t")
    if t.ndim != 1:
        raise ValueError(f"t must have shape (n,), got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("t must be finite")
    if np.any(np.diff(t) < 0):
        raise ValueError("t must be non-decreasing")
    return t


def _measurements(t, y, R, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = _times(t)
    y = check_last_dims(as_float_array(y, name), (3,), name)
    if y.shape != (len(t), 3):
        raise ValueError(f"{name} must have shape ({len(t)}, 3) (one row per time), got {y.shape}")
    if R is None:
        R = np.full((len(t), 3, 3), np.nan)
    R = check_last_dims(as_float_array(R, "covariance"), (3, 3), "covariance")
    if R.shape != (len(t), 3, 3):
        raise ValueError(f"covariance must have shape ({len(t)}, 3, 3), got {R.shape}")
    return t, y, R


def _noise(noise) -> np.ndarray:
    q = np.atleast_1d(as_float_array(noise, "noise"))
    if q.ndim != 1 or not len(q) or not np.all(np.isfinite(q)) or np.any(q <= 0):
        raise ValueError(f"noise must be a positive number or a 1-D array of them, got {noise!r}")
    return q


def _model(model: str) -> int:
    if model not in MODELS:
        raise ValueError(f"model must be one of {', '.join(MODELS)}, got {model!r}")
    return 3 if model == "random_walk" else 6


def valid_measurements(y, covariance) -> np.ndarray:
    """Which rows are usable measurements: a finite 3-vector with a finite, symmetric,
    positive semi-definite, non-zero 3x3 covariance.

    Parameters
    ----------
    y : array_like (n, 3)
    covariance : array_like (n, 3, 3) or None

    Returns
    -------
    ndarray (n,) of bool
    """
    y = check_last_dims(as_float_array(y, "y"), (3,), "y")
    if covariance is None:
        return np.zeros(y.shape[:-1], bool)
    R = check_last_dims(as_float_array(covariance, "covariance"), (3, 3), "covariance")
    ok = np.all(np.isfinite(y), axis=-1) & np.all(np.isfinite(R), axis=(-2, -1))
    Rs = np.where(ok[..., None, None], R, np.eye(3))
    scale = np.max(np.abs(Rs), axis=(-2, -1))
    ok &= np.all(np.abs(Rs - np.swapaxes(Rs, -1, -2)) <= 1e-9 * scale[..., None, None], axis=(-2, -1))
    eig = np.linalg.eigvalsh(0.5 * (Rs + np.swapaxes(Rs, -1, -2)))
    return ok & (eig[..., -1] > 0) & (eig[..., 0] >= -1e-9 * eig[..., -1])


# --------------------------------------------------------------------------- the model
def process_model(dt, noise, model: str = "random_walk") -> tuple[np.ndarray, np.ndarray]:
    """Transition matrix and process-noise covariance of one step.

    Parameters
    ----------
    dt : float
        Time step, s (>= 0).
    noise : float or array_like (G,)
        Square root of the spectral density of the white noise driving the model:
        angular acceleration in rad/s^2 per sqrt(Hz) for ``random_walk`` (and for the
        heading, 1/s per sqrt(Hz)); angular jerk in rad/s^3 per sqrt(Hz) for
        ``constant_acceleration``.
    model : {"random_walk", "constant_acceleration"}

    Returns
    -------
    F : ndarray (d, d)
    Q : ndarray (G, d, d)
        ``d = 3`` (state: omega) or 6 (state: omega, angular acceleration).

    Notes
    -----
    ``random_walk`` (the Wiener velocity model): ``d omega / dt = w(t)`` with ``w`` white,
    ``E[w(t) w(s)^T] = noise^2 I delta(t - s)``; over a step ``F = I``, ``Q = noise^2 dt I``.

    ``constant_acceleration`` (the Wiener acceleration model): state ``(omega, alpha)``,
    ``d alpha / dt = w(t)``; ``F = [[I, dt I], [0, I]]``,
    ``Q = noise^2 [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]`` (Särkkä 2013, eq. 4.22 - 4.23).
    """
    d = _model(model)
    q2 = _noise(noise) ** 2
    dt = float(dt)
    if not np.isfinite(dt) or dt < 0:
        raise ValueError(f"dt must be finite and >= 0, got {dt}")
    eye = np.eye(3)
    if d == 3:
        return eye.copy(), q2[:, None, None] * (dt * eye)
    F = np.eye(6)
    F[:3, 3:] = dt * eye
    block = np.block([[dt ** 3 / 3 * eye, dt ** 2 / 2 * eye], [dt ** 2 / 2 * eye, dt * eye]])
    return F, q2[:, None, None] * block


# --------------------------------------------------------------------------- one step each
def _prior(G: int, d: int, prior_sigma: float, mean0: Optional[np.ndarray] = None):
    x = np.zeros((G, d))
    if mean0 is not None:
        x[:, :3] = mean0
    P = np.broadcast_to(prior_sigma ** 2 * np.eye(d), (G, d, d)).copy()
    return x, P


def _predict(x, P, F, Q):
    x = x @ F.T
    P = F @ P @ F.T + Q
    return x, 0.5 * (P + np.swapaxes(P, -1, -2))


def _update(x, P, y, R):
    """Measurement ``y = H x + e``, ``e ~ N(0, R)``, ``H = [I 0]``: the filtered state (Joseph
    form) and the log-likelihood of the innovation, per noise value."""
    d = x.shape[-1]
    S = P[:, :3, :3] + R
    e = y - x[:, :3]
    PHt = P[:, :, :3]
    K = np.swapaxes(np.linalg.solve(S, np.swapaxes(PHt, -1, -2)), -1, -2)  # P H^T S^-1 (S symmetric)
    x = x + np.einsum("gij,gj->gi", K, e)
    IKH = np.broadcast_to(np.eye(d), P.shape).copy()
    IKH[:, :, :3] -= K
    P = IKH @ P @ np.swapaxes(IKH, -1, -2) + K @ R @ np.swapaxes(K, -1, -2)
    _, logdet = np.linalg.slogdet(S)
    mahal = np.einsum("gi,gi->g", e, np.linalg.solve(S, e[..., None])[..., 0])
    return x, 0.5 * (P + np.swapaxes(P, -1, -2)), -0.5 * (mahal + logdet + 3 * LOG2PI)


def _rts_step(x_f, P_f, x_p_next, P_p_next, F_next, x_s_next, P_s_next):
    """One backward step: the smoothed state of step k from the filtered state of k, the
    prediction of k + 1 and the smoothed state of k + 1 (Rauch, Tung, Striebel 1965)."""
    C = np.swapaxes(np.linalg.solve(P_p_next, F_next @ P_f), -1, -2)  # P_f F^T P_p^-1 (P_p symmetric)
    x = x_f + np.einsum("gij,gj->gi", C, x_s_next - x_p_next)
    P = P_f + C @ (P_s_next - P_p_next) @ np.swapaxes(C, -1, -2)
    return x, 0.5 * (P + np.swapaxes(P, -1, -2))


# --------------------------------------------------------------------------- batch
@dataclass(frozen=True)
class KalmanResult:
    """The forward pass of :func:`kalman_filter` (``G`` noise values, ``n`` steps, state ``d``).

    Attributes
    ----------
    x_pred, P_pred : ndarray (G, n, d), (G, n, d, d)
        Predicted state of step k from the steps before (step 0: the prior).
    x_filt, P_filt : ndarray (G, n, d), (G, n, d, d)
        Filtered state (equal to the prediction where the step is not measured).
    F : ndarray (n, d, d)
        Transition from step k - 1 to k (step 0: identity).
    log_likelihood : ndarray (G, n)
        Log-density of each measured step's innovation (0 where not measured).
    measured : ndarray (n,) of bool
    noise : ndarray (G,)
    model : str
    """

    x_pred: np.ndarray
    P_pred: np.ndarray
    x_filt: np.ndarray
    P_filt: np.ndarray
    F: np.ndarray
    log_likelihood: np.ndarray
    measured: np.ndarray
    noise: np.ndarray
    model: str


def kalman_filter(t, y, covariance, noise, model: str = "random_walk",
                  prior_sigma: float = OMEGA_PRIOR_SIGMA) -> KalmanResult:
    """Kalman filter of 3-vector measurements with per-step covariances at times ``t``.

    Parameters
    ----------
    t : array_like (n,)
        Time of each measurement, s, non-decreasing (the steps are ``diff(t)``, any size).
    y : array_like (n, 3)
        Measurements (NaN rows: not measured, prediction only).
    covariance : array_like (n, 3, 3) or None
        Covariance of each measurement, units of ``y`` squared; rows that are not finite,
        symmetric and positive semi-definite make their step prediction-only
        (:func:`valid_measurements`).
    noise : float or array_like (G,)
        Process noise (:func:`process_model`), one filter per value.
    model : {"random_walk", "constant_acceleration"}
    prior_sigma : float
        Standard deviation of the zero-mean diffuse prior of every state component.

    Returns
    -------
    KalmanResult

    Notes
    -----
    Prediction ``x_k|k-1 = F_k x_k-1|k-1``, ``P_k|k-1 = F_k P_k-1|k-1 F_k^T + Q_k``; update
    (measured steps) with ``H = [I 0]``: ``S_k = H P_k|k-1 H^T + R_k``,
    ``K_k = P_k|k-1 H^T S_k^-1``, ``x_k|k = x_k|k-1 + K_k (y_k - H x_k|k-1)``,
    ``P_k|k = (I - K_k H) P_k|k-1 (I - K_k H)^T + K_k R_k K_k^T`` (Joseph form: symmetric
    and positive semi-definite in floating point). Särkkä 2013, Theorem 4.2.

    References
    ----------
    S. Särkkä, *Bayesian Filtering and Smoothing*, Cambridge University Press, 2013.
    """
    t, y, R = _measurements(t, y, covariance, "y")
    d = _model(model)
    q = _noise(noise)
    G, n = len(q), len(t)
    measured = valid_measurements(y, R)
    out = {k: np.empty((G, n, d)) for k in ("x_pred", "x_filt")}
    out.update({k: np.empty((G, n, d, d)) for k in ("P_pred", "P_filt")})
    F_all = np.empty((n, d, d))
    ll = np.zeros((G, n))
    x, P = _prior(G, d, prior_sigma)
    for k in range(n):
        if k:
            F, Q = process_model(t[k] - t[k - 1], q, model)
            x, P = _predict(x, P, F, Q)
        else:
            F = np.eye(d)
        F_all[k] = F
        out["x_pred"][:, k], out["P_pred"][:, k] = x, P
        if measured[k]:
            x, P, ll[:, k] = _update(x, P, y[k], R[k])
        out["x_filt"][:, k], out["P_filt"][:, k] = x, P
    return KalmanResult(out["x_pred"], out["P_pred"], out["x_filt"], out["P_filt"], F_all, ll, measured, q, model)


def rts_smoother(kf: KalmanResult) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel backward pass over a :func:`kalman_filter` result.

    Returns
    -------
    x_smooth : ndarray (G, n, d)
    P_smooth : ndarray (G, n, d, d)

    Notes
    -----
    With ``C_k = P_k|k F_k+1^T P_k+1|k^-1``:
    ``x_k|n = x_k|k + C_k (x_k+1|n - x_k+1|k)``,
    ``P_k|n = P_k|k + C_k (P_k+1|n - P_k+1|k) C_k^T`` (Särkkä 2013, Theorem 8.2).
    """
    n = kf.x_filt.shape[1]
    xs, Ps = np.empty_like(kf.x_filt), np.empty_like(kf.P_filt)
    if not n:
        return xs, Ps
    x, P = kf.x_filt[:, -1], kf.P_filt[:, -1]
    xs[:, -1], Ps[:, -1] = x, P
    for k in range(n - 2, -1, -1):
        x, P = _rts_step(kf.x_filt[:, k], kf.P_filt[:, k], kf.x_pred[:, k + 1], kf.P_pred[:, k + 1], kf.F[k + 1], x, P)
        xs[:, k], Ps[:, k] = x, P
    return xs, Ps


def _skip(model: str) -> int:
    return _model(model) // 3  # measured steps the diffuse prior decides (omega; omega and alpha)


def _total_log_likelihood(ll: np.ndarray, measured: np.ndarray, skip: int) -> np.ndarray:
    """Sum over the measured steps after the first ``skip`` ones (those the diffuse prior
    dominates), per noise value: (G,)."""
    idx = np.flatnonzero(measured)[skip:]
    return ll[:, idx].sum(axis=1)


@dataclass(frozen=True)
class Smoothed:
    """Smoothed means and covariances of a sequence (``G`` noise values, ``n`` steps).

    Attributes
    ----------
    mean : ndarray (n, 3) or (G, n, 3)
        The smoothed omega (rad/s) or unit heading (NaN where it has no direction).
    covariance : ndarray (n, 3, 3) or (G, n, 3, 3)
        Its covariance (for the heading: in the tangent plane, rank 2).
    measured : ndarray (n,) of bool
        Whether the step's own measurement was used (False: prediction only, from the
        other steps).
    log_likelihood : float or ndarray (G,)
        The filter's marginal log-likelihood of the measurements (:func:`log_likelihood`).
    noise : float or ndarray (G,)
        The process noise used.
    """

    mean: np.ndarray
    covariance: np.ndarray
    measured: np.ndarray
    log_likelihood: object
    noise: object

    @property
    def sigma(self) -> np.ndarray:
        """Standard deviations (sqrt of the covariance's diagonal), units of the mean."""
        return np.sqrt(np.clip(np.diagonal(self.covariance, axis1=-2, axis2=-1), 0, None))


def _squeeze(noise, *arrays):
    if np.ndim(noise) == 0:
        return tuple(a[0] for a in arrays)
    return arrays


def smooth_omega(t, omega, covariance, noise, model: str = "random_walk",
                 prior_sigma: float = OMEGA_PRIOR_SIGMA) -> Smoothed:
    """RTS-smoothed camera angular velocity of a sequence of frame pairs.

    Parameters
    ----------
    t : array_like (n,)
        Time of each pair, s (the pipeline uses the middle of the pair's interval),
        non-decreasing.
    omega : array_like (n, 3)
        Each pair's angular velocity, rad/s (NaN: no estimate, prediction only).
    covariance : array_like (n, 3, 3) or None
        Each pair's omega covariance, (rad/s)^2 (``Egomotion.covariance[:3, :3]``); a
        missing or invalid one makes the pair prediction-only.
    noise : float or array_like (G,)
        Process noise: angular acceleration, rad/s^2 per sqrt(Hz) (``random_walk``), or
        angular jerk, rad/s^3 per sqrt(Hz) (``constant_acceleration``).
    model : {"random_walk", "constant_acceleration"}
    prior_sigma : float
        rad/s (and rad/s^2): the diffuse prior.

    Returns
    -------
    Smoothed
        ``mean`` (n, 3) rad/s and ``covariance`` (n, 3, 3) (with a leading ``G`` axis when
        ``noise`` is an array).

    Notes
    -----
    The state is ``x_k = omega(t_k)`` (with ``alpha(t_k)`` for ``constant_acceleration``),
    ``x_k = F_k x_k-1 + q_k``, ``q_k ~ N(0, Q_k)`` (:func:`process_model`), and each
    measured pair ``y_k = H x_k + r_k``, ``r_k ~ N(0, R_k)``, ``H = [I 0]``. The Kalman
    filter gives ``x_k|k``; the RTS pass ``x_k|n``, the mean of ``omega(t_k)`` given every
    pair, and its covariance, which is honest when the ``R_k`` are. A pair's own
    measurement is treated as that of ``omega`` at ``t_k``, not as the mean over its
    interval (a difference of ``noise^2 dt / 3`` in variance, negligible at video rates).

    Examples
    --------
    >>> t = np.arange(5) / 30.0
    >>> w = np.array([[0.1, 0.0, 0.0]] * 5)
    >>> R = np.broadcast_to(1e-4 * np.eye(3), (5, 3, 3))
    >>> s = smooth_omega(t, w, R, noise=0.1)
    >>> bool(np.all(s.sigma < 0.01))
    True
    """
    kf = kalman_filter(t, omega, covariance, noise, model, prior_sigma)
    xs, Ps = rts_smoother(kf)
    ll = _total_log_likelihood(kf.log_likelihood, kf.measured, _skip(model))
    mean, cov = xs[..., :3], Ps[..., :3, :3]
    if not kf.measured.any():  # the prior's values: nothing is known
        mean, cov = np.full_like(mean, np.nan), np.full_like(cov, np.nan)
    mean, cov, ll = _squeeze(noise, mean, cov, ll)
    return Smoothed(mean, cov, kf.measured, float(ll) if np.ndim(noise) == 0 else ll,
                    float(noise) if np.ndim(noise) == 0 else kf.noise)


def normalize_heading(mean, covariance) -> tuple[np.ndarray, np.ndarray]:
    """A heading estimated in R^3 as a unit vector with its covariance in the tangent plane.

    Parameters
    ----------
    mean : array_like (..., 3)
    covariance : array_like (..., 3, 3)

    Returns
    -------
    unit : ndarray (..., 3)
        ``mean / |mean|`` (NaN where ``mean`` is zero or not finite: no direction known).
    covariance : ndarray (..., 3, 3)
        ``J P J^T`` with ``J = (I - u u^T) / |mean|``, the Jacobian of the normalization.
    """
    x = check_last_dims(as_float_array(mean, "mean"), (3,), "mean")
    P = check_last_dims(as_float_array(covariance, "covariance"), (3, 3), "covariance")
    norm = np.linalg.norm(x, axis=-1)
    ok = np.isfinite(norm) & (norm > 0)
    safe = np.where(ok, norm, 1.0)[..., None]
    u = np.where(ok[..., None], x / safe, np.nan)
    J = (np.eye(3) - u[..., :, None] * u[..., None, :]) / safe[..., None]
    cov = J @ P @ np.swapaxes(J, -1, -2)
    return u, np.where(ok[..., None, None], 0.5 * (cov + np.swapaxes(cov, -1, -2)), np.nan)


def smooth_heading(t, v, covariance, noise, prior_sigma: float = HEADING_PRIOR_SIGMA) -> Smoothed:
    """RTS-smoothed unit heading (direction of the camera's translation) of a sequence.

    Parameters
    ----------
    t : array_like (n,)
        Time of each pair, s, non-decreasing.
    v : array_like (n, 3)
        Each pair's unit heading, camera axes (NaN where unobservable, e.g.
        ``pure_rotation`` pairs: prediction only).
    covariance : array_like (n, 3, 3) or None
        Each pair's heading covariance (``Egomotion.covariance[3:, 3:]``, rank 2: tangent
        to the sphere).
    noise : float or array_like (G,)
        Process noise of the heading, 1/s per sqrt(Hz) (a random walk in R^3: over a step
        ``dt`` the direction changes by about ``noise sqrt(2 dt)`` rad).
    prior_sigma : float
        Per axis, about a prior mean of zero (no direction).

    Returns
    -------
    Smoothed
        ``mean`` unit vectors (NaN where no pair had a heading), ``covariance`` in the
        tangent plane (:func:`normalize_heading`).

    Notes
    -----
    The heading is smoothed as a vector in R^3 with the random-walk model
    (:func:`process_model`) and the per-pair covariances as given (their zero variance
    along the measured direction says its length is exactly 1), then normalized; the
    covariance is carried through the normalization to first order.
    """
    kf = kalman_filter(t, v, covariance, noise, "random_walk", prior_sigma)
    xs, Ps = rts_smoother(kf)
    unit, cov = normalize_heading(xs, Ps)
    ll = _total_log_likelihood(kf.log_likelihood, kf.measured, 1)
    mean, cov, ll = _squeeze(noise, unit, cov, ll)
    return Smoothed(mean, cov, kf.measured, float(ll) if np.ndim(noise) == 0 else ll,
                    float(noise) if np.ndim(noise) == 0 else kf.noise)


# --------------------------------------------------------------------------- the noise
def log_likelihood(t, y, covariance, noise, model: str = "random_walk",
                   prior_sigma: float = OMEGA_PRIOR_SIGMA) -> np.ndarray:
    """The filter's marginal log-likelihood of the measurements, per process-noise value.

    Parameters
    ----------
    t, y, covariance, noise, model, prior_sigma
        As :func:`kalman_filter`.

    Returns
    -------
    ndarray (G,)
        ``sum_k log N(e_k; 0, S_k)`` over the measured steps, ``e_k = y_k - H x_k|k-1``,
        ``S_k = H P_k|k-1 H^T + R_k``, leaving out the first measured step (first two
        with ``constant_acceleration``) that the diffuse prior dominates (Särkkä 2013,
        Sec. 12.3.1: the prediction-error decomposition).
    """
    kf = kalman_filter(t, y, covariance, noise, model, prior_sigma)
    return _total_log_likelihood(kf.log_likelihood, kf.measured, _skip(model))


@dataclass(frozen=True)
class NoiseFit:
    """The maximum-likelihood process noise of :func:`fit_noise`.

    Attributes
    ----------
    noise : float
        The grid value of highest likelihood (what :class:`FixedLagSmoother` with the grid
        uses), NaN without enough measurements.
    refined : float
        A parabola through the log-likelihood at the best grid value and its neighbours,
        in log(noise) (for reporting; equal to ``noise`` at the grid's ends).
    at_bound : bool
        The best value is the grid's smallest or largest: the likelihood still rises
        beyond it.
    grid, log_likelihood : ndarray (G,)
    n_terms : int
        Measured steps in the likelihood.
    """

    noise: float
    refined: float
    at_bound: bool
    grid: np.ndarray
    log_likelihood: np.ndarray
    n_terms: int


def _refine(grid: np.ndarray, ll: np.ndarray, i: int) -> float:
    if i == 0 or i == len(grid) - 1:
        return float(grid[i])
    x = np.log(grid[i - 1:i + 2])
    a, b, _ = np.polyfit(x - x[1], ll[i - 1:i + 2], 2)
    if a >= 0:
        return float(grid[i])
    return float(np.exp(x[1] + np.clip(-b / (2 * a), x[0] - x[1], x[2] - x[1])))


def fit_noise(t, y, covariance, model: str = "random_walk", grid=None, heading: bool = False) -> NoiseFit:
    """Maximum-likelihood process noise on a log grid.

    Parameters
    ----------
    t, y, covariance
        As :func:`kalman_filter` (for ``heading``: unit headings and their 3x3 blocks).
    model : {"random_walk", "constant_acceleration"}
    grid : array_like (G,), optional
        Noise values tried (default :data:`OMEGA_NOISE_GRID`, :data:`JERK_NOISE_GRID`,
        or :data:`HEADING_NOISE_GRID` with ``heading``).
    heading : bool
        The measurements are headings (random walk, the heading's prior).

    Returns
    -------
    NoiseFit
    """
    if heading:
        model = "random_walk"
    if grid is None:
        grid = HEADING_NOISE_GRID if heading else (OMEGA_NOISE_GRID if model == "random_walk" else JERK_NOISE_GRID)
    grid = _noise(grid)
    prior = HEADING_PRIOR_SIGMA if heading else OMEGA_PRIOR_SIGMA
    kf = kalman_filter(t, y, covariance, grid, model, prior)
    skip = _skip(model)
    ll = _total_log_likelihood(kf.log_likelihood, kf.measured, skip)
    n_terms = max(int(kf.measured.sum()) - skip, 0)
    if n_terms < 2:
        return NoiseFit(float("nan"), float("nan"), False, grid, ll, n_terms)
    i = int(np.argmax(ll))
    return NoiseFit(float(grid[i]), _refine(grid, ll, i), i in (0, len(grid) - 1), grid, ll, n_terms)


# --------------------------------------------------------------------------- consistency
def _heading_basis(y: np.ndarray) -> np.ndarray:
    """(..., 3, 2): an orthonormal basis of the plane tangent to the unit vectors ``y``."""
    other = np.where((np.abs(y[..., :1]) < 0.9), np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    b1 = np.cross(y, other)
    b1 /= np.linalg.norm(b1, axis=-1, keepdims=True)
    return np.stack([b1, np.cross(y, b1)], axis=-1)


def measurement_chi2(y, covariance, mean, mean_covariance, heading: bool = False) -> np.ndarray:
    """How far each measurement lies from its own smoothed value, in units of their joint
    uncertainty: the squared Mahalanobis distance of the smoothed residual.

    Parameters
    ----------
    y : array_like (n, 3)
        The measurements (rad/s, or unit headings with ``heading``).
    covariance : array_like (n, 3, 3)
        Their covariances ``R`` (for headings rank 2, tangent to the sphere at ``y``).
    mean : array_like (n, 3)
        The smoothed values that used them (:class:`SmoothedStep`, :func:`smooth_omega`).
    mean_covariance : array_like (n, 3, 3)
        Their covariances ``P``.
    heading : bool
        ``y`` and ``mean`` are unit headings: the residual is the tangent vector at ``y``
        towards ``mean`` (its length the angle between them), two degrees of freedom.

    Returns
    -------
    ndarray (n,)
        ``d^2 = e^T (R - P)^-1 e``; chi-square with 3 degrees of freedom (2 for headings)
        when the covariances are honest; NaN where an input is not finite or ``R`` is not
        positive definite (in the tangent plane, for headings).

    Notes
    -----
    For a linear Gaussian smoother that used the measurement, the residual
    ``e = y - x_k|n`` has covariance ``R - P_k|n`` (the smoothed estimate is correlated
    with its own measurement), and the statistic equals the leave-one-out one,
    ``(y - x_k|-k)^T (R + P_k|-k)^-1 (y - x_k|-k)``: the measurement against what the
    other pairs say. ``R - P`` is ill-conditioned where the smoother follows its measurement
    closely; whitened by ``R`` (``I - L^-1 P L^-T``, ``R = L L^T``) its eigenvalues are
    floored at 0.01 (a conservative distance, where the smoother follows the measurement
    to within 10 % of its σ). A value above :data:`DISAGREEMENT_CHI2` (probability 0.001 for honest
    covariances) is the pipeline's ``smooth_disagrees``.

    References
    ----------
    S. Särkkä, *Bayesian Filtering and Smoothing*, 2013, Sec. 8.2 (smoothed covariances);
    Y. Bar-Shalom, X. R. Li, T. Kirubarajan, *Estimation with Applications to Tracking and
    Navigation*, Wiley 2001, Sec. 5.4 (consistency by normalized residuals).

    Examples
    --------
    >>> R = np.broadcast_to(1e-4 * np.eye(3), (2, 3, 3))
    >>> d2 = measurement_chi2([[0.1, 0, 0], [0.2, 0, 0]], R, [[0.1, 0, 0], [0.1, 0, 0]], 0.5 * R)
    >>> [round(float(x), 1) for x in d2]
    [0.0, 200.0]
    """
    y = check_last_dims(as_float_array(y, "y"), (3,), "y")
    R = check_last_dims(as_float_array(covariance, "covariance"), (3, 3), "covariance")
    m = check_last_dims(as_float_array(mean, "mean"), (3,), "mean")
    P = check_last_dims(as_float_array(mean_covariance, "mean_covariance"), (3, 3), "mean_covariance")
    if not (y.shape[:-1] == R.shape[:-2] == m.shape[:-1] == P.shape[:-2]):
        raise ValueError(f"shapes disagree: y {y.shape}, covariance {R.shape}, mean {m.shape}, "
                         f"mean_covariance {P.shape}")
    ok = (np.all(np.isfinite(y), -1) & np.all(np.isfinite(m), -1) & np.all(np.isfinite(R), (-2, -1))
          & np.all(np.isfinite(P), (-2, -1)))
    y, m = np.where(ok[..., None], y, [1.0, 0.0, 0.0]), np.where(ok[..., None], m, [1.0, 0.0, 0.0])
    R, P = np.where(ok[..., None, None], R, np.eye(3)), np.where(ok[..., None, None], P, 0.0)
    C = R - P
    if heading:
        B = _heading_basis(y)
        c = np.clip(np.sum(y * m, axis=-1), -1.0, 1.0)
        toward = m - c[..., None] * y
        norm = np.linalg.norm(toward, axis=-1, keepdims=True)
        angle = np.arccos(c)[..., None]
        # antipodal: every direction is as far; the first basis vector's is taken
        direction = np.where(norm > 1e-15, toward / np.where(norm > 1e-15, norm, 1.0),
                             np.where(c[..., None] < 0, B[..., 0], 0.0))
        e3 = angle * direction
        e = np.einsum("...ij,...i->...j", B, e3)
        Bt = np.swapaxes(B, -1, -2)
        C, R = Bt @ C @ B, Bt @ R @ B
    else:
        e = y - m
    # Whitened by R (affine invariant): C_w = L^-1 (R - P) L^-T = I - L^-1 P L^-T, e_w = L^-1 e.
    dim = e.shape[-1]
    R = 0.5 * (R + np.swapaxes(R, -1, -2))
    eig = np.linalg.eigvalsh(R)
    ok &= eig[..., 0] > 1e-12 * np.maximum(eig[..., -1], 1e-300)  # a usable measurement covariance
    R = np.where(ok[..., None, None], R, np.eye(dim))
    scale = np.maximum(np.trace(R, axis1=-2, axis2=-1), 1e-300)[..., None, None]
    L = np.linalg.cholesky(R / scale + 1e-12 * np.eye(dim)) * np.sqrt(scale)
    e_w = np.linalg.solve(L, e[..., None])[..., 0]
    Linv_C = np.linalg.solve(L, C)
    C_w = np.swapaxes(np.linalg.solve(L, np.swapaxes(Linv_C, -1, -2)), -1, -2)
    lam, vec = np.linalg.eigh(0.5 * (C_w + np.swapaxes(C_w, -1, -2)))
    lam = np.maximum(lam, _RESIDUAL_FLOOR)
    proj = np.einsum("...ij,...i->...j", vec, e_w)
    d2 = np.sum(proj ** 2 / lam, axis=-1)
    return np.where(ok, d2, np.nan)


# --------------------------------------------------------------------------- fixed lag
@dataclass(frozen=True)
class SmoothedStep:
    """One step's smoothed value from :class:`FixedLagSmoother`.

    Attributes
    ----------
    index : int
        The step (0 = the first pushed).
    mean : ndarray (3,)
        Smoothed omega, rad/s, or unit heading (NaN: no direction known).
    covariance : ndarray (3, 3)
    measured : bool
        Whether the step's own measurement was used.
    noise : float
        The process noise it was smoothed with (with a grid: the maximum-likelihood value
        over every step pushed when it was emitted).
    lag : int
        Later steps it was smoothed with (``lag``, fewer at the end of a run).
    """

    index: int
    mean: np.ndarray
    covariance: np.ndarray
    measured: bool
    noise: float
    lag: int


class FixedLagSmoother:
    """Streaming smoother: the value of step k once step k + ``lag`` has arrived.

    ``push(t, y, covariance)`` filters one step and returns the steps now ready (at most
    one); ``finish()`` returns the rest, smoothed with everything pushed (the RTS pass over
    the last window). Each emitted value is the exact ``E[x_k | y_0 .. y_k+lag]``: with
    ``lag`` at least the number of steps, the outputs equal :func:`smooth_omega` /
    :func:`smooth_heading` (bitwise: the same arithmetic).

    Parameters
    ----------
    lag : int
        Steps of delay (>= 0; 0 is the Kalman filter itself).
    noise : float or array_like (G,)
        Process noise (:func:`process_model`); with several values, every one is filtered
        and each step is emitted with the value of highest likelihood so far
        (:func:`fit_noise`'s grid choice over the steps pushed until then).
    model : {"random_walk", "constant_acceleration"}
    heading : bool
        The steps are unit headings: random walk, the heading's prior, outputs normalized
        (:func:`smooth_heading`).
    prior_sigma : float, optional

    Notes
    -----
    The filter (:func:`kalman_filter`) runs as the steps come; the window holds, for each
    step not emitted yet, ``x_j|j, P_j|j`` and the prediction ``x_j|j-1, P_j|j-1``. When step
    ``m = k + lag`` arrives, the RTS recursion (:func:`rts_smoother`) from ``x_m|m`` back to
    ``k`` gives ``x_k|m`` and ``P_k|m``: the fixed-lag smoother's estimate, exact for the
    linear Gaussian model (Särkkä 2013, Sec. 8.1 and 12.2). Cost per step: ``lag`` backward
    steps on the selected noise value, and one filter step per noise value.

    References
    ----------
    H. E. Rauch, F. Tung, C. T. Striebel, "Maximum likelihood estimates of linear dynamic
    systems", AIAA Journal 3(8), 1965. S. Särkkä, *Bayesian Filtering and Smoothing*, 2013.

    Examples
    --------
    >>> s = FixedLagSmoother(lag=2, noise=0.1)
    >>> R = 1e-4 * np.eye(3)
    >>> [len(s.push(k / 30, [0.1, 0, 0], R)) for k in range(4)]
    [0, 0, 1, 1]
    >>> [step.index for step in s.finish()]
    [2, 3]
    """

    def __init__(self, lag: int, noise, model: str = "random_walk", heading: bool = False,
                 prior_sigma: Optional[float] = None):
        if isinstance(lag, bool) or not isinstance(lag, (int, np.integer)) or lag < 0:
            raise ValueError(f"lag must be a whole number >= 0, got {lag!r}")
        self.lag = int(lag)
        self.heading = bool(heading)
        self.model = "random_walk" if heading else model
        self.d = _model(self.model)
        self.noise = _noise(noise)
        self.prior_sigma = float(prior_sigma if prior_sigma is not None else
                                 (HEADING_PRIOR_SIGMA if heading else OMEGA_PRIOR_SIGMA))
        self.skip = _skip(self.model)
        G = len(self.noise)
        self._x, self._P = _prior(G, self.d, self.prior_sigma)
        self._t: Optional[float] = None
        self._n = 0  # steps pushed
        self._first = 0  # the first step not emitted yet
        self._window: list = []  # per step not emitted: (x_pred, P_pred, F, x_filt, P_filt, measured)
        self._measured_steps = 0
        self.log_likelihood = np.zeros(G)  # over the measured steps after the first ``skip``

    @property
    def measured_steps(self) -> int:
        """Steps pushed so far with a usable measurement."""
        return self._measured_steps

    @property
    def has_noise_estimate(self) -> bool:
        """Enough measured steps for :attr:`best_noise` to be a maximum-likelihood value (with a
        grid): two likelihood terms, as :func:`fit_noise` asks."""
        return self._measured_steps >= self.skip + 2

    @property
    def best_noise(self) -> float:
        """The process noise of highest likelihood over the steps pushed so far."""
        return float(self.noise[self._best()])

    def _best(self) -> int:
        return int(np.argmax(self.log_likelihood)) if len(self.noise) > 1 else 0

    def push(self, t: float, y, covariance) -> list[SmoothedStep]:
        """Filter one step (``y`` NaN or ``covariance`` None/invalid: prediction only)."""
        t = float(t)
        if not np.isfinite(t) or (self._t is not None and t < self._t):
            raise ValueError(f"t must be finite and non-decreasing, got {t} after {self._t}")
        y = check_last_dims(as_float_array(y, "y"), (3,), "y").reshape(3)
        R = (np.full((3, 3), np.nan) if covariance is None
             else check_last_dims(as_float_array(covariance, "covariance"), (3, 3), "covariance").reshape(3, 3))
        if self._n:
            F, Q = process_model(t - self._t, self.noise, self.model)
            self._x, self._P = _predict(self._x, self._P, F, Q)
        else:
            F = np.eye(self.d)
        x_pred, P_pred = self._x, self._P
        measured = bool(valid_measurements(y[None], R[None])[0])
        if measured:
            self._x, self._P, ll = _update(self._x, self._P, y, R)
            if self._measured_steps >= self.skip:
                self.log_likelihood = self.log_likelihood + ll
            self._measured_steps += 1
        self._window.append((x_pred, P_pred, F, self._x, self._P, measured))
        self._t = t
        self._n += 1
        if self._n - 1 - self._first >= self.lag:
            return [self._emit(1)[0]]
        return []

    def finish(self) -> list[SmoothedStep]:
        """Every step not emitted yet, smoothed with all the steps pushed."""
        out = self._emit(len(self._window)) if self._window else []
        return out

    def _emit(self, count: int) -> list[SmoothedStep]:
        """The RTS pass from the newest step back to the oldest of the window, with the
        noise value of highest likelihood so far; the oldest ``count`` steps are emitted and
        leave the window."""
        w = self._window
        g = self._best()
        sl = slice(g, g + 1)
        x, P = w[-1][3][sl], w[-1][4][sl]
        states = [None] * len(w)
        states[-1] = (x, P)
        for j in range(len(w) - 2, -1, -1):
            x, P = _rts_step(w[j][3][sl], w[j][4][sl], w[j + 1][0][sl], w[j + 1][1][sl], w[j + 1][2], x, P)
            states[j] = (x, P)
        informed = self._measured_steps > 0  # else the values are the prior's: nothing is known
        out = []
        newest = self._n - 1
        for j in range(count):
            x, P = states[j]
            mean, cov = x[0, :3], P[0, :3, :3]
            if not informed:
                mean, cov = np.full(3, np.nan), np.full((3, 3), np.nan)
            elif self.heading:
                mean, cov = normalize_heading(mean, cov)
            index = self._first + j
            out.append(SmoothedStep(index, mean, cov, w[j][5], float(self.noise[g]), newest - index))
        del self._window[:count]
        self._first += count
        return out
