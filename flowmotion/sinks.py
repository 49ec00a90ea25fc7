"""The writers of a run, as sinks fed tracked pairs in frame order.

Every sink has ``start(first_frame)``, ``write(pair)`` and ``close()``; each line or block
is flushed as it is written, so an interrupted run leaves valid files. Sinks are looked up
by name in :data:`SINKS` (name -> factory), so a notebook or a batch runner can add its own.

A sink describes itself: its ``filename``, ``content`` (one line: what the file holds) and
``enabled(options)`` (whether a run with these :class:`flowmotion.RunOptions` writes it).
The run's files (:func:`run_sinks`), what ``--overwrite`` may replace
(:func:`flowmotion.pipeline.own_outputs`), the command line's end-of-run list and the
README's outputs table (checked by ``tests/test_pipeline.py``) are read from them: a new
output file is one sink, registered with :func:`register_sink` (``standard=True``: written by
every run it is enabled for).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from .core.trajectory import quaternion_xyzw
from .io.camera import Camera
from .io.video import Frame
from .io.writers import COVARIANCE_COLUMNS, MOTION_AXES, MOTION_COLUMNS, SMOOTH_COLUMNS, CsvWriter, TumWriter
from .regions import REGION_COLUMNS
from .track import TrackedPair

__all__ = ["Sink", "SinkContext", "SINKS", "STANDARD_SINKS", "register_sink", "run_sinks", "sink_filename",
           "motion_row", "smoothed_row", "MotionSink",
           "CovarianceSink",
           "TrajectorySink", "SmoothedTrajectorySink", "RegionsSink", "RecordingSink"]


@dataclass(frozen=True)
class SinkContext:
    """What sinks are told when a run starts.

    Attributes
    ----------
    out_dir : Path
    camera : Camera
        Intrinsics of the processed frames.
    scale_meaning : str
    video_path : str or None
        The input video (the recording may reference it).
    codec : str or None
    image_every : int
        Log every n-th frame image.
    ground_truth : flowmotion.io.groundtruth.GroundTruthPoses or None
        ``--gt``'s poses (TUM rows) with the rule matching them to frames.
    recording_id : str or None
    smoothing : bool
        The pairs come with their smoothed motion (``--smooth``): motion.csv gains
        :data:`~flowmotion.io.writers.SMOOTH_COLUMNS`.
    calibration : flowmotion.calibrate.CameraEstimate or None
        The focal length's estimate of ``--camera auto`` (the recording shows its convergence).
    """

    out_dir: Path
    camera: Camera
    scale_meaning: str = ""
    video_path: Optional[str] = None
    codec: Optional[str] = None
    image_every: int = 1
    ground_truth: Optional[object] = None  # GroundTruthPoses
    recording_id: Optional[str] = None
    smoothing: bool = False
    calibration: Optional[object] = None


class Sink:
    """Base class: override what you need.

    Attributes
    ----------
    filename : str
        The file it writes in the run directory ("" for a sink that writes none).
    content : str
        What the file holds, one line (the README's outputs table has it at length).
    counts_rows : bool
        Kept for sinks written before 2026-12-25 (summary.json then counted the pairs as the
        sink with it set wrote them); summary.json now counts a pair once every sink has it.
    """

    filename: str = ""
    content: str = ""
    counts_rows: bool = False  # summary.json counts the pairs as this sink writes them (motion.csv's rows)

    @classmethod
    def enabled(cls, options) -> bool:
        """Whether a run with ``options`` (:class:`flowmotion.RunOptions`) writes this sink's
        file (a standard sink; an extra one is written when named in ``extra_sinks``)."""
        return True

    def __init__(self, ctx: SinkContext):
        self.ctx = ctx

    @property
    def path(self) -> Path:
        return self.ctx.out_dir / self.filename

    def start(self, first: Frame, image: Optional[bytes]) -> None:
        """The first frame of the run (``image``: its JPEG, when encoded)."""

    def write(self, pair: TrackedPair) -> None:
        """One tracked pair, in frame order."""

    def mark(self):
        """Where this sink's output ends before a pair is written (None: it cannot take a pair
        back). A pair that a later sink could not write (a full disk) is taken back to it
        (:meth:`cut_back`): every file ends at the same pair."""
        writer = getattr(self, "_w", None)
        return writer.mark() if hasattr(writer, "mark") else None

    def cut_back(self, mark) -> None:
        """Take back what :meth:`write` wrote since ``mark`` (:meth:`mark`'s value)."""
        writer = getattr(self, "_w", None)
        if mark is not None and hasattr(writer, "cut_back"):
            writer.cut_back(mark)

    def close(self) -> None:
        """End of the run (also after an interruption or an error)."""


def _sigma(est) -> np.ndarray:
    if est.covariance is None:
        return np.full(3, np.nan)
    return np.sqrt(np.clip(np.diag(est.covariance)[:3], 0, None))


def motion_row(pair: TrackedPair, camera: Camera) -> dict:
    """The ``motion.csv`` row (:data:`flowmotion.io.writers.MOTION_COLUMNS`) of a tracked pair."""
    m, est = pair.measurement, pair.motion
    omega = est.omega if est.ok else np.full(3, np.nan)
    quat = quaternion_xyzw(pair.R_wc)
    n = len(m.samples)
    n_in = int(est.inliers.sum()) if est.inliers is not None else 0
    px_per_frame = camera.focal_px * m.dt
    sigma = _sigma(est)
    gaps = [float(np.linalg.norm(a.omega - est.omega)) for a in est.alternatives if np.all(np.isfinite(a.omega))]
    ratio = pair.scale_ratio
    return {"frame": m.index, "t": m.t, "dt": m.dt, "wx": omega[0], "wy": omega[1], "wz": omega[2],
            "vx": est.v[0], "vy": est.v[1], "vz": est.v[2],
            "px": pair.t_wc[0], "py": pair.t_wc[1], "pz": pair.t_wc[2],
            "qx": quat[0], "qy": quat[1], "qz": quat[2], "qw": quat[3], "status": str(est.status),
            "inlier_ratio": n_in / n if n else math.nan, "residual_px": est.residual_rms * px_per_frame,
            "n_samples": n, "wx_sigma": sigma[0], "wy_sigma": sigma[1], "wz_sigma": sigma[2],
            "model": est.model, "n_inliers": n_in, "sigma_px": est.sigma * px_per_frame, "speed": pair.speed,
            "alternatives": len(est.alternatives), "flow_pass": m.flow_pass,
            "alternative_omega_gap": (max(gaps, default=0.0) if est.ok else math.nan), "fb_check": m.fb_check,
            "scale_source": pair.scale_source, "scale_ratio": ratio.ratio if ratio is not None else math.nan,
            "scale_ratio_sigma": ratio.log_sigma if ratio is not None else math.nan,
            "scale_reference": pair.scale_reference if pair.scale_reference is not None else -1}


def smoothed_row(pair: TrackedPair) -> dict:
    """The smoothed columns (:data:`flowmotion.io.writers.SMOOTH_COLUMNS`) of a pair that went
    through the smoothing stage (``pair.smoothed``)."""
    s = pair.smoothed
    sigma = s.omega_sigma
    return {"wx_smooth": s.omega[0], "wy_smooth": s.omega[1], "wz_smooth": s.omega[2],
            "wx_smooth_sigma": sigma[0], "wy_smooth_sigma": sigma[1], "wz_smooth_sigma": sigma[2],
            "omega_smooth_measured": int(s.omega_measured), "vx_smooth": s.v[0], "vy_smooth": s.v[1],
            "vz_smooth": s.v[2], "v_smooth_sigma_deg": s.v_sigma_deg, "v_smooth_measured": int(s.v_measured),
            "omega_smooth_chi2": s.omega_chi2, "v_smooth_chi2": s.v_chi2, "smooth_disagrees": int(s.disagrees)}


class MotionSink(Sink):
    """``motion.csv``: one row per frame pair (with the smoothed columns after the others
    when the run smooths)."""

    filename = "motion.csv"
    content = "per frame pair: time, omega (rad/s), heading, pose, status, sigmas (and the smoothed columns)"
    counts_rows = True  # summary.json's frames_processed and counts are its rows

    def __init__(self, ctx: SinkContext):
        super().__init__(ctx)
        self._w = CsvWriter(self.path, MOTION_COLUMNS + (SMOOTH_COLUMNS if ctx.smoothing else []))

    def write(self, pair: TrackedPair) -> None:
        row = motion_row(pair, self.ctx.camera)
        if self.ctx.smoothing:
            row.update(smoothed_row(pair))
        self._w.write(row)

    def close(self) -> None:
        self._w.close()


class CovarianceSink(Sink):
    """``covariance.csv``: the full 6x6 covariance of every pair's (omega, v), its upper
    triangle (``c_wx_wx, c_wx_wy, ..., c_vz_vz``; rad^2/s^2, rad/s and unit-vector products;
    docs/conventions.md). NaN where the status has no such block (``pure_rotation``: v) or
    no estimate."""

    filename = "covariance.csv"
    content = "per frame pair: the upper triangle of the 6x6 covariance of (omega, v)"

    def __init__(self, ctx: SinkContext):
        super().__init__(ctx)
        self._w = CsvWriter(self.path, COVARIANCE_COLUMNS)

    def write(self, pair: TrackedPair) -> None:
        m, est = pair.measurement, pair.motion
        cov = est.covariance if est.covariance is not None and est.ok else np.full((6, 6), np.nan)
        row = {"frame": m.index, "t": m.t, "status": str(est.status)}
        for i, a in enumerate(MOTION_AXES):
            for j in range(i, 6):
                row[f"c_{a}_{MOTION_AXES[j]}"] = float(cov[i, j])
        self._w.write(row)

    def close(self) -> None:
        self._w.close()


class TrajectorySink(Sink):
    """``trajectory.tum``: the camera-to-world pose of every frame (the first: identity), as
    the tracker integrated it; :class:`SmoothedTrajectorySink` the same of the smoothed omega
    and heading. One writer, parameterised by its source (``smoothed``)."""

    filename = "trajectory.tum"
    content = "t tx ty tz qx qy qz qw per frame (first = identity), for evo"
    smoothed = False  # the source: the tracked poses, or the smoothed motion integrated here

    def __init__(self, ctx: SinkContext):
        super().__init__(ctx)
        source = "camera-to-world from the smoothed omega and heading (--smooth)" if self.smoothed \
            else "camera-to-world"
        self._w = TumWriter(self.path, f"t tx ty tz qx qy qz qw: {source}, world = first camera, OpenCV axes; "
                                       f"scale: {ctx.scale_meaning}")
        self._R, self._t = np.eye(3), np.zeros(3)

    def start(self, first: Frame, image: Optional[bytes]) -> None:
        self._w.write(first.time, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))

    def write(self, pair: TrackedPair) -> None:
        m = pair.measurement
        if self.smoothed:
            from .smooth import integrate_smoothed

            self._R, self._t = integrate_smoothed(pair, self._R, self._t)
            self._w.write(m.t + m.dt, self._t, quaternion_xyzw(self._R))
        else:
            self._w.write(m.t + m.dt, pair.t_wc, quaternion_xyzw(pair.R_wc))

    def close(self) -> None:
        self._w.close()


class SmoothedTrajectorySink(TrajectorySink):
    """``trajectory_smoothed.tum``: the trajectory of the smoothed omega and heading
    (:func:`flowmotion.smooth.integrate_smoothed`: the integration of trajectory.tum), one
    pose per frame as trajectory.tum; written by runs with ``--smooth``."""

    filename = "trajectory_smoothed.tum"
    content = "the trajectory of the smoothed omega and heading (--smooth), as trajectory.tum"
    smoothed = True

    @classmethod
    def enabled(cls, options) -> bool:
        return bool(options.smooth)


class RegionsSink(Sink):
    """``regions.csv``: one row per frame pair and region."""

    filename = "regions.csv"
    content = "per frame pair and region: the planar flow's eight parameters, its vector and tensor parts, invariants"

    def __init__(self, ctx: SinkContext):
        super().__init__(ctx)
        self._w = CsvWriter(self.path, REGION_COLUMNS)

    def write(self, pair: TrackedPair) -> None:
        m = pair.measurement
        self._w.write_many(m.regions.rows(m.index, m.t))

    def close(self) -> None:
        self._w.close()


class RecordingSink(Sink):
    """``recording.rrd``: the Rerun recording (:mod:`flowmotion.io.recording`)."""

    filename = "recording.rrd"
    content = "the Rerun recording (open it with rerun)"

    @classmethod
    def enabled(cls, options) -> bool:
        return bool(options.recording)

    def __init__(self, ctx: SinkContext):
        super().__init__(ctx)
        from .io.recording import RecordingWriter

        self._rec = RecordingWriter(self.path, ctx.camera, video_path=ctx.video_path, codec=ctx.codec,
                                    recording_id=ctx.recording_id,
                                    ground_truth=ctx.ground_truth, smoothing=ctx.smoothing,
                                    calibration=ctx.calibration)

    def start(self, first: Frame, image: Optional[bytes]) -> None:
        self._rec.start(first.index, first.time, image)

    def write(self, pair: TrackedPair) -> None:
        self._rec.write(pair)

    def note(self, text: str, level: str = "INFO") -> None:
        self._rec.log_text(text, level)

    def close(self) -> None:
        self._rec.close()


SINKS: dict[str, Callable[[SinkContext], Sink]] = {
    "motion": MotionSink, "covariance": CovarianceSink, "trajectory": TrajectorySink,
    "trajectory_smoothed": SmoothedTrajectorySink, "regions": RegionsSink, "recording": RecordingSink}
STANDARD_SINKS: list = list(SINKS)  # written by every run they are enabled for, in this order


def register_sink(name: str, factory: Callable[[SinkContext], Sink], standard: bool = False) -> None:
    """Add (or replace) a sink: ``factory(SinkContext) -> Sink`` (a :class:`Sink` subclass
    describes its file: ``filename``, ``content``, ``enabled``). ``standard``: every run
    writes it where ``enabled(options)`` says so (else only runs that name it in
    ``RunOptions.extra_sinks``); its file is then one of the run's own outputs.

    Raises ValueError for a file name that is not a plain name in the run directory (a path,
    ``..``, hidden) or that is another sink's or the summary's."""
    import re

    filename = getattr(factory, "filename", "")
    if filename:
        if not re.fullmatch(r"[\w+-][\w.+-]*", filename) or filename in (".", ".."):
            raise ValueError(f"sink {name!r}: filename {filename!r} must be a plain file name in the run directory "
                             f"(letters, digits, '.', '_', '+', '-'; no path)")
        taken = {getattr(f, "filename", ""): n for n, f in SINKS.items() if n != name}
        taken["summary.json"] = "the run's summary"
        if filename in taken:
            raise ValueError(f"sink {name!r}: {filename} is already written by {taken[filename]!r}")
    SINKS[name] = factory
    if standard and name not in STANDARD_SINKS:
        STANDARD_SINKS.append(name)
    elif not standard and name in STANDARD_SINKS:
        STANDARD_SINKS.remove(name)


def run_sinks(options) -> list:
    """The names of the sinks a run with ``options`` writes: the standard ones it enables, in
    order, then ``options.extra_sinks``."""
    standard = [n for n in STANDARD_SINKS if getattr(SINKS[n], "enabled", lambda o: True)(options)]
    return standard + [n for n in options.extra_sinks if n not in standard]


def sink_filename(name: str) -> str:
    """The file sink ``name`` writes ("" for none, or a factory that does not say)."""
    return getattr(SINKS[name], "filename", "")
