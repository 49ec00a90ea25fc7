"""The camera model: :class:`Camera` (a central camera, pinhole with OpenCV's distortion or fisheye
/ Kannala-Brandt) - rescaling, turning by quarter turns, pixel <-> normalized conversion with the
lens distortion removed from points - and the names other tools give its two models. Reading
camera files is :mod:`flowmotion.io.camera`'s and :mod:`flowmotion.io.calibration_formats`'s;
both import this module, and it imports neither."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np

from ..config import MAX_FOCAL_PX, setting  # MAX_FOCAL_PX: also the --fx/--fy range
from ..errors import CameraError

__all__ = ["Camera", "CAMERA_MODELS", "MODEL_ALIASES", "MAX_SIZE_PX", "MAX_FPS", "MAX_FOCAL_PX", "MAX_DISTORTION",
           "PINHOLE_DIST_SIZES", "FISHEYE_DIST_SIZES", "quarter_turn_matrix", "camera_model"]

MAX_SIZE_PX = 100_000  # image sides beyond this are a mistake (and overflow OpenCV)
MAX_FPS = float(setting("fps").maximum)  # flowmotion.config: --fps and a camera's fps alike
MAX_DISTORTION = 1e4  # |coefficient|; real calibrations stay well below 1e3
CAMERA_MODELS = ("pinhole", "fisheye")
PINHOLE_DIST_SIZES = (4, 5, 8, 12, 14)  # OpenCV's k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tx ty]]]]
FISHEYE_DIST_SIZES = (4,)  # cv2.fisheye's k1 k2 k3 k4 (Kannala-Brandt, equidistant base)
# Names other tools give the two models (Kalibr, ROS, COLMAP, OpenCV), in lower case.
MODEL_ALIASES = {"pinhole": "pinhole", "opencv": "pinhole", "radtan": "pinhole", "plumb_bob": "pinhole",
                 "pinhole-radtan": "pinhole", "rational_polynomial": "pinhole", "brown": "pinhole",
                 "fisheye": "fisheye", "equidistant": "fisheye", "kannala_brandt": "fisheye",
                 "kannala-brandt": "fisheye", "opencv_fisheye": "fisheye", "pinhole-equi": "fisheye", "equi": "fisheye"}


@dataclass(frozen=True)
class Camera:
    """A central camera: pinhole with OpenCV's distortion, or fisheye (Kannala-Brandt).

    Attributes
    ----------
    K : ndarray (3, 3)
        Intrinsic matrix in pixels (``fx, fy, cx, cy``; OpenCV's pixel convention: the centre
        of the top-left pixel is (0, 0)).
    dist : ndarray (k,)
        ``model="pinhole"``: OpenCV distortion coefficients ``k1, k2, p1, p2[, k3[, k4, k5, k6
        [, s1..s4[, tx, ty]]]]`` (4, 5, 8, 12 or 14). ``model="fisheye"``: ``k1, k2, k3, k4`` of
        ``cv2.fisheye``, ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``.
    width, height : int
        Image size the intrinsics refer to, pixels.
    fps : float or None
        Frame rate from the camera file, if any.
    source : str
        Where the intrinsics came from (a path, ``"flags"`` or ``"assumed"``).
    assumed : bool
        True when no intrinsics were given and a default field of view was assumed.
    model : str
        ``"pinhole"`` or ``"fisheye"`` (:data:`CAMERA_MODELS`).
    focal_sigma_px : float or None
        The focal length's standard deviation (pixels) when it was estimated from the clip
        (``--camera auto``, ``flowmotion calibrate``; ``source="auto"``); None otherwise.

    Notes
    -----
    Normalized coordinates are ``x = X / Z, y = Y / Z`` of the ray in camera axes (x right,
    y down, z forward) for both models, so every later stage is the same for both.
    """

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    width: int = 0
    height: int = 0
    fps: Optional[float] = None
    source: str = ""
    assumed: bool = False
    model: str = "pinhole"
    focal_sigma_px: Optional[float] = None

    def __post_init__(self):
        where = f"{self.source}: " if self.source else ""
        try:
            K = np.asarray(self.K, dtype=float)
            dist = np.asarray(self.dist, dtype=float).ravel()
        except (TypeError, ValueError):
            raise CameraError(f"{where}K and dist must be numbers") from None
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CameraError(f"{where}camera matrix K must be 3x3 with finite entries and positive fx, fy; "
                              f"got {np.asarray(self.K).tolist()}")
        if np.any(np.abs(K[2] - [0.0, 0.0, 1.0]) > 1e-9) or abs(K[1, 0]) > 1e-9:
            raise CameraError(f"{where}K must be upper triangular with last row [0, 0, 1] "
                              f"(fx s cx; 0 fy cy; 0 0 1), got {np.asarray(self.K).tolist()}")
        if max(K[0, 0], K[1, 1]) > MAX_FOCAL_PX:
            raise CameraError(f"{where}fx = {K[0, 0]:.12g}, fy = {K[1, 1]:.12g}: focal lengths above {MAX_FOCAL_PX:.12g} px "
                              f"are not a camera")
        size = max(int(self.width or 0), int(self.height or 0), 1) if isinstance(self.width, (int, np.integer)) \
            and isinstance(self.height, (int, np.integer)) else 1
        if abs(K[0, 2]) > 10 * max(size, 100) or abs(K[1, 2]) > 10 * max(size, 100):
            raise CameraError(f"{where}principal point ({K[0, 2]:g}, {K[1, 2]:g}) is far outside the image")
        if abs(K[0, 1]) > K[0, 0]:
            raise CameraError(f"{where}skew {K[0, 1]:g} is larger than fx = {K[0, 0]:g}: not a camera")
        if max(K[0, 0], K[1, 1]) > 100 * min(K[0, 0], K[1, 1]):
            raise CameraError(f"{where}fx = {K[0, 0]:g} and fy = {K[1, 1]:g} differ by more than 100x")
        if self.model not in CAMERA_MODELS:
            raise CameraError(f"{where}camera model {self.model!r} is not supported "
                              f"(one of {', '.join(CAMERA_MODELS)})")
        if self.model == "fisheye":
            if dist.size not in (0, 4) or not np.all(np.isfinite(dist)) or np.any(np.abs(dist) > MAX_DISTORTION):
                raise CameraError(f"{where}a fisheye camera has 4 finite distortion coefficients k1, k2, k3, k4 "
                                  f"(cv2.fisheye, Kannala-Brandt), got {dist.tolist()[:14]}")
            if not dist.size:
                dist = np.zeros(4)
        elif dist.size not in (0,) + PINHOLE_DIST_SIZES or not np.all(np.isfinite(dist)) \
                or np.any(np.abs(dist) > MAX_DISTORTION):
            raise CameraError(f"{where}distortion must have 4, 5, 8, 12 or 14 finite OpenCV coefficients of at "
                              f"most {MAX_DISTORTION:g} in size, got {dist.tolist()[:14]}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= value <= MAX_SIZE_PX:
                raise CameraError(f"{where}{name} must be a whole number of pixels up to {MAX_SIZE_PX}, got {value!r}")
        if self.fps is not None and not (math.isfinite(self.fps) and 0 < self.fps <= MAX_FPS):
            raise CameraError(f"{where}fps must be in (0, {MAX_FPS:g}], got {self.fps!r}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist if dist.size else np.zeros(5))

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def focal_px(self) -> float:
        """Mean focal length in pixels: the scale of pixel thresholds."""
        return 0.5 * (self.fx + self.fy)

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def normalize(self, pixels) -> np.ndarray:
        """Pixel coordinates (N, 2) -> undistorted normalized coordinates (N, 2), ``x = X/Z``.

        Pinhole: ``cv2.undistortPoints``; fisheye: ``cv2.fisheye.undistortPoints`` (both
        iterated to 1e-9; fisheye pixels beyond 90 degrees off the axis have no ``X/Z`` and
        come back NaN)."""
        import cv2

        pts = np.ascontiguousarray(np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2))
        if not len(pts):
            return np.zeros((0, 2))
        if not self.has_distortion and self.model == "pinhole":
            # x = (u - cx - s y) / fx with y = (v - cy) / fy (skew s = K[0, 1])
            y = (pts[:, 0, 1] - self.cy) / self.fy
            x = (pts[:, 0, 0] - self.cx - self.K[0, 1] * y) / self.fx
            return np.column_stack([x, y])
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)
        if self.model == "fisheye":
            out = cv2.fisheye.undistortPoints(pts, self.K, self.dist, criteria=(criteria[0], 30, 1e-12))[:, 0, :]
            return self._fisheye_valid(pts[:, 0, :], out)
        return cv2.undistortPoints(pts, self.K, self.dist, criteria=criteria)[:, 0, :]

    def _fisheye_valid(self, pixels: np.ndarray, normalized: np.ndarray) -> np.ndarray:
        """NaN where ``cv2.fisheye.undistortPoints`` did not invert the model (beyond the
        angle where ``theta_d(theta)`` stops increasing, or behind the camera)."""
        back = self.pixels(normalized)
        bad = ~np.all(np.abs(back - pixels) < 1e-4 * max(1.0, self.focal_px / 100), axis=1)
        if np.any(bad):
            normalized = normalized.copy()
            normalized[bad] = np.nan
        return normalized

    def pixels(self, normalized) -> np.ndarray:
        """Normalized coordinates (N, 2) -> distorted pixel coordinates (N, 2)."""
        import cv2

        xn = np.asarray(normalized, dtype=np.float64).reshape(-1, 2)
        if not self.has_distortion and self.model == "pinhole":
            return np.column_stack([xn[:, 0] * self.fx + xn[:, 1] * self.K[0, 1] + self.cx, xn[:, 1] * self.fy + self.cy])
        if self.model == "fisheye":
            if not len(xn):
                return np.zeros((0, 2))
            alpha = self.K[0, 1] / self.fx
            return cv2.fisheye.distortPoints(np.ascontiguousarray(xn.reshape(-1, 1, 2)), self.K, self.dist,
                                             alpha=alpha)[:, 0, :]
        obj = np.column_stack([xn, np.ones(len(xn))]).reshape(-1, 1, 3)
        img, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), self.K, self.dist)
        return img[:, 0, :]

    def rescaled(self, width: int, height: int) -> "Camera":
        """The same camera for images resized to ``width`` x ``height``."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, :] *= sx
        K[1, :] *= sy
        # Pixel centres: x' + 0.5 = s (x + 0.5)
        K[0, 2] = (self.cx + 0.5) * sx - 0.5
        K[1, 2] = (self.cy + 0.5) * sy - 0.5
        sigma = None if self.focal_sigma_px is None else self.focal_sigma_px * sx
        return replace(self, K=K, width=int(width), height=int(height), focal_sigma_px=sigma)

    def turned(self, quarter_turns: int) -> "Camera":
        """The same camera for its images turned clockwise by ``quarter_turns`` x 90 degrees
        (``cv2.rotate`` with ``ROTATE_90_CLOCKWISE`` applied that many times).

        Exact for both models: a clockwise quarter turn maps pixel ``(u, v)`` of a W x H image
        to ``(H - 1 - v, u)`` and the camera axes by ``x' = -y, y' = x, z' = z``
        (:func:`quarter_turn_matrix`), so ``fx' = fy, fy' = fx, cx' = H - 1 - cy, cy' = cx``;
        radial coefficients are unchanged and OpenCV's tangential and thin-prism ones become
        ``p1' = p2, p2' = -p1, s1' = -s3, s2' = -s4, s3' = s1, s4' = s2``; a half turn is
        ``cx' = W - 1 - cx, cy' = H - 1 - cy`` with the tangential and thin-prism terms negated
        (exact with a skew too). Refused: a quarter turn of a skewed K, any turn of a tilted
        sensor model (``tx, ty``), which do not turn into the same form.
        """
        turns = int(quarter_turns) % 4
        if turns == 0:
            return self
        if self.model == "pinhole" and self.dist.size == 14 and np.any(self.dist[12:] != 0):
            raise CameraError(f"{self.source or 'camera'}: a tilted sensor model (tx, ty) cannot be turned")
        if turns == 2:  # u' = W - 1 - u, v' = H - 1 - v: exact with a skew as well
            K = self.K.copy()
            K[0, 2], K[1, 2] = self.width - 1 - self.cx, self.height - 1 - self.cy
            dist = self.dist.copy()
            if self.model == "pinhole":
                dist[2:4] = -dist[2:4]
                if dist.size >= 12:
                    dist[8:12] = -dist[8:12]
            return replace(self, K=K, dist=dist)
        if abs(self.K[0, 1]) > 1e-12:
            raise CameraError(f"{self.source or 'camera'}: a skewed camera matrix cannot be turned by 90 degrees "
                              f"(only by 180)")
        cam = self
        for _ in range(turns):
            K = np.array([[cam.fy, 0.0, cam.height - 1 - cam.cy], [0.0, cam.fx, cam.cx], [0.0, 0.0, 1.0]])
            dist = cam.dist.copy()
            if cam.model == "pinhole":
                dist[2], dist[3] = cam.dist[3], -cam.dist[2]
                if dist.size >= 12:
                    dist[8], dist[9], dist[10], dist[11] = -cam.dist[10], -cam.dist[11], cam.dist[8], cam.dist[9]
            cam = replace(cam, K=K, dist=dist, width=cam.height, height=cam.width)
        return cam

    def to_dict(self) -> dict:
        return {"model": self.model, "K": self.K.tolist(), "dist": self.dist.tolist(), "width": self.width,
                "height": self.height, "fps": self.fps, "source": self.source, "assumed": self.assumed,
                **({} if self.focal_sigma_px is None else {"f_sigma_px": self.focal_sigma_px})}


def quarter_turn_matrix(quarter_turns: int) -> np.ndarray:
    """Rotation (3, 3) from a camera's axes to the axes of its images turned clockwise by
    ``quarter_turns`` x 90 degrees: ``p_turned = M @ p`` (one turn: ``x' = -y, y' = x``)."""
    one = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    return np.linalg.matrix_power(one, int(quarter_turns) % 4)


def camera_model(name, source: str, default: str = "pinhole") -> str:
    """``"pinhole"`` or ``"fisheye"`` for a model name as tools write it (:data:`MODEL_ALIASES`);
    :class:`CameraError` for anything else (an unknown model is never taken as pinhole)."""
    if name is None:
        return default
    model = MODEL_ALIASES.get(str(name).strip().lower())
    if model is None:
        pinhole = ", ".join(sorted(k for k, v in MODEL_ALIASES.items() if v == "pinhole"))
        fisheye = ", ".join(sorted(k for k, v in MODEL_ALIASES.items() if v == "fisheye"))
        raise CameraError(f"{source}: camera model {name!r} is not supported: pinhole with OpenCV distortion "
                          f"({pinhole}) or fisheye ({fisheye})")
    return model
