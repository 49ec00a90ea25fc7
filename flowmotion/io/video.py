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

from ..errors import SourceError, TimestampsError, TruncatedInputError

__all__ = ["Frame", "SourceInfo", "SourceError", "TruncatedInputError", "open_source", "probe_source",
           "IMAGE_SUFFIXES", "MIN_SIZE_PX", "read_timestamps", "truncation_tolerance"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp", ".exr")


MIN_SIZE_PX = 32  # smaller frames are below what DIS's pyramid and the region grid need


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
    source_size: Optional[tuple] = None  # (width, height) as stored, when frames are resized

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def _natural_key(path: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", Path(path).name)]


def _image_list(path: str) -> Optional[list[str]]:
    p = Path(path)
    if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES:
        return [path]  # one image: a sequence of one frame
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


def _printable(path: str) -> str:
    return path.encode("utf-8", "backslashreplace").decode("utf-8") if _undecodable(path) else path


def _undecodable(path: str) -> bool:
    try:
        path.encode("utf-8")
        return False
    except UnicodeEncodeError:
        return True


def _check_size(path: str, width: int, height: int) -> None:
    if width < MIN_SIZE_PX or height < MIN_SIZE_PX:
        raise SourceError(f"{path}: frames of {width}x{height} are too small (at least {MIN_SIZE_PX}x{MIN_SIZE_PX})")


def probe_source(path, fps: Optional[float] = None) -> SourceInfo:
    """What flowmotion sees in a video or image sequence, without decoding it all.

    Raises :class:`SourceError` for an input that cannot be read (missing, not a video, no
    decodable frame, a name OpenCV cannot take, frames smaller than ``MIN_SIZE_PX``).
    """
    import cv2

    path = str(path)
    if _undecodable(path):  # OpenCV's FFmpeg backend crashes on names that are not UTF-8
        raise SourceError(f"{_printable(path)}: the file name is not valid UTF-8; rename the file")
    images = _image_list(path)
    if images is not None:
        if not images:
            raise SourceError(f"no images ({', '.join(IMAGE_SUFFIXES[:4])}, ...) in {path}")
        bad = next((f for f in images if _undecodable(f)), None)
        if bad is not None:
            raise SourceError(f"{_printable(bad)}: the file name is not valid UTF-8; rename the file")
        first = cv2.imread(images[0], cv2.IMREAD_UNCHANGED)
        if first is None:
            raise SourceError(f"cannot read image {images[0]}")
        _check_size(images[0], first.shape[1], first.shape[0])
        n = len(images)
        return SourceInfo(path, "images", first.shape[1], first.shape[0], fps, n, Path(images[0]).suffix.lstrip("."),
                          (n / fps) if fps else None)
    p = Path(path)
    if not p.exists():
        raise SourceError(f"input not found: {path}")
    if p.is_dir():
        raise SourceError(f"{path}: a folder without images ({', '.join(IMAGE_SUFFIXES[:4])}, ...)")
    try:
        with open(p, "rb") as fh:
            fh.read(1)
    except OSError as exc:
        raise SourceError(f"cannot read {path}: {exc.strerror or exc}") from None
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
        if not ok or frame is None:
            raise SourceError(f"{path}: no frame could be decoded")
        height, width = frame.shape[:2]
        _check_size(path, width, height)
    finally:
        cap.release()
    if vfps is not None and not (np.isfinite(vfps) and 0 < vfps <= 100_000):
        vfps = None
    if n is not None and n < 0:
        n = None
    use_fps = fps or vfps
    return SourceInfo(path, "video", width, height, use_fps, n, codec, (n / use_fps) if (n and use_fps) else None)


def read_timestamps(path) -> list[float]:
    """Times (s) of the input's frames from a text file: one line per frame, the time in
    the last column (``frame_times.txt``, a TUM-style file, CSV); ``#`` comments and a
    header line are skipped. Raises :class:`TimestampsError` naming the line.
    """
    from .textfile import read_text

    path = Path(path)
    text = read_text(path, TimestampsError, "timestamps: one time in seconds per line")
    times = []
    for number, line in enumerate(text.splitlines(), 1):
        parts = line.replace(",", " ").split()
        if not parts or parts[0].startswith("#"):
            continue
        try:
            times.append(float(parts[-1]))
        except ValueError:
            if not times:  # a header line
                continue
            raise TimestampsError(f"{path}, line {number}: {parts[-1]!r} is not a time in seconds") from None
    if not times:
        raise TimestampsError(f"{path}: no times (one time in seconds per line, the last column)")
    return times


def truncation_tolerance(declared: int) -> int:
    """Frames a video may fall short of its container's count and still be whole: one.

    Containers that store no frame count (Matroska, WebM) have it estimated by OpenCV from the
    duration and the frame rate; measured exact on the FFV1, VP9 and MJPEG files ``flowmotion
    synth`` writes and on the shared sequences. A stream one frame short is taken as whole (an
    estimate rounded up); two or more is a cut or corrupt stream.
    """
    return 1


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
    times = None
    if timestamps is not None:
        try:
            times = np.asarray(timestamps, dtype=float).ravel()
        except (TypeError, ValueError):
            raise TimestampsError("timestamps must be numbers (seconds)") from None
        if not np.all(np.isfinite(times)):
            raise TimestampsError("timestamps must be finite")
        if np.any(np.diff(times) <= 0):
            k = int(np.argmax(np.diff(times) <= 0))
            raise TimestampsError(f"timestamps must increase: frame {k + 1} at {times[k + 1]!r} s "
                                  f"after frame {k} at {times[k]!r} s")
        needed = info.n_frames if end is None or info.n_frames is None else min(end, info.n_frames)
        slack = 0 if info.kind == "images" or needed is None else truncation_tolerance(needed)
        if needed is not None and len(times) < needed - slack:
            raise TimestampsError(f"{len(times)} timestamps for {needed} frames")
    if info.fps is None and times is None:
        raise SourceError(f"{path} has no time base: pass --fps (or timestamps)")
    if info.n_frames is not None and start >= info.n_frames:
        raise SourceError(f"{path}: --start {start} is beyond the input's {info.n_frames} frames")
    size = (info.width, info.height)
    if resize is not None:
        info = SourceInfo(info.path, info.kind, int(resize[0]), int(resize[1]), info.fps, info.n_frames, info.codec,
                          info.duration, size)

    def time_of(i: int) -> float:
        if times is not None:
            if i >= len(times):
                raise TimestampsError(f"no timestamp for frame {i} (only {len(times)} given)")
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
                if (image.shape[1], image.shape[0]) != (size[0], size[1]):
                    raise SourceError(f"{images[i]} is {image.shape[1]}x{image.shape[0]}, the sequence's first "
                                      f"image {size[0]}x{size[1]}")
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
            pending = None  # one frame held back: the last frame before a break may be damaged
            while end is None or i < end:
                ok = cap.grab()
                if not ok:
                    break
                if i >= start and (i - start) % stride == 0:
                    ok, image = cap.retrieve()
                    if not ok or image is None:
                        break
                    if (image.shape[1], image.shape[0]) != (size[0], size[1]):
                        raise SourceError(f"{path}: frame {i} is {image.shape[1]}x{image.shape[0]}, "
                                          f"the first {size[0]}x{size[1]}")
                    if pending is not None:
                        yield pending
                    pending = prepare(i, image)
                i += 1
        finally:
            cap.release()
        declared = info.n_frames
        # Frames that must be there: the container's count, less what its estimate may be off
        # by (near the end only: a range that ends earlier needs every frame before its end).
        need = None if declared is None else declared - truncation_tolerance(declared)
        if need is not None and end is not None:
            need = min(end, need)
        if need is not None and i < need:
            raise TruncatedInputError(f"{path}: the stream ended at frame {i} of the {declared} its container "
                                      f"declares (cut or corrupt); the pairs before frame {i - 1} are written "
                                      f"(the last decoded frame may be damaged and is not used)")
        if pending is not None:
            yield pending

    return info, frames()
