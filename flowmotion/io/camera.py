"""Camera files and the cameras a run assumes: loading (JSON, OpenCV FileStorage, Kalibr camchain,
COLMAP cameras.txt, ROS camera_info - the last three in :mod:`flowmotion.io.calibration_formats`),
intrinsics from flags, an assumed field of view. The model itself (:class:`Camera`: rescaling,
turning by quarter turns, pixel <-> normalized conversion with the lens distortion removed from
points) is :mod:`flowmotion.io.camera_model`'s, re-exported here."""

from __future__ import annotations

import json
import os
import math
import numbers
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..errors import CameraError
from .calibration_formats import detect_format, looks_opencv_yaml, read_colmap, read_yaml
from .camera_model import (CAMERA_MODELS, FISHEYE_DIST_SIZES, MAX_DISTORTION, MAX_FOCAL_PX, MAX_FPS, MAX_SIZE_PX,
                           MODEL_ALIASES, PINHOLE_DIST_SIZES, Camera, camera_model, quarter_turn_matrix)

__all__ = ["Camera", "CameraError", "load_camera", "camera_from_flags", "assumed_camera", "DEFAULT_HFOV_DEG",
           "CAMERA_MODELS", "quarter_turn_matrix", "looks_opencv_yaml", "camera_model", "MODEL_ALIASES", "MAX_SIZE_PX",
           "MAX_FPS", "MAX_FOCAL_PX", "MAX_DISTORTION", "PINHOLE_DIST_SIZES", "FISHEYE_DIST_SIZES"]

DEFAULT_HFOV_DEG = 60.0  # horizontal field of view assumed when no camera is given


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
