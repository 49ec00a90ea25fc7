"""Image regions and the per-region Kanatani analysis of one frame pair, all regions at once."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from .core.kernels import kanatani_parts
from .core.planar_fit import PlanarFitOptions, fit_planar_flows
from .core.status_policy import DEFAULT_POLICY
from .errors import OptionsError, SourceError

__all__ = ["Region", "RegionAnalysis", "grid_regions", "regions_from_masks", "analyse_regions", "REGION_COLUMNS"]

# IRLS stops after 8 iterations or when the parameters change by less than 1e-4 (relative): far below the flow noise
REGION_FIT = PlanarFitOptions(max_iter=8, tol=1e-4)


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
        raise OptionsError(f"regions must look like '4x4' (columns x rows), got {spec!r}")
    cols, rows = int(m.group(1)), int(m.group(2))
    if not (1 <= cols <= 32 and 1 <= rows <= 32):
        raise OptionsError(f"--regions {spec.strip()}: 1 to 32 columns and rows (e.g. 4x4, or none)")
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
            raise SourceError(f"mask {i} is empty (no non-zero pixel)")
        out.append(Region(i, int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1, m))
    return out


REGION_COLUMNS = (
    ["frame", "t", "region", "x0", "y0", "x1", "y1", "status", "n_samples", "n_inliers",
     "u0", "v0", "A", "B", "C", "D", "E", "F",
     "a1", "a2", "a3", "b11", "b22", "b33", "b12", "b13", "b23",
     "inv_aa", "inv_trB2", "inv_trB3", "inv_aBa", "inv_aB2a", "residual", "residual_px"]
)


@dataclass(frozen=True)
class RegionAnalysis:
    """The planar-flow analysis of every region of one frame pair (R regions).

    Attributes
    ----------
    regions : tuple of Region
    status : ndarray (R,) of str
        ``ok``, ``ill_conditioned``, ``degenerate``, ``too_few`` (of the planar fit).
    n_samples, n_inliers : ndarray (R,) of int
    params : ndarray (R, 8)
        ``u0, v0, A, B, C, D, E, F``: normalized coordinates, per second.
    vector : ndarray (R, 3)
        Kanatani's vector part (rad/s).
    tensor : ndarray (R, 3, 3)
        The tensor part (1/s).
    invariants : ndarray (R, 5)
    residual : ndarray (R,)
        RMS flow residual, normalized units per second.
    residual_px : ndarray (R,)
        RMS flow residual, pixels per frame.
    """

    regions: tuple
    status: np.ndarray
    n_samples: np.ndarray
    n_inliers: np.ndarray
    params: np.ndarray
    vector: np.ndarray
    tensor: np.ndarray
    invariants: np.ndarray
    residual: np.ndarray
    residual_px: np.ndarray

    def __len__(self) -> int:
        return len(self.regions)

    def retimed(self, scale: float) -> "RegionAnalysis":
        """The analysis with its time unit changed: rates times ``scale``, each invariant by
        its degree (``a.a, tr B^2``: 2; ``tr B^3, a.B.a``: 3; ``a.B^2.a``: 4)."""
        from dataclasses import replace

        return replace(self, params=self.params * scale, vector=self.vector * scale, tensor=self.tensor * scale,
                       invariants=self.invariants * scale ** np.array([2, 2, 3, 3, 4]),
                       residual=self.residual * scale)

    def rows(self, frame: int, t: float) -> list[dict]:
        """One ``regions.csv`` row (:data:`REGION_COLUMNS`) per region."""
        out = []
        for k, r in enumerate(self.regions):
            B = self.tensor[k]
            values = [frame, t, r.id, r.x0, r.y0, r.x1, r.y1, str(self.status[k]), int(self.n_samples[k]),
                      int(self.n_inliers[k]), *self.params[k].tolist(), *self.vector[k].tolist(),
                      B[0, 0], B[1, 1], B[2, 2], B[0, 1], B[0, 2], B[1, 2], *self.invariants[k].tolist(),
                      float(self.residual[k]), float(self.residual_px[k])]
            out.append(dict(zip(REGION_COLUMNS, values)))
        return out

    @classmethod
    def empty(cls) -> "RegionAnalysis":
        return cls((), np.zeros(0, str), np.zeros(0, int), np.zeros(0, int), np.zeros((0, 8)), np.zeros((0, 3)),
                   np.zeros((0, 3, 3)), np.zeros((0, 5)), np.zeros(0), np.zeros(0))


def region_membership(regions: Sequence[Region], pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sample index, region index) of every sample in every region that contains it."""
    if not regions or len(pixels) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    if all(r.mask is None for r in regions):  # bounds only: one compiled pass
        from .core.kernels import region_membership as compiled

        bounds = np.array([[r.x0, r.y0, r.x1, r.y1] for r in regions], np.float64)
        return compiled(np.ascontiguousarray(pixels[:, 0], dtype=np.float64),
                        np.ascontiguousarray(pixels[:, 1], dtype=np.float64), bounds)
    inside = np.stack([r.contains(pixels) for r in regions], axis=1)  # (N, R)
    samples, region = np.nonzero(inside)
    return samples, region


def analyse_regions(regions: Sequence[Region], pixels: np.ndarray, x: np.ndarray, flow: np.ndarray,
                    weights: np.ndarray, dt: float, focal_px: float,
                    min_samples: int = DEFAULT_POLICY.min_region_samples) -> RegionAnalysis:
    """Robust (Tukey) eight-parameter fit per region, in normalized coordinates, per second.

    Parameters
    ----------
    regions : sequence of Region
    pixels : ndarray (N, 2)
        Sample positions, pixels (locate the samples in the regions).
    x : ndarray (N, 2)
        Their normalized coordinates.
    flow : ndarray (N, 2)
        Normalized flow per second.
    weights : ndarray (N,)
    dt : float
        Frame interval, s (for ``residual_px``).
    focal_px : float

    Returns
    -------
    RegionAnalysis
        All regions fitted in one batched call of :func:`flowmotion.fit_planar_flows`
        (a sample in overlapping masks counts in each).
    """
    R = len(regions)
    if R == 0:
        return RegionAnalysis.empty()
    samples, region = region_membership(regions, pixels)
    counts = np.bincount(region, minlength=R)
    fitted = counts >= min_samples
    use = fitted[region]
    s_idx, r_idx = samples[use], region[use]
    # Fit the regions with enough samples, renumbered 0..G-1.
    fit_ids = np.flatnonzero(fitted)
    renumber = np.full(R, -1)
    renumber[fit_ids] = np.arange(len(fit_ids))
    params = np.full((R, 8), np.nan)
    status = np.array(["too_few"] * R, dtype=object)
    n_inliers = np.zeros(R, int)
    residual = np.full(R, np.nan)
    if len(fit_ids):
        fits = fit_planar_flows(x[s_idx], flow[s_idx], renumber[r_idx], len(fit_ids), weights=weights[s_idx],
                                robust="tukey", options=REGION_FIT)
        params[fit_ids] = fits.params
        status[fit_ids] = fits.status
        n_inliers[fit_ids] = fits.n_inliers
        residual[fit_ids] = fits.residual_rms
    ok = np.isin(status, ("ok", "ill_conditioned"))
    vector = np.full((R, 3), np.nan)
    tensor = np.full((R, 3, 3), np.nan)
    invariants = np.full((R, 5), np.nan)
    if ok.any():
        vector[ok], tensor[ok], invariants[ok] = kanatani_parts(np.ascontiguousarray(params[ok]), 1.0)
    residual = np.where(ok, residual, np.nan)
    return RegionAnalysis(tuple(regions), status.astype(str), counts.astype(int), n_inliers, params, vector, tensor,
                          invariants, residual, residual * focal_px * dt)
