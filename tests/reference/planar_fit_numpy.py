"""The numpy eight-parameter fits the compiled kernels replaced (flowmotion.core.planar_fit at
commit a2a04df), kept verbatim as the reference tests/test_kernels.py compares against.

The original module docstring follows.

Least-squares and robust (IRLS) fits of Kanatani's eight-parameter planar flow.

The eight-parameter family is the image of linear vector fields ``dm/dt = M m`` on
rays ``m = (x/f, y/f, 1)``. It is closed under affine changes of image coordinates:
in centred and scaled coordinates ``m~ = H^-1 m`` the same flow has matrix
``M~ = H^-1 M H``. So we fit in coordinates centred on the samples and scaled to unit
spread (where the design matrix is well conditioned) and map the result back exactly.

:func:`fit_planar_flows` fits many groups of samples (the regions of an image) at once:
every step - centring, normal equations, IRLS reweighting, robust scales - is one
vectorised operation over all groups, so 16 regions cost about as much as one.
:func:`fit_planar_flow` is the one-group case.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from flowmotion.core._checks import as_float_array, check_focal
from flowmotion.core.planar_flow import PlanarFlow, flow_matrix, planar_flow_from_matrix
from flowmotion.core.robust import M_ESTIMATORS, RAYLEIGH_MEDIAN, m_estimator_weights

__all__ = ["PlanarFit", "PlanarFits", "fit_planar_flow", "fit_planar_flows", "planar_design", "planar_flow_residuals",
           "MIN_PLANAR_SAMPLES"]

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


def _conditioning_maps(cx: np.ndarray, cy: np.ndarray, s: np.ndarray, f: float) -> np.ndarray:
    """The 8x8 matrices L (G, 8, 8) with params(f) = L @ params~ for ``x = cx + s xi``, ``u = s u~``."""
    G = cx.shape[0]
    H = np.zeros((G, 3, 3))
    H[:, 0, 0] = H[:, 1, 1] = s / f
    H[:, 0, 2] = cx / f
    H[:, 1, 2] = cy / f
    H[:, 2, 2] = 1.0
    Hinv = np.linalg.inv(H)
    basis_matrices = flow_matrix(np.eye(8), 1.0)  # (8, 3, 3)
    mapped = H[:, None] @ basis_matrices[None] @ Hinv[:, None]  # (G, 8, 3, 3)
    return np.swapaxes(planar_flow_from_matrix(mapped, f).as_array(), -1, -2)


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


class _Groups:
    """Sums and medians over the samples of each group, for samples sorted by group
    (contiguous segments): sums by ``np.add.reduceat``, medians by one sort of a padded
    table."""

    def __init__(self, groups: np.ndarray, n_groups: int):
        self.n = n_groups
        self.groups = groups
        counts = np.bincount(groups, minlength=n_groups)
        self.counts = counts
        self.starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.intp)
        self.nonempty = counts > 0
        if n_groups > 1 and len(groups) and np.any(np.diff(groups) < 0):
            raise ValueError("samples must be sorted by group")
        self._mask = None
        self._membership = None
        if n_groups > 1:
            from scipy.sparse import csr_matrix

            # Rows: groups; the samples are sorted by group, so the stored entries are in
            # sample order and the weights can be written straight into them.
            self._membership = csr_matrix((np.ones(len(groups)), (groups, np.arange(len(groups)))),
                                          shape=(n_groups, len(groups)))
        width = max(int(counts.max(initial=0)), 1)
        rank = np.arange(len(groups)) - np.repeat(self.starts, counts)
        self.table = np.full((n_groups, width), -1)
        self.table[groups, rank] = np.arange(len(groups))

    def weighted_sum(self, w: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Per group, sum of ``w * values`` over its samples: (N,), (N, k) -> (G, k)."""
        if self._membership is None:
            return (w @ values)[None]
        self._membership.data[:] = w
        return self._membership @ values

    def sum(self, values: np.ndarray) -> np.ndarray:
        """(N,) or (N, k) -> (G,) or (G, k)."""
        if self.n == 1:
            return values.sum(axis=0)[None]
        out = np.zeros((self.n,) + values.shape[1:])
        if len(values):
            ne = self.nonempty
            out[ne] = np.add.reduceat(values, self.starts[ne], axis=0)
        return out

    def median(self, values: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Median of ``values[mask]`` within each group (as np.median); NaN for empty groups."""
        if self.n == 1:
            vals = values[mask]
            return np.array([np.median(vals) if vals.size else np.nan])
        if self._mask is not mask:  # the same mask across IRLS iterations: prepared once
            present = self.table >= 0
            self._idx = np.where(present, self.table, 0)
            self._drop = ~(present & mask[self._idx])
            counts = (~self._drop).sum(axis=1)
            self._rows = np.flatnonzero(counts > 0)
            self._lo, self._hi = (counts[self._rows] - 1) // 2, counts[self._rows] // 2
            self._mask = mask
        vals = values[self._idx]
        vals[self._drop] = np.inf
        vals.sort(axis=1)
        out = np.full(self.n, np.nan)
        out[self._rows] = 0.5 * (vals[self._rows, self._lo] + vals[self._rows, self._hi])
        return out


def _monomials(xi: np.ndarray, eta: np.ndarray) -> np.ndarray:
    """(N, 15) monomials ``xi^a eta^b`` of degree <= 4, in the order of _EXPONENTS."""
    powers_x = [np.ones_like(xi), xi, xi * xi, xi * xi * xi, (xi * xi) ** 2]
    powers_y = [np.ones_like(eta), eta, eta * eta, eta * eta * eta, (eta * eta) ** 2]
    return np.column_stack([powers_x[a] * powers_y[b] for a, b in _EXPONENTS])


def _moment_features(mono: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 27): the monomials (15), and u and v times the monomials of degree <= 2 (6 + 6):
    weighted sums of these columns are every entry of the normal equations."""
    return np.concatenate([mono, mono[:, :6] * b[:, :1], mono[:, :6] * b[:, 1:2]], axis=1)


def _normal_equations(features: np.ndarray, w: np.ndarray, groups: "_Groups"):
    """Per group G^T W G (G, 8, 8) and G^T W b (G, 8) from the weighted moments."""
    sums = groups.weighted_sum(w, features)  # (G, 27): one (sparse) matrix product
    normal = (sums[:, :15] @ _NORMAL_MAP.T).reshape(-1, 8, 8)
    rhs = sums[:, 15:] @ _RHS_MAP.T
    return normal, rhs


def _weighted_solve(features, w, groups: "_Groups", active, spectrum: bool = True):
    """Weighted least squares per group through the 8x8 normal equations.

    ``features`` (N, 27) from :func:`_moment_features`, ``w`` (N,) weights. Returns theta (G, 8) and, with ``spectrum``, the singular values of the
    weighted design (G, 8, descending), V (G, 8, 8) (columns: right singular vectors) and
    the truncated inverse singular values (G, 8) (else None, None, None: a Cholesky-type
    solve, for the IRLS iterations). In centred, scaled coordinates the design is well
    conditioned, so squaring its condition number in the normal equations costs no
    accuracy that matters.
    """
    normal, rhs = _normal_equations(features, w, groups)
    normal[~active] = np.eye(8)
    if not spectrum:
        try:
            return np.linalg.solve(normal, rhs[..., None])[..., 0], None, None, None
        except np.linalg.LinAlgError:
            pass  # a singular group: the truncated solve below
    lam, V = np.linalg.eigh(normal)
    lam, V = lam[:, ::-1], V[:, :, ::-1]
    sv = np.sqrt(np.maximum(lam, 0.0))
    inv = np.where(sv > sv[:, :1] * TRUNCATION_RATIO, 1.0 / np.where(sv > 0, sv, 1.0), 0.0)
    theta = np.einsum("gij,gj->gi", V, inv ** 2 * np.einsum("gji,gj->gi", V, rhs))
    return theta, sv, V, inv


def _predict(theta, mono: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flow (u, v) at centred coordinates of parameters ``theta`` (8,) or per sample (8, N)."""
    xi, eta, xi2, xe, eta2 = mono[:, 1], mono[:, 2], mono[:, 3], mono[:, 4], mono[:, 5]
    t = theta
    pu = t[0] + t[2] * xi + t[3] * eta + t[6] * xi2 + t[7] * xe
    pv = t[1] + t[4] * xi + t[5] * eta + t[6] * xe + t[7] * eta2
    return pu, pv


def fit_planar_flows(x, y, u, v, groups, n_groups: Optional[int] = None, weights=None, f: float = 1.0,
                     robust: Optional[str] = None, *, max_iter: int = 30, tol: float = 1e-10,
                     max_condition: float = 1e8, min_scale: float = 0.0) -> PlanarFits:
    """Fit the eight planar-flow parameters (Kanatani eq. 3.1) to each group of samples, batched.

    Parameters
    ----------
    x, y, u, v, weights, f, robust, max_iter, tol, max_condition, min_scale
        As in :func:`fit_planar_flow`, for all samples at once.
    groups : array_like (N,) of int
        Group (region) of each sample, ``0 <= groups < n_groups``; samples of group ``-1``
        belong to none.
    n_groups : int, optional
        Number of groups (default ``max(groups) + 1``).

    Returns
    -------
    PlanarFits
        Identical, group by group, to :func:`fit_planar_flow` on that group's samples
        (each group iterates until its own convergence).

    Examples
    --------
    >>> import numpy as np
    >>> from flowmotion import PlanarFlow, planar_flow_field  # this module's fit_planar_flows: the reference
    >>> truth = [PlanarFlow(0.1, -0.2, 0.01, 0.02, -0.03, 0.04, 0.05, -0.06),
    ...          PlanarFlow(-0.3, 0.1, 0.0, 0.01, 0.02, -0.01, 0.0, 0.02)]
    >>> x, y = np.meshgrid(np.linspace(-0.5, 0.5, 8), np.linspace(-0.4, 0.4, 6))
    >>> x, y = x.ravel(), y.ravel()
    >>> groups = (x > 0).astype(int)
    >>> u, v = np.zeros_like(x), np.zeros_like(x)
    >>> for g, p in enumerate(truth):
    ...     u[groups == g], v[groups == g] = planar_flow_field(p, x[groups == g], y[groups == g])
    >>> fits = fit_planar_flows(x, y, u, v, groups)
    >>> bool(np.allclose(fits.params, [t.as_array() for t in truth])), fits.status.tolist()
    (True, ['ok', 'ok'])
    """
    f = check_focal(f)
    x, y, u, v = (as_float_array(a, n).ravel() for a, n in ((x, "x"), (y, "y"), (u, "u"), (v, "v")))
    n = x.shape[0]
    if not (y.shape[0] == n and u.shape[0] == n and v.shape[0] == n):
        raise ValueError(f"x, y, u, v must have the same length, got {x.size}, {y.size}, {u.size}, {v.size}")
    groups = np.asarray(groups).ravel()
    if groups.shape[0] != n or (n and not np.issubdtype(groups.dtype, np.integer)):
        raise ValueError(f"groups must be {n} integers")
    groups = groups.astype(np.int64)
    n_groups = int(groups.max(initial=-1) + 1) if n_groups is None else int(n_groups)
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
    status = np.full(G, "ok", dtype=object)
    messages = [""] * G
    condition = np.full(G, np.inf)
    n_samples = np.bincount(g_idx[member], minlength=G).astype(int)
    used = prior > 0
    n_used = np.bincount(g_idx, weights=used.astype(float), minlength=G)
    for g in np.flatnonzero(n_used < MIN_PLANAR_SAMPLES):
        status[g] = "too_few"
        messages[g] = (f"{int(n_used[g])} weighted samples; the eight-parameter flow needs "
                       f"at least {MIN_PLANAR_SAMPLES}")
    wsum = np.bincount(g_idx, weights=prior, minlength=G)
    safe = np.where(wsum > 0, wsum, 1.0)
    cx = np.bincount(g_idx, weights=prior * x, minlength=G) / safe
    cy = np.bincount(g_idx, weights=prior * y, minlength=G) / safe
    spread = np.bincount(g_idx, weights=prior * ((x - cx[g_idx]) ** 2 + (y - cy[g_idx]) ** 2), minlength=G)
    s = np.sqrt(spread / (2 * safe))
    for g in np.flatnonzero((status == "ok") & ~(s > 1e-12 * f)):
        status[g] = "degenerate"
        messages[g] = "all samples coincide"
    s = np.where(s > 1e-12 * f, s, 1.0)
    si = s[g_idx]
    mono = _monomials((x - cx[g_idx]) / si, (y - cy[g_idx]) / si)
    b = np.column_stack([u / si, v / si])
    L = _conditioning_maps(cx, cy, s, f)
    sums = _Groups(g_idx, G)
    features = _moment_features(mono, b)

    active = status == "ok"
    theta, sv, V, inv = _weighted_solve(features, prior, sums, active)
    singular = active & (sv[:, -1] <= sv[:, 0] * SINGULAR_RATIO)
    for g in np.flatnonzero(singular):
        status[g] = "degenerate"
        messages[g] = "samples do not determine the eight parameters (collinear or too few distinct points)"
        condition[g] = float(sv[g, 0] / max(sv[g, -1], 1e-300))
    active &= ~singular

    # The flow of parameters theta at the samples: u uses (theta 0, 2, 3, 6, 7) with the
    # monomials (1, xi, eta, xi^2, xi eta), v (1, 4, 5, 6, 7) with (1, xi, eta, xi eta, eta^2);
    # for several groups as block-diagonal sparse products (each sample's row holds its group's
    # five columns).
    mono_u, mono_v = mono[:, [0, 1, 2, 3, 4]], mono[:, [0, 1, 2, 4, 5]]
    if G > 1:
        from scipy.sparse import csr_matrix

        rows = np.repeat(np.arange(n), 5)
        cols = (g_idx[:, None] * 5 + np.arange(5)).ravel()
        mono_u = csr_matrix((mono_u.ravel(), (rows, cols)), shape=(n, 5 * G))
        mono_v = csr_matrix((mono_v.ravel(), (rows, cols)), shape=(n, 5 * G))

    def residual_norms(theta_now):
        du = mono_u @ theta_now[:, [0, 2, 3, 6, 7]].ravel() - b[:, 0]
        dv = mono_v @ theta_now[:, [1, 4, 5, 6, 7]].ravel() - b[:, 1]
        return np.sqrt(du * du + dv * dv) * si

    weights_now = prior.copy()
    iterations = np.zeros(G, int)
    if robust is not None:
        schedule = (["huber"] * 3 if robust == "tukey" else []) + [robust] * max_iter
        running = active.copy()
        b_max = np.zeros(G)
        np.maximum.at(b_max, g_idx, np.abs(b).max(axis=1) * si)
        for kind in schedule:
            if not running.any():
                break
            iterations[running] += 1
            rnorm = residual_norms(theta)
            med = sums.median(rnorm, used) / RAYLEIGH_MEDIAN
            scale = np.maximum(np.where(med > min_scale, med, min_scale), 1e-12 * (b_max + 1e-300))  # NaN -> floor
            new_w = prior * m_estimator_weights(rnorm / scale[g_idx], kind)
            run_s = running[g_idx]
            weights_now = np.where(run_s, new_w, weights_now)
            left = np.bincount(g_idx, weights=(weights_now > 0).astype(float), minlength=G)
            starved = running & (left < MIN_PLANAR_SAMPLES)
            for g in np.flatnonzero(starved):
                status[g] = "too_few"
                messages[g] = "robust weighting left fewer than 4 samples"
            running &= ~starved
            active &= ~starved
            new_theta = _weighted_solve(features, weights_now, sums, running, spectrum=False)[0]
            change = np.linalg.norm(new_theta - theta, axis=1) / np.maximum(np.linalg.norm(theta, axis=1), 1e-300)
            theta = np.where(running[:, None], new_theta, theta)
            if kind == robust:
                running &= ~(change < tol)
        # The spectrum of the final weights (degeneracy test, covariance).
        fitted = active.copy()
        theta_final, sv_f, V_f, inv_f = _weighted_solve(features, weights_now, sums, fitted)
        sv = np.where(fitted[:, None], sv_f, sv)
        V = np.where(fitted[:, None, None], V_f, V)
        inv = np.where(fitted[:, None], inv_f, inv)
        singular = active & (sv[:, -1] <= sv[:, 0] * SINGULAR_RATIO)
        for g in np.flatnonzero(singular):
            status[g] = "degenerate"
            messages[g] = "the inliers do not determine the eight parameters"
        active &= ~singular

    params = np.einsum("gij,gj->gi", L, theta)
    rnorm = residual_norms(theta)
    if robust is not None:
        # The median is biased upwards by the outliers; refine the scale from the RMS of
        # the samples within 3 sigma (a Rayleigh tail beyond 3 sigma holds only 1.1 %).
        scale = np.maximum(np.nan_to_num(sums.median(rnorm, used), nan=0.0) / RAYLEIGH_MEDIAN, min_scale)
        for _ in range(3):
            inl = used & (rnorm <= 3.0 * scale[g_idx])
            cnt = np.bincount(g_idx, weights=inl.astype(float), minlength=G)
            ms = np.bincount(g_idx, weights=np.where(inl, rnorm ** 2, 0.0), minlength=G) / np.maximum(cnt, 1)
            update = cnt >= MIN_PLANAR_SAMPLES
            scale = np.where(update, np.maximum(np.sqrt(ms / 2.0), min_scale), scale)
            if not update.any():
                break
        inliers = used & (rnorm <= 3.0 * scale[g_idx])
    else:
        dof = np.maximum(2 * n_used - 8, 1)
        # sum of squared 2-D residual norms over (2N - 8) degrees of freedom
        wr = np.bincount(g_idx, weights=prior * rnorm ** 2, minlength=G)
        scale = np.sqrt(wr / safe * n_used / dof)
        inliers = used.copy()
    inliers &= active[g_idx]
    n_inliers = np.bincount(g_idx, weights=inliers.astype(float), minlength=G).astype(int)
    residual_rms = np.sqrt(np.bincount(g_idx, weights=np.where(inliers, rnorm ** 2, 0.0), minlength=G)
                           / np.maximum(n_inliers, 1))
    residual_rms = np.where(n_inliers > 0, residual_rms, np.nan)
    # Covariance of theta~ (units of u~ = u/s) -> of params.
    cov_t = np.einsum("gik,gk,gjk->gij", V, inv ** 2, V) * ((scale / s) ** 2)[:, None, None]
    covariance = L @ cov_t @ np.swapaxes(L, -1, -2)
    # Conditioning of the problem in the caller's units (equilibrated columns): the design
    # in the caller's units is G~ L^-1 s, so its Gram matrix is s^2 L^-T (G~^T W G~) L^-1.
    Linv = np.linalg.inv(np.where(active[:, None, None], L, np.eye(8)))
    normal = _normal_equations(features, weights_now, sums)[0]
    gram = np.swapaxes(Linv, -1, -2) @ normal @ Linv * (s ** 2)[:, None, None]
    norms = np.sqrt(np.maximum(np.diagonal(gram, axis1=1, axis2=2), 0.0))
    norms = np.where(norms > 0, norms, 1.0)
    equil = gram / norms[:, :, None] / norms[:, None, :]
    ev = np.linalg.eigvalsh(np.where(active[:, None, None], equil, np.eye(8)))
    cond_active = np.sqrt(np.maximum(ev[:, -1], 0.0) / np.maximum(ev[:, 0], 1e-300))
    condition = np.where(active, cond_active, condition)
    for g in np.flatnonzero(active & (condition > max_condition)):
        status[g] = "ill_conditioned"
        messages[g] = (f"condition number {condition[g]:.3g} > {max_condition:.3g}: the region is too small "
                       "or too far from the principal point for all eight parameters")
    dead = ~active
    params[dead] = np.nan
    scale = np.where(dead, np.nan, scale)
    residual_rms = np.where(dead, np.nan, residual_rms)
    covariance[dead] = np.nan
    n_inliers = np.where(dead, 0, n_inliers)
    iterations = np.where(dead, 0, iterations)
    weights_sorted = np.where(active[g_idx], weights_now, prior)
    weights_out, inliers_out = np.empty(n), np.empty(n, bool)
    weights_out[order], inliers_out[order] = weights_sorted, inliers
    return PlanarFits(params, status.astype(str), residual_rms, np.asarray(scale, float), covariance, condition,
                      n_samples, n_inliers, iterations, weights_out, inliers_out, tuple(messages))


def fit_planar_flow(x, y, u, v, weights=None, f: float = 1.0, robust: Optional[str] = None, *,
                    max_iter: int = 30, tol: float = 1e-10, max_condition: float = 1e8,
                    min_scale: float = 0.0) -> PlanarFit:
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
    max_iter, tol
        IRLS iteration limit and relative parameter-change tolerance.
    max_condition : float
        Above this condition number the result is flagged ``ill_conditioned``.
    min_scale : float
        Floor for the robust scale (units of ``u``), e.g. the flow's quantization.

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
    n = np.asarray(x).size
    fits = fit_planar_flows(x, y, u, v, np.zeros(n, np.int64), 1, weights=weights, f=f, robust=robust,
                            max_iter=max_iter, tol=tol, max_condition=max_condition, min_scale=min_scale)
    return PlanarFit(PlanarFlow.from_array(fits.params[0]), str(fits.status[0]), float(fits.residual_rms[0]),
                     float(fits.scale[0]), fits.weights, fits.inliers, fits.covariance[0], float(fits.condition[0]),
                     n, int(fits.n_inliers[0]), int(fits.iterations[0]), fits.messages[0])


def planar_flow_residuals(x, y, u, v, weights) -> Optional[np.ndarray]:
    """Residual norms (N,) of the weighted least-squares eight-parameter flow, or None.

    A lean form of :func:`fit_planar_flow` for model tests (no robust weights, no
    covariance): centred, scaled coordinates, the 8x8 normal equations with a ridge of
    ``1e-12`` of their mean diagonal. ``x, y, u, v`` in consistent units (f = 1).
    """
    w = np.asarray(weights, float)
    wsum = w.sum()
    if not wsum > 0:
        return None
    cx, cy = (w @ x) / wsum, (w @ y) / wsum
    xc, yc = x - cx, y - cy
    s = float(np.sqrt((w @ (xc * xc + yc * yc)) / wsum)) or 1.0
    mono = _monomials(xc / s, yc / s)
    b = np.column_stack([u / s, v / s])
    normal, rhs = _normal_equations(_moment_features(mono, b), w, _Groups(np.zeros(len(x), np.int64), 1))
    normal = normal[0] + 1e-12 * np.trace(normal[0]) / 8 * np.eye(8)
    try:
        theta = np.linalg.solve(normal, rhs[0])
    except np.linalg.LinAlgError:
        return None
    pu, pv = _predict(theta, mono)
    return np.hypot(pu - b[:, 0], pv - b[:, 1]) * s
