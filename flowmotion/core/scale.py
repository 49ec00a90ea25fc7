"""Relative scale between consecutive frame pairs from the structure they share (pure numpy).

A frame pair k -> k+1 fixes its translation's direction only: the depths of its scene points
are known in units of its step length ``|t_k|``. Frame k+1 is seen by the pair before it (as
its second frame) and by the pair after it (as its first): at the same scene points the first
gives inverse depths ``|t_k| / Z``, the second ``|t_{k+1}| / Z``, and their ratio is the ratio
of the step lengths. This is the standard way monocular visual odometry carries one scale
along a sequence (Scaramuzza & Fraundorfer, "Visual Odometry, Part I", IEEE RAM 18(4), 2011,
section "2-D-to-2-D: motion from image features", eq. (16): the relative scale from the
distances of points triangulated by consecutive pairs); here the points are the flow samples,
compared cell by cell on the shared frame's image (dense flow has no identities to match).

Depths come from the finite motion of the pair (``R = exp(hat(omega) dt)``, translation along
the unit heading ``v``, both in the first camera's axes: docs/conventions.md), not from the
differential flow equation: the two pairs see frame k+1 from opposite sides, and the
differential model's depth, ``Z(1 - V_z dt / Z)``-biased in opposite senses on the two sides,
would give a ratio biased by about ``2 t_z / Z`` (5 % for a car's 0.5 m step at 20 m). After
removing the rotation (the second ray turned into the first camera's axes), the two rays and
the translation close a triangle, which the mid-point method (Hartley & Sturm, "Triangulation",
CVIU 68(2), 1997, section 5.3) solves in closed form: ``lambda_1 x_1 - lambda_2 R x_2 = t``
in the least-squares sense. With ``a = x_1``, ``b = R x_2`` (homogeneous normalized rays,
``z = 1``) the normal equations give

    lambda_1 = ((a.t)(b.b) - (a.b)(b.t)) / D,    lambda_2 = ((a.b)(a.t) - (a.a)(b.t)) / D,

``D = |a x b|^2``; the depths are ``Z_1 = lambda_1`` and ``Z_2 = lambda_2`` (the rays have unit
z), in units of ``|t|``. Their conditioning is the parallax: the angle between the rays after
derotation, which the translational flow is (times the focal length, in pixels).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional

import numpy as np

from . import kernels
from ._checks import as_float_array, check_integer, check_last_dims, check_real, check_rotation
from ._moved import into, moved_keywords

__all__ = ["PairStructure", "StepRatio", "RotationTransport", "rotation_transport", "transported", "cell_centres_px",
           "BRIDGE_MAX_DEPTH_CHANGE", "triangulate_depths", "cell_log_medians", "pair_structure", "StructureSolution",
           "StructureOptions", "DEFAULT_STRUCTURE", "step_ratio",
           "weighted_median", "MOTION_SIGMA_FACTOR", "MIN_PARALLAX_PX", "MIN_SHARED_CELLS", "CELLS_PER_IMAGE", "cell_size_px", "cell_grid"]

MIN_PARALLAX_PX = 1.0  # samples whose derotated rays differ by less (focal length x angle) carry no depth
MIN_SHARED_CELLS = 20  # a ratio needs at least this many cells of the shared frame seen by both pairs
# The motion terms' share of the ratio's variance (sigma factor), fitted so that the median of
# |log error| / log_sigma is 0.6745 (a Gaussian's) over the pairs of KITTI 07, TartanAir, the ECD
# slider and the corridor, drone and speed-change renders (docs/trajectory.md): the two pairs'
# motion errors are partly shared (consecutive flows), and most of the parallax is nearer.
MOTION_SIGMA_FACTOR = 0.215
CELLS_PER_IMAGE = 2400  # the shared frame is compared in about this many square cells
# A pair whose step changes the depths by less than this (median |t| / Z) is bridged: the depths
# before it are carried through its rotation to the pair after it.
BRIDGE_MAX_DEPTH_CHANGE = 0.005


def cell_size_px(width: int, height: int, cells: int = CELLS_PER_IMAGE) -> int:
    """The side (pixels) of the square cells that divide a ``width`` x ``height`` image into
    about ``cells`` of them (at least 4 px)."""
    return max(4, int(round(np.sqrt(width * height / cells))))


def cell_grid(width: int, height: int, cells: int = CELLS_PER_IMAGE) -> tuple:
    """``(cell_px, columns, rows)`` of the cell grid of a ``width`` x ``height`` image
    (:func:`cell_size_px`; the last column and row may be cut by the image's edge)."""
    cell_px = cell_size_px(width, height, cells)
    return cell_px, -(-int(width) // cell_px), -(-int(height) // cell_px)


def triangulate_depths(x1, x2, R, t):
    """Depths of correspondences under a known finite motion (mid-point method).

    Parameters
    ----------
    x1, x2 : array_like (N, 2)
        Undistorted normalized coordinates (``X/Z``, ``Y/Z``) of each point in the first and
        the second camera.
    R : array_like (3, 3)
        Orientation of the second camera in the first camera's axes (camera-to-camera:
        ``X_1 = R X_2 + t``): ``exp(hat(omega) dt)`` for a camera angular velocity ``omega``.
    t : array_like (3,)
        Position of the second camera's centre in the first camera's axes; a unit vector (the
        heading) gives depths in units of the step length.

    Returns
    -------
    depth1, depth2 : ndarray (N,)
        ``Z`` of each point in the first and the second camera, units of ``|t|``; NaN where the
        rays are parallel (no parallax) or a depth is not positive (behind a camera).
    parallax : ndarray (N,)
        Angle (radians) between the first ray and the second one turned into the first
        camera's axes: the translational part of the flow, what the depth is measured from.

    Notes
    -----
    Minimises ``|lambda_1 a - lambda_2 b - t|^2`` with ``a = (x1, 1)``, ``b = R (x2, 1)``
    (module docstring). Exact for noise-free correspondences of a static scene.

    References
    ----------
    R. I. Hartley and P. Sturm, "Triangulation", Computer Vision and Image Understanding
    68(2):146-157, 1997 (the mid-point method).

    Examples
    --------
    >>> import numpy as np
    >>> X = np.array([[0.5, -0.2, 4.0]])                      # a point 4 steps ahead
    >>> t = np.array([0.0, 0.0, 1.0])                          # one step forward
    >>> z1, z2, _ = triangulate_depths(X[:, :2] / X[:, 2:], (X - t)[:, :2] / (X - t)[:, 2:], np.eye(3), t)
    >>> np.round([z1[0], z2[0]], 6).tolist()
    [4.0, 3.0]
    """
    x1 = check_last_dims(as_float_array(x1, "x1"), (2,), "x1")
    x2 = check_last_dims(as_float_array(x2, "x2"), (2,), "x2")
    if x1.shape != x2.shape or x1.ndim != 2:
        raise ValueError(f"x1 and x2 must both have shape (N, 2), got {x1.shape} and {x2.shape}")
    R = check_last_dims(as_float_array(R, "R"), (3, 3), "R")
    t = check_last_dims(as_float_array(t, "t"), (3,), "t")
    a = np.column_stack([x1, np.ones(len(x1))])
    b = np.column_stack([x2, np.ones(len(x2))]) @ R.T
    aa = np.einsum("ij,ij->i", a, a)
    bb = np.einsum("ij,ij->i", b, b)
    ab = np.einsum("ij,ij->i", a, b)
    at, bt = a @ t, b @ t
    D = aa * bb - ab * ab  # |a x b|^2
    with np.errstate(invalid="ignore", divide="ignore"):
        depth1 = (at * bb - ab * bt) / D
        depth2 = (ab * at - aa * bt) / D
    parallax = np.arctan2(np.sqrt(np.clip(D, 0.0, None)), ab)
    bad = ~(depth1 > 0) | ~(depth2 > 0) | ~(D > 0)
    depth1[bad] = np.nan
    depth2[bad] = np.nan
    return depth1, depth2, parallax


def cell_log_medians(points_px, values, cell_px: int, columns: int, parallax_px=None):
    """Median of ``log(values)`` in each square cell of side ``cell_px`` that holds any.

    Parameters
    ----------
    points_px : ndarray (N, 2)
        Pixel positions (column, row), non-negative.
    values : ndarray (N,)
        Positive values (NaN ones are left out).
    cell_px, columns : int
        The cells' side and how many there are across the image.
    parallax_px : ndarray (N,), optional
        Each value's parallax (pixels), averaged per cell.

    Returns
    -------
    cells : ndarray (M,) int32, increasing
        Index ``row_cell * columns + column_cell`` of each cell with a value.
    log_medians : ndarray (M,) float32
    counts : ndarray (M,) int32
    mean_parallax_px : ndarray (M,) float32
        The mean of ``parallax_px`` over each cell's values (NaN without ``parallax_px``).
    """
    points_px = check_last_dims(np.asarray(points_px, dtype=float), (2,), "points_px")
    values = np.asarray(values, dtype=float)
    if values.shape != (len(points_px),):
        raise ValueError(f"values must have shape {(len(points_px),)}, got {values.shape}")
    cell_px = check_integer(cell_px, "cell_px", 1)
    columns = check_integer(columns, "columns", 1)
    if parallax_px is None:
        parallax = np.zeros(len(values))
    else:
        parallax = np.asarray(parallax_px, dtype=float)
        if parallax.shape != values.shape:
            raise ValueError(f"parallax_px must have the shape of values {values.shape}, got {parallax.shape}")
    cells, log_medians, counts, mean_parallax = kernels.cell_log_medians(
        np.ascontiguousarray(points_px[:, 0]), np.ascontiguousarray(points_px[:, 1]), np.ascontiguousarray(values),
        np.ascontiguousarray(parallax), cell_px, columns)
    if parallax_px is None:
        mean_parallax = np.full(len(cells), np.nan, np.float32)
    return cells, log_medians, counts, mean_parallax


@dataclass(frozen=True)
class PairStructure:
    """What one solution of a frame pair says about the scene's depths, compactly: the median
    log inverse depth (units of the pair's step length: ``log(|t| / Z)``) in each cell of the
    first and of the second frame that holds inlier samples with parallax.

    Attributes
    ----------
    cell_px, columns : int
        The cells' side (pixels) and how many there are across the image.
    first_cells, first_log_inverse_depth : ndarray (M1,) int32, float32
        Cells of the first frame (at the samples' positions) and their values.
    second_cells, second_log_inverse_depth : ndarray (M2,) int32, float32
        Cells of the second frame (at the samples' flow ends) and their values.
    first_weights, second_weights : ndarray (M1,), (M2,) float32
        Each cell's precision up to the flow's noise: samples times squared mean parallax
        (pixels^2); a cell's log inverse depth has a variance of about ``sigma_px^2 / weight``.
    n_samples : int
        Samples that gave a depth (inliers with parallax, in front of both cameras).
    parallax_px : float
        Their median parallax (pixels).
    median_inverse_depth : float
        The median of the samples' ``|t| / Z``: how much the step changes the scene's depths
        (a pair below :data:`BRIDGE_MAX_DEPTH_CHANGE` leaves them as they were, up to its rotation).
    transport : RotationTransport or None
        Where the pair's rotation alone takes each cell of its first frame (pairs that may be
        bridged: pure rotation, or a step below :data:`BRIDGE_MAX_DEPTH_CHANGE`).
    rotation_log_sigma : float
        The error of the log inverse depths that the motion's uncertainty makes, common to the
        samples (it does not average out over them; 0 when not given): the rotation's,
        ``sigma_rotation_px / parallax_px`` (an error in omega moves every derotated ray alike),
        and the heading's, ``sigma_heading * median |cot theta|`` (``theta`` the ray's angle to
        the heading: the parallax a point shows is ``|t| sin(theta) / Z``), in quadrature.
    """

    cell_px: int
    columns: int
    first_cells: np.ndarray
    first_log_inverse_depth: np.ndarray
    second_cells: np.ndarray
    second_log_inverse_depth: np.ndarray
    first_weights: np.ndarray
    second_weights: np.ndarray
    n_samples: int
    parallax_px: float = float("nan")
    rotation_log_sigma: float = 0.0
    median_inverse_depth: float = float("nan")
    transport: Optional["RotationTransport"] = None

    @classmethod
    def without_depths(cls, image_size: tuple, transport: Optional["RotationTransport"] = None,
                       cells: int = CELLS_PER_IMAGE):
        """The structure of a solution without translation (pure rotation) on the cell grid of
        an ``image_size`` (width, height) image: no depths, only where its rotation takes each
        cell (``transport``)."""
        cell_px, columns, _ = cell_grid(*image_size, cells)
        empty_cells, values = np.zeros(0, np.int32), np.zeros(0, np.float32)
        return cls(cell_px, columns, empty_cells, values, empty_cells, values, values, values, 0, transport=transport)


@dataclass(frozen=True, eq=False)
class StructureSolution:
    """One solution of a pair's flow samples, as :func:`pair_structure` reads it.

    Attributes
    ----------
    rotation, heading : ndarray (3, 3), (3,)
        The solution's finite motion (:func:`triangulate_depths`): ``heading`` a unit vector.
    inliers : ndarray (N,) of bool, optional
        The solution's inliers among the samples (default: all).
    rotation_sigma_px : float
        Its rotation's uncertainty as image motion (pixels per frame:
        ``sqrt(trace(cov_omega)) dt f``), for :attr:`PairStructure.rotation_log_sigma`.
    heading_sigma : float
        Its heading's uncertainty (radians: ``sqrt(trace(cov_v))``), for the same.
    """

    rotation: np.ndarray
    heading: np.ndarray
    inliers: Optional[np.ndarray] = None
    rotation_sigma_px: float = 0.0
    heading_sigma: float = 0.0

    def __post_init__(self):
        check_real(self.rotation_sigma_px, "rotation_sigma_px", 0.0)
        check_real(self.heading_sigma, "heading_sigma", 0.0)
        rotation = as_float_array(self.rotation, "rotation")
        if rotation.shape != (3, 3) or not np.isfinite(rotation).all():
            raise ValueError(f"rotation must be a finite 3x3 rotation matrix, got {self.rotation!r}"[:200])
        object.__setattr__(self, "rotation", check_rotation(rotation, "rotation"))
        heading = as_float_array(self.heading, "heading")
        x, y, z = heading.tolist() if heading.shape == (3,) else (np.nan,) * 3
        if not abs(x * x + y * y + z * z - 1.0) < 2e-6:  # NaN too
            raise ValueError(f"heading must be a unit 3-vector, got {self.heading!r}")
        object.__setattr__(self, "heading", heading)
        if self.inliers is not None:
            inliers = np.asarray(self.inliers)
            if inliers.ndim != 1 or inliers.dtype != bool:
                raise TypeError(f"inliers must be a 1-D boolean array or None, got {self.inliers!r}"[:200])


@dataclass(frozen=True)
class StructureOptions:
    """The cell grid of :func:`pair_structure` and the parallax a sample needs to carry a depth.

    Attributes
    ----------
    cells : int
        The image is compared in about this many square cells.
    min_parallax_px : float
        Samples whose derotated rays differ by less (focal length x angle) carry no depth.
    """

    cells: int = CELLS_PER_IMAGE
    min_parallax_px: float = MIN_PARALLAX_PX

    def __post_init__(self):
        check_integer(self.cells, "cells", 1)
        check_real(self.min_parallax_px, "min_parallax_px", 0.0)


DEFAULT_STRUCTURE = StructureOptions()


@moved_keywords({**{k: f"solution=StructureSolution(rotation, heading, {k}=...)"
                    for k in ("usable", "rotation_sigma_px", "heading_sigma")},
                 "R": "solution=StructureSolution(rotation=R, heading=t)", "t": "solution=StructureSolution(rotation=R, heading=t)",
                 **into("StructureOptions", ("cells", "min_parallax_px"), "options")})
def pair_structure(points_px, displacement_px, x1, x2, solution: StructureSolution, focal_px: float,
                   image_size: tuple, options: StructureOptions = DEFAULT_STRUCTURE) -> PairStructure:
    """The :class:`PairStructure` of one solution of a pair's flow samples.

    Parameters
    ----------
    points_px, displacement_px : array_like (N, 2)
        Samples' pixel positions in the first frame and their displacements to the second.
    x1, x2 : array_like (N, 2)
        The same in undistorted normalized coordinates, both ends.
    solution : StructureSolution
        The solution's finite motion, inliers and uncertainty.
    focal_px : float
        Converts parallax angles to pixels.
    image_size : (width, height)
    options : StructureOptions
        The cell grid's size and the parallax a sample needs.
    """
    if not isinstance(solution, StructureSolution) or not isinstance(options, StructureOptions):
        raise TypeError(f"solution must be a StructureSolution and options a StructureOptions, got "
                        f"{type(solution).__name__} and {type(options).__name__}")
    points_px = check_last_dims(as_float_array(points_px, "points_px"), (2,), "points_px")
    displacement_px = check_last_dims(as_float_array(displacement_px, "displacement_px"), (2,), "displacement_px")
    n = len(points_px)
    for name, a in (("displacement_px", displacement_px), ("x1", np.asarray(x1)), ("x2", np.asarray(x2))):
        if a.shape != (n, 2):
            raise ValueError(f"{name} must have the shape of points_px {(n, 2)}, got {a.shape}")
    usable, R, t = solution.inliers, solution.rotation, solution.heading
    if usable is not None and np.shape(usable) != (n,):
        raise ValueError(f"solution.inliers must have shape {(n,)}, got {np.shape(usable)}")
    if not isinstance(image_size, (tuple, list)) or len(image_size) != 2:
        raise TypeError(f"image_size must be (width, height), got {image_size!r}")
    width, height = (check_integer(v, "image_size", 1) for v in image_size)
    check_real(focal_px, "focal_px", 0.0, lower_open=True)
    cells, min_parallax_px = options.cells, options.min_parallax_px
    rotation_sigma_px, heading_sigma = solution.rotation_sigma_px, solution.heading_sigma
    ends_px = points_px + displacement_px
    depth1, depth2, parallax = triangulate_depths(x1, x2, R, t)

    cell_px, columns, _ = cell_grid(width, height, cells)
    usable = np.ones(n, bool) if usable is None else np.ascontiguousarray(usable, dtype=bool)
    (c1, l1, n1, p1), (c2, l2, n2, p2), keep, used, median_parallax, median_inverse = kernels.structure_cells(
        np.ascontiguousarray(points_px), np.ascontiguousarray(ends_px), depth1, depth2, parallax, float(focal_px),
        float(min_parallax_px), usable, width, height, cell_px, columns)
    if used:
        rays = np.column_stack([np.asarray(x1, dtype=float)[keep], np.ones(used)])
        cos = np.abs(rays @ np.asarray(t, dtype=float)) / np.linalg.norm(rays, axis=1)
        cot = float(np.median(cos / np.sqrt(np.clip(1.0 - cos * cos, 1e-12, None))))
        rotation = float(np.hypot(float(rotation_sigma_px) / median_parallax, float(heading_sigma) * cot))
    else:
        rotation = float("inf")
    return PairStructure(cell_px, columns, c1, l1, c2, l2, (n1 * p1 * p1).astype(np.float32),
                         (n2 * p2 * p2).astype(np.float32), used, median_parallax,
                         rotation if np.isfinite(rotation) else float("inf"), float(median_inverse))


@dataclass(frozen=True)
class RotationTransport:
    """Where a rotation ``R`` (second camera in the first's axes) takes each cell of the first
    frame, and how it changes the log inverse depth there.

    Attributes
    ----------
    destination : ndarray (n_cells,) int32
        The second frame's cell each first-frame cell's centre lands in (-1: out of the image
        or behind the camera).
    log_change : ndarray (n_cells,) float32
        ``-log((R^T x)_z)``: a point's depth in the second camera is ``Z (R^T x)_z`` for the
        ray ``x = (x, y, 1)`` of its cell's centre.
    """

    destination: np.ndarray
    log_change: np.ndarray


def cell_centres_px(width: int, height: int, cells: int = CELLS_PER_IMAGE) -> np.ndarray:
    """Pixel positions (n_cells, 2) of the centres of the cells of :func:`cell_size_px`, in
    cell-index order (row by row)."""
    cell_px, columns, rows = cell_grid(width, height, cells)
    gy, gx = np.mgrid[0:rows, 0:columns]
    return np.column_stack([gx.ravel(), gy.ravel()]).astype(float) * cell_px + (cell_px - 1) / 2


def rotation_transport(centres_normalized, R, to_pixels, image_size: tuple,
                       cells: int = CELLS_PER_IMAGE) -> RotationTransport:
    """The :class:`RotationTransport` of rotation ``R`` for cells whose centres have the
    normalized coordinates ``centres_normalized`` (n_cells, 2; NaN where none);
    ``to_pixels`` maps normalized coordinates (M, 2) to pixels (the camera's distortion)."""
    x = np.asarray(centres_normalized, dtype=float)
    R = check_last_dims(as_float_array(R, "R"), (3, 3), "R")
    rays = np.column_stack([x, np.ones(len(x))]) @ R  # R^T x, row-wise
    width, height = image_size
    cell_px, columns, _ = cell_grid(width, height, cells)
    destination = np.full(len(x), -1, np.int32)
    change = np.zeros(len(x), np.float32)
    ahead = np.isfinite(rays).all(axis=1) & (rays[:, 2] > 1e-6)
    if ahead.any():
        pixels = np.asarray(to_pixels(rays[ahead, :2] / rays[ahead, 2:]), dtype=float)
        inside = np.isfinite(pixels).all(axis=1) & (pixels >= 0).all(axis=1) & (pixels[:, 0] < width) \
            & (pixels[:, 1] < height)
        idx = np.flatnonzero(ahead)[inside]
        destination[idx] = ((pixels[inside, 1] // cell_px) * columns + pixels[inside, 0] // cell_px).astype(np.int32)
        change[idx] = -np.log(rays[idx, 2])
    return RotationTransport(destination, change)


def transported(structure: PairStructure, transport: RotationTransport) -> PairStructure:
    """``structure``'s second-frame cells carried into the next frame by a pair that only
    rotates (its translation negligible against the depths): each cell moved to its
    destination with its log inverse depth changed (a destination reached from several cells
    keeps the one with the largest weight); the first-frame cells are dropped."""
    dest = transport.destination[structure.second_cells]
    keep = dest >= 0
    cells = dest[keep]
    values = structure.second_log_inverse_depth[keep] + transport.log_change[structure.second_cells[keep]]
    weights = structure.second_weights[keep]
    order = np.lexsort((-weights, cells))  # by cell, the heaviest first
    cells, values, weights = cells[order], values[order], weights[order]
    first = np.r_[True, cells[1:] != cells[:-1]] if len(cells) else np.zeros(0, bool)
    empty = np.zeros(0, np.int32), np.zeros(0, np.float32)
    return replace(structure, first_cells=empty[0], first_log_inverse_depth=empty[1], first_weights=empty[1],
                   second_cells=cells[first].astype(np.int32), second_log_inverse_depth=values[first].astype(np.float32),
                   second_weights=weights[first].astype(np.float32), transport=None)


@dataclass(frozen=True)
class StepRatio:
    """``|t_next| / |t_previous|`` of two consecutive pairs and how well it is known.

    Attributes
    ----------
    ratio : float
        NaN when not observable (``message`` says why).
    log_sigma : float
        Standard deviation of ``log(ratio)`` (about its relative error).
    n_cells : int
        Cells of the shared frame both pairs gave a depth in.
    message : str
    sampling_log_sigma : float
        The part of ``log_sigma`` that the cells' scatter gives (the rest: the two pairs'
        :attr:`PairStructure.rotation_log_sigma`).
    """

    ratio: float
    log_sigma: float
    n_cells: int
    message: str = ""
    sampling_log_sigma: float = float("nan")


def step_ratio(previous: PairStructure, following: PairStructure, min_cells: int = MIN_SHARED_CELLS) -> StepRatio:
    """The ratio of the step lengths of two consecutive pairs from their shared frame.

    ``previous`` ends at the frame ``following`` starts at. In each cell of that frame seen by
    both, the difference of the median log inverse depths is ``log(|t_following| / |t_previous|)``;
    the ratio is the exponential of their weighted median (each cell weighted by the inverse
    variance of its difference, :attr:`PairStructure.first_weights`). ``log_sigma`` adds the
    median's standard error (``1.2533 * 1.4826 * MAD / sqrt(n_effective)``) and both pairs'
    :attr:`PairStructure.rotation_log_sigma` times :data:`MOTION_SIGMA_FACTOR`, in quadrature.
    """
    if not isinstance(previous, PairStructure) or not isinstance(following, PairStructure):
        raise TypeError(f"step_ratio compares two PairStructure, got {type(previous).__name__} and "
                        f"{type(following).__name__}")
    if int(min_cells) < 1:
        raise ValueError(f"min_cells must be at least 1, got {min_cells}")
    if (previous.cell_px, previous.columns) != (following.cell_px, following.columns):
        raise ValueError("the two pairs' structures are on different cell grids (different image sizes?)")
    shared, i_prev, i_next = np.intersect1d(previous.second_cells, following.first_cells, assume_unique=True,
                                            return_indices=True)
    n = len(shared)
    if n < min_cells:
        return StepRatio(float("nan"), float("nan"), n, f"{n} cells of the shared frame with depth in both pairs "
                                                         f"(fewer than {min_cells})")
    d = following.first_log_inverse_depth[i_next].astype(float) - previous.second_log_inverse_depth[i_prev]
    # Each cell weighted by the inverse of its difference's variance (up to the flow's noise).
    with np.errstate(divide="ignore"):
        w = 1.0 / (1.0 / previous.second_weights[i_prev].astype(float) + 1.0 / following.first_weights[i_next])
    good = np.isfinite(d) & np.isfinite(w) & (w > 0)
    if np.count_nonzero(good) < min_cells:
        return StepRatio(float("nan"), float("nan"), n, f"{int(np.count_nonzero(good))} of the {n} shared cells "
                                                        f"have a finite depth and weight (fewer than {min_cells})")
    d, w = d[good], w[good]
    centre = weighted_median(d, w)
    spread = weighted_median(np.abs(d - centre), w)
    n_effective = float(w.sum() ** 2 / np.sum(w * w))
    sampling = 1.2533 * 1.4826 * spread / np.sqrt(n_effective)
    coherent = MOTION_SIGMA_FACTOR * np.hypot(previous.rotation_log_sigma, following.rotation_log_sigma)
    log_sigma = float(np.hypot(sampling, coherent))
    return StepRatio(float(np.exp(centre)), log_sigma, n, sampling_log_sigma=float(sampling))


def weighted_median(values, weights) -> float:
    """The value where the cumulative weight of the sorted ``values`` reaches half (the mean
    of the two middle ones on an exact tie)."""
    values = np.asarray(values, dtype=float)
    weights = np.asarray(weights, dtype=float)
    if values.ndim != 1 or values.shape != weights.shape or not len(values):
        raise ValueError(f"weighted_median needs 1-D values and weights of one non-zero length, got "
                         f"{values.shape} and {weights.shape}")
    if not (np.all(np.isfinite(weights)) and np.all(weights >= 0) and weights.sum() > 0):
        raise ValueError("weighted_median needs finite, non-negative weights with a positive sum")
    order = np.argsort(values)
    v, c = values[order], np.cumsum(weights[order])
    half = c[-1] / 2
    k = int(np.searchsorted(c, half))
    if k + 1 < len(v) and np.isclose(c[k], half, rtol=1e-12, atol=0.0):
        return float((v[k] + v[k + 1]) / 2)
    return float(v[k])
