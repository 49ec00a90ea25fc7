"""Frame sources: video files OpenCV decodes and image sequences (folder or glob).

Frames are decoded once, converted to 8-bit gray once, and handed out as
:class:`Frame` (index in the input, time in seconds, gray image, optional colour image).

Times (docs/conventions.md, "Time"): a timestamps file, else an explicit frame rate, else
the container's presentation timestamps (every video: variable frame rate and dropped
frames come out as they are), else (image sequences) a frame rate from the camera file.

Orientation: a video's display-rotation tag (phones store portrait video as landscape
frames and a 90 degree tag) is read, and frames are handed out as stored (the sensor's
orientation, the one its calibration belongs to) unless ``orientation="display"``.
"""

from __future__ import annotations

import glob
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from ..config import DEFAULTS
from ..core._checks import check_bool, check_integer, check_real
from ..core._moved import into, moved_keywords
from ..errors import OptionsError, SourceError, TimestampsError, TruncatedInputError

__all__ = ["Frame", "SourceInfo", "SourceSpec", "SourceError", "TruncatedInputError", "open_source", "probe_source",
           "IMAGE_SUFFIXES", "MIN_SIZE_PX", "ORIENTATIONS", "read_timestamps", "truncation_tolerance",
           "snap_to_frame_grid", "frame_pairs"]

ORIENTATIONS = ("sensor", "display")  # frames as stored, or turned as the rotation tag says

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
    source_size: Optional[tuple] = None  # (width, height) before resizing, in the processed orientation
    rotation_tag_deg: int = 0  # the container's display rotation: displayed = stored turned clockwise by this
    orientation: str = DEFAULTS["orientation"]  # "sensor": frames as stored; "display": turned by rotation_tag_deg
    time_source: str = "frame rate"  # where frame times come from: timestamps, fps, container or frame rate
    stored_size: Optional[tuple] = None  # (width, height) of the frames as stored in the file

    @property
    def quarter_turns(self) -> int:
        """Clockwise quarter turns applied to the stored frames (0 in sensor orientation)."""
        return (self.rotation_tag_deg // 90) % 4 if self.orientation == "display" else 0

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def _source_images(path: str) -> Optional[list[str]]:
    """:func:`_image_list`, but None for a video named like an image (``clip.png`` that
    FFmpeg decodes and OpenCV's image reader does not): it is read as the video it is."""
    import cv2

    images = _image_list(path)
    if images == [path] and cv2.imread(path, cv2.IMREAD_UNCHANGED) is None and _is_video(path):
        return None
    return images


def _is_video(path: str) -> bool:
    """Whether FFmpeg (through OpenCV) decodes a frame of ``path``."""
    import cv2

    cap = cv2.VideoCapture(path)
    try:
        return bool(cap.isOpened() and cap.grab())
    finally:
        cap.release()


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


def _rotation_tag(cap) -> int:
    """The display rotation (0, 90, 180 or 270 degrees clockwise) an open capture's stream
    declares; other angles are rounded to a quarter turn."""
    import cv2

    try:
        deg = float(cap.get(cv2.CAP_PROP_ORIENTATION_META))
    except cv2.error:
        return 0
    if not np.isfinite(deg):
        return 0
    return int(round(deg / 90.0)) % 4 * 90


def _count_frames(path: str, limit: int) -> int:
    """Frames a video holds (decoded without conversion), counting up to ``limit``."""
    cap = _open_capture(path)
    n = 0
    try:
        while n < limit and cap.grab():
            n += 1
    finally:
        cap.release()
    return n


def _open_capture(path: str, threads: Optional[int] = None):
    """A capture that hands out frames as stored (OpenCV's automatic rotation off), decoding
    on ``threads`` FFmpeg threads (None: FFmpeg's choice, one per core)."""
    import cv2

    if threads is None:
        cap = cv2.VideoCapture(path)
    else:
        cap = cv2.VideoCapture(path, cv2.CAP_ANY, [cv2.CAP_PROP_N_THREADS, int(threads)])
        if not cap.isOpened():  # a backend that does not take the property: its own threads
            cap = cv2.VideoCapture(path)
    if cap.isOpened():
        cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 0)
    return cap


def snap_to_frame_grid(pts_s: float, fps: Optional[float]) -> float:
    """A container time (s) snapped to the nominal frame grid ``n / fps`` when it lies within
    the container's time resolution of a grid point, else as it is.

    Matroska and WebM store times in whole milliseconds (33, 67, 100 ms at 30 fps): without
    the snap every constant-rate clip would carry a +-1.5 % jitter in dt, hence in omega in
    rad/s. The tolerance is ``min(1 ms, 0.25 / fps)``: dropped frames keep their grid times
    (``n`` skips), times between grid points (a true variable frame rate) are kept.
    """
    if not fps or not np.isfinite(pts_s):
        return pts_s
    n = round(pts_s * fps)
    grid = n / fps
    return grid if abs(grid - pts_s) <= min(1e-3, 0.25 / fps) else pts_s


def probe_source(path, fps: Optional[float] = None, orientation: str = DEFAULTS["orientation"]) -> SourceInfo:
    """What flowmotion sees in a video or image sequence, without decoding it all.

    Parameters
    ----------
    path : str or Path
    fps : float, optional
        An explicit frame rate: frame times ``i / fps`` instead of the container's.
    orientation : {"sensor", "display"}
        Frames as stored, or turned as the container's rotation tag says.

    Raises :class:`SourceError` for an input that cannot be read (missing, not a video, no
    decodable frame, a name OpenCV cannot take, frames smaller than ``MIN_SIZE_PX``).
    """
    import cv2

    if orientation not in ORIENTATIONS:
        raise SourceError(f"orientation must be one of {', '.join(ORIENTATIONS)}, got {orientation!r}")
    path = str(path)
    if _undecodable(path):  # OpenCV's FFmpeg backend crashes on names that are not UTF-8
        raise SourceError(f"{_printable(path)}: the file name is not valid UTF-8; rename the file")
    images = _source_images(path)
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
        size = (first.shape[1], first.shape[0])
        return SourceInfo(path, "images", size[0], size[1], fps, n, Path(images[0]).suffix.lstrip("."),
                          (n / fps) if fps else None, time_source="fps" if fps else "frame rate", stored_size=size,
                          orientation=orientation)  # images carry no rotation tag: both are the same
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
    cap = _open_capture(path)
    try:
        if not cap.isOpened():
            raise SourceError(f"OpenCV cannot open {path} as a video (unsupported container or codec, or a file "
                              f"cut before its index: an MP4 whose 'moov' box is missing)")
        vfps = cap.get(cv2.CAP_PROP_FPS) or None
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None
        codec = _fourcc(cap.get(cv2.CAP_PROP_FOURCC))
        tag = _rotation_tag(cap)
        stamps = []
        for _ in range(2):  # the first two frames' container times tell whether there are any
            if not cap.grab():
                break
            stamps.append(cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0)
            if len(stamps) == 1:
                ok, frame = cap.retrieve()
                if not ok or frame is None:
                    raise SourceError(f"{path}: no frame could be decoded")
        if not stamps:
            raise SourceError(f"{path}: no frame could be decoded")
        height, width = frame.shape[:2]
        _check_size(path, width, height)
    finally:
        cap.release()
    if vfps is not None and not (np.isfinite(vfps) and 0 < vfps <= 100_000):
        vfps = None
    if n is not None and n < 0:
        n = None
    container_times = len(stamps) == 2 and all(np.isfinite(stamps)) and 0 <= stamps[0] < stamps[1]
    use_fps = fps or vfps
    time_source = "fps" if fps else ("container" if container_times else "frame rate")
    stored = (width, height)
    if orientation == "display" and tag in (90, 270):
        width, height = height, width
    return SourceInfo(path, "video", width, height, use_fps, n, codec, (n / vfps) if (n and vfps) else None,
                      rotation_tag_deg=tag, orientation=orientation, time_source=time_source, stored_size=stored)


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


@dataclass(frozen=True)
class SourceSpec:
    """How a run reads its input (:func:`open_source`), so that a part of it (a batch chunk:
    pairs ``[first_pair, end_pair)``) opens as the run would.

    Attributes
    ----------
    fps : float, optional
        An explicit frame rate (``--fps``): frame ``i`` at ``i / fps`` s, whatever the
        container says.
    fallback_fps : float, optional
        The frame rate used only when the input has no time base of its own (image sequences,
        a video without timestamps): a camera file's ``fps``.
    start, end, stride : int
        Frames ``start, start + stride, ...`` before ``end`` (exclusive; None: to the input's
        end), input numbering (decoding order of the file): ``--start``, ``--end``, ``--stride``.
    resize : (width, height), optional
        In the processed orientation.
    timestamps : sequence of float, optional
        Time of every input frame in seconds (``--timestamps``); overrides the rest.
    orientation : {"sensor", "display"}
        ``"sensor"`` (default): frames as stored in the file. ``"display"``: turned as the
        container's rotation tag says (what a player shows).
    keep_color : bool
        Also hand out the (resized) colour frame.
    decode_threads : int, optional
        Threads FFmpeg decodes a video on. None (default): FFmpeg's choice, one per core,
        which is fastest for one run alone. Fewer for processes that share the cores already
        (``flowmotion batch``'s tasks: :func:`flowmotion.batch.decode_threads`): FFmpeg's
        threads cost about a third more CPU per frame than one thread does. The frames do
        not depend on it.
    worker_threads_by_host : dict, optional
        A cluster's worker threads per host: FFmpeg then decodes on the cores they leave free
        (:func:`flowmotion.batch.decode_threads`; :func:`open_source` does not read it).
    """

    fps: Optional[float] = None
    fallback_fps: Optional[float] = None
    start: int = 0
    end: Optional[int] = None
    stride: int = 1
    resize: Optional[tuple] = None
    timestamps: Optional[tuple] = None
    orientation: str = DEFAULTS["orientation"]
    keep_color: bool = False
    decode_threads: Optional[int] = None
    worker_threads_by_host: Optional[dict] = field(default=None, compare=False)

    def __post_init__(self):
        """Each field checked where the spec is made, named in the message (OptionsError; a
        wrong type TypeError)."""
        check_real(self.fps, "fps", 0.0, lower_open=True, optional=True, error=OptionsError)
        check_real(self.fallback_fps, "fallback_fps", 0.0, lower_open=True, optional=True, error=OptionsError)
        check_integer(self.start, "start", 0, error=OptionsError)
        check_integer(self.end, "end", self.start + 1, optional=True, error=OptionsError)
        check_integer(self.stride, "stride", 1, error=OptionsError)
        check_integer(self.decode_threads, "decode_threads", 1, optional=True, error=OptionsError)
        check_bool(self.keep_color, "keep_color")
        if self.orientation not in ORIENTATIONS:
            raise OptionsError(f"orientation must be one of {', '.join(ORIENTATIONS)}, got {self.orientation!r}")
        if self.resize is not None:
            if not isinstance(self.resize, (tuple, list)) or len(self.resize) != 2:
                raise OptionsError(f"resize must be (width, height) in pixels, got {self.resize!r}")
            for name, value in zip(("resize width", "resize height"), self.resize):
                check_integer(value, name, MIN_SIZE_PX, 100_000, error=OptionsError)
            object.__setattr__(self, "resize", (int(self.resize[0]), int(self.resize[1])))
        if self.timestamps is not None:
            try:
                times = np.asarray(self.timestamps, dtype=float).ravel()
            except (TypeError, ValueError):
                raise TimestampsError("timestamps must be numbers (seconds)") from None
            object.__setattr__(self, "timestamps", tuple(times.tolist()))

    def open_pairs(self, path, first_pair: int, end_pair: int, decode_threads: Optional[int] = None):
        """:func:`open_source` for pairs ``[first_pair, end_pair)`` of the run: frames
        ``start + first_pair * stride`` on, and one frame beyond the last pair (used only if
        the stream goes on after it: :func:`open_source` holds the last frame before a break
        back, as in a whole run)."""
        start = self.start + first_pair * self.stride
        end = start + (end_pair - first_pair + 1) * self.stride + 1
        return open_source(path, replace(self, start=start, end=end, decode_threads=decode_threads or self.decode_threads))


DEFAULT_SOURCE = SourceSpec()


@moved_keywords(into("SourceSpec", ("fps", "start", "end", "stride", "resize", "timestamps", "keep_color", "fallback_fps",
                                     "orientation", "decode_threads"), "spec"))
def open_source(path, spec: SourceSpec = DEFAULT_SOURCE) -> tuple[SourceInfo, Iterator[Frame]]:
    """Open a video or image sequence; return its info and an iterator of frames.

    Parameters
    ----------
    path : str or Path
        A video file, a folder of images, or a glob (``"frames/*.png"``), sorted naturally.
    spec : SourceSpec
        Which frames, at which times, size and orientation (:class:`SourceSpec`).

    Notes
    -----
    A video's frame times are its presentation timestamps (``CAP_PROP_POS_MSEC``, relative
    to the stream's start) snapped to the nominal frame grid where they lie on it
    (:func:`snap_to_frame_grid`): a variable frame rate and dropped frames give the times the
    container holds. A seek (``start > 0``) is checked against them and replaced by reading
    from the first frame where it does not land on frame ``start`` (OpenCV seeks by
    ``start / fps``, which is not frame ``start`` of a variable-rate file).
    """
    if not isinstance(spec, SourceSpec):
        raise TypeError(f"spec must be a flowmotion.io.video.SourceSpec, got {type(spec).__name__}")
    fps, fallback_fps, start, end, stride = spec.fps, spec.fallback_fps, spec.start, spec.end, spec.stride  # checked
    info = probe_source(path, fps, spec.orientation)
    times = None
    if spec.timestamps is not None:
        times = _checked_timestamps(spec.timestamps, info, end, path)
        info = replace(info, time_source="timestamps")
    elif info.fps is None and fallback_fps:
        info = replace(info, fps=float(fallback_fps), time_source="frame rate",
                       duration=(info.n_frames / fallback_fps) if info.n_frames else None)
    if info.fps is None and times is None and info.time_source != "container":
        raise SourceError(f"{path} has no time base: pass --fps (or timestamps)")
    if info.n_frames is not None and start >= info.n_frames:
        raise SourceError(f"{path}: --start {start} is beyond the input's {info.n_frames} frames")
    stored = tuple(info.stored_size or (info.width, info.height))
    processed = (info.width, info.height)
    if spec.resize is not None:
        info = replace(info, width=int(spec.resize[0]), height=int(spec.resize[1]), source_size=processed)
    reader = _FrameReader(str(path), info, times, start, end, stride, spec.resize, spec.keep_color, spec.decode_threads,
                          stored)
    return info, reader.frames()


def _checked_timestamps(timestamps, info: "SourceInfo", end: Optional[int], path) -> np.ndarray:
    """``timestamps`` as seconds, refused unless finite, increasing and one per frame of the range."""
    try:
        times = np.asarray(timestamps, dtype=float).ravel()
    except (TypeError, ValueError):
        raise TimestampsError("timestamps must be numbers (seconds)") from None
    if not np.all(np.isfinite(times)):
        raise TimestampsError("timestamps must be finite")
    if np.any(np.diff(times) <= 0):
        k = int(np.argmax(np.diff(times) <= 0))
        raise TimestampsError(f"timestamps must increase: frame {k + 1} at {float(times[k + 1])!r} s "
                              f"after frame {k} at {float(times[k])!r} s")
    needed = info.n_frames if end is None or info.n_frames is None else min(end, info.n_frames)
    slack = 0 if info.kind == "images" or needed is None else truncation_tolerance(needed)
    if needed is not None and len(times) < needed - slack:
        # Matroska's count is an estimate (its duration times the nominal rate: too many for a
        # variable rate): count the frames before calling the file short of timestamps.
        needed = needed if info.kind == "images" else min(needed, _count_frames(str(path), needed))
        if len(times) < needed - slack:
            raise TimestampsError(f"{len(times)} timestamps for {needed} frames")
    return times


@dataclass
class _FrameReader:
    """The frames of an opened source (:func:`open_source`), decoded as they are asked for."""

    path: str
    info: "SourceInfo"  # as processed (after --resize)
    times: Optional[np.ndarray]  # the given timestamps (None: the container's, or the frame rate's)
    start: int
    end: Optional[int]
    stride: int
    resize: Optional[tuple]
    keep_color: bool
    decode_threads: Optional[int]
    stored: tuple  # the frames' size in the file

    def __post_init__(self):
        import cv2  # once per source, not per frame (the command line's help does not import it)

        self.cv2 = cv2
        self.container = self.info.time_source == "container"
        self.grid_fps = self.info.fps  # the container's nominal rate (the snap grid)
        self.tolerance = min(1e-3, 0.25 / self.grid_fps) if self.grid_fps else 1e-3

    def time_of(self, i: int, pts: Optional[float], previous: Optional[float]) -> float:
        times, path = self.times, self.path
        if times is not None:
            if i >= len(times):
                raise TimestampsError(f"no timestamp for frame {i} (only {len(times)} given)")
            return float(times[i])
        if not self.container:
            return i / self.info.fps
        t = snap_to_frame_grid(pts, self.grid_fps)
        if previous is not None and not t > previous:
            t = pts  # a true variable rate faster than the grid: the time as it is
        if previous is not None and not t > previous:
            raise TimestampsError(f"{path}: the container's time of frame {i} ({pts:.6f} s) does not come after "
                                  f"the previous frame's ({previous:.6f} s); pass --fps to use a constant "
                                  f"frame rate")
        return t

    def prepare(self, i: int, image: np.ndarray, t: float) -> Frame:
        cv2, turns, resize = self.cv2, self.info.quarter_turns, self.resize
        if turns:
            image = np.ascontiguousarray(np.rot90(image, -turns))  # clockwise, as cv2.rotate
        if resize is not None and (image.shape[1], image.shape[0]) != tuple(resize):
            image = cv2.resize(image, tuple(int(v) for v in resize), interpolation=cv2.INTER_AREA)
        color = None
        if self.keep_color:
            color = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
            if color.dtype != np.uint8:
                color = cv2.cvtColor(_to_gray(image), cv2.COLOR_GRAY2BGR)
            if color.shape[2] == 4:
                color = color[:, :, :3]
        return Frame(i, t, _to_gray(image), color)

    def seek(self, cap) -> tuple:
        """(capture, first frame number, whether that frame is grabbed already)."""
        import cv2

        start = self.start
        if start == 0:
            return cap, 0, False
        cap.set(cv2.CAP_PROP_POS_FRAMES, start)
        if int(cap.get(cv2.CAP_PROP_POS_FRAMES)) == start:
            if not self.container:
                return cap, start, False
            if cap.grab():
                pts = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
                if self.grid_fps and abs(pts - start / self.grid_fps) <= self.tolerance:
                    return cap, start, True
        cap.release()  # the seek did not land on frame `start`: read from the first frame
        return _open_capture(self.path, self.decode_threads), 0, False

    def frames(self) -> Iterator[Frame]:
        import cv2

        path, start, end, stride, stored, info = self.path, self.start, self.end, self.stride, self.stored, self.info
        images = _source_images(path)
        if images is not None:
            stop = len(images) if end is None else min(end, len(images))
            for i in range(start, stop, stride):
                image = cv2.imread(images[i], cv2.IMREAD_UNCHANGED)
                if image is None:
                    raise SourceError(f"cannot read image {images[i]}")
                if (image.shape[1], image.shape[0]) != stored:
                    raise SourceError(f"{images[i]} is {image.shape[1]}x{image.shape[0]}, the sequence's first "
                                      f"image {stored[0]}x{stored[1]}")
                yield self.prepare(i, image, self.time_of(i, None, None))
            return
        cap, i, grabbed = self.seek(_open_capture(path, self.decode_threads))
        last_pts = None
        try:
            previous = None
            pending = None  # one frame held back: the last frame before a break may be damaged
            while end is None or i < end:
                if not grabbed and not cap.grab():
                    break
                grabbed = False
                last_pts = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0  # also for the end check under --fps
                if i >= start and (i - start) % stride == 0:
                    ok, image = cap.retrieve()
                    if not ok or image is None:
                        break
                    if (image.shape[1], image.shape[0]) != stored:
                        raise SourceError(f"{path}: frame {i} is {image.shape[1]}x{image.shape[0]}, "
                                          f"the first {stored[0]}x{stored[1]}")
                    t = self.time_of(i, last_pts, previous)
                    previous = t
                    if pending is not None:
                        yield pending
                    pending = self.prepare(i, image, t)
                i += 1
        finally:
            cap.release()
        declared = info.n_frames
        # Frames that must be there: the container's count, less what its estimate may be off
        # by (near the end only: a range that ends earlier needs every frame before its end).
        need = None if declared is None else declared - truncation_tolerance(declared)
        if need is not None and end is not None:
            need = min(end, need)
        # A variable-rate Matroska file's count is its duration times the nominal rate (too
        # many frames): a stream whose times reach the declared duration is whole.
        container_fps = info.n_frames / info.duration if info.n_frames and info.duration else None
        reached_end = (last_pts is not None and container_fps is not None and i > 1
                       and last_pts + 2.5 / container_fps >= info.duration)  # a dropped last frame or two
        if need is not None and i < need and not reached_end:
            raise TruncatedInputError(f"{path}: the stream ended at frame {i} of the {declared} its container "
                                      f"declares (cut or corrupt); the pairs before frame {i - 1} are written "
                                      f"(the last decoded frame may be damaged and is not used)")
        if pending is not None:
            yield pending


def frame_pairs(frames) -> Iterator[tuple]:
    """``(prev, frame, decode_s)`` for the frames in order: ``prev`` None for the first frame,
    then each frame with the one before it; ``decode_s`` the wall time it took to read
    ``frame`` (FFmpeg decodes on threads of its own). The one pairing of frames that ``run``
    (:mod:`flowmotion.pipeline`) and ``batch``'s chunks (:mod:`flowmotion.batch`) share: an
    error of the source (a truncated input) is raised where it is met, after the pairs before.

    >>> [(p and p.index, f.index) for p, f, _ in frame_pairs(Frame(k, k / 10, None) for k in range(3))]
    [(None, 0), (0, 1), (1, 2)]
    """
    import time

    prev = None
    source = iter(frames)
    while True:
        t0 = time.perf_counter()
        frame = next(source, None)
        decode_s = time.perf_counter() - t0
        if frame is None:
            return
        yield prev, frame, decode_s
        prev = frame
