"""``--camera auto`` and ``flowmotion calibrate``: the focal length from the clip itself.

The clip's frames are tracked in windows (Lucas-Kanade point tracks, OpenCV, checked forward and
backward at every frame) until the points have moved far enough for the rotation's
focal-length-dependent image motion to stand out of the tracking noise; each window gives one
:class:`~flowmotion.core.self_calibration.CalibrationPair` (its fundamental matrix and
homography by RANSAC), and :func:`~flowmotion.core.self_calibration.estimate_focal` pools them
(docs/cameras.md, "--camera auto").

Why point tracks and not the run's dense flow: the focal length is seen through the rotation's
quadratic image motion, which grows with the angle between the frames while the flow's error
from frame to frame does not; tracks carried through many frames reach 5-15 degree windows at
a tracking error of a few tenths of a pixel, where the dense flow of neighbouring frames sees
0.3-3 degrees. The tracks are also cheap: about 2 ms a frame at 640 x 480.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Callable, Iterable, Iterator, Optional

import cv2
import numpy as np

from .core.self_calibration import CalibrationPair, FocalEstimate, estimate_focal
from .config import DEFAULTS
from .errors import NotObservableError, OptionsError, TruncatedInputError
from .interrupts import raise_if_stopped
from .io.camera import Camera

__all__ = ["NotObservableError", "AUTO_CAMERA", "CameraEstimate", "track_calibration_pairs", "calibration_pair",
           "estimate_camera", "auto_camera", "required_camera", "weak_notice", "fallback_camera", "FALLBACK_NOTE", "MAX_PAIRS", "WINDOW_MOTION", "MAX_WINDOW_FRAMES"]

WINDOW_MOTION = 0.08  # a window ends when its points' median motion reaches this share of the width
MAX_WINDOW_FRAMES = 30  # ... or after this many frames
MIN_WINDOW_MOTION = 0.01  # a window whose points moved less than this share of the width: no pair
MIN_POINTS = 40  # a pair needs this many tracked points (fundamental matrix inliers)
MAX_POINTS = 200  # points per pair used by the fit (the strongest corners, spread over the image)
MAX_PAIRS = 40  # windows spread over a long clip (about 40 x 10 frames tracked, the rest skipped)
_LK = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
_FORWARD_BACKWARD_PX = 0.5  # a track whose backward track misses its start by more is dropped
_RANSAC_PX = 1.0
_CORNERS = 300

AUTO_CAMERA = "auto"  # the camera argument (CLI, manifest, Python API) that asks for the estimate


@dataclass(frozen=True)
class CameraEstimate:
    """What ``--camera auto`` found.

    Attributes
    ----------
    camera : Camera or None
        The estimated camera (``source="auto"``), None when ``f`` is not observable.
    focal : FocalEstimate
        The estimate, its sigma, the pairs and the convergence.
    pairs : list of (int, int)
        The frame pairs (input numbering) in the order the estimate saw them.
    frames : int
        Frames read.
    seconds : float
        Wall time of the estimation (decode, tracking, fit).
    """

    camera: Optional[Camera]
    focal: FocalEstimate
    pairs: list
    frames: int
    seconds: float

    def to_dict(self) -> dict:
        """summary.json's ``camera.calibration`` (numbers in pixels of the frames estimated from,
        ``image_size``: before ``--resize``; NaN as null)."""
        f = self.focal

        def num(x):
            return None if x is None or not np.isfinite(x) else round(float(x), 6)

        return {"method": "ray-profile (point tracks, profile likelihood over f, jackknife sigma)",
                "focal_px": num(f.focal_px), "focal_sigma_px": num(f.sigma_px), "observable": f.observable,
                "weak": f.weak, "reason": f.reason or None, "pairs": f.n_pairs, "pairs_used": f.n_informative,
                "points_used": f.n_points, "frames_read": self.frames, "seconds": round(self.seconds, 3),
                "image_size": None if self.camera is None else [self.camera.width, self.camera.height],
                "frame_pairs": [list(p) for p in self.pairs]}


def calibration_pair(first_frame: int, second_frame: int, first_px: np.ndarray, second_px: np.ndarray,
                     principal_point) -> Optional[CalibrationPair]:
    """One window's tracks as a :class:`CalibrationPair`, or None when they do not fit two views.

    ``first_px``, ``second_px`` (N, 2) are pixels of the image; the pair keeps the fundamental
    matrix's RANSAC inliers (1 px), centred on ``principal_point`` (cx, cy).
    """
    if len(first_px) < MIN_POINTS:
        return None
    F, mask = cv2.findFundamentalMat(first_px, second_px, cv2.FM_RANSAC, _RANSAC_PX, 0.999)
    if F is None or F.shape != (3, 3) or mask is None:
        return None
    inliers = mask.ravel() > 0
    if inliers.sum() < MIN_POINTS:
        return None
    c = np.asarray(principal_point, dtype=float)
    T = np.array([[1.0, 0, c[0]], [0, 1.0, c[1]], [0, 0, 1.0]])
    F = T.T @ F @ T
    first = (first_px[inliers] - c).astype(float)
    second = (second_px[inliers] - c).astype(float)
    H, _ = cv2.findHomography(first, second, cv2.RANSAC, 2 * _RANSAC_PX)
    if H is not None and abs(np.linalg.det(H)) > 1e-12:
        H = H / np.cbrt(np.linalg.det(H))
    else:
        H = None
    h1 = np.c_[first, np.ones(len(first))]
    h2 = np.c_[second, np.ones(len(second))]
    Fx1, Ftx2 = h1 @ F.T, h2 @ F
    distance = np.abs(np.sum(h2 * Fx1, axis=1)) / np.sqrt(np.maximum(
        Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2, 1e-300))
    noise = max(0.05, 1.4826 * float(np.median(distance)))
    return CalibrationPair(int(first_frame), int(second_frame), first, second, F / np.linalg.norm(F), H, noise)


def track_calibration_pairs(frames: Iterable, width: int, height: int, total_frames: Optional[int] = None,
                            max_pairs: int = MAX_PAIRS,
                            progress: Optional[Callable[[int], None]] = None) -> tuple[list[CalibrationPair], int]:
    """Windows of point tracks over ``frames`` (an iterator of :class:`flowmotion.io.video.Frame`).

    A window starts with up to 300 corners (Shi-Tomasi) and tracks them frame by frame
    (pyramidal Lucas-Kanade, each step checked backward: 0.5 px) until their median motion
    reaches :data:`WINDOW_MOTION` of the width, :data:`MAX_WINDOW_FRAMES` frames have passed
    or fewer than :data:`MIN_POINTS` remain. On a clip longer than ``max_pairs`` windows the
    windows start evenly spread. Returns the pairs and the number of frames read.
    """
    spacing = 0 if not total_frames else max(0, total_frames // max(1, max_pairs))
    centre = ((width - 1) / 2.0, (height - 1) / 2.0)
    min_distance = max(4, width // 60)
    pairs: list[CalibrationPair] = []
    window = None  # the open window: _Window
    previous = None
    next_start = 0
    read = 0

    def opened(frame, position: int, image):
        corners = cv2.goodFeaturesToTrack(image, _CORNERS, 0.01, min_distance)
        if corners is None or len(corners) < MIN_POINTS:
            return None
        corners = corners.reshape(-1, 2).astype(np.float32)
        return _Window(frame.index, position, corners, corners.copy(), np.ones(len(corners), dtype=bool))

    def closed(w, last_index: int, motion: float) -> None:
        if motion >= MIN_WINDOW_MOTION * width and w.alive.sum() >= MIN_POINTS:
            keep = np.flatnonzero(w.alive)[:MAX_POINTS]  # corners come strongest first
            pair = calibration_pair(w.first_index, last_index, w.corners[keep], w.points[keep], centre)
            if pair is not None:
                pairs.append(pair)

    motion, last_index = 0.0, None
    for position, frame in enumerate(frames):
        raise_if_stopped()  # Ctrl-C and SIGTERM are taken between frames (flowmotion.interrupts)
        read += 1
        if progress is not None:
            progress(read)
        image = frame.gray
        if window is not None:
            moved, status, _ = cv2.calcOpticalFlowPyrLK(previous, image, window.points, None, **_LK)
            back, status_back, _ = cv2.calcOpticalFlowPyrLK(image, previous, moved, None, **_LK)
            window.alive &= ((status.ravel() == 1) & (status_back.ravel() == 1)
                             & (np.linalg.norm(back - window.points, axis=1) < _FORWARD_BACKWARD_PX))
            window.points = moved
            alive = window.alive
            motion = float(np.median(np.linalg.norm(moved[alive] - window.corners[alive], axis=1))) if alive.any() else 0.0
            last_index = frame.index
            if (motion >= WINDOW_MOTION * width or position - window.first_position >= MAX_WINDOW_FRAMES
                    or alive.sum() < MIN_POINTS):
                closed(window, frame.index, motion)
                next_start = max(position, window.first_position + spacing)
                window = None
                if len(pairs) >= max_pairs:
                    break
        if window is None and position >= next_start:  # a window starts at this frame
            window = opened(frame, position, image)
            motion = 0.0
        previous = image
    if window is not None and last_index is not None and last_index != window.first_index:
        closed(window, last_index, motion)  # the clip ended inside a window
    return pairs, read


@dataclass
class _Window:
    """A window of point tracks: where it began, its corners there, where they are now."""

    first_index: int
    first_position: int
    corners: np.ndarray
    points: np.ndarray
    alive: np.ndarray


def estimate_camera(frames: Iterable, width: int, height: int, total_frames: Optional[int] = None,
                    fps: Optional[float] = None, progress: Optional[Callable[[int], None]] = None) -> CameraEstimate:
    """The camera of a clip from its frames: ``f`` estimated (fx = fy), the principal point at
    the image centre, no distortion. :attr:`CameraEstimate.camera` is None when ``f`` is not
    observable (``focal.reason`` says why)."""
    began = time.perf_counter()
    pairs, read = track_calibration_pairs(frames, width, height, total_frames, progress=progress)
    focal = estimate_focal(pairs, width)
    if read < 2:
        focal = replace(focal, reason=f"the clip has {read} frame{'' if read == 1 else 's'}: two or more are needed")
    camera = None
    if focal.observable:
        K = np.array([[focal.focal_px, 0.0, (width - 1) / 2], [0.0, focal.focal_px, (height - 1) / 2], [0, 0, 1.0]])
        camera = Camera(K, np.zeros(5), int(width), int(height), fps, "auto", focal_sigma_px=float(focal.sigma_px))
    return CameraEstimate(camera, focal, [(p.first_frame, p.second_frame) for p in pairs], read,
                          time.perf_counter() - began)


def auto_camera(input_path, *, fps: Optional[float] = None, start: int = 0, end: Optional[int] = None,
                timestamps=None, orientation: str = DEFAULTS["orientation"],
                progress: Optional[Callable[[int], None]] = None) -> CameraEstimate:
    """:func:`estimate_camera` on a video or image sequence (its frames ``start`` to ``end``,
    every one of them: tracks need neighbouring frames, whatever a run's ``stride``).

    A stream cut before the frames its container declares is estimated from the frames before
    the cut (the run that follows says the cut, and writes its pairs)."""
    from .io.video import SourceSpec, open_source

    if fps is not None and not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise OptionsError(f"fps must be a positive number of frames per second, got {fps!r}")
    info, frames = open_source(input_path, SourceSpec(fps=fps, fallback_fps=30.0, start=start, end=end,
                                                      timestamps=timestamps, orientation=orientation))
    total = None if info.n_frames is None else max(0, min(info.n_frames, end or info.n_frames) - start)
    # the camera's frame rate: the one given, else a video's own (an image folder's is not known)
    rate = float(fps) if fps is not None else (info.fps if info.kind == "video" and timestamps is None else None)
    return estimate_camera(_until_cut(frames), info.width, info.height, total, fps=rate, progress=progress)


def _until_cut(frames: Iterable) -> Iterator:
    """The frames, ending quietly where the stream is cut (:class:`TruncatedInputError`)."""
    try:
        yield from frames
    except TruncatedInputError:
        return


def required_camera(estimate: CameraEstimate, input_path) -> Camera:
    """The estimated camera, or :class:`~flowmotion.errors.NotObservableError` saying why
    there is none."""
    if estimate.camera is None:
        error = NotObservableError(f"{input_path}: f not observable from this clip ({estimate.focal.reason}); give "
                                   f"a calibration (--camera FILE) or allow an assumed field of view "
                                   f"(--camera auto --hfov DEG)")
        error.reason = estimate.focal.reason
        raise error
    return estimate.camera


FALLBACK_NOTE = "--camera auto: f is not observable from this clip"


def fallback_camera(width: int, height: int, hfov_deg: float, reason: str) -> Camera:
    """The assumed camera ``--camera auto --hfov DEG`` falls back to where f is not observable;
    its ``source`` says why (and so the run's notice and summary.json)."""
    from dataclasses import replace

    from .io.camera import assumed_camera

    camera = assumed_camera(width, height, hfov_deg)
    return replace(camera, source=f"{FALLBACK_NOTE} ({reason}); assumed {hfov_deg:g} deg horizontal field of "
                                  f"view instead (--hfov)")


def weak_notice(estimate: CameraEstimate) -> Optional[str]:
    """The warning of a weakly constrained estimate (None when it is determined)."""
    f = estimate.focal
    if not f.observable or not f.weak:
        return None
    return (f"--camera auto: f = {f.focal_px:.1f} +- {f.sigma_px:.1f} px is weakly constrained "
            f"({100 * f.sigma_px / f.focal_px:.0f} % from {f.n_informative} frame pairs): angles and headings are "
            f"only as good as that")
