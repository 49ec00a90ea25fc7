"""Least-squares and robust (IRLS) fits of Kanatani's eight-parameter planar flow.

The eight-parameter family is the image of linear vector fields ``dm/dt = M m`` on
rays ``m = (x/f, y/f, 1)``. It is closed under affine changes of image coordinates:
in centred and scaled coordinates ``m~ = H^-1 m`` the same flow has matrix
``M~ = H^-1 M H``. So we fit in coordinates centred on the samples and scaled to unit
spread (where the design matrix is well conditioned) and map the result back exactly.

:func:`fit_planar_flows` fits many groups of samples (the regions of an image) at once, in
one compiled pass over the samples sorted by group (:func:`flowmotion.core.kernels.planar_fits`:
centring, the normal equations from 27 weighted moments, IRLS reweighting, robust scales,
spectrum, covariance and conditioning per group), so 16 regions cost about as much as one.
:func:`fit_planar_flow` is the one-group case.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from . import kernels
from ._checks import as_float_array, check_focal, check_integer, check_real
from ._moved import into, moved_keywords
from .planar_flow import PlanarFlow
from .robust import M_ESTIMATORS, RAYLEIGH_MEDIAN

__all__ = ["PlanarFit", "PlanarFits", "PlanarFitOptions", "DEFAULT_FIT_OPTIONS", "fit_planar_flow", "fit_planar_flows", "planar_design", "planar_flow_residuals",
           "MIN_PLANAR_SAMPLES", "PLANAR_MOMENT_MAPS"]

MIN_PLANAR_SAMPLES = 4  # 2 equations per sample, 8 unknowns
SINGULAR_RATIO = 1e-9  # smallest / largest singular value of the weighted design below which it is degenerate
TRUNCATION_RATIO = 1e-12  # singular values below this fraction of the largest are dropped from the solve


@dataclass(frozen=True)
class PlanarFit:
    """Result of :func:`fit_planar_flow`.

    Attributes
    ----------
    params : PlanarFlow
        Fitted flow parameters (units of the fit's ``f``); NaN when ``status`` is
        ``"too_few"`` or ``"degenerate"``.
    status : str
        ``"ok"``; ``"too_few"`` (fewer than 4 samples with positive weight);
        ``"degenerate"`` (samples do not determine the eight parameters: collinear,
        coincident); ``"ill_conditioned"`` (determined, but the parameters are
        extrapolated from a region too small or too far from the principal point
        to be trusted: ``condition`` above ``max_condition``).
    residual_rms : float
        RMS norm of the 2-D flow residual over inliers, units of ``u``.
    scale : float
        Robust per-axis noise sigma of the residual (units of ``u``).
    weights : ndarray (N,)
        Final sample weights (prior weight times M-estimator weight).
    inliers : ndarray (N,) of bool
        Samples with residual norm <= 3 * scale (all weighted samples when not robust).
    covariance : ndarray (8, 8)
        Covariance of the parameters, ``scale^2 (G^T W G)^-1``.
    condition : float
        Condition number of the column-equilibrated design matrix in the fit's units.
    n_samples, n_inliers, iterations : int
    message : str
    """

    params: PlanarFlow
    status: str
    residual_rms: float
    scale: float
    weights: np.ndarray
    inliers: np.ndarray
    covariance: np.ndarray
    condition: float
    n_samples: int
    n_inliers: int
    iterations: int
    message: str = ""

    @property
    def ok(self) -> bool:
        """True when the parameters are determined (status ``ok`` or ``ill_conditioned``)."""
        return self.status in ("ok", "ill_conditioned")


@dataclass(frozen=True)
class PlanarFits:
    """Result of :func:`fit_planar_flows`: one entry per group (G groups, N samples).

    Attributes
    ----------
    params : ndarray (G, 8)
        Flow parameters ``u0, v0, A, B, C, D, E, F`` per group (NaN where not determined).
    status : ndarray (G,) of str
        As :attr:`PlanarFit.status`.
    residual_rms, scale, condition : ndarray (G,)
    covariance : ndarray (G, 8, 8)
    n_samples, n_inliers, iterations : ndarray (G,) of int
        ``n_samples`` counts the group's samples (any weight).
    weights : ndarray (N,)
        Final sample weights.
    inliers : ndarray (N,) of bool
    messages : tuple of str (G,)
    """

    params: np.ndarray
    status: np.ndarray
    residual_rms: np.ndarray
    scale: np.ndarray
    covariance: np.ndarray
    condition: np.ndarray
    n_samples: np.ndarray
    n_inliers: np.ndarray
    iterations: np.ndarray
    weights: np.ndarray
    inliers: np.ndarray
    messages: tuple

    @property
    def ok(self) -> np.ndarray:
        """(G,) bool: parameters determined (``ok`` or ``ill_conditioned``)."""
        return np.isin(self.status, ("ok", "ill_conditioned"))

    def __len__(self) -> int:
        return len(self.status)


def planar_design(xi: np.ndarray, eta: np.ndarray) -> np.ndarray:
    """Design matrix (2N, 8) of eq. (3.1) with f = 1: rows for u then v of each sample.

    Parameters
    ----------
    xi, eta : ndarray (N,)
        Image coordinates (f = 1).
    """
    n = xi.shape[0]
    G = np.zeros((n, 2, 8))
    G[:, 0, 0] = 1.0
    G[:, 1, 1] = 1.0
    G[:, 0, 2] = xi
    G[:, 0, 3] = eta
    G[:, 1, 4] = xi
    G[:, 1, 5] = eta
    G[:, 0, 6] = xi * xi
    G[:, 0, 7] = xi * eta
    G[:, 1, 6] = xi * eta
    G[:, 1, 7] = eta * eta
    return G.reshape(2 * n, 8)


# The design's entries are monomials of the centred coordinates: the u row of a sample is
# (1, 0, xi, eta, 0, 0, xi^2, xi eta), the v row (0, 1, 0, 0, xi, eta, xi eta, eta^2). So the
# normal matrix G^T W G of a group is a linear map of its 15 weighted moments of degree <= 4,
# and G^T W b of the 12 moments of u and v times the monomials of degree <= 2: one matrix
# product over all samples gives every group's normal equations.
_EXPONENTS = [(a, d - a) for d in range(5) for a in range(d, -1, -1)]  # 15 monomials xi^a eta^b
_U_ROW = {0: (0, 0), 2: (1, 0), 3: (0, 1), 6: (2, 0), 7: (1, 1)}  # column -> monomial in the u row
_V_ROW = {1: (0, 0), 4: (1, 0), 5: (0, 1), 6: (1, 1), 7: (0, 2)}  # column -> monomial in the v row


def _moment_maps():
    index = {e: k for k, e in enumerate(_EXPONENTS)}
    normal = np.zeros((64, 15))
    rhs = np.zeros((8, 12))
    for row in (_U_ROW, _V_ROW):
        for i, ei in row.items():
            for j, ej in row.items():
                normal[8 * i + j, index[(ei[0] + ej[0], ei[1] + ej[1])]] += 1.0
    for i, e in _U_ROW.items():
        rhs[i, index[e]] += 1.0
    for i, e in _V_ROW.items():
        rhs[i, 6 + index[e]] += 1.0
    return normal, rhs


_NORMAL_MAP, _RHS_MAP = _moment_maps()
PLANAR_MOMENT_MAPS = (_NORMAL_MAP, _RHS_MAP)  # for the compiled kernels (flowmotion.core.kernels)


_LOSS_CODES = {"huber": kernels.LOSS_HUBER, "cauchy": kernels.LOSS_CAUCHY, "tukey": kernels.LOSS_TUKEY}


@dataclass(frozen=True)
class PlanarFitOptions:
    """How :func:`fit_planar_flow` and :func:`fit_planar_flows` iterate and judge a fit.

    Attributes
    ----------
    max_iter : int
        Iterations of iteratively reweighted least squares at most (with ``robust``).
    tol : float
        Relative parameter change below which the iterations stop.
    max_condition : float
        Above this condition number the result is flagged ``ill_conditioned``.
    min_scale : float
        Floor for the robust scale (units of ``u``), e.g. the flow's quantization.
    """

    max_iter: int = 30
    tol: float = 1e-10
    max_condition: float = 1e8
    min_scale: float = 0.0

    def __post_init__(self):
        check_integer(self.max_iter, "max_iter", 0)
        check_real(self.tol, "tol", 0.0)
        check_real(self.max_condition, "max_condition", 0.0, lower_open=True)
        check_real(self.min_scale, "min_scale", 0.0)


DEFAULT_FIT_OPTIONS = PlanarFitOptions()


_MOVED_FIT = into("PlanarFitOptions", ("max_iter", "tol", "max_condition", "min_scale"), "options")


@moved_keywords(_MOVED_FIT)
def fit_planar_flows(points, flow, groups, n_groups: Optional[int] = None, weights=None, f: float = 1.0,
                     robust: Optional[str] = None, *, options: PlanarFitOptions = DEFAULT_FIT_OPTIONS) -> PlanarFits:
    """Fit the eight planar-flow parameters (Kanatani eq. 3.1) to each group of samples, batched.

    Parameters
    ----------
    points : array_like (N, 2)
        Sample positions ``(x, y)`` relative to the principal point, units of ``f``.
    flow : array_like (N, 2)
        Flow ``(u, v)`` at the samples, units of ``points`` per second (or per frame).
    groups : array_like (N,) of int
        Group (region) of each sample, ``0 <= groups < n_groups``; samples of group ``-1``
        belong to none.
    n_groups : int, optional
        Number of groups (default ``max(groups) + 1``).
    weights, f, robust, options
        As in :func:`fit_planar_flow`, for all samples at once.

    Returns
    -------
    PlanarFits
        Identical, group by group, to :func:`fit_planar_flow` on that group's samples
        (each group iterates until its own convergence).

    Examples
    --------
    >>> import numpy as np
    >>> from flowmotion import PlanarFlow, planar_flow_field, fit_planar_flows
    >>> truth = [PlanarFlow(0.1, -0.2, 0.01, 0.02, -0.03, 0.04, 0.05, -0.06),
    ...          PlanarFlow(-0.3, 0.1, 0.0, 0.01, 0.02, -0.01, 0.0, 0.02)]
    >>> x, y = np.meshgrid(np.linspace(-0.5, 0.5, 8), np.linspace(-0.4, 0.4, 6))
    >>> x, y = x.ravel(), y.ravel()
    >>> groups = (x > 0).astype(int)
    >>> u, v = np.zeros_like(x), np.zeros_like(x)
    >>> for g, p in enumerate(truth):
    ...     u[groups == g], v[groups == g] = planar_flow_field(p, x[groups == g], y[groups == g])
    >>> fits = fit_planar_flows(np.column_stack([x, y]), np.column_stack([u, v]), groups)
    >>> bool(np.allclose(fits.params, [t.as_array() for t in truth])), fits.status.tolist()
    (True, ['ok', 'ok'])
    """
    f = check_focal(f)
    if not isinstance(options, PlanarFitOptions):
        raise TypeError(f"options must be a PlanarFitOptions, got {type(options).__name__}")
    points, flow = as_float_array(points, "points"), as_float_array(flow, "flow")
    if points.ndim != 2 or points.shape[1] != 2 or flow.shape != points.shape:
        raise ValueError(f"points and flow must both have shape (N, 2), got {points.shape} and {flow.shape} (the "
                         "batched fit takes the samples as (N, 2) arrays; fit_planar_flow takes x, y, u, v)")
    x, y, u, v = points[:, 0], points[:, 1], flow[:, 0], flow[:, 1]
    n = x.shape[0]
    groups = np.asarray(groups).ravel()
    if groups.shape[0] != n or (n and not np.issubdtype(groups.dtype, np.integer)):
        raise ValueError(f"groups must be {n} integers")
    groups = groups.astype(np.int64)
    n_groups = int(groups.max(initial=-1) + 1) if n_groups is None else check_integer(n_groups, "n_groups", 0)
    if n and (groups.min() < -1 or groups.max() >= n_groups):
        raise ValueError(f"groups must lie in [-1, {n_groups})")
    prior = np.ones(n) if weights is None else as_float_array(weights, "weights").ravel()
    if prior.shape[0] != n:
        raise ValueError(f"weights must have length {n}, got {prior.shape[0]}")
    if np.any(prior < 0) or not np.all(np.isfinite(prior)):
        raise ValueError("weights must be finite and non-negative")
    if robust is not None and robust not in M_ESTIMATORS:
        raise ValueError(f"robust must be None or one of {sorted(M_ESTIMATORS)}, got {robust!r}")
    finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(u) & np.isfinite(v)
    member = groups >= 0
    prior = np.where(finite & member, prior, 0.0)
    x, y, u, v = (np.where(finite, a, 0.0) for a in (x, y, u, v))
    g_idx = np.where(member, groups, 0)  # samples of no group carry zero weight
    # Work on the samples sorted by group (contiguous segments), and put them back at the end.
    order = np.argsort(g_idx, kind="stable")
    x, y, u, v, prior, g_idx, member = (a[order] for a in (x, y, u, v, prior, g_idx, member))

    G = n_groups
    n_samples = np.bincount(g_idx[member], minlength=G).astype(int)
    counts = np.bincount(g_idx, minlength=G)
    stops = np.cumsum(counts)
    starts = stops - counts
    schedule = [] if robust is None else (["huber"] * 3 if robust == "tukey" else []) + [robust] * int(options.max_iter)
    codes = np.array([_LOSS_CODES[k] for k in schedule], np.int64)
    (params, code, condition, residual_rms, scale, covariance, n_used, n_inliers, iterations, weights_sorted,
     inliers) = kernels.planar_fits(x, y, u, v, prior, starts, stops, float(f), codes, float(options.tol),
                                    float(options.max_condition), float(options.min_scale), _NORMAL_MAP, _RHS_MAP,
                                    RAYLEIGH_MEDIAN, MIN_PLANAR_SAMPLES, SINGULAR_RATIO, TRUNCATION_RATIO)
    status, messages = _statuses(code, n_used, condition, options.max_condition)
    weights_out, inliers_out = np.empty(n), np.empty(n, bool)
    weights_out[order], inliers_out[order] = weights_sorted, inliers
    return PlanarFits(params, status, residual_rms, scale, covariance, condition, n_samples, n_inliers.astype(int),
                      iterations.astype(int), weights_out, inliers_out, messages)


_STATUS_OF_CODE = {kernels.PLANAR_OK: "ok", kernels.PLANAR_TOO_FEW: "too_few", kernels.PLANAR_COINCIDENT: "degenerate",
                   kernels.PLANAR_SINGULAR: "degenerate", kernels.PLANAR_STARVED: "too_few",
                   kernels.PLANAR_SINGULAR_INLIERS: "degenerate", kernels.PLANAR_ILL_CONDITIONED: "ill_conditioned"}


def _statuses(code: np.ndarray, n_used: np.ndarray, condition: np.ndarray, max_condition: float):
    """The fits' status strings and messages from the kernel's codes."""
    status = np.array([_STATUS_OF_CODE[int(c)] for c in code], dtype="<U15")
    messages = []
    for c, used, cond in zip(code.tolist(), n_used.tolist(), condition.tolist()):
        if c == kernels.PLANAR_OK:
            messages.append("")
            continue
        messages.append({
            kernels.PLANAR_TOO_FEW: f"{used} weighted samples; the eight-parameter flow needs at least "
                                    f"{MIN_PLANAR_SAMPLES}",
            kernels.PLANAR_COINCIDENT: "all samples coincide",
            kernels.PLANAR_SINGULAR: "samples do not determine the eight parameters (collinear or too few distinct "
                                     "points)",
            kernels.PLANAR_STARVED: "robust weighting left fewer than 4 samples",
            kernels.PLANAR_SINGULAR_INLIERS: "the inliers do not determine the eight parameters",
            kernels.PLANAR_ILL_CONDITIONED: f"condition number {cond:.3g} > {max_condition:.3g}: the region is too "
                                            "small or too far from the principal point for all eight parameters",
        }[c])
    return status, tuple(messages)


@moved_keywords(_MOVED_FIT)
def fit_planar_flow(x, y, u, v, weights=None, f: float = 1.0, robust: Optional[str] = None, *,
                    options: PlanarFitOptions = DEFAULT_FIT_OPTIONS) -> PlanarFit:
    """Fit the eight planar-flow parameters (Kanatani eq. 3.1) to flow samples.

    Parameters
    ----------
    x, y : array_like (N,)
        Sample positions relative to the principal point, units of ``f``.
    u, v : array_like (N,)
        Flow at the samples, units of ``x`` per second (or per frame: the parameters
        then come out per frame).
    weights : array_like (N,), optional
        Non-negative prior weights (e.g. flow confidence); default 1.
    f : float
        Focal length in the units of ``x`` (1 for normalized coordinates).
    robust : {None, "huber", "cauchy", "tukey"}
        None: weighted linear least squares. Otherwise iteratively reweighted least
        squares with that M-estimator; the residual scale is re-estimated each
        iteration from the median residual norm (:func:`robust_scale_2d`). Tukey's
        redescending estimator is started from the Huber solution.
    options : PlanarFitOptions
        The iterations' limit and tolerance, the condition number beyond which a fit is
        ``ill_conditioned``, the robust scale's floor.

    Returns
    -------
    PlanarFit

    Notes
    -----
    With ``xi = (x - cx)/s``, ``eta = (y - cy)/s`` (weighted centroid, RMS spread) the
    flow ``u~ = u/s`` is again an eight-parameter flow with f = 1, whose matrix is
    ``M~ = H^-1 M H``, ``H = [[s/f, 0, cx/f], [0, s/f, cy/f], [0, 0, 1]]``. The fit is
    solved in those coordinates (8x8 normal equations, truncated eigen-solve) and
    mapped back exactly, so pixel and normalized fits agree to rounding
    (tests/test_planar_fit.py). The one-group case of :func:`fit_planar_flows`.

    Examples
    --------
    >>> import numpy as np
    >>> from flowmotion import PlanarFlow, planar_flow_field, fit_planar_flow
    >>> true = PlanarFlow(0.1, -0.2, 0.01, 0.02, -0.03, 0.04, 0.05, -0.06)
    >>> x, y = np.meshgrid(np.linspace(-0.5, 0.5, 9), np.linspace(-0.4, 0.4, 7))
    >>> u, v = planar_flow_field(true, x.ravel(), y.ravel())
    >>> fit = fit_planar_flow(x.ravel(), y.ravel(), u, v)
    >>> bool(np.allclose(fit.params.as_array(), true.as_array())), fit.status
    (True, 'ok')
    """
    x, y, u, v = (as_float_array(a, name).ravel() for a, name in ((x, "x"), (y, "y"), (u, "u"), (v, "v")))
    n = x.shape[0]
    if not (y.shape[0] == n and u.shape[0] == n and v.shape[0] == n):
        raise ValueError(f"x, y, u, v must have the same length, got {x.size}, {y.size}, {u.size}, {v.size}")
    fits = fit_planar_flows(np.column_stack((x, y)), np.column_stack((u, v)), np.zeros(n, np.int64), 1,
                            weights=weights, f=f, robust=robust, options=options)
    return PlanarFit(PlanarFlow.from_array(fits.params[0]), str(fits.status[0]), float(fits.residual_rms[0]),
                     float(fits.scale[0]), fits.weights, fits.inliers, fits.covariance[0], float(fits.condition[0]),
                     n, int(fits.n_inliers[0]), int(fits.iterations[0]), fits.messages[0])


def planar_flow_residuals(x, y, u, v, weights) -> Optional[np.ndarray]:
    """Residual norms (N,) of the weighted least-squares eight-parameter flow, or None.

    A lean form of :func:`fit_planar_flow` for model tests (no robust weights, no
    covariance): centred, scaled coordinates, the 8x8 normal equations with a ridge of
    ``1e-12`` of their mean diagonal. ``x, y, u, v`` in consistent units (f = 1).
    """
    columns = [np.ascontiguousarray(a, dtype=np.float64) for a in (x, y, u, v, weights)]
    res, solved = kernels.planar_flow_residuals(*columns, _NORMAL_MAP, _RHS_MAP)
    return res if solved else None
