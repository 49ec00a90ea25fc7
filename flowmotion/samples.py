"""Flow samples of one frame pair: drawn from a dense field or sparse tracks, each weighted
by a forward-backward check.

The stage between the flow (:mod:`flowmotion.flow`) and the estimators: pixel positions in
the first frame, their displacement to the second frame (pixels per frame) and a
confidence weight ``exp(-(e / s)^2)`` of the forward-backward error ``e``.

The forward-backward check is measured against a *backward field* (second frame to first).
The default, ``dis-ultrafast``, computes it with DIS's ultrafast preset: about a tenth of
the time of a second DIS-medium pass, and on the benchmark sequences as good a filter
(docs/performance.md). The same backward field also gives the pair's *pilot* estimate,
from which the derotation pre-warp is decided (:mod:`flowmotion.measure`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from .config import DEFAULTS
from .errors import OptionsError

__all__ = ["FlowSamples", "Sampler", "FBCheck", "FB_CHECKS", "DEFAULT_FB_CHECK", "register_fb_check",
           "photometric_agreement",
           "backward_field_method",
           "warp_second_frame", "TEXTURE_MIN_GRADIENT"]

TEXTURE_MIN_GRADIENT = 4.0  # Sobel magnitude (gray levels/px) below which a pixel's flow is interpolated, not measured
CANDIDATES_PER_SAMPLE = 4.0  # the candidate grid holds about this many pixels per sample wanted
WARP_MARGIN_PX = 9  # samples whose end point lies this close to the warped frame's border are dropped
AGREEMENT_PATCH = 5  # px, the side of the patches that photometric_agreement compares
AGREEMENT_SAMPLES = 500  # at most this many samples' patches are compared


@dataclass(frozen=True)
class FlowSamples:
    """Flow samples of one frame pair, in pixels of the (resized) input.

    Attributes
    ----------
    points : ndarray (N, 2) float
        Pixel positions (column, row) in the first frame.
    displacement : ndarray (N, 2) float
        Displacement to the second frame, pixels per frame.
    weights : ndarray (N,) float in (0, 1]
        Confidence: ``exp(-(e / s)^2)`` of the forward-backward error ``e`` (pixels).
    fb_error : ndarray (N,)
        Forward-backward error, pixels (0 when the check is off).
    grid_index : ndarray (N,) of int or None
        Node of the sampler's fixed grid each sample sits on (dense methods).
    """

    points: np.ndarray
    displacement: np.ndarray
    weights: np.ndarray
    fb_error: np.ndarray
    grid_index: Optional[np.ndarray] = None

    def __len__(self) -> int:
        return len(self.points)

    @classmethod
    def empty(cls) -> "FlowSamples":
        z = np.zeros((0, 2))
        return cls(z, z.copy(), np.zeros(0), np.zeros(0))


@dataclass(frozen=True)
class FBCheck:
    """A forward-backward check: the backward field's flow method (``"same"``: the pair's own
    method; None: no check) and the error scale of the weights and the rejection threshold
    that suit its precision (pixels). ``escalate``: another check's name, by which a pair is
    measured again when this one leaves its estimate in doubt (:mod:`flowmotion.measure`)."""

    backward_method: Optional[str]
    scale_px: float = 0.5
    threshold_px: float = 1.0
    escalate: Optional[str] = None


FB_CHECKS: dict[str, FBCheck] = {}
DEFAULT_FB_CHECK = DEFAULTS["fb_check"]


def register_fb_check(name: str, backward_method: Optional[str], scale_px: float = 0.5,
                      threshold_px: float = 1.0, escalate: Optional[str] = None) -> None:
    """A forward-backward check measured against ``backward_method``'s backward field (a dense
    flow method's name; ``"same"``: the pair's own method; None: no check), with samples
    weighted ``exp(-(e / scale_px)^2)`` and dropped beyond ``threshold_px``; with ``escalate``
    (a registered check's name) a pair whose estimate is in doubt is measured again with that
    check (the forward flows reused)."""
    if escalate is not None and (escalate not in FB_CHECKS or FB_CHECKS[escalate].escalate is not None):
        raise OptionsError(f"escalate must name a registered check that does not escalate itself, got {escalate!r}")
    FB_CHECKS[name] = FBCheck(backward_method, float(scale_px), float(threshold_px), escalate)


# DIS ultrafast works at a quarter of the resolution: its own error widens the forward-backward
# error, so its weights are twice as wide (scale 1.0 px). Measured (3 seeds, rendered scenes;
# TartanAir factory, 99 pairs): with scale 0.5 px the drone's omega error was 7 % and
# TartanAir's mean 18 % larger; a 1.5 px threshold helped the corridor but kept TartanAir's
# occlusion edges (median over the first 24 pairs 0.14 -> 0.22 deg/frame), so it stays 1.0 px.
register_fb_check("dis-ultrafast", "dis-ultrafast", scale_px=1.0, threshold_px=1.0)
register_fb_check("same", "same", scale_px=0.5, threshold_px=1.0)
register_fb_check("none", None)
# DIS ultrafast's cheap check, and on the pairs it leaves in doubt - omega known to less than
# 0.5 px of image motion, or no motion found - the full one (a second pass of the pair's own
# method), its estimate kept where it leaves less doubt, with the larger covariance. Measured
# on every sequence over three seeds (docs/fb_checks.md): about as accurate as the cheap check
# alone, at a fifth more time on TartanAir; measuring ambiguous pairs again too was more
# accurate but relabelled pairs 'ok' whose truth lay outside their 95 % ellipsoid. Not the
# default: the measurements chose DIS ultrafast.
register_fb_check("escalate", "dis-ultrafast", scale_px=1.0, threshold_px=1.0, escalate="same")


def backward_field_method(fb_check: str, flow_method: str) -> Optional[str]:
    """The dense flow method that computes the backward field of ``fb_check``, or None."""
    if fb_check not in FB_CHECKS:
        raise OptionsError(f"unknown forward-backward check {fb_check!r}; choose from {', '.join(FB_CHECKS)}")
    method = FB_CHECKS[fb_check].backward_method
    return flow_method if method == "same" else method


def _bilinear(field: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``field`` (H, W, 2) sampled at pixel positions ``xy`` (N, 2), bilinear, clamped."""
    import cv2

    n = len(xy)
    if n == 0:
        return np.zeros((0, 2), np.float32)
    # cv2.remap's maps must be under 32767 a side: the points as rows of at most REMAP_ROW
    # (each point's value does not depend on the layout)
    width = min(n, REMAP_ROW)
    rows = -(-n // width)
    m = np.zeros((rows * width, 2), np.float32)
    m[:n] = xy
    m = m.reshape(rows, width, 2)
    out = cv2.remap(field, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 2)[:n]


REMAP_ROW = 4096  # points per row of _bilinear's maps (cv2.remap refuses maps of 32767 or more a side)


def _transform(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    p = xy @ H[:2, :2].T + H[:2, 2]
    w = xy @ H[2, :2] + H[2, 2]
    return p / w[:, None]


_NO_PIXELS = np.zeros((1, 1), bool)  # dense_candidates' ``valid`` when there is none


class Sampler:
    """Draws flow samples for frames of one size.

    Parameters
    ----------
    width, height : int
        Frame size, pixels.
    max_samples : int
        Samples drawn per frame pair.
    fb_threshold : float
        Forward-backward error (pixels) beyond which a sample is dropped.
    fb_scale : float
        Scale of the confidence weight (pixels).

    Notes
    -----
    Dense fields are sampled on a fixed grid with about ``4 * max_samples`` nodes (the
    same pixels every frame); untextured nodes (Sobel magnitude below
    ``max(4, 0.1 median)``) and nodes whose flow leaves the frame or fails the check are
    dropped, and ``max_samples`` are drawn from the rest with probability proportional to
    their weight.
    """

    def __init__(self, width: int, height: int, max_samples: int = DEFAULTS["max_samples"], fb_threshold: float = 1.0,
                 fb_scale: float = 0.5):
        self.width, self.height = int(width), int(height)
        self.max_samples = int(max_samples)
        self.fb_threshold = float(fb_threshold)
        self.fb_scale = float(fb_scale)
        step = max(int(np.sqrt(self.width * self.height / (CANDIDATES_PER_SAMPLE * self.max_samples))), 1)
        gy, gx = np.mgrid[step // 2:self.height:step, step // 2:self.width:step]
        self.grid_x = gx.ravel().astype(np.int32)
        self.grid_y = gy.ravel().astype(np.int32)
        self.grid = np.column_stack([self.grid_x, self.grid_y]).astype(np.float64)

    def textured(self, image: np.ndarray, xi: np.ndarray, yi: np.ndarray) -> np.ndarray:
        """Whether the image is textured at integer pixels ``(xi, yi)`` (3x3 Sobel magnitude)."""
        from .core import kernels

        # 3x3 Sobel at the nodes only (what cv2.Sobel with BORDER_REFLECT_101 gives inside).
        grad = kernels.node_gradients(np.ascontiguousarray(image), np.ascontiguousarray(xi),
                                      np.ascontiguousarray(yi))
        return grad > max(TEXTURE_MIN_GRADIENT, 0.1 * float(np.median(grad)))

    def _weights(self, fb: np.ndarray) -> np.ndarray:
        return np.exp(-(fb / self.fb_scale) ** 2)

    def _draw(self, rng, idx, weights):
        if len(idx) > self.max_samples:
            pick = rng.choice(len(idx), self.max_samples, replace=False, p=weights / weights.sum())
            pick.sort()
            idx, weights = idx[pick], weights[pick]
        return idx, weights

    def grid_texture(self, image: np.ndarray) -> np.ndarray:
        """Whether ``image`` is textured at each node of the sampling grid (:meth:`textured`)."""
        return self.textured(image, self.grid_x, self.grid_y)

    def dense(self, prev: np.ndarray, field: np.ndarray, backward: Optional[np.ndarray], rng,
              prewarp: Optional[np.ndarray] = None, valid: Optional[np.ndarray] = None,
              texture: Optional[np.ndarray] = None) -> FlowSamples:
        """Samples of a dense forward ``field`` (H, W, 2), checked against ``backward``.

        Parameters
        ----------
        prev : ndarray (H, W) uint8
            The first frame (for the texture test).
        field : ndarray (H, W, 2)
            Forward flow; with ``prewarp`` measured towards the second frame resampled at
            ``H x`` (:func:`flowmotion.measure.measure_pair`).
        backward : ndarray (H, W, 2) or None
            Backward flow, second frame to first: from the warped second frame when
            ``prewarp`` is given (the check then sees the same small residual motion as the
            forward flow), else from the second frame; None: no check (weights 1).
        rng : numpy Generator
        prewarp : ndarray (3, 3), optional
            The homography ``H``: end points are mapped back into the second frame.
        valid : ndarray (H, W) bool, optional
            Where the warped second frame has pixels (end points elsewhere are dropped).
        texture : ndarray (nodes,) bool, optional
            :meth:`grid_texture` of ``prev``, when already computed (a pair's passes share it).
        """
        from .core import kernels

        w, h = self.width, self.height
        use_valid = prewarp is not None and valid is not None
        # The textured nodes whose end point (in the warped second frame that the flow was
        # measured towards) is finite, inside it and, pre-warped, on its pixels.
        idx, end = kernels.dense_candidates(np.ascontiguousarray(field), self.grid_x, self.grid_y,
                                            self.grid_texture(prev) if texture is None else texture,
                                            valid if use_valid else _NO_PIXELS, use_valid)
        if backward is not None:
            back = _bilinear(backward, end).astype(np.float64)
            fb = np.hypot(end[:, 0] + back[:, 0] - self.grid[idx, 0], end[:, 1] + back[:, 1] - self.grid[idx, 1])
            keep = fb <= self.fb_threshold
            idx, end, fb = idx[keep], end[keep], fb[keep]
        else:
            fb = np.zeros(len(idx))
        if prewarp is not None:  # end points back into the second frame's own pixels
            end = _transform(prewarp, end)
            inside = (end[:, 0] >= 0) & (end[:, 0] <= w - 1) & (end[:, 1] >= 0) & (end[:, 1] <= h - 1)
            idx, end, fb = idx[inside], end[inside], fb[inside]
        weights = self._weights(fb)
        order = np.arange(len(idx))
        order, weights = self._draw(rng, order, weights)
        nodes = idx[order]
        pts = self.grid[nodes]
        return FlowSamples(pts, end[order] - pts, weights, fb[order], nodes)

    def sparse(self, curr: np.ndarray, prev: np.ndarray, p0: np.ndarray, p1: np.ndarray, ok: np.ndarray,
               prewarp: Optional[np.ndarray] = None, valid: Optional[np.ndarray] = None) -> FlowSamples:
        """Samples of sparse tracks ``p0 -> p1`` (pixels; ``p1`` in the warped second frame
        when ``prewarp``), checked by tracking ``p1`` back with pyramidal LK."""
        import cv2

        from .flow import LK_LEVELS, LK_WINDOW

        if len(p0) == 0:
            return FlowSamples.empty()
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
        pb, st, _ = cv2.calcOpticalFlowPyrLK(curr, prev, p1.reshape(-1, 1, 2).astype(np.float32), None,
                                             winSize=LK_WINDOW, maxLevel=LK_LEVELS, criteria=crit)
        fb = np.linalg.norm(pb.reshape(-1, 2) - p0, axis=1).astype(np.float64)
        good = ok & (st.ravel() == 1) & (fb <= self.fb_threshold)
        end = p1.astype(np.float64)
        w, h = self.width, self.height
        if prewarp is not None:
            if valid is not None:
                ei = np.clip(np.rint(end[:, 0]).astype(int), 0, w - 1)
                ej = np.clip(np.rint(end[:, 1]).astype(int), 0, h - 1)
                good &= valid[ej, ei]
            end = _transform(prewarp, end)
        good &= (end[:, 0] >= 0) & (end[:, 0] <= w - 1) & (end[:, 1] >= 0) & (end[:, 1] <= h - 1)
        pts = p0[good].astype(np.float64)
        return FlowSamples(pts, end[good] - pts, self._weights(fb[good]), fb[good])

    def pilot(self, curr: np.ndarray, backward: np.ndarray, rng, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Up to ``n`` correspondences from the backward field alone: ``(points in the first
        frame, points in the second)``, at textured nodes of a coarse grid of the second
        frame (for the pilot estimate that decides the pre-warp)."""
        stride = max(1, int(np.sqrt(len(self.grid) / max(4 * n, 1))))
        sel = np.arange(0, len(self.grid), stride)
        gx, gy = self.grid_x[sel], self.grid_y[sel]
        b = backward[gy, gx].astype(np.float64)
        start = self.grid[sel] + b
        w, h = self.width, self.height
        ok = np.all(np.isfinite(b), axis=1) & (start[:, 0] >= 0) & (start[:, 0] <= w - 1) \
            & (start[:, 1] >= 0) & (start[:, 1] <= h - 1) & self.textured(curr, gx, gy)
        idx = np.flatnonzero(ok)
        if len(idx) > n:
            idx = np.sort(rng.choice(idx, n, replace=False))
        return start[idx], self.grid[sel][idx]


def warp_second_frame(curr: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The second frame resampled at ``H x`` (bicubic) and where it has pixels (eroded by
    ``WARP_MARGIN_PX``: the flow near the footprint's edge sees the replicated border)."""
    import cv2

    h, w = curr.shape
    flags = cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP  # dst(x) = curr(H x)
    warped = cv2.warpPerspective(curr, H, (w, h), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    valid = cv2.warpPerspective(np.full((h, w), 255, np.uint8), H, (w, h),
                                flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=0)
    valid = cv2.erode(valid, np.ones((WARP_MARGIN_PX, WARP_MARGIN_PX), np.uint8)) > 0
    return warped, valid



def photometric_agreement(first: np.ndarray, second: np.ndarray, points: np.ndarray, displacement: np.ndarray) -> float:
    """Whether the flow explains the images: the median zero-mean normalized correlation of
    small patches of ``first`` at ``points`` with ``second`` at ``points + displacement``.

    Parameters
    ----------
    first, second : ndarray (H, W) uint8
        The pair's frames.
    points, displacement : ndarray (N, 2)
        Sample positions in ``first`` and their flow to ``second`` (pixels).

    Returns
    -------
    float
        In [-1, 1]; NaN without samples. Measured (docs/calibration.md): 0.88-1.0 on every
        real and rendered sequence, 0.1-0.35 for frames of independent noise, where the
        flow is an artefact of the solver's smoothness and agrees with itself forwards and
        backwards although it matches nothing.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> a = (rng.random((60, 80)) * 255).astype(np.uint8)
    >>> b = np.roll(a, 3, axis=1)  # moved 3 px to the right
    >>> p = np.array([[40.0, 30.0], [20.0, 20.0], [50.0, 40.0]])
    >>> round(photometric_agreement(a, b, p, np.tile([3.0, 0.0], (3, 1))), 3)
    1.0
    """
    from .core.kernels import patch_ncc_median

    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    displacement = np.asarray(displacement, dtype=np.float64).reshape(-1, 2)
    if len(points) == 0:
        return float("nan")
    if len(points) > AGREEMENT_SAMPLES:  # a median over evenly spaced samples: plenty, a quarter of the cost
        every = np.linspace(0, len(points) - 1, AGREEMENT_SAMPLES).astype(int)
        points, displacement = points[every], displacement[every]
    return float(patch_ncc_median(np.ascontiguousarray(first), np.ascontiguousarray(second),
                                  np.ascontiguousarray(points[:, 0]), np.ascontiguousarray(points[:, 1]),
                                  np.ascontiguousarray(displacement[:, 0]), np.ascontiguousarray(displacement[:, 1]),
                                  AGREEMENT_PATCH // 2))
