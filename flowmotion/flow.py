"""Optical flow between two gray frames (OpenCV) and the samples drawn from it.

Dense methods return a flow field; sparse ones tracked corners. Either way the stage
ends in :class:`FlowSamples`: pixel positions in the first frame, their displacement to
the second frame (pixels per frame), a confidence weight from forward-backward
consistency, and (dense only) the field itself for display.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

__all__ = ["FLOW_METHODS", "DEFAULT_FLOW", "FlowSamples", "FlowEstimator", "stretch_contrast"]

DENSE_METHODS = ("dis-ultrafast", "dis-fast", "dis-medium", "dis-fine", "farneback", "tvl1", "deepflow", "pcaflow", "rlof")
SPARSE_METHODS = ("lk", "lk-fast")
FLOW_METHODS = DENSE_METHODS + SPARSE_METHODS
DEFAULT_FLOW = "dis-medium"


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
        Confidence: ``exp(-(e / s)^2)`` of the forward-backward error ``e`` (pixels),
        ``s`` = ``fb_scale``.
    fb_error : ndarray (N,)
    field : ndarray (H, W, 2) float32 or None
        The dense forward flow, when the method is dense.
    """

    points: np.ndarray
    displacement: np.ndarray
    weights: np.ndarray
    fb_error: np.ndarray
    field: Optional[np.ndarray] = None

    def __len__(self) -> int:
        return len(self.points)


def stretch_contrast(prev: np.ndarray, curr: np.ndarray, min_range: float = 96.0):
    """Stretch the gray levels of a frame pair whose range is small (dark or flat footage).

    One gain and offset for both frames, from the 0.5 and 99.5 percentiles of ``prev``, so
    brightness constancy between them is kept; frames already using ``min_range`` gray
    levels are returned unchanged. With a large gain the amplified sensor noise is
    smoothed (Gaussian, sigma 1 px).
    """
    import cv2

    lo, hi = np.percentile(prev, [0.5, 99.5])
    if hi - lo >= min_range:
        return prev, curr
    gain = 255.0 / max(hi - lo, 1.0)

    def apply(img):
        out = cv2.convertScaleAbs(img, alpha=gain, beta=-lo * gain)
        return cv2.GaussianBlur(out, (0, 0), 1.0) if gain > 4 else out

    return apply(prev), apply(curr)


class FlowEstimator:
    """Computes flow between consecutive frames and draws samples with confidence weights.

    Parameters
    ----------
    method : str
        One of :data:`FLOW_METHODS`. Dense: DIS presets (``dis-ultrafast``, ``dis-fast``,
        ``dis-medium``; ``dis-fine`` is the medium preset down to full resolution), ``farneback``, ``tvl1``, ``deepflow``, ``pcaflow``, ``rlof``
        (dense RLOF). Sparse: ``lk`` (Shi-Tomasi corners + pyramidal Lucas-Kanade),
        ``lk-fast`` (FAST corners + LK).
    max_samples : int
        Samples drawn per frame pair.
    fb_threshold : float
        Forward-backward error (pixels) beyond which a sample is dropped.
    fb_scale : float
        Scale of the confidence weight (pixels).
    normalize : bool
        Stretch the contrast of dark or flat frames before the flow (:func:`stretch_contrast`).
    """

    def __init__(self, method: str = DEFAULT_FLOW, max_samples: int = 2000, fb_threshold: float = 1.0,
                 fb_scale: float = 0.5, seed: int = 0, normalize: bool = True):
        if method not in FLOW_METHODS:
            raise ValueError(f"unknown flow method {method!r}; choose from {', '.join(FLOW_METHODS)}")
        self.method = method
        self.max_samples = int(max_samples)
        self.fb_threshold = float(fb_threshold)
        self.fb_scale = float(fb_scale)
        self.rng = np.random.default_rng(seed)
        self.normalize = bool(normalize)
        self._dense = None
        self._create()

    @property
    def dense(self) -> bool:
        return self.method in DENSE_METHODS

    def _create(self):
        import cv2

        m = self.method
        if m.startswith("dis-"):
            preset = {"dis-ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "dis-fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
                      "dis-medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM, "dis-fine": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}[m]
            dis = cv2.DISOpticalFlow_create(preset)
            if m == "dis-fine":
                # The medium preset stops at half resolution (finest scale 1) and upsamples;
                # patch search and refinement at full resolution halve the omega error on
                # textured scenes at about 4x the time (docs/flow_methods.md).
                dis.setFinestScale(0)
            self._dense = lambda a, b: dis.calc(a, b, None)
        elif m == "farneback":
            self._dense = lambda a, b: cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 5, 21, 5, 7, 1.5, 0)
        elif m == "tvl1":
            tv = cv2.optflow.DualTVL1OpticalFlow_create()
            self._dense = lambda a, b: tv.calc(a, b, None)
        elif m == "deepflow":
            df = cv2.optflow.createOptFlow_DeepFlow()
            self._dense = lambda a, b: df.calc(a, b, None)
        elif m == "pcaflow":
            pf = cv2.optflow.createOptFlow_PCAFlow()
            self._dense = lambda a, b: pf.calc(a, b, None)
        elif m == "rlof":
            def rlof(a, b):
                ca = cv2.cvtColor(a, cv2.COLOR_GRAY2BGR)
                cb = cv2.cvtColor(b, cv2.COLOR_GRAY2BGR)
                return cv2.optflow.calcOpticalFlowDenseRLOF(ca, cb, None)
            self._dense = rlof

    def __call__(self, prev: np.ndarray, curr: np.ndarray, prewarp: Optional[np.ndarray] = None) -> FlowSamples:
        """Flow samples from gray frame ``prev`` to gray frame ``curr`` (uint8, same size).

        ``prewarp``, a 3x3 homography ``H`` (pixels of ``prev`` to predicted pixels of
        ``curr``, e.g. ``K R^T K^-1`` for a predicted camera rotation ``R``), makes the flow
        method measure only what the prediction misses: ``curr`` is resampled at ``H x``,
        the residual flow ``r`` is computed on that pair, and each sample's displacement is
        returned in ``curr``'s pixels, ``H(x + r) - x``. Any invertible ``H`` gives the same
        correspondences up to the flow method's error, which is smaller for small, undistorted
        residual motion (fast turns: the rotation's tens of pixels no longer have to be found).
        Samples whose residual flow lands where ``curr`` has no pixels are dropped.
        """
        if prev.shape != curr.shape:
            raise ValueError("frames must have the same size")
        if self.normalize:
            prev, curr = stretch_contrast(prev, curr)
        if prewarp is None:
            return self._dense_samples(prev, curr) if self.dense else self._sparse_samples(prev, curr)
        return self._prewarped_samples(prev, curr, np.asarray(prewarp, dtype=np.float64))

    def _prewarped_samples(self, prev, curr, H) -> FlowSamples:
        import cv2

        if H.shape != (3, 3) or not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-12:
            raise ValueError("prewarp must be a finite, invertible 3x3 homography")
        h, w = prev.shape
        flags = cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP  # dst(x) = curr(H x)
        warped = cv2.warpPerspective(curr, H, (w, h), flags=flags, borderMode=cv2.BORDER_REPLICATE)
        valid = cv2.warpPerspective(np.full((h, w), 255, np.uint8), H, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        # Keep a margin from the edge of curr's footprint: the flow there sees replicated border.
        valid = cv2.erode(valid, np.ones((9, 9), np.uint8))
        s = self._dense_samples(prev, warped) if self.dense else self._sparse_samples(prev, warped)
        if len(s) == 0:
            return s
        end = s.points + s.displacement
        xi = np.clip(np.rint(end[:, 0]).astype(int), 0, w - 1)
        yi = np.clip(np.rint(end[:, 1]).astype(int), 0, h - 1)
        keep = valid[yi, xi] > 0
        end_h = np.column_stack([end[keep], np.ones(int(keep.sum()))]) @ H.T
        end_curr = end_h[:, :2] / end_h[:, 2:3]
        return FlowSamples(s.points[keep], end_curr - s.points[keep], s.weights[keep], s.fb_error[keep], None)

    # ------------------------------------------------------------------ dense
    def _dense_samples(self, prev, curr) -> FlowSamples:
        import cv2

        fwd = self._dense(prev, curr).astype(np.float32)
        bwd = self._dense(curr, prev).astype(np.float32)
        h, w = prev.shape
        # Candidate pixels: a jittered grid with about 4x the samples wanted.
        step = max(int(np.sqrt(h * w / (4.0 * self.max_samples))), 1)
        gy, gx = np.mgrid[step // 2:h:step, step // 2:w:step]
        gx = gx.ravel().astype(np.float32)
        gy = gy.ravel().astype(np.float32)
        f = fwd[gy.astype(int), gx.astype(int)]
        x2 = gx + f[:, 0]
        y2 = gy + f[:, 1]
        inside = (x2 >= 0) & (x2 <= w - 1) & (y2 >= 0) & (y2 <= h - 1)
        b = cv2.remap(bwd, x2.reshape(1, -1), y2.reshape(1, -1), cv2.INTER_LINEAR)[0]
        fb = np.hypot(f[:, 0] + b[:, 0], f[:, 1] + b[:, 1])
        # Texture: flow in flat regions is interpolated, not measured.
        gxx = cv2.Sobel(prev, cv2.CV_32F, 1, 0, ksize=3)
        gyy = cv2.Sobel(prev, cv2.CV_32F, 0, 1, ksize=3)
        grad = np.hypot(gxx, gyy)[gy.astype(int), gx.astype(int)]
        textured = grad > max(4.0, 0.1 * float(np.median(grad)))
        good = inside & (fb <= self.fb_threshold) & textured & np.all(np.isfinite(f), axis=1)
        idx = np.flatnonzero(good)
        weights = np.exp(-(fb[idx] / self.fb_scale) ** 2)
        if len(idx) > self.max_samples:
            pick = self.rng.choice(len(idx), self.max_samples, replace=False, p=weights / weights.sum())
            idx, weights = idx[pick], weights[pick]
        pts = np.column_stack([gx[idx], gy[idx]]).astype(np.float64)
        return FlowSamples(pts, f[idx].astype(np.float64), weights, fb[idx], fwd)

    # ------------------------------------------------------------------ sparse
    def _sparse_samples(self, prev, curr) -> FlowSamples:
        import cv2

        if self.method == "lk-fast":
            fast = cv2.FastFeatureDetector_create(threshold=12, nonmaxSuppression=True)
            kps = fast.detect(prev, None)
            kps = sorted(kps, key=lambda k: -k.response)[: self.max_samples]
            p0 = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 1, 2)
        else:
            p0 = cv2.goodFeaturesToTrack(prev, maxCorners=self.max_samples, qualityLevel=0.005, minDistance=5,
                                         blockSize=7)
        if p0 is None or len(p0) == 0:
            empty = np.zeros((0, 2))
            return FlowSamples(empty, empty, np.zeros(0), np.zeros(0), None)
        p0 = p0.astype(np.float32)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, curr, p0, None, winSize=(21, 21), maxLevel=4, criteria=crit)
        pb, st2, _ = cv2.calcOpticalFlowPyrLK(curr, prev, p1, None, winSize=(21, 21), maxLevel=4, criteria=crit)
        fb = np.linalg.norm((pb - p0).reshape(-1, 2), axis=1)
        good = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb <= self.fb_threshold)
        pts = p0.reshape(-1, 2)[good].astype(np.float64)
        disp = (p1 - p0).reshape(-1, 2)[good].astype(np.float64)
        fbg = fb[good]
        return FlowSamples(pts, disp, np.exp(-(fbg / self.fb_scale) ** 2), fbg, None)
