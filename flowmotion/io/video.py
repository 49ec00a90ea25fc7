"""Frame sources: video files OpenCV decodes and image sequences (folder or glob).

Frames are decoded once, converted to 8-bit gray once, and handed out as
:class:`Frame` (index in the input, time in seconds, gray image, optional colour image).
"""

from __future__ import annotations

import glob
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

__all__ = ["Frame", "SourceInfo", "SourceError", "open_source", "probe_source", "IMAGE_SUFFIXES"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp", ".exr")


class SourceError(ValueError):
    """An input that cannot be read as video or image sequence."""


@dataclass(frozen=True)
class Frame:
    index: int  # frame number in the input (before stride)
    time: float  # seconds
    gray: np.ndarray  # (H, W) uint8
    color: Optional[np.ndarray] = None  # (H, W, 3) uint8 BGR, when kept


@dataclass(frozen=True)
class SourceInfo:
    path: str
    kind: str  # "video" or "images"
    width: int
    height: int
    fps: Optional[float]
    n_frames: Optional[int]
    codec: Optional[str]
    duration: Optional[float]

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def _natural_key(path: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", Path(path).name)]


def _image_list(path: str) -> Optional[list[str]]:
    p = Path(path)
    if p.is_dir():
        files = [str(f) for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES]
    elif any(ch in path for ch in "*?["):
        files = [f for f in glob.glob(path) if Path(f).suffix.lower() in IMAGE_SUFFIXES]
    else:
        return None
    return sorted(files, key=_natural_key)


def _fourcc(code: float) -> Optional[str]:
    c = int(code)
    if c <= 0:
        return None
    s = "".join(chr((c >> (8 * i)) & 0xFF) for i in range(4))
    return s if s.isprintable() else None


def probe_source(path, fps: Optional[float] = None) -> SourceInfo:
    """What flowmotion sees in a video or image sequence, without decoding it all."""
    import cv2

    path = str(path)
    images = _image_list(path)
    if images is not None:
        if not images:
            raise SourceError(f"no images ({', '.join(IMAGE_SUFFIXES[:4])}, ...) in {path}")
        first = cv2.imread(images[0], cv2.IMREAD_UNCHANGED)
        if first is None:
            raise SourceError(f"cannot read image {images[0]}")
        n = len(images)
        return SourceInfo(path, "images", first.shape[1], first.shape[0], fps, n, Path(images[0]).suffix.lstrip("."),
                          (n / fps) if fps else None)
    if not Path(path).exists():
        raise SourceError(f"input not found: {path}")
    cap = cv2.VideoCapture(path)
    try:
        if not cap.isOpened():
            raise SourceError(f"OpenCV cannot open {path} as a video (unsupported container or codec)")
        width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        vfps = cap.get(cv2.CAP_PROP_FPS) or None
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None
        codec = _fourcc(cap.get(cv2.CAP_PROP_FOURCC))
        ok, frame = cap.read()
        if not ok:
            raise SourceError(f"{path}: no frame could be decoded")
        height, width = frame.shape[:2]
    finally:
        cap.release()
    use_fps = fps or vfps
    return SourceInfo(path, "video", width, height, use_fps, n, codec, (n / use_fps) if (n and use_fps) else None)


def _to_gray(image: np.ndarray) -> np.ndarray:
    import cv2

    if image.dtype != np.uint8:
        scale = 255.0 / max(float(np.iinfo(image.dtype).max) if image.dtype.kind in "ui" else float(image.max()), 1.0)
        image = np.clip(image.astype(np.float32) * scale, 0, 255).astype(np.uint8)
    if image.ndim == 2:
        return image
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def open_source(path, *, fps: Optional[float] = None, start: int = 0, end: Optional[int] = None, stride: int = 1,
                resize: Optional[tuple[int, int]] = None, timestamps=None,
                keep_color: bool = False) -> tuple[SourceInfo, Iterator[Frame]]:
    """Open a video or image sequence; return its info and an iterator of frames.

    Parameters
    ----------
    path : str or Path
        A video file, a folder of images, or a glob (``"frames/*.png"``), sorted naturally.
    fps : float, optional
        Frame rate; overrides the video's. Required for image sequences without ``timestamps``.
    start, end, stride : int
        Frames ``start, start + stride, ...`` before ``end`` (exclusive), input numbering.
    resize : (width, height), optional
    timestamps : sequence of float, optional
        Time of every input frame in seconds (e.g. ``frame_times.txt``).
    keep_color : bool
        Also hand out the (resized) colour frame.
    """
    import cv2

    if stride < 1:
        raise SourceError("stride must be >= 1")
    if start < 0 or (end is not None and end <= start):
        raise SourceError("need 0 <= start < end")
    info = probe_source(path, fps)
    times = None if timestamps is None else np.asarray(timestamps, dtype=float)
    if info.fps is None and times is None:
        raise SourceError(f"{path} has no time base: pass --fps (or timestamps)")
    if resize is not None:
        info = SourceInfo(info.path, info.kind, int(resize[0]), int(resize[1]), info.fps, info.n_frames, info.codec,
                          info.duration)

    def time_of(i: int) -> float:
        if times is not None:
            if i >= len(times):
                raise SourceError(f"no timestamp for frame {i} (only {len(times)} given)")
            return float(times[i])
        return i / info.fps

    def prepare(i: int, image: np.ndarray) -> Frame:
        if resize is not None and (image.shape[1], image.shape[0]) != tuple(resize):
            image = cv2.resize(image, tuple(int(v) for v in resize), interpolation=cv2.INTER_AREA)
        color = None
        if keep_color:
            color = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
            if color.dtype != np.uint8:
                color = cv2.cvtColor(_to_gray(image), cv2.COLOR_GRAY2BGR)
            if color.shape[2] == 4:
                color = color[:, :, :3]
        return Frame(i, time_of(i), _to_gray(image), color)

    def frames() -> Iterator[Frame]:
        images = _image_list(str(path))
        if images is not None:
            stop = len(images) if end is None else min(end, len(images))
            for i in range(start, stop, stride):
                image = cv2.imread(images[i], cv2.IMREAD_UNCHANGED)
                if image is None:
                    raise SourceError(f"cannot read image {images[i]}")
                yield prepare(i, image)
            return
        cap = cv2.VideoCapture(str(path))
        try:
            i = 0
            if start > 0:
                cap.set(cv2.CAP_PROP_POS_FRAMES, start)
                got = int(cap.get(cv2.CAP_PROP_POS_FRAMES))
                if got == start:
                    i = start
            while end is None or i < end:
                ok = cap.grab()
                if not ok:
                    break
                if i >= start and (i - start) % stride == 0:
                    ok, image = cap.retrieve()
                    if not ok:
                        break
                    yield prepare(i, image)
                i += 1
        finally:
            cap.release()

    return info, frames()
