"""Covariances that account for the spatial correlation of dense-flow errors.

A least-squares fit to ``N`` flow samples reports ``sigma^2 (J^T W J)^-1`` when the samples'
errors are independent. Dense optical flow is not: DIS fits patches of 8-12 px that overlap,
then smooths the field variationally and coarse-to-fine, so neighbouring samples share their
errors, and 2000 samples of a 640x480 field carry the information of far fewer. The
independent covariance is then 4-15x too small in variance (docs/calibration.md).

This module gives the estimators a sandwich (heteroscedasticity- and
autocorrelation-consistent) covariance with a spatial kernel (Conley 1999),

    C = kappa^2 H^-1 M H^-1,   H = sum_i w_i J_i J_i^T,
    M = sum_i sum_j K(|p_i - p_j|) s_i s_j^T,   s_i = w_i J_i^T r_i,

``K(d) = exp(-d^2 / (2 h^2))`` with a bandwidth ``h`` (pixels) of at least twice the
correlation length of the flow's errors (the kernel multiplies the correlation it counts: a
kernel as wide as the correlation itself leaves the covariance ~1.7x optimistic, measured in
tests/test_uncertainty.py), and a calibration factor ``kappa^2`` for the part of the error that the residuals
cannot show: an error field that varies slowly over the image looks like motion and is
absorbed by the fit, so no residual-based estimate sees it. Both constants are properties
of a flow method (:class:`FlowErrorModel`, :data:`flowmotion.flow.FLOW_METHODS`), measured
against ground truth by ``benchmarks/calibration.py``.

The kernel sum is computed on a grid: the scores are summed into cells of ``cell_px``
pixels and the grid is blurred with the (separable, unnormalised) Gaussian at the occupied
cells (compiled: :func:`flowmotion.core.kernels.spatial_meat`), so the cost is that of a
small image filter, not of the N x N kernel matrix.

References
----------
.. [1] T. G. Conley, "GMM estimation with cross sectional dependence", J. Econometrics 92
   (1999) 1-45.
.. [2] H. White, "A heteroskedasticity-consistent covariance matrix estimator and a direct
   test for heteroskedasticity", Econometrica 48 (1980) 817-838.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from .flow_error import INDEPENDENT, FlowErrorModel

__all__ = ["FlowErrorModel", "INDEPENDENT", "spatial_meat", "sandwich_covariance", "sandwich_from_parts",
           "inflate_heading", "effective_patches", "hidden_translation_covariance"]


def effective_patches(pixels: np.ndarray, correlation_px: float, cell_px: float = 8.0) -> float:
    """How many independent patches of the flow's error the samples span: ``N^2 / sum_ij K_ij``.

    Kish's effective sample size under the spatial kernel ``K`` of :func:`spatial_meat`
    (``N`` samples far apart: ``N``; all within one kernel width: 1). The sandwich estimates
    its meat from the residuals of these patches; the fit's ``k`` parameters absorb ``k`` of
    them (the scores sum to zero at the optimum), so with few patches the residuals show
    almost nothing of the error and the covariance collapses (a 32x32 clip: 1.2 patches,
    median NEES 300-13852).

    Parameters
    ----------
    pixels : ndarray (N, 2)
        Positions of the samples with a score (pixels).
    correlation_px, cell_px : float
        The flow error model's kernel and grid (:class:`FlowErrorModel`).

    Returns
    -------
    float
        In ``[1, N]``; ``N`` without a kernel (``correlation_px <= 0``), 0 without samples.

    Examples
    --------
    >>> round(effective_patches(np.array([[0.0, 0.0], [1000.0, 0.0]]), 10.0), 6)
    2.0
    >>> round(effective_patches(np.zeros((50, 2)), 10.0), 6)
    1.0
    """
    pixels = np.asarray(pixels, dtype=float)
    if pixels.ndim != 2 or pixels.shape[1] != 2:
        raise ValueError(f"pixels (N, 2) expected, got {pixels.shape}")
    n = len(pixels)
    if n == 0:
        return 0.0
    if correlation_px <= 0:
        return float(n)
    total = float(spatial_meat(np.ones((n, 1)), pixels, correlation_px, cell_px)[0, 0])
    return float(min(max(n * n / total, 1.0), n)) if total > 0 else float(n)



def spatial_meat(scores: np.ndarray, pixels: np.ndarray, correlation_px: float, cell_px: float = 8.0) -> np.ndarray:
    """The kernel-weighted outer products ``sum_ij K(|p_i - p_j|) s_i s_j^T``.

    Parameters
    ----------
    scores : ndarray (N, k)
        Per-sample score vectors ``s_i``.
    pixels : ndarray (N, 2)
        The samples' image positions (pixels).
    correlation_px : float
        Kernel standard deviation ``h`` (pixels); 0 gives ``sum_i s_i s_i^T``.
    cell_px : float
        Grid cell of the sum (pixels).

    Returns
    -------
    ndarray (k, k)
        Symmetric; positive semi-definite up to the grid's rounding (the Gaussian kernel is
        positive definite).

    Examples
    --------
    >>> s = np.array([[1.0], [1.0]]); p = np.array([[0.0, 0.0], [1000.0, 0.0]])
    >>> float(spatial_meat(s, p, 10.0)[0, 0])  # far apart: independent
    2.0
    >>> float(spatial_meat(s, np.zeros((2, 2)), 10.0)[0, 0])  # together: one sample, counted twice
    4.0
    """
    scores = np.asarray(scores, dtype=float)
    pixels = np.asarray(pixels, dtype=float)
    if scores.ndim != 2 or pixels.shape != (len(scores), 2):
        raise ValueError(f"scores (N, k) and pixels (N, 2) expected, got {scores.shape} and {pixels.shape}")
    if correlation_px <= 0 or len(scores) == 0:
        return scores.T @ scores
    from .kernels import spatial_meat as compiled

    return compiled(np.ascontiguousarray(scores), np.ascontiguousarray(pixels), float(correlation_px),
                    float(cell_px))


def sandwich_covariance(bread: np.ndarray, scores: np.ndarray, pixels: np.ndarray,
                        model: FlowErrorModel) -> Optional[np.ndarray]:
    """``kappa^2 H^-1 M H^-1`` of a weighted least-squares fit (see the module's Notes).

    Parameters
    ----------
    bread : ndarray (k, k)
        ``H = sum_i w_i J_i J_i^T`` (the Gauss-Newton Hessian of the weighted cost).
    scores : ndarray (N, k)
        ``s_i = w_i J_i^T r_i`` (each sample's gradient of the cost).
    pixels : ndarray (N, 2)
        Image positions of the samples (pixels).
    model : FlowErrorModel

    Returns
    -------
    ndarray (k, k) or None
        None where ``H`` is singular (a direction the samples do not determine) or there
        are no more samples than parameters. Includes the small-sample factor
        ``n / (n - k)`` (MacKinnon and White's HC1) for ``n`` samples with a score.
    """
    n = int(np.count_nonzero(np.any(scores != 0, axis=1)))
    return sandwich_from_parts(bread, spatial_meat(scores, pixels, model.correlation_px, model.cell_px), n, model)


def sandwich_from_parts(bread: np.ndarray, meat: np.ndarray, n_scored: int,
                        model: FlowErrorModel) -> Optional[np.ndarray]:
    """:func:`sandwich_covariance` from its bread ``H``, its meat ``M`` (:func:`spatial_meat`)
    and the number of samples with a score (for ``n / (n - k)``)."""
    bread = 0.5 * (bread + bread.T)
    lam, V = np.linalg.eigh(bread)
    if not np.all(np.isfinite(lam)) or lam[0] <= 1e-12 * max(lam[-1], 1e-300):
        return None
    inverse = (V / lam) @ V.T
    lam_m, V_m = np.linalg.eigh(meat)
    meat = (V_m * np.clip(lam_m, 0.0, None)) @ V_m.T  # the grid's rounding can leave tiny negative modes
    # The residuals are smaller than the errors by the k fitted parameters: n / (n - k) (HC1).
    k = bread.shape[0]
    if n_scored <= k:
        return None
    cov = model.inflation * n_scored / (n_scored - k) * inverse @ meat @ inverse
    return 0.5 * (cov + cov.T)


def inflate_heading(covariance: Optional[np.ndarray], model: FlowErrorModel) -> Optional[np.ndarray]:
    """A 6x6 covariance of (omega, v) with its heading block scaled by
    ``model.heading_inflation`` (``D C D``, ``D = diag(1, 1, 1, sqrt h, sqrt h, sqrt h)``:
    positive semi-definite as ``C`` is). None stays None."""
    if covariance is None or model.heading_inflation == 1.0:
        return covariance
    d = np.ones(6)
    d[3:] = np.sqrt(model.heading_inflation)
    return covariance * np.outer(d, d)


def hidden_translation_covariance(rays: np.ndarray, inverse_depth: np.ndarray, detectable_px: float,
                                  focal_px: float) -> np.ndarray:
    """The angular-velocity covariance (rad^2 per frame^2) that a translation hidden in a
    rotation-only fit adds, for a scene of known inverse depths.

    A pure rotation is stated when the flow that a translation would explain beyond the
    best rotation is too small to see. A translation against a scene that spans little depth
    (a far wall, a narrow field of view) makes flow that a rotation nearly reproduces:
    ``-rho t_xy`` is almost uniform, and a turn about the perpendicular axis absorbs it. The
    rotation-only fit then carries the translation in its omega, by ``rho |t|`` rad per
    frame, while its own covariance (which assumes no translation) says nothing of it.

    Given the scene's inverse depths at the fit's samples (from a pair that moved, in units
    of a step that is assumed to continue), for each axis ``k`` of a translation ``t = e_k``
    the flow ``u_i = rho_i (t_z x_i - t_xy)`` is split into the rotation that absorbs it
    (``d_k``, least squares over the samples) and what is left (``l_i``). A translation of
    ``s`` steps leaves ``s f median|l|`` pixels; ``detectable_px`` being the least that the
    fit would have seen, ``s_k = min(1, detectable_px / (f median|l|))`` steps can hide, and
    they move omega by ``b_k = s_k d_k``. The step's direction unknown (uniform on the
    sphere, each axis carrying a third of its square), the covariance is
    ``sum_k b_k b_k^T / 3``.

    Parameters
    ----------
    rays : ndarray (N, 2)
        Undistorted normalized image coordinates ``x = X/Z`` of the samples.
    inverse_depth : ndarray (N,)
        ``|t| / Z`` at each sample (t the assumed step), >= 0.
    detectable_px : float
        The least flow (pixels per frame, median over the samples) beyond the rotation that
        the fit would have taken for a translation.
    focal_px : float

    Returns
    -------
    ndarray (3, 3)
        In the camera frame (scene and camera omega differ in sign only: the same matrix).

    Notes
    -----
    The perspective flow of a camera translating by ``t`` per frame at inverse depth ``rho``
    is ``rho (x t_z - t_xy)`` (Longuet-Higgins & Prazdny 1980), its rotational flow is
    linear in omega (:func:`flowmotion.core.epipolar.rotational_flow_basis`), and the
    least-squares rotation of a flow field is linear in it, so ``d_k`` and ``l`` follow by
    one solve per axis.

    References
    ----------
    .. [1] H. C. Longuet-Higgins and K. Prazdny, "The interpretation of a moving retinal
       image", Proc. R. Soc. Lond. B 208 (1980) 385-397.

    Examples
    --------
    >>> import numpy as np
    >>> g = np.linspace(-0.3, 0.3, 9)
    >>> rays = np.array([(x, y) for x in g for y in g])
    >>> cov = hidden_translation_covariance(rays, np.full(len(rays), 0.002), 0.1, 800.0)
    >>> bool(np.sqrt(cov[1, 1]) > 0.5 * 0.002 / np.sqrt(3))   # a far wall: most of a lateral step hides
    True
    """
    from .epipolar import rotational_flow_basis

    rays = np.asarray(rays, dtype=float)
    rho = np.asarray(inverse_depth, dtype=float)
    if rays.ndim != 2 or rays.shape[1] != 2 or rho.shape != (len(rays),):
        raise ValueError(f"rays must be (N, 2) and inverse_depth (N,), got {rays.shape} and {rho.shape}")
    if not (np.isfinite(detectable_px) and detectable_px > 0 and np.isfinite(focal_px) and focal_px > 0):
        raise ValueError(f"detectable_px and focal_px must be positive, got {detectable_px!r} and {focal_px!r}")
    cov = np.zeros((3, 3))
    if len(rays) < 3:
        return cov
    q = np.column_stack([rays, np.ones(len(rays))])
    G = rotational_flow_basis(q)[:, :2, :].reshape(-1, 3)
    for t in np.eye(3):
        u = (rho[:, None] * (rays * t[2] - t[:2])).reshape(-1)
        d = np.linalg.lstsq(G, u, rcond=None)[0]
        left_px = focal_px * float(np.median(np.linalg.norm((u - G @ d).reshape(-1, 2), axis=1)))
        s = 1.0 if left_px <= detectable_px else detectable_px / left_px
        cov += np.outer(s * d, s * d) / 3.0
    return cov
