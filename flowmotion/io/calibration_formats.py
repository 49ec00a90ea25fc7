"""Calibration files of other tools, read into :class:`~flowmotion.io.camera.Camera` and
written from it: Kalibr camchain YAML, COLMAP ``cameras.txt``, ROS ``camera_info`` YAML
(camera_calibration files and CameraInfo messages dumped by ``rostopic echo`` / ``ros2 topic
echo``), and, for writing, OpenCV FileStorage YAML and flowmotion's camera.json.

Pure functions (text -> Camera, Camera -> text); files are read by
:func:`~flowmotion.io.camera.load_camera`, which picks the reader by content (and the name
``cameras.txt``). Every refusal is a one-line :class:`CameraError` naming the file, the
camera and the field.

Pixel conventions: Camera uses OpenCV's (the centre of the top-left pixel is (0, 0)), as do
Kalibr and ROS, whose values are taken as they are. COLMAP puts that centre at (0.5, 0.5):
its principal point is shifted by 0.5 px on reading and back on writing.
See docs/cameras.md.
"""

from __future__ import annotations

import json
import math
import re
from typing import Optional, Sequence, Union

import numpy as np

from ..errors import CameraError
from .camera_model import MAX_SIZE_PX, Camera

__all__ = ["detect_format", "read_yaml", "read_kalibr", "read_ros", "read_colmap", "to_kalibr", "to_colmap",
           "to_ros", "to_opencv_yaml", "to_json", "COLMAP_MODELS", "COLMAP_PIXEL_OFFSET", "KALIBR_DISTORTIONS",
           "ROS_DISTORTIONS"]

COLMAP_PIXEL_OFFSET = 0.5  # px: COLMAP's top-left pixel centre is (0.5, 0.5), OpenCV's (0, 0)
# Kalibr distortion_model -> (Camera model, number of distortion_coeffs); omni/eucm/ds and fov refused.
KALIBR_DISTORTIONS = {"radtan": ("pinhole", 4), "equidistant": ("fisheye", 4), "none": ("pinhole", 0)}
# ROS distortion_model -> (Camera model, accepted numbers of coefficients).
ROS_DISTORTIONS = {"plumb_bob": ("pinhole", (4, 5)), "rational_polynomial": ("pinhole", (8, 12, 14)),
                   "equidistant": ("fisheye", (4,))}
# COLMAP model -> (Camera model, number of focal lengths, number of distortion parameters). Each maps
# exactly onto OpenCV's pinhole model (k1 k2 p1 p2 [k3 k4 k5 k6] in OpenCV's order) or cv2.fisheye
# (k1..k4); the fisheye ones with fewer parameters have the higher k's zero.
COLMAP_MODELS = {"SIMPLE_PINHOLE": ("pinhole", 1, 0), "PINHOLE": ("pinhole", 2, 0),
                 "SIMPLE_RADIAL": ("pinhole", 1, 1), "RADIAL": ("pinhole", 1, 2), "OPENCV": ("pinhole", 2, 4),
                 "FULL_OPENCV": ("pinhole", 2, 8), "OPENCV_FISHEYE": ("fisheye", 2, 4),
                 "SIMPLE_RADIAL_FISHEYE": ("fisheye", 1, 1), "RADIAL_FISHEYE": ("fisheye", 1, 2),
                 "SIMPLE_FISHEYE": ("fisheye", 1, 0), "FISHEYE": ("fisheye", 2, 0)}
_MAX_LISTED = 8  # camera names listed in a message
_FLOAT_TEXT = re.compile(r"[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?\Z")
_WHOLE_TEXT = re.compile(r"[0-9]+\Z")
_COLMAP_LINE = re.compile(r"[0-9]+\s+[A-Z][A-Z0-9_]*\s+[0-9]+\s+[0-9]+(?:\s|\Z)")
_PLAIN_SCALAR = re.compile(r"[A-Za-z0-9_/][A-Za-z0-9_./-]*\Z")


# ---------------------------------------------------------------- detection


def looks_opencv_yaml(text: str) -> bool:
    """Whether ``text`` is OpenCV FileStorage YAML: the ``%YAML:1.0`` header OpenCV writes or
    an ``!!opencv-matrix`` node (a ROS camera_info file has ``camera_matrix`` too, but neither)."""
    return text.lstrip().startswith("%YAML:") or "!!opencv-matrix" in text


def detect_format(text: str, name: str = "") -> str:
    """The format of a camera file from its text (and its file name).

    Parameters
    ----------
    text : str
        The file's content.
    name : str
        The file's name (``cameras.txt`` is COLMAP's whatever it holds).

    Returns
    -------
    str
        ``"json"``, ``"opencv"`` (FileStorage XML, or YAML with ``%YAML:1.0`` /
        ``!!opencv-matrix``), ``"colmap"`` or ``"yaml"`` (Kalibr or ROS, told apart by
        :func:`read_yaml` after parsing).
    """
    head = text.lstrip()
    if name.lower().endswith(".json") or head.startswith("{"):
        return "json"
    if head.startswith("<") or looks_opencv_yaml(text):
        return "opencv"
    if name.lower() == "cameras.txt" or head.startswith("# Camera list") or _first_colmap_line(text):
        return "colmap"
    return "yaml"


def _first_colmap_line(text: str) -> bool:
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            return bool(_COLMAP_LINE.match(line))
    return False


# ---------------------------------------------------------------- values from YAML


def _describe(value) -> str:
    """A short description of a YAML value for a message (never the repr of a big or recursive one)."""
    if isinstance(value, str):
        return repr(value[:40] + ("..." if len(value) > 40 else ""))
    if value is None or isinstance(value, (bool, int, float)):
        return repr(value) if not isinstance(value, int) or abs(value) < 10**20 else "a huge integer"
    if isinstance(value, list):
        return f"a list of {len(value)} item{'' if len(value) == 1 else 's'}"
    if isinstance(value, dict):
        return "a mapping"
    return f"a {type(value).__name__}"


def _float(value, field: str, where: str) -> float:
    """A finite number; a numeric string too (PyYAML reads ``1e-05``, without a dot, as text)."""
    if isinstance(value, str) and _FLOAT_TEXT.match(value.strip()):
        value = float(value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CameraError(f"{where}: '{field}' must be a number, got {_describe(value)}")
    try:
        number = float(value)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise CameraError(f"{where}: '{field}' must be a finite number, got {_describe(value)}")
    return number


def _int(value, field: str, where: str, low: int = 1, high: int = MAX_SIZE_PX) -> int:
    """A whole number in ``[low, high]`` (pixels unless told)."""
    number = _float(value, field, where)
    if number != int(number) or not low <= number <= high:
        raise CameraError(f"{where}: '{field}' must be a whole number in [{low}, {high}], got {_describe(value)}")
    return int(number)


def _alternatives(sizes: Sequence[int]) -> str:
    """``"4"``, ``"4 or 5"``, ``"8, 12 or 14"``."""
    words = [str(s) for s in sizes]
    return words[0] if len(words) == 1 else f"{', '.join(words[:-1])} or {words[-1]}"


def _floats(value, field: str, where: str, sizes: Optional[Sequence[int]] = None) -> np.ndarray:
    """A flat list of finite numbers whose length is one of ``sizes`` (any up to 64 if None)."""
    if not isinstance(value, list):
        raise CameraError(f"{where}: '{field}' must be a list of numbers, got {_describe(value)}")
    if sizes is None and len(value) > 64:
        raise CameraError(f"{where}: '{field}' must have at most 64 numbers, got {len(value)}")
    if sizes is not None and len(value) not in sizes:
        raise CameraError(f"{where}: '{field}' must have {_alternatives(sizes)} numbers, got {len(value)}")
    return np.array([_float(v, f"{field}[{i}]", where) for i, v in enumerate(value)], dtype=float)


def _text(mapping: dict, field: str, where: str, default: Optional[str] = None) -> str:
    """A required (or defaulted) string field, stripped and in lower case."""
    value = mapping.get(field, default)
    if value is None:
        raise CameraError(f"{where}: '{field}' is required")
    if not isinstance(value, str):
        raise CameraError(f"{where}: '{field}' must be a name, got {_describe(value)}")
    return value.strip().lower()


def _required(mapping: dict, field: str, where: str):
    if mapping.get(field) is None:
        raise CameraError(f"{where}: '{field}' is required")
    return mapping[field]


def _matrix_k(fx: float, fy: float, cx: float, cy: float, skew: float = 0.0) -> np.ndarray:
    return np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _padded(values: np.ndarray, size: int) -> np.ndarray:
    out = np.zeros(max(size, len(values)))
    out[: len(values)] = values
    return out


# ---------------------------------------------------------------- selecting one camera


def _names(names: Sequence[Optional[str]]) -> str:
    shown = ", ".join("(unnamed)" if n is None else n[:40] for n in names[:_MAX_LISTED])
    return shown + (f" and {len(names) - _MAX_LISTED} more" if len(names) > _MAX_LISTED else "")


def _select(entries: list, select: Optional[str], source: str) -> tuple:
    """The ``(name, value)`` of ``entries`` chosen by ``select`` (a file's ``#name``), or the
    only one; :class:`CameraError` listing the names otherwise."""
    if not entries:
        raise CameraError(f"{source}: holds no camera")
    names = [name for name, _ in entries]
    if select is None:
        if len(entries) == 1:
            return entries[0]
        raise CameraError(f"{source}: holds {len(entries)} cameras ({_names(names)}); choose one with "
                          f"{source}#{names[0]}")
    for name, value in entries:
        if name is not None and name == select:
            return name, value
    raise CameraError(f"{source}: no camera {select!r} in the file (it holds {_names(names)})")


def _labels(source: str, name: Optional[str], select: Optional[str]) -> tuple[str, str]:
    """``where`` for messages (file, then camera) and ``Camera.source`` (``file#name`` when chosen)."""
    where = f"{source}: {name}" if name is not None else source
    return where, (f"{source}#{name}" if select is not None else source)


# ---------------------------------------------------------------- YAML: Kalibr and ROS


def _yaml_document(text: str, source: str) -> dict:
    """The first YAML document of ``text`` that holds something (a topic echo dump holds one
    message per document); :class:`CameraError` for anything PyYAML cannot read."""
    document = _first_yaml_document(text, source)
    if document is None:
        raise CameraError(f"{source}: empty YAML file")
    if not isinstance(document, dict):
        raise CameraError(f"{source}: expected a YAML mapping of camera fields, got {_describe(document)}")
    return document


def _first_yaml_document(text: str, source: str):
    import yaml

    try:
        return next((document for document in yaml.safe_load_all(text) if document is not None), None)
    except yaml.MarkedYAMLError as exc:
        mark = f", line {exc.problem_mark.line + 1}" if exc.problem_mark is not None else ""
        raise CameraError(f"{source}: not valid YAML ({exc.problem or exc.context}{mark})") from None
    except yaml.YAMLError as exc:
        raise CameraError(f"{source}: not valid YAML ({str(exc).splitlines()[0][:100]})") from None
    except (ValueError, TypeError, OverflowError) as exc:  # a timestamp like 2024-02-30, ...
        raise CameraError(f"{source}: YAML value that cannot be read ({str(exc)[:100]})") from None
    except RecursionError:
        raise CameraError(f"{source}: YAML nested too deeply to be a camera file") from None


def _yaml_kind(data: dict) -> Optional[str]:
    """``"ros"`` (camera_calibration file), ``"ros_message"`` (CameraInfo dump), ``"kalibr"``, or None."""
    if "camera_matrix" in data:
        return "ros"
    if ("k" in data or "K" in data) and ("width" in data or "height" in data):
        return "ros_message"
    if "intrinsics" in data or "camera_model" in data:
        return "kalibr"
    if any(isinstance(v, dict) and ("intrinsics" in v or "camera_model" in v) for v in data.values()):
        return "kalibr"
    return None


def read_yaml(text: str, source: str = "camera.yaml", select: Optional[str] = None) -> Camera:
    """Intrinsics from a Kalibr camchain / camera YAML or a ROS camera_info YAML (told apart
    by their fields).

    Parameters
    ----------
    text : str
        The YAML text.
    source : str
        The file's name, for messages and ``Camera.source``.
    select : str, optional
        The camera to take (Kalibr ``cam1``, ROS ``camera_name``); needed when the file holds
        several.

    Returns
    -------
    Camera
    """
    data = _yaml_document(text, source)
    kind = _yaml_kind(data)
    if kind == "kalibr":
        return _kalibr(data, source, select)
    if kind in ("ros", "ros_message"):
        return _ros(data, kind, source, select)
    raise CameraError(f"{source}: YAML without the fields of a Kalibr camchain (camN: camera_model, intrinsics) or "
                      f"a ROS camera_info (camera_matrix, or k and width); not JSON, COLMAP or OpenCV either")


def read_kalibr(text: str, source: str = "camchain.yaml", select: Optional[str] = None) -> Camera:
    """Intrinsics from a Kalibr ``camchain.yaml`` (``cam0: {camera_model, intrinsics, ...}``)
    or a single camera's YAML (the same fields at the top level).

    ``pinhole`` with ``radtan`` (``k1 k2 r1 r2`` = OpenCV's ``k1 k2 p1 p2``), ``equidistant``
    (= ``cv2.fisheye`` ``k1..k4``) or ``none``; ``intrinsics: [fu, fv, pu, pv]`` in pixels
    with OpenCV's pixel centres (taken as they are); ``resolution: [width, height]``. Other
    fields (``T_cn_cnm1``, ``T_cam_imu``, ``timeshift_cam_imu``, ``rostopic``,
    ``cam_overlaps``, ...) are ignored. See :func:`read_yaml` for the parameters.
    """
    data = _yaml_document(text, source)
    if _yaml_kind(data) != "kalibr":
        raise CameraError(f"{source}: not a Kalibr camera file (no camN with camera_model and intrinsics)")
    return _kalibr(data, source, select)


def _kalibr(data: dict, source: str, select: Optional[str]) -> Camera:
    entries = [(None, data)] if "intrinsics" in data or "camera_model" in data \
        else [(str(key), value) for key, value in data.items()]
    name, cam = _select(entries, select, source)
    where, label = _labels(source, name, select)
    if not isinstance(cam, dict):
        raise CameraError(f"{where}: must be a mapping of camera fields, got {_describe(cam)}")
    projection = _text(cam, "camera_model", where)
    if projection != "pinhole":
        raise CameraError(f"{where}: Kalibr camera_model {projection!r} is not supported (only pinhole, with "
                          f"radtan, equidistant or none; omni, eucm and ds have no OpenCV equivalent)")
    distortion = _text(cam, "distortion_model", where)
    if distortion not in KALIBR_DISTORTIONS:
        raise CameraError(f"{where}: Kalibr distortion_model {distortion!r} is not supported (radtan, "
                          f"equidistant or none)")
    model, count = KALIBR_DISTORTIONS[distortion]
    fu, fv, pu, pv = _floats(_required(cam, "intrinsics", where), "intrinsics", where, (4,))
    coeffs = cam.get("distortion_coeffs", []) if count == 0 else _required(cam, "distortion_coeffs", where)
    if count == 0 and coeffs not in ([], None):
        raise CameraError(f"{where}: distortion_model none has no distortion_coeffs, got {_describe(coeffs)}")
    coeffs = [] if coeffs is None else coeffs
    dist = _floats(coeffs, "distortion_coeffs", where, (count,))
    width, height = _resolution(_required(cam, "resolution", where), where)
    dist = dist if dist.size else np.zeros(4)
    return Camera(_matrix_k(fu, fv, pu, pv), dist, width, height, None, label, model=model)


def _resolution(value, where: str) -> tuple[int, int]:
    if not isinstance(value, list) or len(value) != 2:
        raise CameraError(f"{where}: 'resolution' must be [width, height] in pixels, got {_describe(value)}")
    return _int(value[0], "resolution[0]", where), _int(value[1], "resolution[1]", where)


def read_ros(text: str, source: str = "camera_info.yaml", select: Optional[str] = None) -> Camera:
    """Intrinsics from a ROS camera_info YAML: the file camera_calibration /
    camera_calibration_parsers write (``image_width``, ``image_height``, ``camera_name``,
    ``camera_matrix``, ``distortion_model``, ``distortion_coefficients``, ...) or a
    sensor_msgs/CameraInfo message dumped by ``rostopic echo`` (``K``, ``D``) or ``ros2 topic
    echo`` (``k``, ``d``); of a dump with several messages the first is read.

    ``plumb_bob`` (4 or 5) and ``rational_polynomial`` (8, 12 or 14) are OpenCV's pinhole
    coefficients, ``equidistant`` (4) those of ``cv2.fisheye``; K is the raw (distorted)
    image's in OpenCV's pixel convention, taken as it is. ``rectification_matrix`` and
    ``projection_matrix`` (the rectified image) are not used. Refused: an uncalibrated
    camera (K all zero), binning, or a region of interest smaller than the image. See
    :func:`read_yaml` for the parameters.
    """
    data = _yaml_document(text, source)
    kind = _yaml_kind(data)
    if kind not in ("ros", "ros_message"):
        raise CameraError(f"{source}: not a ROS camera_info file (no camera_matrix, nor k and width)")
    return _ros(data, kind, source, select)


def _ros(data: dict, kind: str, source: str, select: Optional[str]) -> Camera:
    name = data.get("camera_name") if isinstance(data.get("camera_name"), str) else None
    _select([(name, data)], select, source)
    where, label = _labels(source, None, select)
    if kind == "ros":
        width = _int(_required(data, "image_width", where), "image_width", where)
        height = _int(_required(data, "image_height", where), "image_height", where)
        K = _ros_matrix(data, "camera_matrix", where, (9,))
        dist = _ros_matrix(data, "distortion_coefficients", where, None) if "distortion_coefficients" in data \
            else np.zeros(0)
    else:
        width = _int(_required(data, "width", where), "width", where)
        height = _int(_required(data, "height", where), "height", where)
        k_key, d_key = ("k" if "k" in data else "K"), ("d" if "d" in data else "D")
        K = _floats(_required(data, k_key, where), k_key, where, (9,))
        dist = _floats(data.get(d_key) or [], d_key, where)
    _ros_full_frame(data, width, height, where)
    if not np.any(K):
        raise CameraError(f"{where}: the camera matrix is all zero (an uncalibrated camera in ROS)")
    default = "plumb_bob" if kind == "ros" else None  # camera_calibration_parsers assume plumb_bob
    distortion = _text(data, "distortion_model", where, default=default)
    return _ros_camera(K.reshape(3, 3), distortion, dist, width, height, label, where)


def _ros_matrix(data: dict, field: str, where: str, sizes: Optional[Sequence[int]]) -> np.ndarray:
    """``{rows, cols, data}`` of camera_calibration's YAML, as a flat array."""
    node = _required(data, field, where)
    if not isinstance(node, dict):
        raise CameraError(f"{where}: '{field}' must be a mapping with rows, cols and data, got {_describe(node)}")
    rows = _int(_required(node, "rows", f"{where}: {field}"), "rows", f"{where}: {field}", 0, 64)
    cols = _int(_required(node, "cols", f"{where}: {field}"), "cols", f"{where}: {field}", 0, 64)
    if sizes is not None and rows * cols not in sizes:
        raise CameraError(f"{where}: '{field}' must be 3x3, got {rows}x{cols}")
    values = _floats(node.get("data", []), f"{field}.data", where, (rows * cols,))
    return values


def _ros_full_frame(data: dict, width: int, height: int, where: str) -> None:
    """Refuse binning and a region of interest: the intrinsics are then those of the full,
    unbinned sensor, not of the images."""
    for field in ("binning_x", "binning_y"):
        if data.get(field) is not None and _int(data[field], field, where, 0, 10**6) > 1:
            raise CameraError(f"{where}: '{field}' is {data[field]}: the intrinsics are those of the unbinned "
                              f"sensor (binned images are not supported; rescale the camera instead)")
    roi = data.get("roi")
    if roi is None:
        return
    if not isinstance(roi, dict):
        raise CameraError(f"{where}: 'roi' must be a mapping, got {_describe(roi)}")
    x, y, w, h = (_int(roi.get(k) or 0, f"roi.{k}", where, 0, 10**6) for k in ("x_offset", "y_offset", "width",
                                                                                    "height"))
    if x or y or w not in (0, width) or h not in (0, height):
        raise CameraError(f"{where}: 'roi' ({w}x{h} at {x}, {y}) is a window of the {width}x{height} image: "
                          f"only full-frame calibrations are supported")


def _ros_camera(K: np.ndarray, distortion: str, dist: np.ndarray, width: int, height: int, label: str,
                where: str) -> Camera:
    if distortion in ("", None) and not dist.size:
        distortion = "plumb_bob"
    if distortion not in ROS_DISTORTIONS:
        raise CameraError(f"{where}: ROS distortion_model {distortion!r} is not supported (plumb_bob, "
                          f"rational_polynomial or equidistant)")
    model, sizes = ROS_DISTORTIONS[distortion]
    if dist.size == 0:
        dist = np.zeros(sizes[0])
    elif dist.size not in sizes:
        raise CameraError(f"{where}: distortion_model {distortion} has {_alternatives(sizes)} coefficients, "
                          f"got {dist.size}")
    return Camera(K, dist, width, height, None, label, model=model)


# ---------------------------------------------------------------- COLMAP


def read_colmap(text: str, source: str = "cameras.txt", select: Optional[str] = None) -> Camera:
    """Intrinsics from COLMAP's ``cameras.txt`` (``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``,
    ``#`` comments).

    The models of :data:`COLMAP_MODELS` are read (they equal OpenCV's pinhole or fisheye
    model exactly; others are refused). COLMAP's principal point counts from the top-left
    pixel's corner: ``cx = cx_colmap - 0.5``, ``cy = cy_colmap - 0.5`` px.

    Parameters
    ----------
    text : str
        The file's text.
    source : str
        The file's name, for messages and ``Camera.source``.
    select : str, optional
        The ``CAMERA_ID`` to take; needed when the file holds several cameras.

    Returns
    -------
    Camera
    """
    entries = _colmap_lines(text, source)
    if select is not None and _WHOLE_TEXT.match(select.strip()):
        select = str(int(select))
    name, (model, width, height, params, line_no) = _select(entries, select, source)
    where = f"{source}: line {line_no}: camera {name}"
    return _colmap_camera(model, width, height, params, where, f"{source}#{name}" if select is not None else source)


def _colmap_lines(text: str, source: str) -> list:
    """``(camera id, (MODEL, width, height, params, line number))`` of each camera line."""
    entries, seen = [], set()
    for line_no, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{source}: line {line_no}"
        tokens = line.split()
        if len(tokens) < 4:
            raise CameraError(f"{where}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...', got {_describe(line)}")
        camera_id = str(_token_int(tokens[0], "CAMERA_ID", where, 0, 2**32 - 1))
        if camera_id in seen:
            raise CameraError(f"{where}: camera {camera_id} is listed twice")
        seen.add(camera_id)
        width, height = _token_int(tokens[2], "WIDTH", where), _token_int(tokens[3], "HEIGHT", where)
        if len(tokens) > 4 + 16:
            raise CameraError(f"{where}: {len(tokens) - 4} parameters are more than any COLMAP model has")
        params = [_token_float(t, f"PARAMS[{i}]", where) for i, t in enumerate(tokens[4:])]
        entries.append((camera_id, (tokens[1], width, height, params, line_no)))
    return entries


def _token_int(token: str, field: str, where: str, low: int = 1, high: int = MAX_SIZE_PX) -> int:
    if not _WHOLE_TEXT.match(token) or not low <= int(token) <= high:
        raise CameraError(f"{where}: {field} must be a whole number in [{low}, {high}], got {_describe(token)}")
    return int(token)


def _token_float(token: str, field: str, where: str) -> float:
    if not _FLOAT_TEXT.match(token) or not math.isfinite(float(token)):
        raise CameraError(f"{where}: {field} must be a finite number, got {_describe(token)}")
    return float(token)


def _colmap_camera(name: str, width: int, height: int, params: list, where: str, label: str) -> Camera:
    if name not in COLMAP_MODELS:
        raise CameraError(f"{where}: COLMAP model {name!r} is not supported (only those equal to OpenCV's: "
                          f"{', '.join(COLMAP_MODELS)})")
    model, n_focal, n_extra = COLMAP_MODELS[name]
    if len(params) != n_focal + 2 + n_extra:
        raise CameraError(f"{where}: {name} has {n_focal + 2 + n_extra} parameters, got {len(params)}")
    fx, fy = (params[0], params[0]) if n_focal == 1 else (params[0], params[1])
    cx, cy = params[n_focal] - COLMAP_PIXEL_OFFSET, params[n_focal + 1] - COLMAP_PIXEL_OFFSET
    extra = np.array(params[n_focal + 2:], dtype=float)
    dist = _padded(extra, 4) if model == "fisheye" else _padded(extra, 5)
    return Camera(_matrix_k(fx, fy, cx, cy), dist, width, height, None, label, model=model)


# ---------------------------------------------------------------- writers


def _num(value: float) -> str:
    """The shortest decimal that reads back as the same double in PyYAML (YAML 1.1 wants a
    dot: ``1.0e-05``, not ``1e-05``), yaml-cpp, OpenCV, COLMAP and JSON."""
    text = repr(float(value))
    if "e" in text and "." not in text:
        mantissa, exponent = text.split("e")
        text = f"{mantissa}.0e{exponent}"
    return text


def _nums(values) -> str:
    return ", ".join(_num(v) for v in np.ravel(values))


def _scalar(text: str) -> str:
    """A YAML scalar for a name: plain if safe, else double-quoted (JSON quoting is valid YAML)."""
    return text if _PLAIN_SCALAR.match(text) and text.lower() not in ("true", "false", "null", "yes", "no", "on",
                                                                        "off", "~") else json.dumps(text)


def _sized(camera: Camera, fmt: str) -> None:
    if not (camera.width > 0 and camera.height > 0):
        raise CameraError(f"{camera.source or 'camera'}: {fmt} needs the image size, which is unknown (0 x 0)")


def _unskewed(camera: Camera, fmt: str) -> None:
    if camera.K[0, 1] != 0:
        raise CameraError(f"{camera.source or 'camera'}: {fmt} has no skew, but K[0][1] = {camera.K[0, 1]:g}")


def _cameras(camera: Union[Camera, Sequence[Camera]]) -> list:
    cameras = [camera] if isinstance(camera, Camera) else list(camera)
    if not cameras or not all(isinstance(c, Camera) for c in cameras):
        raise CameraError(f"expected a Camera or a sequence of them, got {_describe(camera)}")
    return cameras


def to_kalibr(camera: Union[Camera, Sequence[Camera]], rostopic: Optional[str] = None) -> str:
    """Kalibr camchain YAML (``cam0``, ``cam1``, ... in the order given; the keys sorted as
    Kalibr writes them).

    Parameters
    ----------
    camera : Camera or sequence of Camera
        Pinhole with at most ``k1 k2 p1 p2`` (written ``radtan``), or fisheye (written
        ``equidistant``); no skew.
    rostopic : str, optional
        ``rostopic`` of every camera, with ``{i}`` replaced by its index (e.g.
        ``"/cam{i}/image_raw"``); Kalibr's own tools want one. Omitted when None.

    Returns
    -------
    str
    """
    lines = []
    for i, cam in enumerate(_cameras(camera)):
        _sized(cam, "Kalibr")
        _unskewed(cam, "Kalibr")
        if cam.model == "fisheye":
            distortion, coeffs = "equidistant", cam.dist
        elif np.any(cam.dist[4:] != 0):
            raise CameraError(f"{cam.source or 'camera'}: Kalibr's radtan holds k1 k2 p1 p2 only, but the camera "
                              f"has k3.. = {cam.dist[4:].tolist()}")
        else:
            distortion, coeffs = "radtan", cam.dist[:4]
        lines += [f"cam{i}:", "  camera_model: pinhole", f"  distortion_coeffs: [{_nums(coeffs)}]",
                  f"  distortion_model: {distortion}", f"  intrinsics: [{_nums([cam.fx, cam.fy, cam.cx, cam.cy])}]",
                  f"  resolution: [{cam.width}, {cam.height}]"]
        if rostopic is not None:
            lines.append(f"  rostopic: {_scalar(rostopic.replace('{i}', str(i)))}")
    return "\n".join(lines) + "\n"


def _colmap_model(cam: Camera) -> tuple[str, list]:
    """The smallest COLMAP model that holds ``cam`` exactly, and its parameters (COLMAP's
    pixel convention)."""
    _unskewed(cam, "COLMAP")
    cx, cy = cam.cx + COLMAP_PIXEL_OFFSET, cam.cy + COLMAP_PIXEL_OFFSET
    if cam.model == "fisheye":
        return "OPENCV_FISHEYE", [cam.fx, cam.fy, cx, cy, *cam.dist]
    d = _padded(cam.dist, 8)
    if np.any(d[8:] != 0):
        raise CameraError(f"{cam.source or 'camera'}: COLMAP has no thin-prism or tilted pinhole model "
                          f"(s1..s4, tx, ty = {d[8:].tolist()})")
    k1, k2, p1, p2 = d[:4]
    if np.any(d[4:8] != 0):
        return "FULL_OPENCV", [cam.fx, cam.fy, cx, cy, *d[:8]]
    if p1 or p2 or (cam.fx != cam.fy and (k1 or k2)):
        return "OPENCV", [cam.fx, cam.fy, cx, cy, k1, k2, p1, p2]
    if cam.fx != cam.fy:
        return "PINHOLE", [cam.fx, cam.fy, cx, cy]
    if k2:
        return "RADIAL", [cam.fx, cx, cy, k1, k2]
    if k1:
        return "SIMPLE_RADIAL", [cam.fx, cx, cy, k1]
    return "SIMPLE_PINHOLE", [cam.fx, cx, cy]


def to_colmap(camera: Union[Camera, Sequence[Camera]], camera_id: int = 1) -> str:
    """COLMAP ``cameras.txt``, with COLMAP's three-line header.

    Parameters
    ----------
    camera : Camera or sequence of Camera
        Written with the smallest exact model (SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL,
        RADIAL, OPENCV, FULL_OPENCV; fisheye: OPENCV_FISHEYE) and the principal point moved
        to COLMAP's convention (+0.5 px). Refused: skew, thin-prism or tilt coefficients.
    camera_id : int
        ``CAMERA_ID`` of the first camera; the next ones count up.

    Returns
    -------
    str
    """
    cameras = _cameras(camera)
    lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(cameras)}"]
    for i, cam in enumerate(cameras):
        _sized(cam, "COLMAP")
        name, params = _colmap_model(cam)
        lines.append(" ".join([str(int(camera_id) + i), name, str(cam.width), str(cam.height),
                               *(_num(p) for p in params)]))
    return "\n".join(lines) + "\n"


def _ros_distortion(cam: Camera) -> tuple[str, np.ndarray]:
    """ROS distortion_model and coefficients: the shortest of 5, 8, 12, 14 that holds all."""
    if cam.model == "fisheye":
        return "equidistant", cam.dist
    nonzero = np.flatnonzero(cam.dist)
    used = int(nonzero[-1]) + 1 if nonzero.size else 0
    size = next(n for n in (5, 8, 12, 14) if used <= n)
    return ("plumb_bob" if size == 5 else "rational_polynomial"), _padded(cam.dist[:size], size)


def _ros_block(name: str, rows: int, cols: int, values) -> list:
    return [f"{name}:", f"  rows: {rows}", f"  cols: {cols}", f"  data: [{_nums(values)}]"]


def to_ros(camera: Camera, camera_name: str = "camera") -> str:
    """ROS camera_info YAML in camera_calibration's layout (``ost.yaml``).

    Parameters
    ----------
    camera : Camera
        Pinhole (``plumb_bob`` when at most 5 coefficients are non-zero, else
        ``rational_polynomial``) or fisheye (``equidistant``).
    camera_name : str
        ``camera_name`` of the file.

    Returns
    -------
    str
        With ``rectification_matrix`` = I and ``projection_matrix`` = ``[K | 0]`` (a
        monocular camera).
    """
    _sized(camera, "ROS camera_info")
    distortion, coeffs = _ros_distortion(camera)
    P = np.hstack([camera.K, np.zeros((3, 1))])
    lines = [f"image_width: {camera.width}", f"image_height: {camera.height}", f"camera_name: {_scalar(camera_name)}",
             *_ros_block("camera_matrix", 3, 3, camera.K), f"distortion_model: {distortion}",
             *_ros_block("distortion_coefficients", 1, len(coeffs), coeffs),
             *_ros_block("rectification_matrix", 3, 3, np.eye(3)), *_ros_block("projection_matrix", 3, 4, P)]
    return "\n".join(lines) + "\n"


def _opencv_block(name: str, rows: int, cols: int, values) -> list:
    return [f"{name}: !!opencv-matrix", f"   rows: {rows}", f"   cols: {cols}", "   dt: d",
            f"   data: [ {_nums(values)} ]"]


def to_opencv_yaml(camera: Camera) -> str:
    """OpenCV FileStorage YAML (``%YAML:1.0``) in the layout of OpenCV's calibration sample:
    ``image_width``, ``image_height``, ``camera_matrix`` and ``distortion_coefficients`` as
    ``!!opencv-matrix``.

    Pinhole cameras only: the layout has no model field, so a fisheye camera would read
    back as a pinhole one (refused).
    """
    _sized(camera, "OpenCV FileStorage")
    if camera.model != "pinhole":
        raise CameraError(f"{camera.source or 'camera'}: an OpenCV FileStorage calibration has no model field; "
                          f"a {camera.model} camera would read back as pinhole (write camera.json or ROS YAML)")
    lines = ["%YAML:1.0", "---", f"image_width: {camera.width}", f"image_height: {camera.height}",
             *_opencv_block("camera_matrix", 3, 3, camera.K),
             *_opencv_block("distortion_coefficients", 1, camera.dist.size, camera.dist)]
    return "\n".join(lines) + "\n"


def to_json(camera: Camera) -> str:
    """flowmotion's camera.json: ``model``, ``K`` (3x3), ``dist``, ``width``, ``height`` (and
    ``fps`` when known)."""
    data = {"model": camera.model, "K": camera.K.tolist(), "dist": camera.dist.tolist(), "width": camera.width,
            "height": camera.height}
    if camera.fps is not None:
        data["fps"] = camera.fps
    if camera.focal_sigma_px is not None:  # estimated from a clip (--camera auto): readers ignore it
        data["f_sigma_px"] = camera.focal_sigma_px
    # One line per key (K's rows on one line each): readable, and exact (json writes repr floats)
    lines = []
    for key, value in data.items():
        if key == "K":
            rows = ",\n        ".join(json.dumps(row) for row in value)
            lines.append(f'  "K": [{rows}]')
        else:
            lines.append(f"  {json.dumps(key)}: {json.dumps(value)}")
    return "{\n" + ",\n".join(lines) + "\n}\n"
