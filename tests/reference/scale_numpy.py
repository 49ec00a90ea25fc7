"""flowmotion.core.scale's numpy code before its compiled kernels (commit 3c158f6), kept
verbatim but for the argument checks as the reference of kernels.cell_log_medians and
kernels.structure_cells (cell_log_medians and pair_structure)."""

import numpy as np

from flowmotion.core.scale import PairStructure, cell_grid, triangulate_depths


def cell_log_medians(points_px, values, cell_px: int, columns: int, parallax_px=None):
    points_px = np.asarray(points_px, dtype=float)
    values = np.asarray(values, dtype=float)
    keep = np.isfinite(values) & (values > 0) & np.isfinite(points_px).all(axis=1) & (points_px >= 0).all(axis=1)
    col = (points_px[keep, 0] // cell_px).astype(np.int64)
    keep_idx = np.flatnonzero(keep)
    inside = col < columns
    col, keep_idx = col[inside], keep_idx[inside]
    cell = (points_px[keep_idx, 1] // cell_px).astype(np.int64) * columns + col
    logs = np.log(values[keep_idx])
    if not len(cell):
        return np.zeros(0, np.int32), np.zeros(0, np.float32), np.zeros(0, np.int32), np.zeros(0, np.float32)
    order = np.lexsort((logs, cell))
    cell, logs = cell[order], logs[order]
    starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]])
    counts = np.diff(np.r_[starts, len(cell)])
    lower = logs[starts + (counts - 1) // 2]
    upper = logs[starts + counts // 2]
    if parallax_px is None:
        parallax = np.full(len(starts), np.nan)
    else:
        parallax = np.add.reduceat(np.asarray(parallax_px, dtype=float)[keep_idx][order], starts) / counts
    return (cell[starts].astype(np.int32), ((lower + upper) / 2).astype(np.float32), counts.astype(np.int32),
            parallax.astype(np.float32))


def pair_structure(points_px, displacement_px, x1, x2, R, t, usable, rotation_sigma_px, heading_sigma, focal_px,
                   width, height, cells, min_parallax_px):
    ends_px = points_px + displacement_px
    depth1, depth2, parallax = triangulate_depths(x1, x2, R, t)

    def inside(p):
        return np.isfinite(p).all(axis=1) & (p >= 0).all(axis=1) & (p[:, 0] < width) & (p[:, 1] < height)

    keep = np.isfinite(depth1) & (parallax * focal_px >= min_parallax_px) & inside(points_px) & inside(ends_px)
    if usable is not None:
        keep &= np.asarray(usable, dtype=bool)
    cell_px, columns, _ = cell_grid(width, height, cells)
    with np.errstate(divide="ignore"):
        inverse1 = np.where(keep, 1.0 / depth1, np.nan)
        inverse2 = np.where(keep, 1.0 / depth2, np.nan)
    parallax_px = parallax * focal_px
    c1, l1, n1, p1 = cell_log_medians(points_px, inverse1, cell_px, columns, parallax_px)
    c2, l2, n2, p2 = cell_log_medians(ends_px, inverse2, cell_px, columns, parallax_px)
    used = int(np.count_nonzero(keep))
    median_parallax = float(np.median(parallax_px[keep])) if used else float("nan")
    if used:
        rays = np.column_stack([np.asarray(x1, dtype=float)[keep], np.ones(used)])
        cos = np.abs(rays @ np.asarray(t, dtype=float)) / np.linalg.norm(rays, axis=1)
        cot = float(np.median(cos / np.sqrt(np.clip(1.0 - cos * cos, 1e-12, None))))
        rotation = float(np.hypot(float(rotation_sigma_px) / median_parallax, float(heading_sigma) * cot))
    else:
        rotation = float("inf")
    return PairStructure(cell_px, columns, c1, l1, c2, l2, (n1 * p1 * p1).astype(np.float32),
                         (n2 * p2 * p2).astype(np.float32), used, median_parallax,
                         rotation if np.isfinite(rotation) else float("inf"),
                         float(np.median(1.0 / depth1[keep])) if used else float("nan"))
