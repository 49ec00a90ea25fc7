"""The Rerun recording of a run (``recording.rrd``), with a stored default blueprint.

Layout: input frames with the flow (decimated arrows) and the region grid coloured by
planar-fit residual; the 3-D trajectory with the camera frustum at the current pose; time
series of omega (with ground truth when given), v, inlier ratio, residual and the region
invariants; a text log of status changes. Written as the run goes (``RecordingStream.save``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

__all__ = ["RecordingWriter", "VIDEO_ASSET_CODECS"]

# Codecs Rerun's AssetVideo plays (in MP4 containers only).
VIDEO_ASSET_CODECS = {"avc1", "h264", "H264", "av01", "AV01", "vp09", "VP90", "vp9 "}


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
        Log every n-th frame as a compressed image (when the video is not an asset).
    """

    def __init__(self, path, camera, video_path: Optional[str] = None, codec: Optional[str] = None,
                 image_every: int = 1, recording_id: Optional[str] = None):
        import rerun as rr
        import rerun.blueprint as rrb

        self.rr = rr
        self.camera = camera
        self.image_every = max(int(image_every), 1)
        self.rec = rr.RecordingStream("flowmotion", recording_id=recording_id)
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
        self.rec.log("/world", rr.ViewCoordinates.RIGHT_HAND_Y_DOWN, static=True)
        self.rec.log("/camera/image", rr.Pinhole(image_from_camera=camera.K, width=camera.width,
                                                 height=camera.height), static=True)
        self.rec.log("/world/camera", rr.Pinhole(image_from_camera=camera.K, width=camera.width,
                                                 height=camera.height, image_plane_distance=0.3), static=True)
        names = {"omega": ["wx", "wy", "wz"], "v": ["vx", "vy", "vz"]}
        colors = [[230, 60, 60], [60, 180, 60], [60, 100, 230]]
        for group, labels in names.items():
            for label, color in zip(labels, colors):
                self.rec.log(f"/series/{group}/{label}", rr.SeriesLines(colors=[color], names=[label]), static=True)
                if group == "omega":
                    self.rec.log(f"/series/{group}/{label}_gt", rr.SeriesPoints(colors=[[c // 2 for c in color]],
                                                                              names=[f"{label} ground truth"],
                                                                              marker_sizes=[1.5]), static=True)
        self.rec.log("/series/quality/inlier_ratio", rr.SeriesLines(colors=[[200, 150, 30]], names=["inlier ratio"]),
                     static=True)
        self.rec.log("/series/quality/residual_px", rr.SeriesLines(colors=[[150, 60, 200]], names=["residual px"]),
                     static=True)
        self.video_asset = False
        if video_path and codec and codec in VIDEO_ASSET_CODECS and str(video_path).lower().endswith(".mp4"):
            try:
                asset = rr.AssetVideo(path=str(video_path))
                self.rec.log("/camera/image/video", asset, static=True)
                self._frame_ns = asset.read_frame_timestamps_nanos()
                self.video_asset = True
            except Exception:  # noqa: BLE001 - fall back to images
                self.video_asset = False
        self.positions: list = []
        self._last_status = None

    def set_frame(self, index: int, t: float) -> None:
        self.rec.set_time("frame", sequence=int(index))
        self.rec.set_time("time", duration=float(t))

    def log_image(self, index: int, position: int, gray: np.ndarray) -> None:
        """The input frame: a video-frame reference, or a JPEG every ``image_every`` frames."""
        rr = self.rr
        if self.video_asset:
            if position < len(self._frame_ns):
                self.rec.log("/camera/image/video", rr.VideoFrameReference(nanoseconds=int(self._frame_ns[position]),
                                                                          video_reference="/camera/image/video"))
            return
        if position % self.image_every == 0:
            self.rec.log("/camera/image/frame", rr.Image(gray).compress(jpeg_quality=80))

    def log_flow(self, points: np.ndarray, displacement: np.ndarray, inliers: Optional[np.ndarray],
                 max_arrows: int = 400) -> None:
        rr = self.rr
        n = len(points)
        if n == 0:
            self.rec.log("/camera/image/flow", rr.Clear(recursive=False))
            return
        idx = np.linspace(0, n - 1, min(n, max_arrows)).astype(int)
        colors = np.where((inliers[idx] if inliers is not None else np.ones(len(idx), bool))[:, None],
                          [[40, 220, 255, 255]], [[255, 60, 60, 255]]).astype(np.uint8)
        self.rec.log("/camera/image/flow", rr.Arrows2D(origins=points[idx], vectors=displacement[idx], colors=colors,
                                                       radii=0.6))

    def log_regions(self, results, residual_scale_px: float) -> None:
        rr = self.rr
        if not results:
            return
        mins = np.array([[r.region.x0, r.region.y0] for r in results], float)
        sizes = np.array([[r.region.x1 - r.region.x0, r.region.y1 - r.region.y0] for r in results], float)
        res = np.array([r.residual_px for r in results], float)
        labels = []
        for r in results:
            if np.all(np.isfinite(r.vector)):
                labels.append(f"#{r.region.id} a=({r.vector[0]:+.2f},{r.vector[1]:+.2f},{r.vector[2]:+.2f}) "
                              f"|B|={np.linalg.norm(r.tensor):.2f} res={r.residual_px:.2f}px")
            else:
                labels.append(f"#{r.region.id} {r.status}")
        self.rec.log("/camera/image/regions", rr.Boxes2D(mins=mins, sizes=sizes, colors=_residual_colors(res, residual_scale_px),
                                                         labels=labels, show_labels=False))
        for r in results:
            if np.all(np.isfinite(r.invariants)):
                self.rec.log(f"/series/invariants/region{r.region.id}/trB2", rr.Scalars(float(r.invariants[1])))

    def log_motion(self, omega, v, inlier_ratio: float, residual_px: float, status: str, R_wc, t_wc,
                   omega_gt=None) -> None:
        rr = self.rr
        for k, label in enumerate("xyz"):
            if np.isfinite(omega[k]):
                self.rec.log(f"/series/omega/w{label}", rr.Scalars(float(omega[k])))
            if np.isfinite(v[k]):
                self.rec.log(f"/series/v/v{label}", rr.Scalars(float(v[k])))
            if omega_gt is not None and np.isfinite(omega_gt[k]):
                self.rec.log(f"/series/omega/w{label}_gt", rr.Scalars(float(omega_gt[k])))
        if np.isfinite(inlier_ratio):
            self.rec.log("/series/quality/inlier_ratio", rr.Scalars(float(inlier_ratio)))
        if np.isfinite(residual_px):
            self.rec.log("/series/quality/residual_px", rr.Scalars(float(residual_px)))
        self.rec.log("/world/camera", rr.Transform3D(translation=np.asarray(t_wc, float), mat3x3=np.asarray(R_wc, float)))
        self.positions.append(np.asarray(t_wc, float))
        self.rec.log("/world/trajectory", rr.LineStrips3D([np.array(self.positions)], colors=[[255, 200, 0]]))
        if status != self._last_status:
            level = "INFO" if status in ("ok", "pure_rotation") else "WARN"
            self.rec.log("/log", rr.TextLog(f"status {status}", level=level))
            self._last_status = status

    def log_text(self, text: str, level: str = "INFO") -> None:
        self.rec.log("/log", self.rr.TextLog(text, level=level))

    def close(self) -> None:
        self.rec.disconnect()
