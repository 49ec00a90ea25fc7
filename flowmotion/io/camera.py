"""Camera intrinsics: loading (JSON, OpenCV FileStorage, Kalibr camchain, COLMAP cameras.txt,
ROS camera_info - the last three in :mod:`flowmotion.io.calibration_formats` - flags, assumed
field of view), rescaling, turning by quarter turns, and pixel <-> normalized conversion with
the lens distortion (pinhole with OpenCV's model, or fisheye / Kannala-Brandt) removed from
points."""

from __future__ import annotations

import json
import os
import math
import numbers
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..config import setting
from ..errors import CameraError

__all__ = ["Camera", "CameraError", "load_camera", "camera_from_flags", "assumed_camera", "DEFAULT_HFOV_DEG",
           "CAMERA_MODELS", "quarter_turn_matrix", "looks_opencv_yaml"]

DEFAULT_HFOV_DEG = 60.0  # horizontal field of view assumed when no camera is given
MAX_SIZE_PX = 100_000  # image sides beyond this are a mistake (and overflow OpenCV)
MAX_FPS = float(setting("fps").maximum)  # flowmotion.config: --fps and a camera's fps alike
MAX_FOCAL_PX = 1e6  # beyond a 100 MP sensor behind a 1 deg lens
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
            raise CameraError(f"{where}fx = {K[0, 0]:g}, fy = {K[1, 1]:g}: focal lengths above {MAX_FOCAL_PX:g} px "
                              f"are not a camera")
        size = max(int(self.width or 0), int(self.height or 0), 1) if isinstance(self.width, (int, np.integer)) \
            and isinstance(self.height, (int, np.integer)) else 1
        if abs(K[0, 2]) > 10 * max(size, 100) or abs(K[1, 2]) > 10 * max(size, 100) or abs(K[0, 1]) > K[0, 0]:
            raise CameraError(f"{where}principal point ({K[0, 2]:g}, {K[1, 2]:g}) or skew {K[0, 1]:g} is far outside "
                              f"the image")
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


def _number(data: dict, key: str, source: str, *, integer: bool = False, required: bool = True):
    value = data.get(key)
    if value is None:
        if required:
            raise CameraError(f"{source}: '{key}' is required")
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(float(value)):
        raise CameraError(f"{source}: '{key}' must be a finite number, got {value!r}")
    if integer:
        if float(value) != int(value) or not 1 <= int(value) <= MAX_SIZE_PX:
            raise CameraError(f"{source}: '{key}' must be a whole number of pixels in [1, {MAX_SIZE_PX}], got {value!r}")
        return int(value)
    return float(value)


def _matrix(value, key: str, source: str, sizes: tuple) -> np.ndarray:
    def flat(v):
        if isinstance(v, (list, tuple)):
            return [x for item in v for x in flat(item)]
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise CameraError(f"{source}: '{key}' must be a list of numbers, got {value!r}"[:200])
        return [float(v)]

    numbers_ = flat(value)
    if len(numbers_) not in sizes:
        raise CameraError(f"{source}: '{key}' must have {' or '.join(map(str, sizes))} numbers, got {len(numbers_)}")
    return np.array(numbers_)


def _from_mapping(data: dict, source: str) -> Camera:
    if "K" not in data:
        raise CameraError(f"{source}: no 'K' (3x3 camera matrix)")
    K = _matrix(data["K"], "K", source, (9,)).reshape(3, 3)
    dist_value = data.get("dist", data.get("distortion"))
    if isinstance(dist_value, (list, tuple)) and any(isinstance(v, (list, tuple)) for v in dist_value):
        raise CameraError(f"{source}: 'dist' must be a flat list of numbers (k1, k2, p1, p2[, k3...]), got {dist_value!r}"[:200])
    model = camera_model(data.get("model", data.get("camera_model")), source)
    sizes = FISHEYE_DIST_SIZES if model == "fisheye" else PINHOLE_DIST_SIZES
    dist = [] if dist_value in (None, []) else _matrix(dist_value, "dist", source, sizes)  # Camera fills zeros
    width = _number(data, "width", source, integer=True)
    height = _number(data, "height", source, integer=True)
    fps = _number(data, "fps", source, required=False)
    return Camera(K, dist, width, height, fps or None, source, model=model)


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


def load_camera(path) -> Camera:
    """Load intrinsics from a camera file, the format told by its content (and the name
    ``cameras.txt``); ``file#name`` selects one camera of a file that holds several.

    Formats (docs/cameras.md): flowmotion's JSON (``{"model", "K", "dist", "width",
    "height", "fps"}``, unknown keys ignored); OpenCV FileStorage YAML/XML (``camera_matrix``,
    ``distortion_coefficients``, ``image_width``, ``image_height``, as OpenCV's calibration
    samples write them); Kalibr camchain YAML (``camchain.yaml#cam1``); COLMAP
    ``cameras.txt`` (``cameras.txt#2``, the camera id; its half-pixel principal point
    convention converted); ROS camera_info YAML (camera_calibration's ``ost.yaml``, or a
    CameraInfo message dumped by ``rostopic echo`` / ``ros2 topic echo``).

    Parameters
    ----------
    path : str or Path
        The file, or ``file#name`` when ``file#name`` itself does not exist.

    Returns
    -------
    Camera
        ``source`` is the path (with ``#name`` when one was selected).

    Raises :class:`CameraError` naming the file and the field for anything else.

    Notes
    -----
    The OpenCV YAML/XML files are read by flowmotion itself (:func:`_opencv_storage`), not
    by ``cv2.FileStorage``: OpenCV's parser aborts the whole process on some malformed files
    (found by tests/test_parsers_fuzz.py), which no ``except`` can catch.
    """
    from .calibration_formats import detect_format, read_colmap, read_yaml

    path, select = _split_selection(path)
    # A file named like the word for an estimated camera ("auto") is recorded as ./auto, so that
    # summary.json's camera.source never reads as --camera auto's.
    source = f".{os.sep}{path}" if str(path) == "auto" else str(path)
    if path.stat().st_size > 16 * 2**20:
        raise CameraError(f"{path} is too large to be a camera file")
    try:
        text = path.read_text(errors="replace").removeprefix("\ufeff")
    except OSError as exc:
        raise CameraError(f"cannot read camera file {path}: {exc.strerror or exc}") from None
    fmt = detect_format(text, path.name)
    if select is not None and fmt in ("json", "opencv"):
        raise CameraError(f"{path}: a {'JSON' if fmt == 'json' else 'OpenCV FileStorage'} camera file holds one "
                          f"camera, so '#{select}' selects nothing (and {path}#{select} does not exist)")
    try:
        if fmt == "json":
            try:
                data = json.loads(text)
            except json.JSONDecodeError as exc:
                raise CameraError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
            if not isinstance(data, dict):
                raise CameraError(f"{path}: expected a JSON object")
            return _from_mapping(data, source)
        if fmt == "opencv":
            return _opencv_storage(text, source)
        reader = read_colmap if fmt == "colmap" else read_yaml
        return reader(text, source, select)
    except RecursionError:
        raise CameraError(f"{path}: nested too deeply to be a camera file") from None


def _split_selection(path) -> tuple[Path, Optional[str]]:
    """``(file, name)`` of ``file#name`` when that path does not exist but ``file`` does;
    ``(path, None)`` for an existing regular file. :class:`CameraError` otherwise."""
    given = Path(path)
    select = None
    if not given.exists() and "#" in str(path):
        base, _, name = str(path).rpartition("#")
        if base and name and Path(base).exists():
            given, select = Path(base), name
    if not given.exists():
        raise CameraError(f"camera file not found: {path}")
    if not given.is_file():
        raise CameraError(f"{given} is not a regular file (a folder, a pipe or a device?)")
    return given, select


def looks_opencv_yaml(text: str) -> bool:
    """Whether ``text`` is OpenCV FileStorage YAML: the ``%YAML:1.0`` header OpenCV writes or
    an ``!!opencv-matrix`` node (a ROS camera_info file has ``camera_matrix`` too, but neither)."""
    return text.lstrip().startswith("%YAML:") or "!!opencv-matrix" in text


_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def _opencv_storage(text: str, source: str) -> Camera:
    """Intrinsics from an OpenCV FileStorage file (YAML ``%YAML:1.0`` with ``!!opencv-matrix``
    nodes, or XML with ``type_id="opencv-matrix"``), the layout OpenCV's calibration writes."""
    if text.lstrip().startswith("<"):
        values = _opencv_xml(text, source)
    elif looks_opencv_yaml(text):
        values = _opencv_yaml(text, source)
    else:
        raise CameraError(f"{source}: not an OpenCV FileStorage file (YAML with %YAML:1.0 and !!opencv-matrix "
                          f"nodes, or XML)")
    K, dist, width, height = (values.get(k) for k in ("camera_matrix", "distortion_coefficients", "image_width",
                                                        "image_height"))
    if K is None:
        raise CameraError(f"{source}: no 'camera_matrix' node")
    if K.size != 9:
        raise CameraError(f"{source}: 'camera_matrix' must be 3x3, got {K.size} numbers")
    if width is None or height is None:
        raise CameraError(f"{source}: 'image_width' and 'image_height' are required")
    sizes = []
    for name, value in (("image_width", width), ("image_height", height)):
        if not (math.isfinite(value) and value == int(value) and 1 <= value <= MAX_SIZE_PX):
            raise CameraError(f"{source}: '{name}' must be a whole number of pixels, got {value!r}")
        sizes.append(int(value))
    return Camera(K.reshape(3, 3), np.zeros(5) if dist is None else dist.ravel(), sizes[0], sizes[1], None, source)


def _matrix_values(name: str, rows: str, cols: str, data: str, source: str) -> np.ndarray:
    try:
        r, c = int(rows), int(cols)
        values = [float(v) for v in data.replace(",", " ").split()]
    except ValueError:
        raise CameraError(f"{source}: '{name}' has rows, cols or data that are not numbers") from None
    if r * c != len(values) or not 0 < len(values) <= 64:
        raise CameraError(f"{source}: '{name}' is {r}x{c} but holds {len(values)} numbers")
    return np.array(values)


def _opencv_yaml(text: str, source: str) -> dict:
    import re

    out = {}
    for name in ("image_width", "image_height"):
        m = re.search(rf"^[ \t]*{name}[ \t]*:[ \t]*({_NUMBER})[ \t]*(?:#.*)?$", text, re.M)
        if m:
            out[name] = float(m.group(1))
        elif re.search(rf"^[ \t]*{name}[ \t]*:", text, re.M):
            raise CameraError(f"{source}: '{name}' must be a number")
    for name in ("camera_matrix", "distortion_coefficients"):
        head = re.search(rf"^[ \t]*{name}[ \t]*:[ \t]*!!opencv-matrix[ \t]*$", text, re.M)
        if not head:
            if re.search(rf"^[ \t]*{name}[ \t]*:", text, re.M):
                raise CameraError(f"{source}: '{name}' is not an !!opencv-matrix node")
            continue
        body = text[head.end():]
        nxt = re.search(r"^[ \t]*[A-Za-z_]\w*[ \t]*:[ \t]*(?:!!|$)", body[1:], re.M)  # the next top-level node
        block = body[: nxt.start() + 1] if nxt else body
        fields = {}
        for key in ("rows", "cols"):
            m = re.search(rf"^[ \t]*{key}[ \t]*:[ \t]*(\S+)", block, re.M)
            if not m:
                raise CameraError(f"{source}: '{name}' has no '{key}'")
            fields[key] = m.group(1)
        m = re.search(r"data[ \t]*:[ \t]*\[([^\]]*)\]", block, re.S)
        if not m:
            raise CameraError(f"{source}: '{name}' has no 'data: [...]'")
        out[name] = _matrix_values(name, fields["rows"], fields["cols"], m.group(1), source)
    return out


def _opencv_xml(text: str, source: str) -> dict:
    import xml.etree.ElementTree as ET

    if "<!DOCTYPE" in text or "<!ENTITY" in text:  # OpenCV never writes them; entities can explode
        raise CameraError(f"{source}: XML with a DOCTYPE or entities is not an OpenCV camera file")
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise CameraError(f"{source}: not valid XML ({exc})") from None
    out = {}
    for name in ("image_width", "image_height"):
        node = root.find(name)
        if node is not None:
            try:
                out[name] = float((node.text or "").strip())
            except ValueError:
                raise CameraError(f"{source}: '{name}' must be a number") from None
    for name in ("camera_matrix", "distortion_coefficients"):
        node = root.find(name)
        if node is None:
            continue
        parts = {key: node.find(key) for key in ("rows", "cols", "data")}
        missing = [k for k, v in parts.items() if v is None]
        if missing:
            raise CameraError(f"{source}: '{name}' has no '{missing[0]}'")
        out[name] = _matrix_values(name, parts["rows"].text or "", parts["cols"].text or "", parts["data"].text or "",
                                   source)
    return out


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
