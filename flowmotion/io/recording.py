"""The Rerun recording of a run (``recording.rrd``), with a stored default blueprint.

What a first-time user sees (docs/recording.md):

- **Frame k** (``/world/camera/image``): the frame's image (JPEG, decoded by every viewer
  without FFmpeg), the flow from frame k to k + 1 as arrows scaled by a run-wide factor
  (:func:`arrow_scale`, said in the view's name) and coloured by class (an annotation
  context: inlier cyan, outlier red), and the region grid coloured by the planar fit
  (green to red with the fit's residual, grey where the fit failed), labelled.
- **3-D** (``/world``): the estimated trajectory (yellow, growing; the whole path faint) and
  the camera at frame k with the image inside its frustum; with ground truth, its path
  (green) and camera, aligned as ``flowmotion eval`` aligns them (Sim(3), Umeyama).
- **States** (a state timeline): per frame the status (coloured per status), the flow pass
  and the number of competing solutions.
- **Series**: omega with +-sigma lines and the ground truth, the heading error against the
  ground truth, the inlier ratio, the residual (each its own axis), the five region
  invariants per region, one tab per invariant.
- **Log**: the run's notices and every frame that is not ``ok``, with why.

Time: timeline ``frame`` (input frame number; the time panel opens on it) and ``time`` (s).
Entity ``/world/camera`` at frame k holds the pose of frame k.

Constant cost per frame: everything that changes per frame is buffered for
:data:`BLOCK_PAIRS` pairs and sent as columns (``send_columns``), the trajectory as one
growing strip per block (never the whole path again). Each block is written when it is full
and at ``close()`` (an interrupted run keeps every block it wrote); what needs the whole run
(the full path, the ground truth's alignment) is written at ``close()``.
"""

from __future__ import annotations

import errno
import math
import os
import shutil
import time
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import OutputError

__all__ = ["RecordingWriter", "VIDEO_ASSET_CODECS", "BLOCK_PAIRS", "STATUS_COLORS", "FLOW_CLASSES", "arrow_scale",
           "INVARIANT_NAMES"]

# Codecs Rerun's AssetVideo plays (in MP4 containers only; the native viewer needs FFmpeg for them).
VIDEO_ASSET_CODECS = {"avc1", "h264", "H264", "av01", "AV01", "vp09", "VP90", "vp9 "}
BLOCK_PAIRS = 32
MAX_ARROWS = 400
OMEGA_COLORS = [[230, 60, 60], [60, 180, 60], [60, 100, 230]]
STATUS_COLORS = {  # the state timeline's colours, one per status (docs/recording.md)
    "ok": [60, 180, 75], "ambiguous": [255, 190, 0], "uncertain": [200, 200, 90], "pure_rotation": [70, 140, 230], "planar": [160, 90, 220],
    "degenerate": [150, 150, 150], "failed": [220, 50, 50], "duplicate": [90, 90, 90]}
FLOW_CLASSES = {1: ("inlier", [40, 220, 255]), 2: ("outlier", [255, 60, 60])}
INVARIANT_NAMES = (("aa", "a·a", "1/s²"), ("trB2", "tr B²", "1/s²"), ("trB3", "tr B³", "1/s³"),
                   ("aBa", "a·B·a", "1/s³"), ("aB2a", "a·B²·a", "1/s⁴"))
SIGMA_LINE_MAX_PX = 20.0  # omega +-sigma lines are drawn where sigma moves the image by at most this (px per frame)
REGION_RESIDUAL_SCALE_PX = 0.5  # region boxes: green at 0, red at this planar-fit residual (px per frame)
ESTIMATE_COLOR = [255, 200, 0]
GT_COLOR = [60, 200, 90]
# Rerun's flush waits for ever for a file writer that has stopped (a full disk: it logs the
# error on its own thread and writes nothing more): it is waited for in steps this long, and
# the writer taken as stopped when it says so, the disk is full or the file has not grown.
FLUSH_STEP_S = 1.0
FLUSH_STALLED_S = 60.0
LOW_SPACE_BYTES = 1 << 20  # a writer that falls behind with less free than this: the disk is full
# A recording Rerun's file writer ended ends with its footer: these 8 bytes, then a u32 version.
# A writer that could not end it (a disk that filled as the run ended) says so only in its own
# log, and its flush and disconnect return as usual: the file's end tells.
RRD_FOOTER_MAGIC = b"RRF2FOOT"
# How long a recording without its footer yet, on a disk with room, is waited for after the
# writer disconnected before the run is failed: its writer thread may be starved on a loaded
# machine (a whole file normally has it when disconnect returns: no wait).
FOOTER_WAIT_S = 10.0


def free_bytes(path: Path) -> Optional[int]:
    """Bytes free for files in ``path``'s folder (None where the system does not say)."""
    try:
        return shutil.disk_usage(path.parent).free
    except OSError:
        return None


def _writer_stopped(path: Path, message: str, stalled_s: float) -> Optional[str]:
    """Why Rerun's file writer for ``path`` has stopped, after a flush that did not end
    (``message``: Rerun's) and ``stalled_s`` seconds without the file growing; None: it
    may only be behind (a busy machine, a slow disk)."""
    free = free_bytes(path)
    if free is not None and free < LOW_SPACE_BYTES:
        return os.strerror(errno.ENOSPC)
    if "shut down" in message or stalled_s >= FLUSH_STALLED_S:
        return f"Rerun's file writer stopped ({message})"
    return None


def has_footer(path: Path) -> bool:
    """Whether the recording at ``path`` ends with Rerun's footer (a whole file)."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            if size < 12:
                return False
            fh.seek(size - 12)
            return fh.read(8) == RRD_FOOTER_MAGIC
    except OSError:
        return False


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return -1


def arrow_scale(displacements: np.ndarray, target_px: float = 20.0) -> float:
    """The run-wide arrow length factor: the 1-2-5 step that draws the median flow of the
    first pair with flow about ``target_px`` long (1 to 50; flows of a few pixels are
    otherwise only arrowheads)."""
    d = np.linalg.norm(np.asarray(displacements, float).reshape(-1, 2), axis=1)
    d = d[np.isfinite(d)]
    if not len(d) or np.median(d) <= 0:
        return 1.0
    raw = target_px / float(np.median(d))
    steps = [1, 2, 5, 10, 20, 50]
    return float(max([s for s in steps if s <= max(raw, 1.0)]))


def _ramp(values: np.ndarray, scale: float) -> np.ndarray:
    """Green (0) to yellow to red (``scale`` and above) RGBA; grey for NaN."""
    t = np.clip(np.nan_to_num(np.asarray(values, float) / max(scale, 1e-12), nan=-1.0), -1.0, 1.0)
    out = np.zeros((len(t), 4), np.uint8)
    out[:, 3] = 255
    good = t >= 0
    out[good, 0] = (255 * np.clip(2 * t[good], 0, 1)).astype(np.uint8)
    out[good, 1] = (255 * np.clip(2 * (1 - t[good]), 0, 1)).astype(np.uint8)
    out[good, 2] = 40
    out[~good, :3] = 215  # light grey: a failed region's label readable on its dark backdrop
    return out


class _Column:
    """Rows of one entity waiting to be sent: times and per-row component values."""

    def __init__(self):
        self.frames: list[int] = []
        self.times: list[float] = []
        self.rows: list[dict] = []

    def add(self, frame: int, t: float, **values) -> None:
        self.frames.append(int(frame))
        self.times.append(float(t))
        self.rows.append(values)

    def __len__(self) -> int:
        return len(self.frames)


class RecordingWriter:
    """Streams one run into ``path``.

    Parameters
    ----------
    path : path of the ``.rrd`` file
    camera : flowmotion.io.camera.Camera
    video_path : str, optional
        The input video; referenced as an AssetVideo (instead of JPEG frames) when ``codec``
        is given and Rerun plays it (the native viewer then needs FFmpeg).
    codec : str, optional
        The input's FourCC, to use the video itself; None: JPEG frames.
    ground_truth : flowmotion.io.groundtruth.GroundTruthPoses, optional
        TUM rows with the rule matching them to frames (by time, or line k = frame k): omega,
        the heading error and the aligned trajectory.
    calibration : flowmotion.calibrate.CameraEstimate, optional
        ``--camera auto``'s estimate: a tab with its convergence (the focal length and +-sigma
        after each frame pair, at the pair's second frame; dots: each pair's own minimum).
    """

    def __init__(self, path, camera, video_path: Optional[str] = None, codec: Optional[str] = None,
                 recording_id: Optional[str] = None, ground_truth=None, smoothing: bool = False, calibration=None):
        import rerun as rr

        self.rr = rr
        self.camera = camera
        self.ground_truth = ground_truth
        self.smoothing = smoothing  # the pairs carry their smoothed motion (--smooth): series of it too
        self.calibration = calibration
        self.rec = rr.RecordingStream("flowmotion", recording_id=recording_id,
                                      batcher_config=rr.ChunkBatcherConfig.NEVER())
        self._arrow_scale: Optional[float] = None
        self._blueprint_sent = False
        self.video_asset = False
        self._frame_ns = None
        self.path = Path(path)
        self._failed: Optional[str] = None  # the writer stopped (OutputError's message): nothing more is sent
        self.rec.save(str(path))  # the blueprint follows with the first pair (its arrow scale in a view's name)
        self._static_setup(video_path, codec)
        self._flush()
        self._columns: dict[str, _Column] = {}
        self._gt_speed_scale: Optional[float] = None  # the run's speed over the ground truth's at the first moving pair
        self._invariant_entities: dict[int, list] = {}  # region id -> its invariants' entity paths
        self._last_status = None
        self._position = 0  # frames seen so far
        self._block_points: list = []  # trajectory points of the current block (the previous block's last first)
        self._block = 0
        self._pending = 0
        self._poses: list[tuple] = []  # (frame, t, R_wc, t_wc) of every frame, for close()

    # ------------------------------------------------------------------ layout
    def _send_blueprint(self) -> None:
        """The stored default blueprint (once: at the first pair, or at close)."""
        self._blueprint_sent = True
        self.rec.send_blueprint(self._blueprint(self._arrow_scale), make_active=True, make_default=True)

    def _blueprint(self, scale: Optional[float]):
        import rerun.blueprint as rrb

        has_gt = self.ground_truth is not None
        flow = f"flow ×{scale:g}" if scale else "flow"
        invariants = [rrb.TimeSeriesView(origin=f"/series/invariants/{key}", name=f"{label} ({unit})",
                                         plot_legend=rrb.PlotLegend(visible=False))
                      for key, label, unit in INVARIANT_NAMES]
        series = [rrb.TimeSeriesView(origin="/series/omega",
                                     name="ω (rad/s): x red, y green, z blue; thin: ±σ"
                                          + ("; dark: smoothed" if self.smoothing else "")
                                          + ("; dots: ground truth" if has_gt else ""),
                                     plot_legend=rrb.PlotLegend(visible=False))]
        # second: the speed (the trajectory's scale), where the first tabs of the strip show it
        series.append(rrb.TimeSeriesView(origin="/series/speed",
                                         name="speed: thin ±σ of the step ratio"
                                              + ("; dots: ground truth, scaled at the first moving pair"
                                                 if has_gt else ""),
                                         plot_legend=rrb.PlotLegend(visible=False)))
        if has_gt:
            series.append(rrb.TimeSeriesView(origin="/series/heading_error", name="heading error (deg)",
                                             plot_legend=rrb.PlotLegend(visible=False)))
        series.append(rrb.TimeSeriesView(origin="/series/v", name="heading v (unit): x red, y green, z blue",
                                         plot_legend=rrb.PlotLegend(visible=False)))
        quality = [rrb.TimeSeriesView(origin="/series/residual", name="residual (px/frame)",
                                      plot_legend=rrb.PlotLegend(visible=False)),
                   rrb.TimeSeriesView(origin="/series/inlier_ratio", name="inlier ratio",
                                      plot_legend=rrb.PlotLegend(visible=False)),
                   rrb.TextLogView(origin="/log", name="log")]
        if self.calibration is not None:
            quality.append(rrb.TimeSeriesView(origin="/series/calibration",
                                              name="f (px) ±σ, --camera auto", plot_legend=rrb.PlotLegend(visible=False)))
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial2DView(origin="/world/camera/image",
                                      name=f"frame k: {flow} (cyan inlier, red outlier), regions (green to red: "
                                           f"planar-fit residual 0 to {REGION_RESIDUAL_SCALE_PX:g} px)"),
                    rrb.StateTimelineView(origin="/states", name="status, flow pass, solutions"),
                    row_shares=[3, 1],
                ),
                rrb.Vertical(
                    rrb.Spatial3DView(origin="/world", name="trajectory: estimate (yellow)"
                                      + (", ground truth aligned as eval (green)" if has_gt else ""),
                                      contents=["+ $origin/**", "- /world/camera/image/flow",
                                                "- /world/camera/image/regions", "- /world/camera/image/region_labels"],
                                      eye_controls=rrb.EyeControls3D(tracking_entity="/world/camera")),
                    rrb.Tabs(*series, active_tab=0),  # the motion
                    # the fit, the log (the focal length's convergence first with --camera auto), the regions' invariants
                    rrb.Tabs(*quality, *invariants, active_tab=len(quality) - 1 if self.calibration is not None else 0),
                    row_shares=[4, 3, 2],
                ),
                column_shares=[3, 2],
            ),
            rrb.BlueprintPanel(state="collapsed"),
            rrb.SelectionPanel(state="collapsed"),
            rrb.TimePanel(state="expanded", timeline="frame", loop_mode="all"),
        )

    def _static_setup(self, video_path, codec) -> None:
        rr = self.rr
        camera = self.camera
        log = self.rec.log
        log("/world", rr.ViewCoordinates.RIGHT_HAND_Y_DOWN, static=True)
        log("/world/camera/image", rr.Pinhole(image_from_camera=camera.K, width=camera.width, height=camera.height,
                                              image_plane_distance=0.3), static=True)
        log("/world/camera/image", rr.AnnotationContext(
            [rr.AnnotationInfo(id=k, label=label, color=color) for k, (label, color) in FLOW_CLASSES.items()]),
            static=True)
        for group, labels in {"omega": ["wx", "wy", "wz"], "v": ["vx", "vy", "vz"]}.items():
            for label, color in zip(labels, OMEGA_COLORS):
                log(f"/series/{group}/{label}", rr.SeriesLines(colors=[color], names=[label], widths=[2.0]),
                    static=True)
                if group == "omega":
                    light = [min(255, c + 120) for c in color]
                    for side in ("plus_sigma", "minus_sigma"):
                        log(f"/series/omega/{label}_{side}",
                            rr.SeriesLines(colors=[light], names=[f"{label} {'+' if side[0] == 'p' else '-'}σ"],
                                           widths=[0.75]), static=True)
                    if self.smoothing:
                        log(f"/series/omega/{label}_smooth",
                            rr.SeriesLines(colors=[[c // 2 for c in color]], names=[f"{label} smoothed"],
                                           widths=[1.25]), static=True)
                    if self.ground_truth is not None:
                        log(f"/series/omega/{label}_gt", rr.SeriesPoints(colors=[[c // 2 for c in color]],
                                                                         names=[f"{label} ground truth"],
                                                                         marker_sizes=[3.0]), static=True)
        log("/series/speed/speed", rr.SeriesLines(colors=[[40, 160, 200]], names=["speed"], widths=[2.0]), static=True)
        for side in ("plus", "minus"):
            log(f"/series/speed/{side}_sigma", rr.SeriesLines(colors=[[150, 210, 230]], widths=[1.0],
                                                               names=[f"speed {'+' if side == 'plus' else '-'}σ"]),
                static=True)
        if self.ground_truth is not None:
            log("/series/speed/ground_truth", rr.SeriesPoints(colors=[[20, 80, 100]], names=["ground truth"],
                                                              marker_sizes=[3.0]), static=True)
        log("/series/inlier_ratio", rr.SeriesLines(colors=[[200, 150, 30]], names=["inlier ratio"]), static=True)
        log("/series/residual", rr.SeriesLines(colors=[[150, 60, 200]], names=["residual px/frame"]), static=True)
        log("/series/heading_error", rr.SeriesLines(colors=[[230, 120, 30]], names=["heading error deg"]),
            static=True)
        log("/states/status", rr.StateConfiguration(values=list(STATUS_COLORS), labels=list(STATUS_COLORS),
                                                    colors=list(STATUS_COLORS.values())), static=True)
        log("/states/flow_pass", rr.StateConfiguration(values=["as is", "derotated"],
                                                       colors=[[120, 120, 120], [70, 140, 230]]), static=True)
        log("/states/solutions", rr.StateConfiguration(values=["one", "several"],
                                                       colors=[[60, 180, 75], [255, 190, 0]]), static=True)
        if self.calibration is not None:
            self._calibration_series()
        if video_path and codec and codec in VIDEO_ASSET_CODECS and str(video_path).lower().endswith(".mp4"):
            try:
                asset = rr.AssetVideo(path=str(video_path))
                log("/world/camera/image/video", asset, static=True)
                self._frame_ns = asset.read_frame_timestamps_nanos()
                self.video_asset = True
            except Exception:  # noqa: BLE001 - fall back to images
                self.video_asset = False

    def _calibration_series(self) -> None:
        """The focal length's convergence (``--camera auto``), on the frame timeline at each
        pair's second frame: the estimate after the pairs so far, +-sigma, each pair's own."""
        rr = self.rr
        focal = self.calibration.focal
        frames = np.asarray([second for _, second in self.calibration.pairs], np.int64)
        styles = {"estimate": rr.SeriesLines(colors=[[240, 140, 40]], names=["f"], widths=[2.0]),
                  "plus_sigma": rr.SeriesLines(colors=[[245, 200, 150]], names=["f +σ"], widths=[0.75]),
                  "minus_sigma": rr.SeriesLines(colors=[[245, 200, 150]], names=["f -σ"], widths=[0.75]),
                  "pair": rr.SeriesPoints(colors=[[150, 80, 20]], names=["pair's own"], marker_sizes=[3.0])}
        values = {"estimate": focal.running_px, "plus_sigma": focal.running_px + focal.running_sigma_px,
                  "minus_sigma": focal.running_px - focal.running_sigma_px, "pair": focal.pair_focal_px}
        for name, style in styles.items():
            entity = f"/series/calibration/{name}"
            self.rec.log(entity, style, static=True)
            keep = np.isfinite(values[name])  # one value per pair of the estimate, NaN before it has one
            if keep.any():
                self.rec.send_columns(entity, indexes=[rr.TimeColumn("frame", sequence=frames[keep])],
                                      columns=rr.Scalars.columns(scalars=np.asarray(values[name], np.float64)[keep]))

    # ------------------------------------------------------------------ buffering
    def _col(self, entity: str) -> _Column:
        col = self._columns.get(entity)
        if col is None:
            col = self._columns[entity] = _Column()
        return col

    def _image(self, frame: int, t: float, position: int, jpeg: Optional[bytes]) -> None:
        if self.video_asset:
            if self._frame_ns is not None and position < len(self._frame_ns):
                self._col("/world/camera/image/video").add(frame, t, timestamp=int(self._frame_ns[position]))
        elif jpeg is not None:  # the measurement encodes only every n-th frame (MeasureSettings.jpeg_every)
            self._col("/world/camera/image/frame").add(frame, t, blob=jpeg)

    def _pose(self, frame: int, t: float, R_wc, t_wc) -> None:
        R_wc, t_wc = np.asarray(R_wc, float), np.asarray(t_wc, float)
        self._col("/world/camera").add(frame, t, translation=t_wc, mat3x3=R_wc)
        self._block_points.append(t_wc)
        self._col(f"/world/estimate/block{self._block:05d}").add(frame, t, strip=np.array(self._block_points))
        self._poses.append((frame, t, R_wc, t_wc))

    def start(self, frame: int, t: float, jpeg: Optional[bytes]) -> None:
        """The first frame: its image and the identity pose."""
        self._image(frame, t, 0, jpeg)
        self._pose(frame, t, np.eye(3), np.zeros(3))
        self._position = 1

    def _ground_truth_motion(self, m) -> tuple:
        """(omega_gt rad/s, v_gt unit or NaN) of a pair from the ground truth, or (None, None)."""
        poses = self.ground_truth.pair(m) if self.ground_truth is not None else None
        if poses is None:
            return None, None
        from ..core.evaluation import pair_rates
        from ..core.trajectory import rotation_from_quaternion

        a, b = poses
        return pair_rates(rotation_from_quaternion(a[4:8]), a[1:4], rotation_from_quaternion(b[4:8]), b[1:4],
                          m.interval)

    def write(self, pair) -> None:
        """One tracked pair (:class:`flowmotion.track.TrackedPair`)."""
        m, est = pair.measurement, pair.motion
        k, t = m.index, m.t
        s = m.samples
        n = len(s)
        # Flow arrows and regions belong to the first frame of the pair (positions in it).
        if self._arrow_scale is None and n:
            self._arrow_scale = arrow_scale(s.displacement)
        if not self._blueprint_sent:
            self._send_blueprint()
        scale = self._arrow_scale or 1.0
        if n:
            idx = np.linspace(0, n - 1, min(n, MAX_ARROWS)).astype(int)
            inl = est.inliers[idx] if est.inliers is not None and len(est.inliers) == n else np.ones(len(idx), bool)
            self._col("/world/camera/image/flow").add(k, t, origins=s.points[idx], vectors=s.displacement[idx] * scale,
                                                      class_ids=np.where(inl, 1, 2).astype(np.uint16))
        else:
            self._col("/world/camera/image/flow").add(k, t, origins=np.zeros((0, 2)), vectors=np.zeros((0, 2)),
                                                      class_ids=np.zeros(0, np.uint16))
        self._regions(k, t, m.regions)
        omega = est.omega if est.ok else np.full(3, np.nan)
        sigma = np.sqrt(np.clip(np.diag(est.covariance)[:3], 0, None)) if est.covariance is not None \
            else np.full(3, np.nan)
        for axis, label in enumerate("xyz"):
            if np.isfinite(omega[axis]):
                self._col(f"/series/omega/w{label}").add(k, t, scalars=float(omega[axis]))
                # sigma lines only where sigma is of the size of a motion (an 'uncertain' pair's
                # sigma of tens of rad/s would flatten the plot; the state timeline says so)
                if np.isfinite(sigma[axis]) and sigma[axis] * self.camera.focal_px * m.interval <= SIGMA_LINE_MAX_PX:
                    self._col(f"/series/omega/w{label}_plus_sigma").add(k, t, scalars=float(omega[axis] + sigma[axis]))
                    self._col(f"/series/omega/w{label}_minus_sigma").add(k, t,
                                                                         scalars=float(omega[axis] - sigma[axis]))
            if np.isfinite(est.v[axis]):
                self._col(f"/series/v/v{label}").add(k, t, scalars=float(est.v[axis]))
            if self.smoothing and pair.smoothed is not None and np.isfinite(pair.smoothed.omega[axis]):
                self._col(f"/series/omega/w{label}_smooth").add(k, t, scalars=float(pair.smoothed.omega[axis]))
        omega_gt, v_gt = self._ground_truth_motion(m)
        if omega_gt is not None:
            for axis, label in enumerate("xyz"):
                self._col(f"/series/omega/w{label}_gt").add(k, t, scalars=float(omega_gt[axis]))
            if np.all(np.isfinite(v_gt)) and np.all(np.isfinite(est.v)):
                angle = float(np.degrees(np.arccos(np.clip(est.v @ v_gt, -1.0, 1.0))))
                self._col("/series/heading_error").add(k, t, scalars=angle)
        self._speed(k, t, pair)
        if n:
            n_in = int(est.inliers.sum()) if est.inliers is not None else 0
            self._col("/series/inlier_ratio").add(k, t, scalars=n_in / n)
        residual_px = est.residual_rms * self.camera.focal_px * m.interval
        if np.isfinite(residual_px):
            self._col("/series/residual").add(k, t, scalars=float(residual_px))
        status = str(est.status)
        self._col("/states/status").add(k, t, state=status)
        self._col("/states/flow_pass").add(k, t, state="derotated" if m.flow_pass == 2 else "as is")
        self._col("/states/solutions").add(k, t, state="several" if est.alternatives else "one")
        if status != "ok" or self._last_status not in (None, "ok"):
            level = "INFO" if status in ("ok", "pure_rotation", "duplicate") else "WARN"
            why = f": {est.message}" if est.message else ""
            if est.alternatives:
                why += f" ({len(est.alternatives) + 1} solutions)"
            self._col("/log").add(k, t, text=f"frame {k}: {status}{why}", level=level)
        self._last_status = status
        # The second frame: its image and its pose.
        t_next = m.t + m.dt
        self._image(m.next_index, t_next, self._position, m.image)
        self._pose(m.next_index, t_next, pair.R_wc, pair.t_wc)
        self._position += 1
        self._pending += 1
        if self._pending >= BLOCK_PAIRS:
            self.flush_block()

    def _speed(self, k: int, t: float, pair) -> None:
        """The step's speed, ±σ of its ratio to the reference step, and the ground truth's speed
        scaled to the run's at its first moving pair (the run's scale is its own)."""
        m, speed = pair.measurement, float(pair.speed)
        if not (np.isfinite(speed) and pair.motion.ok and np.all(np.isfinite(pair.motion.v))):
            return
        self._col("/series/speed/speed").add(k, t, scalars=speed)
        ratio = pair.scale_ratio
        if pair.scale_source == "ratio" and ratio is not None and np.isfinite(ratio.log_sigma):
            self._col("/series/speed/plus_sigma").add(k, t, scalars=speed * float(np.exp(ratio.log_sigma)))
            self._col("/series/speed/minus_sigma").add(k, t, scalars=speed * float(np.exp(-ratio.log_sigma)))
        poses = self.ground_truth.pair(m) if self.ground_truth is not None else None
        if poses is not None:
            gt_speed = float(np.linalg.norm(poses[1][1:4] - poses[0][1:4])) / m.interval
            if self._gt_speed_scale is None and gt_speed > 0:
                self._gt_speed_scale = speed / gt_speed
            if self._gt_speed_scale is not None:
                self._col("/series/speed/ground_truth").add(k, t, scalars=gt_speed * self._gt_speed_scale)

    def _regions(self, k: int, t: float, reg) -> None:
        if not len(reg):
            return
        mins = np.array([[r.x0, r.y0] for r in reg.regions], float)
        sizes = np.array([[r.x1 - r.x0, r.y1 - r.y0] for r in reg.regions], float)
        residual = np.where(reg.status == "ok", reg.residual_px, np.nan)
        labels = [f"#{r.id} {reg.residual_px[i]:.2f}px" if reg.status[i] == "ok" else f"#{r.id} {reg.status[i]}"
                  for i, r in enumerate(reg.regions)]
        colors = _ramp(residual, REGION_RESIDUAL_SCALE_PX)
        self._col("/world/camera/image/regions").add(k, t, centers=mins + sizes / 2, half_sizes=sizes / 2,
                                                     colors=colors, labels=labels)
        # The labels on points at the boxes' centres: the viewer draws a box's own label under
        # the box, where it reads as the next row's.
        self._col("/world/camera/image/region_labels").add(k, t, positions=mins + sizes / 2, colors=colors,
                                                           labels=labels)
        invariants = reg.invariants.tolist()
        for i, r in enumerate(reg.regions):
            entities = self._invariant_entities.get(r.id)
            if entities is None:
                entities = self._invariant_entities[r.id] = [f"/series/invariants/{key}/region{r.id:02d}"
                                                             for key, _, _ in INVARIANT_NAMES]
            for entity, value in zip(entities, invariants[i]):
                if math.isfinite(value):
                    self._col(entity).add(k, t, scalars=value)

    def log_text(self, text: str, level: str = "INFO") -> None:
        """A note for the whole run (static)."""
        self.rec.log("/log/notes", self.rr.TextLog(text, level=level), static=True)

    # ------------------------------------------------------------------ sending
    def flush_block(self) -> None:
        """Send every buffered row as columns, one chunk per entity."""
        rr = self.rr
        shared_indexes: dict = {}  # most entities have a row at every pair: their time columns made once
        for entity, col in self._columns.items():
            if not len(col):
                continue
            key = (tuple(col.frames), tuple(col.times))
            indexes = shared_indexes.get(key)
            if indexes is None:
                indexes = shared_indexes[key] = [rr.TimeColumn("frame", sequence=np.asarray(col.frames, np.int64)),
                                                 rr.TimeColumn("time", duration=np.asarray(col.times, np.float64))]
            rows = col.rows
            if entity.startswith("/series/"):
                columns = rr.Scalars.columns(scalars=np.asarray([r["scalars"] for r in rows], np.float64))
            elif entity.startswith("/states/"):
                columns = rr.StateChange.columns(state=[r["state"] for r in rows])
            elif entity == "/world/camera/image/frame":
                columns = rr.EncodedImage.columns(blob=[r["blob"] for r in rows], media_type=["image/jpeg"] * len(rows))
            elif entity == "/world/camera/image/video":
                columns = rr.VideoFrameReference.columns_nanos([r["timestamp"] for r in rows])
            elif entity in ("/world/camera", "/world/ground_truth/camera"):
                columns = rr.Transform3D.columns(translation=[r["translation"] for r in rows],
                                                 mat3x3=[r["mat3x3"] for r in rows])
            elif entity.startswith("/world/estimate/"):
                strips = [r["strip"] for r in rows]
                columns = rr.LineStrips3D.columns(strips=strips, colors=[ESTIMATE_COLOR] * len(rows))
            elif entity == "/world/camera/image/flow":
                lengths = [len(r["origins"]) for r in rows]
                columns = rr.Arrows2D.columns(origins=_cat(rows, "origins", 2), vectors=_cat(rows, "vectors", 2),
                                              class_ids=np.concatenate([r["class_ids"] for r in rows]),
                                              radii=[0.6] * sum(lengths)).partition(lengths)
            elif entity == "/world/camera/image/regions":
                lengths = [len(r["centers"]) for r in rows]
                columns = rr.Boxes2D.columns(centers=_cat(rows, "centers", 2), half_sizes=_cat(rows, "half_sizes", 2),
                                             colors=_cat(rows, "colors", 4, np.uint8),
                                             labels=[lab for r in rows for lab in r["labels"]],
                                             show_labels=[False] * sum(lengths)).partition(lengths)
            elif entity == "/world/camera/image/region_labels":
                lengths = [len(r["positions"]) for r in rows]
                columns = rr.Points2D.columns(positions=_cat(rows, "positions", 2), colors=_cat(rows, "colors", 4, np.uint8),
                                              labels=[lab for r in rows for lab in r["labels"]],
                                              radii=[0.5] * sum(lengths),
                                              show_labels=[True] * sum(lengths)).partition(lengths)
            elif entity == "/log":
                columns = rr.TextLog.columns(text=[r["text"] for r in rows], level=[r["level"] for r in rows])
            else:  # pragma: no cover - every entity above
                continue
            self.rec.send_columns(entity, indexes=indexes, columns=columns)
            col.frames.clear()
            col.times.clear()
            col.rows.clear()
        self._pending = 0
        # The next block's strip starts at this block's last point.
        self._block += 1
        self._block_points = self._block_points[-1:]
        # The SDK holds what was sent until its writer has written it: a writer that falls
        # behind (a busy machine; measured with images logged faster than it writes: memory
        # grew by their size, 10-20 KB per frame) is waited for once per block.
        self._flush()

    def _flush(self) -> None:
        """Wait until Rerun's file writer has written what was sent. One that has stopped (a
        full disk) is an OutputError naming the recording (``cannot write DIR/recording.rrd:
        No space left on device``), here and at every later flush, instead of a wait for ever."""
        if self._failed is not None:
            raise OutputError(self._failed)
        size, since = _size(self.path), time.monotonic()
        while True:
            try:
                self.rec.flush(timeout_sec=FLUSH_STEP_S)
                return
            except RuntimeError as exc:  # not written within the step (or the writer has ended)
                if _size(self.path) != size:
                    size, since = _size(self.path), time.monotonic()
                why = _writer_stopped(self.path, str(exc), time.monotonic() - since)
                if why is not None:
                    self._failed = f"cannot write {self.path}: {why}"
                    raise OutputError(self._failed) from None

    def _whole_run(self) -> None:
        """What needs every pose: the whole path (faint, static: the 3-D view frames it from
        the start), a frustum sized to the path, and the ground truth aligned as eval does."""
        rr = self.rr
        if not self._poses:
            return
        frames = np.array([p[0] for p in self._poses])
        times = np.array([p[1] for p in self._poses])
        positions = np.array([p[3] for p in self._poses])
        extent = float(np.max(np.ptp(positions, axis=0))) if len(positions) > 1 else 0.0
        if np.isfinite(extent) and extent > 0:
            self.rec.log("/world/camera/image", rr.Pinhole(image_from_camera=self.camera.K, width=self.camera.width,
                                                           height=self.camera.height,
                                                           image_plane_distance=0.15 * extent), static=True)
        ok = np.all(np.isfinite(positions), axis=1)
        if ok.sum() >= 2:
            self.rec.log("/world/estimate/path", rr.LineStrips3D([positions[ok]], colors=[ESTIMATE_COLOR + [200]],
                                                                 radii=[rr.Radius.ui_points(2.0)]), static=True)
        gt = self.ground_truth
        if gt is None:
            return
        from ..core.evaluation import align_trajectories
        from ..core.trajectory import rotation_from_quaternion

        lines = gt.lines(frames, times)
        inside = lines >= 0
        if inside.sum() < 2:
            return
        g_pos = gt.rows[lines[inside], 1:4]
        g_R = rotation_from_quaternion(gt.rows[lines[inside], 4:8])
        e_R = np.array([p[2] for p in self._poses])[inside]
        s, R, t0 = align_trajectories(positions[inside], g_pos, e_R, g_R)  # gt ~ s R est + t0
        # The ground truth in the estimate's world: x_est = R^T (x_gt - t) / s
        gt_in_est = ((g_pos - t0) @ R) / s
        gt_R_in_est = np.einsum("ji,njk->nik", R, g_R)
        self.rec.log("/world/ground_truth/path", rr.LineStrips3D([gt_in_est], colors=[GT_COLOR],
                                                                 radii=[rr.Radius.ui_points(0.75)]), static=True)
        self.rec.log("/world/ground_truth/camera/frustum",
                     rr.Pinhole(image_from_camera=self.camera.K, width=self.camera.width, height=self.camera.height,
                                image_plane_distance=0.1 * max(extent, 1e-3), color=GT_COLOR), static=True)
        col = self._col("/world/ground_truth/camera")
        for f, tt, p, Rg in zip(frames[inside], times[inside], gt_in_est, gt_R_in_est):
            col.add(int(f), float(tt), translation=p, mat3x3=Rg)

    def close(self) -> None:
        """The blueprint (if the run had no pair), the last block and what needs the whole run;
        the recording's footer. A recording whose writer stopped is only disconnected. One that
        does not end with its footer then (the writer could not write its last blocks: a disk
        that filled as the run ended) is an OutputError naming the recording."""
        try:
            if self._failed is None:
                if not self._blueprint_sent:
                    self._send_blueprint()
                self.flush_block()
                self._whole_run()
                self.flush_block()
        finally:
            self.rec.disconnect()
        if self._failed is None and not self._ended_whole():
            free = free_bytes(self.path)
            why = (os.strerror(errno.ENOSPC) if free is not None and free < LOW_SPACE_BYTES else
                   "Rerun's file writer did not end it (the file has no footer)")
            self._failed = f"cannot write {self.path}: {why}"
            raise OutputError(self._failed)

    def _ended_whole(self) -> bool:
        """The recording ends with its footer (waited for up to FOOTER_WAIT_S, longer while the
        file still grows, as long as the disk has room: the writer's last write may come after
        disconnect)."""
        deadline, size = time.monotonic() + FOOTER_WAIT_S, _size(self.path)
        while not has_footer(self.path):
            free = free_bytes(self.path)
            if time.monotonic() > deadline or (free is not None and free < LOW_SPACE_BYTES):
                return False
            time.sleep(0.05)
            if _size(self.path) != size:
                size, deadline = _size(self.path), time.monotonic() + FOOTER_WAIT_S
        return True


def _cat(rows, key, width, dtype=float):
    parts = [np.asarray(r[key], dtype).reshape(-1, width) for r in rows]
    return np.concatenate(parts) if parts else np.zeros((0, width), dtype)
