"""Camera intrinsics: loading (JSON, OpenCV FileStorage, flags, assumed field of view),
rescaling, and pixel <-> normalized conversion with distortion removed from points."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

__all__ = ["Camera", "CameraError", "load_camera", "camera_from_flags", "assumed_camera", "DEFAULT_HFOV_DEG"]

DEFAULT_HFOV_DEG = 60.0  # horizontal field of view assumed when no camera is given


class CameraError(ValueError):
    """A camera file or camera parameters that cannot be used."""


@dataclass(frozen=True)
class Camera:
    """Pinhole camera with OpenCV distortion.

    Attributes
    ----------
    K : ndarray (3, 3)
        Intrinsic matrix in pixels (``fx, fy, cx, cy``).
    dist : ndarray (k,)
        OpenCV distortion coefficients ``k1, k2, p1, p2[, k3[, k4, k5, k6]]``.
    width, height : int
        Image size the intrinsics refer to, pixels.
    fps : float or None
        Frame rate from the camera file, if any.
    source : str
        Where the intrinsics came from (a path, ``"flags"`` or ``"assumed"``).
    assumed : bool
        True when no intrinsics were given and a default field of view was assumed.
    """

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    width: int = 0
    height: int = 0
    fps: Optional[float] = None
    source: str = ""
    assumed: bool = False

    def __post_init__(self):
        K = np.asarray(self.K, dtype=float)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CameraError(f"camera matrix must be 3x3 with positive fx, fy; got {np.asarray(self.K).tolist()}")
        dist = np.asarray(self.dist, dtype=float).ravel()
        if dist.size not in (0, 4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
            raise CameraError(f"distortion must have 4, 5, 8, 12 or 14 OpenCV coefficients, got {dist.size}")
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
        """Pixel coordinates (N, 2) -> undistorted normalized coordinates (N, 2), ``x = X/Z``."""
        import cv2

        pts = np.ascontiguousarray(np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2))
        if not len(pts):
            return np.zeros((0, 2))
        if not self.has_distortion:
            out = (pts[:, 0, :] - [self.cx, self.cy]) / [self.fx, self.fy]
            return out
        return cv2.undistortPoints(pts, self.K, self.dist, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9))[:, 0, :]

    def pixels(self, normalized) -> np.ndarray:
        """Normalized coordinates (N, 2) -> distorted pixel coordinates (N, 2)."""
        import cv2

        xn = np.asarray(normalized, dtype=np.float64).reshape(-1, 2)
        if not self.has_distortion:
            return xn * [self.fx, self.fy] + [self.cx, self.cy]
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
        return replace(self, K=K, width=int(width), height=int(height))

    def to_dict(self) -> dict:
        return {"K": self.K.tolist(), "dist": self.dist.tolist(), "width": self.width, "height": self.height,
                "fps": self.fps, "source": self.source, "assumed": self.assumed}


def _from_mapping(data: dict, source: str) -> Camera:
    try:
        K = np.asarray(data["K"], dtype=float)
    except KeyError:
        raise CameraError(f"{source}: no 'K' (3x3 camera matrix)") from None
    except (TypeError, ValueError):
        raise CameraError(f"{source}: 'K' is not a 3x3 matrix of numbers") from None
    if K.size == 9:
        K = K.reshape(3, 3)
    dist = data.get("dist", data.get("distortion", [0, 0, 0, 0, 0])) or [0, 0, 0, 0, 0]
    width, height = data.get("width"), data.get("height")
    if width is None or height is None:
        raise CameraError(f"{source}: 'width' and 'height' (pixels) are required")
    fps = data.get("fps")
    return Camera(K, np.asarray(dist, dtype=float), int(width), int(height), float(fps) if fps else None, source)


def load_camera(path) -> Camera:
    """Load intrinsics from JSON (``{"K", "dist", "width", "height", "fps"}``, unknown keys
    ignored) or OpenCV FileStorage YAML/XML (``camera_matrix``, ``distortion_coefficients``,
    ``image_width``, ``image_height``, as written by OpenCV's calibration samples)."""
    path = Path(path)
    if not path.is_file():
        raise CameraError(f"camera file not found: {path}")
    text = path.read_text(errors="replace")
    if path.suffix.lower() == ".json" or text.lstrip().startswith("{"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CameraError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
        if not isinstance(data, dict):
            raise CameraError(f"{path}: expected a JSON object")
        return _from_mapping(data, str(path))
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error:
        fs = None
    if fs is None or not fs.isOpened():
        raise CameraError(f"{path}: neither JSON nor an OpenCV FileStorage (YAML/XML) file")
    try:
        K = fs.getNode("camera_matrix").mat()
        if K is None:
            raise CameraError(f"{path}: no 'camera_matrix' node")
        dist_node = fs.getNode("distortion_coefficients")
        dist = dist_node.mat() if not dist_node.empty() else None
        width = fs.getNode("image_width").real()
        height = fs.getNode("image_height").real()
    finally:
        fs.release()
    if not width or not height:
        raise CameraError(f"{path}: 'image_width' and 'image_height' are required")
    return Camera(K, np.zeros(5) if dist is None else dist.ravel(), int(width), int(height), None, str(path))


def camera_from_flags(fx: float, fy: Optional[float], cx: float, cy: float, dist: Optional[Sequence[float]],
                      width: int, height: int) -> Camera:
    """Intrinsics given on the command line (``fy`` defaults to ``fx``)."""
    fy = fx if fy is None else fy
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return Camera(K, np.asarray(dist if dist else np.zeros(5), dtype=float), int(width), int(height), None, "flags")


def assumed_camera(width: int, height: int, hfov_deg: float = DEFAULT_HFOV_DEG) -> Camera:
    """A distortion-free camera with the given horizontal field of view, centred principal point."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return Camera(K, np.zeros(5), int(width), int(height), None, f"assumed {hfov_deg:g} deg horizontal field of view",
                  assumed=True)
