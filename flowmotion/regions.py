"""Image regions and the per-region Kanatani analysis of one frame pair."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from .core.planar_fit import fit_planar_flow
from .core.planar_flow import flow_invariants, tensor_part, vector_part

__all__ = ["Region", "RegionResult", "grid_regions", "regions_from_masks", "analyse_regions", "REGION_COLUMNS"]


@dataclass(frozen=True)
class Region:
    """A region of the image: pixel bounds ``[x0, x1) x [y0, y1)`` and optionally a mask."""

    id: int
    x0: int
    y0: int
    x1: int
    y1: int
    mask: Optional[np.ndarray] = None  # (H, W) bool, for user masks

    def contains(self, points: np.ndarray) -> np.ndarray:
        x, y = points[:, 0], points[:, 1]
        inside = (x >= self.x0) & (x < self.x1) & (y >= self.y0) & (y < self.y1)
        if self.mask is not None:
            xi = np.clip(x.astype(int), 0, self.mask.shape[1] - 1)
            yi = np.clip(y.astype(int), 0, self.mask.shape[0] - 1)
            inside &= self.mask[yi, xi]
        return inside


def grid_regions(spec: str, width: int, height: int) -> list[Region]:
    """Regions of a ``"COLSxROWS"`` grid (e.g. ``"4x4"``), ids row by row from the top left."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", spec or "")
    if not m:
        raise ValueError(f"regions must look like '4x4' (columns x rows), got {spec!r}")
    cols, rows = int(m.group(1)), int(m.group(2))
    if not (1 <= cols <= 32 and 1 <= rows <= 32):
        raise ValueError("regions: 1 to 32 columns and rows")
    xs = np.linspace(0, width, cols + 1).round().astype(int)
    ys = np.linspace(0, height, rows + 1).round().astype(int)
    return [Region(r * cols + c, int(xs[c]), int(ys[r]), int(xs[c + 1]), int(ys[r + 1]))
            for r in range(rows) for c in range(cols)]


def regions_from_masks(masks: Sequence[np.ndarray]) -> list[Region]:
    """One region per boolean mask (H, W); bounds are the mask's bounding box."""
    out = []
    for i, m in enumerate(masks):
        m = np.asarray(m).astype(bool)
        ys, xs = np.nonzero(m)
        if not len(xs):
            raise ValueError(f"mask {i} is empty")
        out.append(Region(i, int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1, m))
    return out


REGION_COLUMNS = (
    ["frame", "t", "region", "x0", "y0", "x1", "y1", "status", "n_samples", "n_inliers",
     "u0", "v0", "A", "B", "C", "D", "E", "F",
     "a1", "a2", "a3", "b11", "b22", "b33", "b12", "b13", "b23",
     "inv_aa", "inv_trB2", "inv_trB3", "inv_aBa", "inv_aB2a", "residual", "residual_px"]
)


@dataclass(frozen=True)
class RegionResult:
    region: Region
    status: str
    n_samples: int
    n_inliers: int
    params: np.ndarray  # (8,) normalized coordinates, per second
    vector: np.ndarray  # (3,) rad/s
    tensor: np.ndarray  # (3, 3) 1/s
    invariants: np.ndarray  # (5,)
    residual: float  # RMS flow residual, normalized units per second
    residual_px: float  # RMS flow residual, pixels per frame

    def row(self, frame: int, t: float) -> dict:
        B = self.tensor
        r = self.region
        values = [frame, t, r.id, r.x0, r.y0, r.x1, r.y1, self.status, self.n_samples, self.n_inliers,
                  *self.params.tolist(), *self.vector.tolist(),
                  B[0, 0], B[1, 1], B[2, 2], B[0, 1], B[0, 2], B[1, 2], *self.invariants.tolist(),
                  self.residual, self.residual_px]
        return dict(zip(REGION_COLUMNS, values))


def analyse_regions(regions: Sequence[Region], pixels: np.ndarray, x: np.ndarray, flow: np.ndarray,
                    weights: np.ndarray, dt: float, focal_px: float, min_samples: int = 12) -> list[RegionResult]:
    """Robust (Tukey) eight-parameter fit per region, in normalized coordinates, per second.

    ``pixels`` (N, 2) locate the samples; ``x`` (N, 2) are their normalized coordinates and
    ``flow`` (N, 2) the normalized flow per second.
    """
    out = []
    nan3 = np.full(3, np.nan)
    for region in regions:
        sel = region.contains(pixels)
        n = int(sel.sum())
        if n < min_samples:
            out.append(RegionResult(region, "too_few", n, 0, np.full(8, np.nan), nan3, np.full((3, 3), np.nan),
                                    np.full(5, np.nan), np.nan, np.nan))
            continue
        fit = fit_planar_flow(x[sel, 0], x[sel, 1], flow[sel, 0], flow[sel, 1], weights=weights[sel], robust="tukey",
                              max_iter=8, tol=1e-6)
        p = fit.params.as_array()
        if fit.ok:
            vec, ten, inv = vector_part(p), tensor_part(p), flow_invariants(p)
        else:
            vec, ten, inv = nan3, np.full((3, 3), np.nan), np.full(5, np.nan)
        out.append(RegionResult(region, fit.status, n, fit.n_inliers, p, vec, ten, inv, fit.residual_rms,
                                fit.residual_rms * focal_px * dt))
    return out
