"""The focal length from the motion of image points between frames (pure numpy).

Two views of a rigid scene by one camera whose focal length ``f`` is unknown (principal point
known, square pixels, no distortion) are related by a rotation ``R`` and a translation ``t``.
A point seen at ``x_1`` (pixels relative to the principal point) in the first view lies, in the
second, on the image of its ray::

    x_2(rho) = pi(K R K^-1 [x_1; 1] + rho K t),    K = diag(f, f, 1),   rho = 1 / Z_1 >= 0,

a half-line that starts at the point's image at infinity ``p_inf = pi(K R K^-1 [x_1; 1])`` and
runs along the epipolar line (to or away from the epipole ``pi(K t)``). The distance of the
observed ``x_2`` from that half-line is the residual of the pair at a given ``f``
(:func:`ray_residuals`): its component across the epipolar line is the epipolar distance, its
component along the line is non-zero only where the point would need a negative depth.

Why the half-line and not only the epipolar line: ``f`` is seen through the rotational part of
the motion, whose image motion depends on ``f`` quadratically across the view (the flow of a
rotation ``omega`` about the x or y axis has the terms ``x y / f`` and ``f + x^2 / f``; Longuet-
Higgins & Prazdny, Proc. R. Soc. Lond. B 208, 1980). With a wrong ``f`` the error of the
rotational motion is, to first order, a field radial from the principal point whose sign changes
across the image (``(omega_x y - omega_y x) (x, y) (1/f'^2 - 1/f^2)`` times ``f``): the epipolar
constraint alone explains it exactly by a forward translation with the epipole at the centre,
which is why the per-pair epipolar residual barely depends on ``f`` (issue 24's probe). The
depth of half of those points would be negative; the half-line keeps the constraint that every
point is in front of the camera (cheirality, Hartley 1998), and restores the information.

The focal length is then the minimum of the profile cost (the pair's motion re-fitted at every
``f``, Cauchy-robust; a pure rotation or two views with depths, chosen per pair by GRIC),
summed over many pairs of frames some frames apart (:func:`focal_profiles`,
:func:`estimate_focal`); its sigma is the larger of the delete-one-pair jackknife of that
minimum (Efron & Stein 1981) and the spread of the pairs' own minima, with a 1 % floor: what
the pairs' disagreement says, not what a noise model assumes. Pairs that disagree beyond that
(a moving object, a lens the pinhole model cannot follow) are refused, never pooled.
This is the uncalibrated two-view problem with one shared focal length (Kocur et al.,
"Robust Self-calibration of Focal Lengths from the Fundamental Matrix", CVPR 2024; Sturm,
"On Focal Length Calibration from Two Views", CVPR 2001, for its degeneracies) solved by
profile likelihood over the focal length instead of a minimal solver.

What is observable (docs/cameras.md, "--camera auto"): ``f`` needs rotation about an axis across
the view (x or y) or a general motion whose optical axes do not meet; pure translation (any
direction), rotation about the optical axis alone and a static camera do not determine it (the
profile is flat), and :func:`estimate_focal` says so. The principal point is taken at the image
centre; radial distortion is not estimated (both are weakly observable from two views and
trade against ``f``; docs/cameras.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Optional, Sequence

import numpy as np

from ._checks import as_float_array, check_last_dims
from .lie import exp_so3, log_so3

__all__ = ["CalibrationPair", "FocalProfile", "FocalEstimate", "ray_residuals", "refine_pair_motions",
           "initial_motions", "focal_profiles", "estimate_focal", "focal_grid", "MIN_INFORMATIVE_PAIRS",
           "MAX_RELATIVE_SIGMA", "WEAK_RELATIVE_SIGMA", "SYSTEMATIC_RELATIVE_SIGMA", "MAX_OUTSIDE_SHARE", "INFORMATIVE_ROTATION_NOISE", "HFOV_RANGE_DEG"]

HFOV_RANGE_DEG = (15.0, 150.0)  # the horizontal fields of view the search covers (pinhole)
MIN_INFORMATIVE_PAIRS = 5  # fewer pairs with enough rotation across the view: not observable
# A pair informs f when its rotation's f-dependent image motion at the image's side edge,
# |theta_xy| (w/2)^2 / f pixels, exceeds this many times its point noise.
INFORMATIVE_ROTATION_NOISE = 3.0
# Added in quadrature to the jackknife sigma (relative): what the pairs share and the jackknife
# cannot see (the tracker's and the model's common error). Measured: the renders at 40-120 degree
# fields of view come out within 0.0-1.0 % with jackknife sigmas of 0.1-0.2 % (docs/self_calibration.md).
SYSTEMATIC_RELATIVE_SIGMA = 0.01
WEAK_RELATIVE_SIGMA = 0.05  # sigma / f above this: "weakly constrained" (used, with a warning)
MAX_RELATIVE_SIGMA = 0.15  # sigma / f above this: not observable (never guessed through)
# More than this share of the informative pairs with their own minimum outside the fine range
# (over 28 % from the pooled f): they disagree, not observable. Measured: at most 20 % on the
# clips whose estimate holds (docs/self_calibration.md), 55-62 % on renders with a moving
# object or a narrow view with translation, whose pooled f was 7-53 % off.
MAX_OUTSIDE_SHARE = 1 / 3
_LM_ITERATIONS = 25
_COST_TOL = 1e-6  # a fit stops when a step gains less than this (kernels._RAY_COST_TOL) ...
_MAX_REJECTED = 4  # ... or after this many rejected steps in a row (kernels._RAY_MAX_REJECTED)
_FINE_HALF_WIDTH = 0.25  # the fine grid spans f_coarse * exp(+-0.25) ...
_FINE_POINTS = 11  # ... in this many points (5 % steps)
_COARSE_POINTS = 19


@dataclass(frozen=True)
class CalibrationPair:
    """Matched points of two frames some frames apart, with the pair's robust fits.

    Attributes
    ----------
    first_frame, second_frame : int
        Frame indices (input numbering).
    first_px, second_px : ndarray (N, 2)
        The points in the two frames, pixels relative to the principal point, inliers of the
        fundamental matrix only.
    fundamental : ndarray (3, 3)
        The pair's fundamental matrix in those centred coordinates (``x_2^T F x_1 = 0``).
    homography : ndarray (3, 3) or None
        The pair's homography in those coordinates (``x_2 ~ H x_1``), the start of a rotation.
    noise_px : float
        Robust scale of the points' epipolar distances (pixels): the Cauchy loss's scale.
    """

    first_frame: int
    second_frame: int
    first_px: np.ndarray
    second_px: np.ndarray
    fundamental: np.ndarray
    homography: Optional[np.ndarray]
    noise_px: float

    def __post_init__(self):
        for name in ("first_px", "second_px"):
            check_last_dims(as_float_array(getattr(self, name), name), (2,), name)
        if np.shape(self.first_px) != np.shape(self.second_px) or np.ndim(self.first_px) != 2:
            raise ValueError(f"first_px and second_px must both be (N, 2), got {np.shape(self.first_px)} and "
                             f"{np.shape(self.second_px)}")
        if not np.isfinite(self.noise_px) or self.noise_px <= 0:
            raise ValueError(f"noise_px must be positive, got {self.noise_px}")


@dataclass(frozen=True)
class FocalProfile:
    """Every pair's robust cost of the best motion at each focal length of a grid.

    Attributes
    ----------
    focal_px : ndarray (G,)
        The grid, pixels (increasing).
    cost : ndarray (P, G)
        Pair p's cost at ``focal_px[g]``: ``sum log(1 + r^2 / s^2)`` over its points, ``r`` the
        distance (px) from the ray's half-line, ``s`` the pair's ``noise_px``.
    rotation_rad : ndarray (P, G, 3)
        The fitted rotation vector of each pair at each focal length (first camera's axes).
    translation : ndarray (P, G, 3)
        The fitted unit translation (``X_2 = R X_1 + t``).
    """

    focal_px: np.ndarray
    cost: np.ndarray
    rotation_rad: np.ndarray
    translation: np.ndarray


@dataclass(frozen=True)
class FocalEstimate:
    """The focal length a sequence's pairs determine, or why they do not.

    Attributes
    ----------
    focal_px : float
        The estimate (pixels), NaN when not observable.
    sigma_px : float
        Its standard deviation (delete-one-pair jackknife), NaN when not observable.
    observable : bool
        False when the pairs do not determine ``f`` (``reason`` says why).
    weak : bool
        True when ``sigma_px / focal_px`` is above :data:`WEAK_RELATIVE_SIGMA`.
    reason : str
        Empty when determined; otherwise a phrase for the user.
    n_pairs, n_informative, n_points : int
        Pairs given, pairs whose rotation informs ``f``, and their points.
    running_px, running_sigma_px : ndarray (P,)
        The estimate and its sigma after the first p + 1 pairs (the convergence; NaN before
        there are enough pairs).
    pair_focal_px : ndarray (P,)
        Each pair's own minimum of the fine profile (a parabola in log f; NaN for uninformative
        pairs and for pairs whose minimum is outside the fine range).
    profile : FocalProfile
        The fine profile the estimate is the minimum of.
    """

    focal_px: float
    sigma_px: float
    observable: bool
    weak: bool
    reason: str
    n_pairs: int
    n_informative: int
    n_points: int
    running_px: np.ndarray
    running_sigma_px: np.ndarray
    pair_focal_px: np.ndarray
    profile: Optional[FocalProfile]


def focal_grid(width: int, points: int = _COARSE_POINTS, hfov_range_deg=HFOV_RANGE_DEG) -> np.ndarray:
    """Focal lengths (pixels, increasing, log-spaced) of a pinhole ``width`` pixels wide whose
    horizontal field of view spans ``hfov_range_deg``."""
    lo, hi = (0.5 * width / np.tan(np.radians(a) / 2) for a in sorted(hfov_range_deg, reverse=True))
    return np.exp(np.linspace(np.log(lo), np.log(hi), int(points)))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)


def ray_residuals(rotation, translation, focal_px, first_px, second_px, rotation_only=None) -> np.ndarray:
    """Distances of the observed points from their rays' half-lines, for a batch of motions.

    Parameters
    ----------
    rotation : ndarray (B, 3)
        Rotation vectors (radians), ``X_2 = R X_1 + t`` (first camera to second).
    translation : ndarray (B, 3)
        Translations (any length: only the direction matters).
    focal_px : ndarray (B,)
        Focal lengths, pixels.
    first_px, second_px : ndarray (B, N, 2)
        The points in the two frames, pixels relative to the principal point.

    Returns
    -------
    ndarray (B, N, 2)
        ``[:, :, 0]``: the signed distance across the epipolar line; ``[:, :, 1]``: the distance
        along it behind the point at infinity (non-zero only for a point that would need a
        negative depth).

    Notes
    -----
    ``A = K R K^-1 [x_1; 1]``, ``b = K t``; ``p_inf = A_xy / A_z``; the ray moves, as its inverse
    depth grows from 0, along ``u = b_xy - p_inf b_z`` (the derivative of ``pi(A + rho b)`` at
    ``rho = 0`` times ``A_z^2 / A_z``). With ``d = x_2 - p_inf`` and ``u`` normalized, the
    residual is ``(d x u, min(d . u, 0))``.
    """
    rotation = check_last_dims(as_float_array(rotation, "rotation"), (3,), "rotation")
    translation = check_last_dims(as_float_array(translation, "translation"), (3,), "translation")
    focal = as_float_array(focal_px, "focal_px")[:, None]
    first = check_last_dims(as_float_array(first_px, "first_px"), (2,), "first_px")
    second = check_last_dims(as_float_array(second_px, "second_px"), (2,), "second_px")
    R = exp_so3(rotation)[:, None]  # (B, 1, 3, 3)
    x = first[..., 0] / focal
    y = first[..., 1] / focal
    ax = R[..., 0, 0] * x + R[..., 0, 1] * y + R[..., 0, 2]
    ay = R[..., 1, 0] * x + R[..., 1, 1] * y + R[..., 1, 2]
    az = np.maximum(R[..., 2, 0] * x + R[..., 2, 1] * y + R[..., 2, 2], 1e-9)
    px = focal * ax / az
    py = focal * ay / az
    tz = translation[:, None, 2]
    ux = focal * translation[:, None, 0] - px * tz
    uy = focal * translation[:, None, 1] - py * tz
    length = np.maximum(np.sqrt(ux * ux + uy * uy), 1e-300)
    ux, uy = ux / length, uy / length
    dx = second[..., 0] - px
    dy = second[..., 1] - py
    across = dx * uy - dy * ux
    along = np.minimum(dx * ux + dy * uy, 0.0)
    if rotation_only is not None:
        only = np.asarray(rotation_only, dtype=bool)[:, None]
        across = np.where(only, dx, across)
        along = np.where(only, dy, along)
    return np.stack([across, along], axis=-1)


def _costs(res: np.ndarray, valid: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r2 = np.sum(res * res, axis=-1) / (scale[:, None] ** 2)
    return np.sum(np.where(valid, np.log1p(r2), 0.0), axis=1), np.where(valid, 1.0 / (1.0 + r2), 0.0)


def _tangent_basis(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two directions across each unit vector of ``t`` (B, 3): batched
    :func:`flowmotion.core.kernels.tangent_basis` (``b1 = v x e_k`` with ``k`` its smallest
    component, ``b2 = v x b1``), the basis the compiled fit uses."""
    k = np.argmin(np.abs(t), axis=1)
    e1 = _unit(np.cross(t, np.eye(3)[k]))
    return e1, np.cross(t, e1)


def refine_pair_motions(rotation, translation, focal_px, first_px, second_px, valid, noise_px,
                        rotation_only=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on the Cauchy-robust ray residuals, for a batch of (pair, focal) fits.

    Parameters
    ----------
    rotation, translation : ndarray (B, 3)
        Starting motions (``translation`` is normalized; its direction is refined on the sphere).
    focal_px : ndarray (B,)
        Fixed focal lengths, pixels.
    first_px, second_px : ndarray (B, N, 2)
        Points (padded), pixels relative to the principal point.
    valid : ndarray (B, N) of bool
        Which points are real (padding is False).
    noise_px : ndarray (B,)
        The Cauchy scale of each fit, pixels.
    rotation_only : ndarray (B,) of bool, optional
        Fits of the pure-rotation model (the translation stays as given).

    Returns
    -------
    rotation (B, 3), translation (B, 3) unit, cost (B,)
        The refined motions and their costs ``sum log(1 + r^2 / s^2)``.

    Notes
    -----
    Iteratively reweighted Gauss-Newton with Levenberg's damping per batch element; the
    Jacobian by forward differences (1e-6 rad) in the tangent space (rotation vector; two
    directions across the translation), so forward motion has no singular parameter. A fit
    stops when a step gains less than 1e-6 of cost, after 4 rejected steps in a row, or after
    ``_LM_ITERATIONS`` (the compiled fit's limit: this is its numpy reference).
    """
    rot = np.array(as_float_array(rotation, "rotation"), copy=True)
    trans = _unit(np.array(as_float_array(translation, "translation"), copy=True))
    focal = as_float_array(focal_px, "focal_px")
    scale = as_float_array(noise_px, "noise_px")
    valid = np.asarray(valid, dtype=bool)
    batch = len(rot)
    only = np.zeros(batch, dtype=bool) if rotation_only is None else np.asarray(rotation_only, dtype=bool)

    def residual(rv, tv):
        return ray_residuals(rv, tv, focal, first_px, second_px, only)

    res = residual(rot, trans)
    cost, weights = _costs(res, valid, scale)
    damping = np.full(batch, 1e-3)
    rejected = np.zeros(batch, dtype=int)
    stopped = np.zeros(batch, dtype=bool)
    step = 1e-6
    for _ in range(_LM_ITERATIONS):
        active = ~stopped
        if not active.any():
            break
        e1, e2 = _tangent_basis(trans)
        columns = []
        for axis in range(3):
            rv = rot.copy()
            rv[:, axis] += step
            columns.append((residual(rv, trans) - res) / step)
        for direction in (e1, e2):
            columns.append((residual(rot, _unit(trans + step * direction)) - res) / step)
        J = np.stack(columns, axis=-1).reshape(batch, -1, 5)  # (B, 2N, 5)
        w = np.repeat(weights, 2, axis=1)
        r = res.reshape(batch, -1)
        Jw = J * w[:, :, None]
        H = np.swapaxes(Jw, 1, 2) @ J
        g = (np.swapaxes(Jw, 1, 2) @ r[:, :, None])[:, :, 0]
        H[only, 3:, :] = 0.0  # the pure-rotation model has no translation
        H[only, :, 3:] = 0.0
        H[only, 3, 3] = H[only, 4, 4] = 1.0
        g[only, 3:] = 0.0
        diag = np.einsum("bii->bi", H)
        A = H + (damping[:, None] * (diag + 1e-9))[:, :, None] * np.eye(5)
        try:
            delta = -np.linalg.solve(A, g[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            delta = -np.linalg.lstsq(A.reshape(-1, 5), g.reshape(-1), rcond=None)[0].reshape(batch, 5)
        new_rot = rot + delta[:, :3]
        new_trans = _unit(trans + delta[:, 3:4] * e1 + delta[:, 4:5] * e2)
        new_res = residual(new_rot, new_trans)
        new_cost, new_weights = _costs(new_res, valid, scale)
        better = (new_cost < cost) & active
        converged = better & (cost - new_cost < _COST_TOL)
        rot = np.where(better[:, None], new_rot, rot)
        trans = np.where(better[:, None], new_trans, trans)
        res = np.where(better[:, None, None], new_res, res)
        cost = np.where(better, new_cost, cost)
        weights = np.where(better[:, None], new_weights, weights)
        damping = np.where(active, np.clip(np.where(better, damping / 3.0, damping * 4.0), 1e-9, 1e9), damping)
        rejected = np.where(better, 0, np.where(active, rejected + 1, rejected))
        stopped |= converged | (damping > 1e6) | (rejected >= _MAX_REJECTED)
    return rot, trans, cost


def _nearest_rotation(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    flip = np.linalg.det(R) < 0
    U[flip, :, 2] *= -1
    return U @ Vt


def initial_motions(pair: CalibrationPair, focal_px: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Starting motions of ``pair`` at every focal length of ``focal_px`` (G,).

    Returns a list of candidates, each ``(rotation (G, 3), translation (G, 3))``: the four
    decompositions of ``E = K^T F K`` (Hartley & Zisserman, Multiple View Geometry, 2nd ed.,
    result 9.19) reduced to the one with most points in front of both cameras, and the rotation
    nearest ``K^-1 H K`` (pure rotation, Hartley 1994) with a forward translation.
    """
    f = as_float_array(focal_px, "focal_px")
    G = len(f)
    K = np.zeros((G, 3, 3))
    K[:, 0, 0] = K[:, 1, 1] = f
    K[:, 2, 2] = 1.0
    Kinv = np.linalg.inv(K)
    candidates = []
    E = np.swapaxes(K, 1, 2) @ pair.fundamental @ K
    U, _, Vt = np.linalg.svd(E)
    U = U * np.where(np.linalg.det(U) < 0, -1.0, 1.0)[:, None, None]
    Vt = Vt * np.where(np.linalg.det(Vt) < 0, -1.0, 1.0)[:, None, None]
    W = np.array([[0, -1.0, 0], [1.0, 0, 0], [0, 0, 1.0]])
    x1 = np.concatenate([pair.first_px[None] / f[:, None, None], np.ones((G, len(pair.first_px), 1))], axis=2)
    x2 = np.concatenate([pair.second_px[None] / f[:, None, None], np.ones((G, len(pair.second_px), 1))], axis=2)
    best_count = np.full(G, -1)
    best_R = np.tile(np.eye(3), (G, 1, 1))
    best_t = np.tile(np.array([0, 0, 1.0]), (G, 1))
    for Wm in (W, W.T):
        R = U @ Wm @ Vt
        for sign in (1.0, -1.0):
            t = sign * U[:, :, 2]
            # depths: Z2 x2 = Z1 R x1 + t  ->  solve in the least-squares sense per point
            Rx1 = np.einsum("gij,gnj->gni", R, x1)
            a = np.cross(x2, Rx1)
            b = np.cross(x2, np.broadcast_to(t[:, None, :], Rx1.shape))
            z1 = -np.sum(a * b, axis=2) / np.maximum(np.sum(a * a, axis=2), 1e-300)
            z2 = z1[..., None] * Rx1 + t[:, None, :]
            count = np.sum((z1 > 0) & (z2[..., 2] > 0), axis=1)
            take = count > best_count
            best_count = np.where(take, count, best_count)
            best_R = np.where(take[:, None, None], R, best_R)
            best_t = np.where(take[:, None], t, best_t)
    candidates.append((log_so3(best_R), best_t))
    if pair.homography is not None:
        R = _nearest_rotation(Kinv @ pair.homography @ K)
        candidates.append((log_so3(R), np.tile(np.array([0, 0, -1.0]), (G, 1))))
    return candidates


class _PaddedPairs(NamedTuple):
    """The pairs' points padded to one length (B, N, 2), which are real (B, N), each pair's
    Cauchy scale (B,) and whether it is fitted by the pure-rotation model (B,)."""

    first: np.ndarray
    second: np.ndarray
    valid: np.ndarray
    noise: np.ndarray
    rotation_only: np.ndarray


def _padded(pairs: Sequence[CalibrationPair], rotation_only: np.ndarray) -> _PaddedPairs:
    n = max(len(p.first_px) for p in pairs)
    first = np.zeros((len(pairs), n, 2))
    second = np.zeros((len(pairs), n, 2))
    valid = np.zeros((len(pairs), n), dtype=bool)
    for i, p in enumerate(pairs):
        first[i, :len(p.first_px)] = p.first_px
        second[i, :len(p.second_px)] = p.second_px
        valid[i, :len(p.first_px)] = True
    return _PaddedPairs(first, second, valid, np.array([p.noise_px for p in pairs]), rotation_only)


def _compiled_refine(rotation, translation, focal, pairs: _PaddedPairs, pair_index):
    from .kernels import ray_refine

    return ray_refine(np.ascontiguousarray(rotation, dtype=float), np.ascontiguousarray(translation, dtype=float),
                      np.ascontiguousarray(focal, dtype=float), pairs.first, pairs.second,
                      pairs.valid.sum(axis=1).astype(np.int64), np.ascontiguousarray(pairs.noise, dtype=float),
                      np.ascontiguousarray(pairs.rotation_only, dtype=np.bool_), pair_index.astype(np.int64),
                      _LM_ITERATIONS)


def _numpy_refine(rotation, translation, focal, pairs: _PaddedPairs, pair_index):
    return refine_pair_motions(rotation, translation, focal, pairs.first[pair_index], pairs.second[pair_index],
                               pairs.valid[pair_index], pairs.noise[pair_index], pairs.rotation_only[pair_index])


def focal_profiles(pairs: Sequence[CalibrationPair], focal_px, start: Optional[FocalProfile] = None,
                   rotation_only=None, compiled: bool = True) -> FocalProfile:
    """Each pair's motion re-fitted at every focal length of the grid ``focal_px`` (G,).

    Parameters
    ----------
    pairs : sequence of CalibrationPair
    focal_px : array (G,)
        Focal lengths, pixels, increasing.
    start : FocalProfile, optional
        Fits of the same pairs on another grid (the coarse search): each also starts from the
        fit at its nearest focal length there.
    rotation_only : array (P,) of bool, optional
        Pairs fitted by the pure-rotation model (default: none).
    compiled : bool
        The numba kernel (:func:`flowmotion.core.kernels.ray_refine`, default) or
        the numpy reference (:func:`refine_pair_motions`); the same steps.

    Returns
    -------
    FocalProfile
        P pairs x G focal lengths.

    Notes
    -----
    A continuation along the grid: at each focal length every pair's fit starts from
    :func:`initial_motions` (without ``start``; a pure-rotation pair from the homography's
    rotation only), from its fit at the previous focal length and (``start``) from the nearest
    coarse fit, and keeps the lowest cost; a backward sweep then restarts each from the next
    focal length's fit, so a fit stuck in another basin is found again from the side.
    """
    if not pairs:
        raise ValueError("focal_profiles needs at least one pair")
    grid = np.asarray(focal_px, dtype=float)
    if grid.ndim != 1 or len(grid) < 1 or np.any(~np.isfinite(grid)) or np.any(grid <= 0):
        raise ValueError(f"focal_px must be a 1-D array of positive focal lengths, got shape {grid.shape}")
    refine = _compiled_refine if compiled else _numpy_refine
    P, G = len(pairs), len(grid)
    only = np.zeros(P, dtype=bool) if rotation_only is None else np.asarray(rotation_only, dtype=bool)
    padded = _padded(pairs, only)
    if start is None:  # fresh starts: E's decomposition (two views) and H's rotation (pure rotations: only it)
        inits = [initial_motions(p, grid)[-1:] if o and p.homography is not None else initial_motions(p, grid)
                 for p, o in zip(pairs, only)]
    else:  # around a coarse profile: its fits are the starts
        inits = [[] for _ in pairs]
    n_init = max(len(c) for c in inits)
    rot = np.zeros((P, G, 3))
    trans = np.zeros((P, G, 3))
    cost = np.full((P, G), np.inf)
    if start is not None:
        nearest = np.abs(np.log(start.focal_px)[None, :] - np.log(grid)[:, None]).argmin(axis=1)
    pair_ids = np.arange(P)

    def fit(g, candidates):
        rot0 = np.concatenate([c[0] for c in candidates])
        trans0 = np.concatenate([c[1] for c in candidates])
        index = np.tile(pair_ids, len(candidates))
        r, t, c = refine(rot0, trans0, np.full(len(index), grid[g]), padded, index)
        c = c.reshape(len(candidates), P)
        best = np.argmin(c, axis=0)
        take = c[best, pair_ids] < cost[:, g]
        pick = best * P + pair_ids
        rot[take, g] = r[pick][take]
        trans[take, g] = t[pick][take]
        cost[take, g] = c[best, pair_ids][take]

    for g in range(G):
        candidates = [(np.stack([c[min(k, len(c) - 1)][0][g] for c in inits]),
                       np.stack([c[min(k, len(c) - 1)][1][g] for c in inits])) for k in range(n_init)] if n_init else []
        if g > 0:
            candidates.append((rot[:, g - 1], trans[:, g - 1]))
        if start is not None:
            candidates.append((start.rotation_rad[:, nearest[g]], start.translation[:, nearest[g]]))
        fit(g, candidates)
    for g in range(G - 2, -1, -1):
        fit(g, [(rot[:, g + 1].copy(), trans[:, g + 1].copy())])
    return FocalProfile(grid, cost, rot, trans)


def _minimum(focal_px: np.ndarray, total: np.ndarray) -> tuple[float, bool]:
    """The parabolic minimum (in log f) of ``total`` on the grid; False when it is at an end."""
    i = int(np.argmin(total))
    if i == 0 or i == len(total) - 1:
        return float(focal_px[i]), False
    log_f = np.log(focal_px)
    a, b, c = total[i - 1], total[i], total[i + 1]
    curvature = a - 2 * b + c
    offset = 0.5 * (a - c) / curvature if curvature > 0 else 0.0
    return float(np.exp(log_f[i] + np.clip(offset, -0.5, 0.5) * (log_f[i + 1] - log_f[i]))), True


def _sigma(estimate: float, jackknife_sigma: float, own_minima: np.ndarray) -> float:
    """The estimate's sigma: the larger of the jackknife's and the pairs' own minima's spread
    (1.4826 MAD of log f over sqrt(n), those with a minimum inside the fine range), and the
    floor :data:`SYSTEMATIC_RELATIVE_SIGMA` in quadrature."""
    own = np.asarray(own_minima, float)
    own = own[np.isfinite(own)]
    spread = 0.0
    if len(own) >= 2:
        log_own = np.log(own)
        spread = estimate * 1.4826 * float(np.median(np.abs(log_own - np.median(log_own)))) / np.sqrt(len(own))
    return float(np.hypot(max(jackknife_sigma, spread), SYSTEMATIC_RELATIVE_SIGMA * estimate))


def _jackknife(focal_px: np.ndarray, cost: np.ndarray) -> tuple[float, float, bool]:
    total = cost.sum(axis=0)
    estimate, inside = _minimum(focal_px, total)
    n = len(cost)
    if n < 2:
        return estimate, np.inf, inside
    leave_out = np.array([_minimum(focal_px, total - cost[i])[0] for i in range(n)])
    sigma = float(np.sqrt((n - 1) / n * np.sum((leave_out - leave_out.mean()) ** 2)))
    return estimate, sigma, inside


def estimate_focal(pairs: Sequence[CalibrationPair], width: int) -> FocalEstimate:
    """The focal length where the pairs' summed profile cost is lowest, its jackknife sigma, the
    convergence, and whether the pairs determine it at all.

    Parameters
    ----------
    pairs : sequence of CalibrationPair
        Frame pairs of one clip (their points centred on the principal point).
    width : int
        Image width, pixels (the search range of :func:`focal_grid`; the rotation's image motion
        at the side edge).

    Returns
    -------
    FocalEstimate

    Notes
    -----
    The coarse profile (:data:`HFOV_RANGE_DEG`, 19 focal lengths, 20 % apart) finds the basin;
    the fine one (11 focal lengths, 5 % apart, around it) the minimum, by a parabola in log f.
    A pair informs ``f`` when its fitted rotation about the x and y axes, ``theta_xy``, moves the
    image's side edge by ``theta_xy (w/2)^2 / f`` pixels beyond the motion at the centre (the
    quadratic term) by more than :data:`INFORMATIVE_ROTATION_NOISE` times its noise; only those
    pairs are pooled. Not observable: fewer than :data:`MIN_INFORMATIVE_PAIRS` of them; the summed
    coarse profile lowest at an end of the search range; a relative sigma above
    :data:`MAX_RELATIVE_SIGMA`; more than :data:`MAX_OUTSIDE_SHARE` of the informative pairs
    with their own minimum outside the fine range. The sigma is the larger of the delete-one-pair
    jackknife of the minimum and the spread of the pairs' own minima over sqrt(n) (pairs share
    no frames, so both count what the clip's pairs disagree by, noise and model error alike; the
    jackknife alone is too small when a few deep profiles dominate the sum) and, in quadrature,
    :data:`SYSTEMATIC_RELATIVE_SIGMA` for what they share.

    Each pair is fitted by the model its points choose (Torr's GRIC): a pure rotation, whose
    residual is the whole distance from the point at infinity, or two views with depths (the
    half-line). A rotation fitted by the second model is biased: its free depths absorb the
    noise along the epipolar lines differently at each ``f`` (measured: -1 to -7 % on rendered
    turns, against 0.0-1.0 % with the choice).

    Examples
    --------
    >>> from flowmotion.core.self_calibration import estimate_focal
    >>> estimate_focal([], 640).reason
    'no frame pair moves'
    """
    P = len(pairs)
    nan = np.full(P, np.nan)

    def refused(reason, n_inf=0, n_points=0, profile=None):
        return FocalEstimate(np.nan, np.nan, False, False, reason, P, n_inf, n_points, nan, nan, nan, profile)

    if P == 0:
        return refused("no frame pair moves")
    grid = focal_grid(width)
    general = focal_profiles(pairs, grid)
    rotation = focal_profiles(pairs, grid, rotation_only=np.ones(P, dtype=bool))
    n_each = np.array([len(p.first_px) for p in pairs])
    # Geometric robust information criterion (Torr, "Geometric motion segmentation and model
    # selection", Phil. Trans. R. Soc. A 356, 1998): per point log(4) for each dimension of the
    # model's manifold (2 for a rotation's homography, 3 for two views with depth), log(4 n) per
    # parameter (3 and 5). The pure rotation wins unless the depths buy more than that.
    penalty = np.log(4.0) * n_each + np.log(4.0 * n_each) * 2
    rotation_only = rotation.cost.min(axis=1) <= general.cost.min(axis=1) + penalty
    pick = rotation_only[:, None]
    coarse = FocalProfile(grid, np.where(pick, rotation.cost, general.cost),
                          np.where(pick[..., None], rotation.rotation_rad, general.rotation_rad),
                          np.where(pick[..., None], rotation.translation, general.translation))
    g = int(np.argmin(coarse.cost.sum(axis=0)))
    theta_xy = np.linalg.norm(coarse.rotation_rad[:, g, :2], axis=1)
    noise = np.array([p.noise_px for p in pairs])
    informative = theta_xy * (0.5 * width) ** 2 / coarse.focal_px[g] > INFORMATIVE_ROTATION_NOISE * noise
    n_inf = int(informative.sum())
    n_points = int(sum(len(p.first_px) for p, use in zip(pairs, informative) if use))
    if n_inf < MIN_INFORMATIVE_PAIRS:
        return refused(f"{n_inf} of the clip's {P} frame {'pair' if P == 1 else 'pairs'} "
                       f"{'turns' if n_inf == 1 or P == 1 else 'turn'} enough about an "
                       f"axis across the view, fewer than the {MIN_INFORMATIVE_PAIRS} needed: pure translation, "
                       f"rotation about the optical axis only, or too short a clip", n_inf, n_points, coarse)
    inf_cost = coarse.cost[informative]
    g = int(np.argmin(inf_cost.sum(axis=0)))
    if g in (0, len(coarse.focal_px) - 1):
        lo, hi = HFOV_RANGE_DEG
        side = (f"the widest view searched, {hi:g} deg (a wider lens, a fisheye?)" if g == 0 else
                f"the narrowest view searched, {lo:g} deg (a longer lens, or a camera that translates without turning?)")
        return refused(f"the pairs' fit is lowest at the end of the search, f = {coarse.focal_px[g]:.0f} px: "
                       f"{side}; lens distortion the pinhole model cannot follow does the same", n_inf, n_points, coarse)
    used = [p for p, use in zip(pairs, informative) if use]
    fine_grid = coarse.focal_px[g] * np.exp(np.linspace(-_FINE_HALF_WIDTH, _FINE_HALF_WIDTH, _FINE_POINTS))
    sub = FocalProfile(coarse.focal_px, inf_cost, coarse.rotation_rad[informative], coarse.translation[informative])
    fine = focal_profiles(used, fine_grid, start=sub, rotation_only=rotation_only[informative])
    estimate, jackknife_sigma, inside = _jackknife(fine.focal_px, fine.cost)
    if not inside:
        return refused("the pairs' fit has no minimum near the coarse search's", n_inf, n_points, fine)
    order = np.flatnonzero(informative)
    own = [_minimum(fine.focal_px, c) for c in fine.cost]  # each informative pair's (f, inside the range)
    per_pair = np.full(P, np.nan)
    per_pair[order] = [m if ok else np.nan for m, ok in own]
    outside = sum(not ok for _, ok in own)
    if outside > MAX_OUTSIDE_SHARE * n_inf:
        return FocalEstimate(np.nan, np.nan, False, False,
                             f"the pairs disagree: {outside} of the {n_inf} informative ones have their own minimum "
                             f"more than {100 * (np.exp(_FINE_HALF_WIDTH) - 1):.0f} % from the pooled f = "
                             f"{estimate:.0f} px (a moving object, a lens the pinhole model cannot follow?)",
                             P, n_inf, n_points, nan, nan, per_pair, fine)
    sigma = _sigma(estimate, jackknife_sigma, per_pair[order])
    running = np.full(P, np.nan)
    running_sigma = np.full(P, np.nan)
    for k in range(2, n_inf):  # after the first k + 1 informative pairs
        e, s, ok = _jackknife(fine.focal_px, fine.cost[:k + 1])
        running[order[k]], running_sigma[order[k]] = (e, _sigma(e, s, per_pair[order[:k + 1]])) if ok else (np.nan, np.nan)
    relative = sigma / estimate
    if not np.isfinite(relative) or relative > MAX_RELATIVE_SIGMA:
        return FocalEstimate(np.nan, np.nan, False, False,
                             f"the {n_inf} informative pairs disagree: f = {estimate:.0f} +- {sigma:.0f} px "
                             f"({100 * relative:.0f} %, more than {100 * MAX_RELATIVE_SIGMA:.0f} %)",
                             P, n_inf, n_points, running, running_sigma, per_pair, fine)
    return FocalEstimate(estimate, sigma, True, bool(relative > WEAK_RELATIVE_SIGMA), "", P, n_inf, n_points,
                         running, running_sigma, per_pair, fine)
