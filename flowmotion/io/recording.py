"""The Rerun recording of a run (``recording.rrd``), with a stored default blueprint.

Layout: input frames with the flow (decimated arrows) and the region grid coloured by
planar-fit residual; the 3-D trajectory with the camera frustum at the current pose; time
series of omega (with ground truth when given), v, inlier ratio, residual and the region
invariants; a text log of status changes.

Constant cost per frame: everything that changes per frame is buffered for
:data:`BLOCK_PAIRS` pairs and sent as columns (``send_columns``, one chunk per entity and
block), the trajectory as one growing strip per block (never the whole path again), so the
file's layout - and its size - does not depend on how busy the machine was. Each block is
written when it is full and at ``close()`` (an interrupted run keeps every block it wrote).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

__all__ = ["RecordingWriter", "VIDEO_ASSET_CODECS", "BLOCK_PAIRS"]

# Codecs Rerun's AssetVideo plays (in MP4 containers only).
VIDEO_ASSET_CODECS = {"avc1", "h264", "H264", "av01", "AV01", "vp09", "VP90", "vp9 "}
BLOCK_PAIRS = 32
MAX_ARROWS = 400
OMEGA_COLORS = [[230, 60, 60], [60, 180, 60], [60, 100, 230]]


def _residual_colors(values: np.ndarray, scale: float) -> np.ndarray:
    """Green (small) to red (large) RGBA for residuals; grey for NaN."""
    t = np.clip(np.nan_to_num(values / max(scale, 1e-12), nan=-1.0), -1.0, 1.0)
    out = np.zeros((len(values), 4), np.uint8)
    out[:, 3] = 255
    good = t >= 0
    out[good, 0] = (255 * t[good]).astype(np.uint8)
    out[good, 1] = (255 * (1 - t[good])).astype(np.uint8)
    out[good, 2] = 40
    out[~good, :3] = 128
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
        The input video; referenced as an AssetVideo when Rerun can play its codec.
    codec : str, optional
        The input's FourCC.
    image_every : int
        Log every n-th frame as a JPEG (when the video is not an asset).
    ground_truth : ndarray (M, 8), optional
        TUM rows (line k = frame k): omega is logged beside the estimate.
    """

    def __init__(self, path, camera, video_path: Optional[str] = None, codec: Optional[str] = None,
                 image_every: int = 1, recording_id: Optional[str] = None, ground_truth=None):
        import rerun as rr
        import rerun.blueprint as rrb

        self.rr = rr
        self.camera = camera
        self.image_every = max(int(image_every), 1)
        self.ground_truth = ground_truth
        self.rec = rr.RecordingStream("flowmotion", recording_id=recording_id,
                                      batcher_config=rr.ChunkBatcherConfig.NEVER())
        blueprint = rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial2DView(origin="/camera/image", name="Frames, flow, regions"),
                    rrb.TextLogView(origin="/log", name="Status"),
                    row_shares=[4, 1],
                ),
                rrb.Vertical(
                    rrb.Spatial3DView(origin="/world", name="Trajectory"),
                    rrb.Tabs(
                        rrb.TimeSeriesView(origin="/series/omega", name="omega (rad/s)"),
                        rrb.TimeSeriesView(origin="/series/v", name="v (unit)"),
                        rrb.TimeSeriesView(origin="/series/quality", name="inliers, residual"),
                        rrb.TimeSeriesView(origin="/series/invariants", name="region invariants"),
                    ),
                    row_shares=[1, 1],
                ),
                column_shares=[3, 2],
            ),
            collapse_panels=True,
        )
        self.rec.save(str(path), default_blueprint=blueprint)
        log = self.rec.log
        log("/world", rr.ViewCoordinates.RIGHT_HAND_Y_DOWN, static=True)
        log("/camera/image", rr.Pinhole(image_from_camera=camera.K, width=camera.width, height=camera.height),
            static=True)
        log("/world/camera", rr.Pinhole(image_from_camera=camera.K, width=camera.width, height=camera.height,
                                        image_plane_distance=0.3), static=True)
        for group, labels in {"omega": ["wx", "wy", "wz"], "v": ["vx", "vy", "vz"]}.items():
            for label, color in zip(labels, OMEGA_COLORS):
                log(f"/series/{group}/{label}", rr.SeriesLines(colors=[color], names=[label]), static=True)
                if group == "omega":
                    log(f"/series/{group}/{label}_gt", rr.SeriesPoints(colors=[[c // 2 for c in color]],
                                                                       names=[f"{label} ground truth"],
                                                                       marker_sizes=[1.5]), static=True)
        log("/series/quality/inlier_ratio", rr.SeriesLines(colors=[[200, 150, 30]], names=["inlier ratio"]), static=True)
        log("/series/quality/residual_px", rr.SeriesLines(colors=[[150, 60, 200]], names=["residual px"]), static=True)
        self.video_asset = False
        self._frame_ns = None
        if video_path and codec and codec in VIDEO_ASSET_CODECS and str(video_path).lower().endswith(".mp4"):
            try:
                asset = rr.AssetVideo(path=str(video_path))
                log("/camera/image/video", asset, static=True)
                self._frame_ns = asset.read_frame_timestamps_nanos()
                self.video_asset = True
            except Exception:  # noqa: BLE001 - fall back to images
                self.video_asset = False
        self.rec.flush()
        self._columns: dict[str, _Column] = {}
        self._last_status = None
        self._position = 0  # frames seen so far
        self._block_points: list = []  # trajectory points of the current block (the previous block's last first)
        self._block = 0
        self._pending = 0

    # ------------------------------------------------------------------ buffering
    def _col(self, entity: str) -> _Column:
        col = self._columns.get(entity)
        if col is None:
            col = self._columns[entity] = _Column()
        return col

    def _image(self, frame: int, t: float, position: int, jpeg: Optional[bytes]) -> None:
        if self.video_asset:
            if self._frame_ns is not None and position < len(self._frame_ns):
                self._col("/camera/image/video").add(frame, t, timestamp=int(self._frame_ns[position]))
        elif jpeg is not None:  # the measurement encodes only every image_every-th frame
            self._col("/camera/image/frame").add(frame, t, blob=jpeg)

    def _pose(self, frame: int, t: float, R_wc, t_wc) -> None:
        self._col("/world/camera").add(frame, t, translation=np.asarray(t_wc, float), mat3x3=np.asarray(R_wc, float))
        self._block_points.append(np.asarray(t_wc, float))
        self._col(f"/world/trajectory/block{self._block:05d}").add(frame, t, strip=np.array(self._block_points))

    def start(self, frame: int, t: float, jpeg: Optional[bytes]) -> None:
        """The first frame: its image and the identity pose."""
        self._image(frame, t, 0, jpeg)
        self._pose(frame, t, np.eye(3), np.zeros(3))
        self._position = 1

    def write(self, pair) -> None:
        """One tracked pair (:class:`flowmotion.track.TrackedPair`)."""
        m, est = pair.measurement, pair.motion
        k, t = m.index, m.t
        s = m.samples
        n = len(s)
        # Flow arrows and regions belong to the first frame of the pair (positions in it).
        if n:
            idx = np.linspace(0, n - 1, min(n, MAX_ARROWS)).astype(int)
            inl = est.inliers[idx] if est.inliers is not None and len(est.inliers) == n else np.ones(len(idx), bool)
            colors = np.where(inl[:, None], [[40, 220, 255, 255]], [[255, 60, 60, 255]]).astype(np.uint8)
            self._col("/camera/image/flow").add(k, t, origins=s.points[idx], vectors=s.displacement[idx],
                                                colors=colors)
        else:
            self._col("/camera/image/flow").add(k, t, origins=np.zeros((0, 2)), vectors=np.zeros((0, 2)),
                                                colors=np.zeros((0, 4), np.uint8))
        reg = m.regions
        if len(reg):
            mins = np.array([[r.x0, r.y0] for r in reg.regions], float)
            sizes = np.array([[r.x1 - r.x0, r.y1 - r.y0] for r in reg.regions], float)
            labels = []
            for i, r in enumerate(reg.regions):
                if np.all(np.isfinite(reg.vector[i])):
                    a = reg.vector[i]
                    labels.append(f"#{r.id} a=({a[0]:+.2f},{a[1]:+.2f},{a[2]:+.2f}) "
                                  f"|B|={np.linalg.norm(reg.tensor[i]):.2f} res={reg.residual_px[i]:.2f}px")
                else:
                    labels.append(f"#{r.id} {reg.status[i]}")
            self._col("/camera/image/regions").add(k, t, centers=mins + sizes / 2, half_sizes=sizes / 2,
                                                   colors=_residual_colors(reg.residual_px, 2.0), labels=labels)
            for i, r in enumerate(reg.regions):
                if np.isfinite(reg.invariants[i, 1]):
                    self._col(f"/series/invariants/region{r.id}/trB2").add(k, t, scalars=float(reg.invariants[i, 1]))
        omega = est.omega if est.ok else np.full(3, np.nan)
        for axis, label in enumerate("xyz"):
            if np.isfinite(omega[axis]):
                self._col(f"/series/omega/w{label}").add(k, t, scalars=float(omega[axis]))
            if np.isfinite(est.v[axis]):
                self._col(f"/series/v/v{label}").add(k, t, scalars=float(est.v[axis]))
        gt = self.ground_truth
        if gt is not None and m.next_index < len(gt):
            from ..core.lie import log_so3
            from ..core.trajectory import rotation_from_quaternion

            Ra, Rb = rotation_from_quaternion(gt[m.index, 4:8]), rotation_from_quaternion(gt[m.next_index, 4:8])
            omega_gt = log_so3(Ra.T @ Rb) / m.dt
            for axis, label in enumerate("xyz"):
                self._col(f"/series/omega/w{label}_gt").add(k, t, scalars=float(omega_gt[axis]))
        if n:
            n_in = int(est.inliers.sum()) if est.inliers is not None else 0
            self._col("/series/quality/inlier_ratio").add(k, t, scalars=n_in / n)
        residual_px = est.residual_rms * self.camera.focal_px * m.dt
        if np.isfinite(residual_px):
            self._col("/series/quality/residual_px").add(k, t, scalars=float(residual_px))
        if est.status != self._last_status:
            level = "INFO" if est.status in ("ok", "pure_rotation") else "WARN"
            self._col("/log").add(k, t, text=f"frame {k}: status {est.status}", level=level)
            self._last_status = est.status
        # The second frame: its image and its pose.
        t_next = m.t + m.dt
        self._image(m.next_index, t_next, self._position, m.image)
        self._pose(m.next_index, t_next, pair.R_wc, pair.t_wc)
        self._position += 1
        self._pending += 1
        if self._pending >= BLOCK_PAIRS:
            self.flush_block()

    def log_text(self, text: str, level: str = "INFO") -> None:
        """A note for the whole run (static)."""
        self.rec.log("/log/notes", self.rr.TextLog(text, level=level), static=True)

    # ------------------------------------------------------------------ sending
    def flush_block(self) -> None:
        """Send every buffered row as columns, one chunk per entity."""
        rr = self.rr
        for entity, col in self._columns.items():
            if not len(col):
                continue
            indexes = [rr.TimeColumn("frame", sequence=col.frames), rr.TimeColumn("time", duration=col.times)]
            rows = col.rows
            if entity.startswith("/series/"):
                columns = rr.Scalars.columns(scalars=[r["scalars"] for r in rows])
            elif entity == "/camera/image/frame":
                columns = rr.EncodedImage.columns(blob=[r["blob"] for r in rows], media_type=["image/jpeg"] * len(rows))
            elif entity == "/camera/image/video":
                columns = rr.VideoFrameReference.columns_nanos([r["timestamp"] for r in rows])
            elif entity == "/world/camera":
                columns = rr.Transform3D.columns(translation=[r["translation"] for r in rows],
                                                 mat3x3=[r["mat3x3"] for r in rows])
            elif entity.startswith("/world/trajectory/"):
                strips = [r["strip"] for r in rows]
                columns = rr.LineStrips3D.columns(strips=strips, colors=[[255, 200, 0]] * len(rows))
            elif entity == "/camera/image/flow":
                lengths = [len(r["origins"]) for r in rows]
                columns = rr.Arrows2D.columns(origins=_cat(rows, "origins", 2), vectors=_cat(rows, "vectors", 2),
                                              colors=_cat(rows, "colors", 4, np.uint8),
                                              radii=[0.6] * sum(lengths)).partition(lengths)
            elif entity == "/camera/image/regions":
                lengths = [len(r["centers"]) for r in rows]
                columns = rr.Boxes2D.columns(centers=_cat(rows, "centers", 2), half_sizes=_cat(rows, "half_sizes", 2),
                                             colors=_cat(rows, "colors", 4, np.uint8),
                                             labels=[lab for r in rows for lab in r["labels"]],
                                             show_labels=[False] * sum(lengths)).partition(lengths)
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

    def close(self) -> None:
        self.flush_block()
        self.rec.flush()
        self.rec.disconnect()


def _cat(rows, key, width, dtype=float):
    parts = [np.asarray(r[key], dtype).reshape(-1, width) for r in rows]
    return np.concatenate(parts) if parts else np.zeros((0, width), dtype)
