"""The video pipeline: source -> flow -> samples -> planar fits -> ego-motion -> trajectory -> writers.

:func:`run` is what ``flowmotion run`` calls; it can be used from a notebook too. Every
output is written as the run goes, so an interrupted or failed run leaves valid files.
"""

from __future__ import annotations

import platform
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from . import __version__
from .core.egomotion import _failure, estimate_egomotion
from .core.lie import log_so3
from .core.trajectory import integrate_step, quaternion_xyzw, rotation_from_quaternion
from .flow import DEFAULT_FLOW, FlowEstimator
from .io.camera import Camera, CameraError
from .io.video import SourceError, open_source
from .io.writers import MOTION_COLUMNS, CsvWriter, TumWriter, read_tum, write_json_atomic
from .regions import REGION_COLUMNS, analyse_regions, grid_regions, regions_from_masks

__all__ = ["RunOptions", "RunResult", "OutputExistsError", "run", "ground_truth_rates", "rotation_prewarp", "ESTIMATORS"]

ESTIMATORS = ("flowmotion", "linear", "heeger_jepson", "opencv")
CONTINUITY_COST_RATIO = 1.5  # minima within this factor of the best cost compete on continuity
# Continuity: a rotation difference that moves the image by AMBIGUITY_PX counts as much as a
# heading change of HEADING_SCALE_DEG (measured: 3, 10, 30 deg and rotation alone on the real
# sequences; 30 was best or equal on each, docs/accuracy.md).
AMBIGUITY_PX = 2.0  # continuity's unit of rotation difference (the default of --ambiguity-px, but not tied to it)
HEADING_SCALE_DEG = 30.0
PREWARP_AGREEMENT_PX = 2.0  # competing minima must predict the derotation warp to within this
LOOKAHEAD_PAIRS = 3  # pairs at the start of a run held until a later pair can choose among their solutions



def _baseline(name, x, u, dt, focal_px, threshold_px):
    """The comparison estimators on the same samples (camera motion, per second)."""
    from .core.baselines import egomotion_heeger_jepson, egomotion_opencv
    from .core.egomotion import egomotion_linear

    if name == "linear":
        return egomotion_linear(x, u)
    if name == "heeger_jepson":
        return egomotion_heeger_jepson(x, u)
    return egomotion_opencv(x, u, dt=dt, focal_px=focal_px, threshold_px=threshold_px)


class OutputExistsError(RuntimeError):
    """The output directory exists and is not empty."""


@dataclass
class RunOptions:
    """Settings of a run (defaults are flowmotion's; see docs/pipeline.md)."""

    flow: str = DEFAULT_FLOW
    estimator: str = "flowmotion"  # or "linear", "heeger_jepson", "opencv" (baselines, for comparison)
    regions: str = "4x4"  # "none": no region analysis
    masks: Optional[list] = None
    max_samples: int = 2000
    threshold_px: float = 2.0
    flow_precision_px: float = 0.05  # noise floor of the model tests, px per frame
    fb_threshold_px: float = 1.0
    prewarp: str = "auto"  # "auto": flow again on the derotated pair when the rotation moves the image > prewarp_min_px; "off"
    prewarp_min_px: float = 10.0
    ambiguity_px: float = 2.0  # 'ambiguous': a competing minimum's rotation moves the image by more than this
    start: int = 0
    end: Optional[int] = None
    stride: int = 1
    resize: Optional[tuple] = None
    fps: Optional[float] = None
    timestamps: Optional[list] = None
    speed: Optional[float] = None  # m/s; None: unit speed (up to scale)
    plane_distance: Optional[float] = None  # m, perpendicular distance to the dominant plane
    gt: Optional[str] = None  # TUM ground truth, one line per input frame
    recording: bool = True
    image_every: Optional[int] = None  # log every n-th frame image (default: decimate long inputs)
    overwrite: bool = False
    rescale_camera: bool = False
    seed: int = 0


@dataclass
class RunResult:
    out_dir: Path
    summary: dict
    files: dict = field(default_factory=dict)


def ground_truth_rates(path, frames: list[int], times: list[float]) -> dict:
    """Camera angular velocity (rad/s, camera axes) and translation direction per frame pair
    from a TUM ground truth whose line k is frame k: ``rotvec(R_k^T R_k+1) / dt`` and
    ``R_k^T (t_k+1 - t_k)``."""
    rows = read_tum(path)
    out = {}
    for a, b, ta, tb in zip(frames[:-1], frames[1:], times[:-1], times[1:]):
        if b >= len(rows):
            break
        Ra, Rb = rotation_from_quaternion(rows[a, 4:8]), rotation_from_quaternion(rows[b, 4:8])
        d = Ra.T @ (rows[b, 1:4] - rows[a, 1:4])
        n = np.linalg.norm(d)
        out[a] = (log_so3(Ra.T @ Rb) / (tb - ta), d / n if n > 0 else np.full(3, np.nan))
    return out


def _prepare_out_dir(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists():
        if not out_dir.is_dir():
            raise OutputExistsError(f"output path {out_dir} exists and is not a directory")
        if any(out_dir.iterdir()) and not overwrite:
            raise OutputExistsError(f"output directory {out_dir} is not empty (use --overwrite)")
    out_dir.mkdir(parents=True, exist_ok=True)


def run(input_path, out_dir, camera: Camera, options: Optional[RunOptions] = None,
        progress: Optional[Callable[[int, Optional[int]], None]] = None,
        notice: Optional[Callable[[str], None]] = None) -> RunResult:
    """Estimate camera motion for every frame pair of a video or image sequence.

    Parameters
    ----------
    input_path : str or Path
        Video file, image folder or glob.
    out_dir : str or Path
        Output directory (created; refused if not empty unless ``options.overwrite``).
    camera : Camera
        Intrinsics of the input (before ``options.resize``).
    options : RunOptions
    progress : callable(done, total), optional
    notice : callable(str), optional
        Receives warnings meant for the user (also stored in summary.json).

    Returns
    -------
    RunResult with the summary (as in summary.json) and the written files.

    Raises
    ------
    SourceError, CameraError, OutputExistsError, ValueError
        Bad input; nothing but the output directory has been written.
    """
    opts = options or RunOptions()
    out_dir = Path(out_dir)
    notices: list[str] = []

    def warn(msg: str) -> None:
        notices.append(msg)
        if notice:
            notice(msg)

    info, frames = open_source(input_path, fps=opts.fps or camera.fps, start=opts.start, end=opts.end,
                               stride=opts.stride, resize=opts.resize, timestamps=opts.timestamps)
    source_size = (info.width, info.height)
    if opts.resize is None and (camera.width, camera.height) != source_size:
        if not opts.rescale_camera:
            raise CameraError(f"camera is {camera.width}x{camera.height} but the input is "
                              f"{source_size[0]}x{source_size[1]} (pass --rescale-camera to scale the intrinsics)")
        warn(f"camera intrinsics rescaled from {camera.width}x{camera.height} to {source_size[0]}x{source_size[1]}")
        camera = camera.rescaled(*source_size)
    elif opts.resize is not None:
        camera = camera.rescaled(*opts.resize)
    if camera.assumed:
        warn(f"no camera given: {camera.source} (f = {camera.focal_px:.1f} px); angles and headings are "
             f"only as good as that guess")
    if opts.prewarp not in ("auto", "off"):
        raise ValueError(f"prewarp must be 'auto' or 'off', got {opts.prewarp!r}")
    if not (np.isfinite(opts.ambiguity_px) and opts.ambiguity_px > 0):
        raise ValueError(f"ambiguity_px must be positive, got {opts.ambiguity_px!r}")
    if opts.estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {opts.estimator!r}")
    if opts.masks:
        regions = regions_from_masks(opts.masks)
    elif opts.regions == "none":
        regions = []
    else:
        regions = grid_regions(opts.regions, info.width, info.height)
    flow = FlowEstimator(opts.flow, max_samples=opts.max_samples, fb_threshold=opts.fb_threshold_px, seed=opts.seed)
    _prepare_out_dir(out_dir, opts.overwrite)

    files = {"motion": out_dir / "motion.csv", "trajectory": out_dir / "trajectory.tum",
             "regions": out_dir / "regions.csv", "summary": out_dir / "summary.json"}
    if opts.recording:
        files["recording"] = out_dir / "recording.rrd"
    scale_policy = ("speed" if opts.speed else "plane_distance" if opts.plane_distance else "unit")
    summary = {
        "flowmotion": __version__,
        "versions": _versions(),
        "input": {**info.to_dict(), "start": opts.start, "end": opts.end, "stride": opts.stride},
        "camera": camera.to_dict(),
        "settings": {k: v for k, v in asdict(opts).items() if k not in ("masks", "timestamps")},
        "scale": {"policy": scale_policy,
                  "meaning": {"unit": "translation up to scale: unit speed (1 per second)",
                              "speed": f"metres, at {opts.speed} m/s",
                              "plane_distance": f"metres, from the dominant plane at {opts.plane_distance} m"}[scale_policy]},
        "notices": notices,
        "status": "running",
        "frames_processed": 0,
        "counts": {},
        "timings_s": {},
        "files": {k: str(v) for k, v in files.items()},
    }
    write_json_atomic(files["summary"], summary)
    motion_w = CsvWriter(files["motion"], MOTION_COLUMNS)
    regions_w = CsvWriter(files["regions"], REGION_COLUMNS)
    tum_w = TumWriter(files["trajectory"], "t tx ty tz qx qy qz qw: camera-to-world, world = first camera, "
                                           f"OpenCV axes; scale: {summary['scale']['meaning']}")
    recorder = None
    timings = {k: 0.0 for k in ("decode", "flow", "egomotion", "regions", "write", "recording")}
    counts: dict = {}
    gt = None
    end_status = "error"
    error_message = None
    n_total = None
    if info.n_frames:
        stop = info.n_frames if opts.end is None else min(opts.end, info.n_frames)
        n_total = max(0, (stop - opts.start + opts.stride - 1) // opts.stride)
    try:
        if opts.recording:
            from .io.recording import RecordingWriter

            every = opts.image_every or max(1, (n_total or 0) // 300)
            recorder = RecordingWriter(files["recording"], camera,
                                       video_path=str(input_path) if info.kind == "video" else None,
                                       codec=info.codec if (opts.resize is None and opts.start == 0
                                                             and opts.stride == 1) else None,
                                       image_every=every)
            for msg in notices:
                recorder.log_text(msg, "WARN")
        R_wc, t_wc = np.eye(3), np.zeros(3)
        prev = None
        speed = opts.speed if opts.speed else (1.0 if not opts.plane_distance else np.nan)
        continuity = _Continuity(focal_px=camera.focal_px)
        position = 0
        t0 = time.perf_counter()
        lookahead = _StartLookahead(camera.focal_px)
        source = iter(frames)
        while True:
            stopped = None  # an interruption or error while reading or estimating
            try:
                frame = next(source, None)
                timings["decode"] += time.perf_counter() - t0
                if frame is None:  # end of the source: release what the look-ahead still holds
                    ready = lookahead.push(None)
                elif prev is None:
                    tum_w.write(frame.time, t_wc, quaternion_xyzw(R_wc))
                    if recorder:
                        t1 = time.perf_counter()
                        recorder.set_frame(frame.index, frame.time)
                        recorder.log_image(frame.index, position, frame.gray)
                        recorder.log_motion(np.full(3, np.nan), np.full(3, np.nan), np.nan, np.nan, "start", R_wc, t_wc)
                        timings["recording"] += time.perf_counter() - t1
                    prev = frame
                    position += 1
                    if progress:
                        progress(0, n_total)
                    t0 = time.perf_counter()
                    continue
                else:
                    ready = lookahead.push(_measure_pair(flow, prev, frame, position, camera, opts, continuity, timings))
                    prev = frame
                    position += 1
            except BaseException as exc:  # noqa: BLE001 - what is held is written first, then re-raised
                stopped = exc
                ready = lookahead.push(None)
            for pair in ready:
                pos = pair.position
                est, samples, x1, u, dt = pair.est, pair.samples, pair.x1, pair.u, pair.dt
                continuity.update(est)
                if opts.plane_distance and est.status == "planar":
                    p, q = est.diagnostics.get("plane_gradient", (np.nan, np.nan))
                    r = opts.plane_distance * np.sqrt(1 + p * p + q * q)
                    speed = float(est.diagnostics.get("speed_over_depth", np.nan) * r)
                t1 = time.perf_counter()
                region_results = analyse_regions(regions, samples.points, x1, u, samples.weights, dt, camera.focal_px)
                timings["regions"] += time.perf_counter() - t1
                omega = est.omega if est.ok else np.full(3, np.nan)
                R_wc, t_wc = integrate_step(R_wc, t_wc, omega, est.v, dt, speed)
                quat = quaternion_xyzw(R_wc)
                n_in = int(est.inliers.sum()) if est.inliers is not None else 0
                inlier_ratio = n_in / len(x1) if len(x1) else np.nan
                sigma = est.covariance[:3, :3].diagonal() ** 0.5 if est.covariance is not None else np.full(3, np.nan)
                row = {"frame": pair.prev.index, "t": pair.prev.time, "dt": dt,
                       "wx": omega[0], "wy": omega[1], "wz": omega[2],
                       "vx": est.v[0], "vy": est.v[1], "vz": est.v[2], "px": t_wc[0], "py": t_wc[1], "pz": t_wc[2],
                       "qx": quat[0], "qy": quat[1], "qz": quat[2], "qw": quat[3], "status": est.status,
                       "inlier_ratio": inlier_ratio, "residual_px": est.residual_rms * camera.focal_px * dt,
                       "n_samples": len(x1), "wx_sigma": sigma[0], "wy_sigma": sigma[1], "wz_sigma": sigma[2],
                       "model": est.diagnostics.get("model", ""), "n_inliers": n_in,
                       "sigma_px": est.diagnostics.get("sigma", np.nan) * camera.focal_px * dt, "speed": speed,
                       "alternatives": len(est.alternatives),
                       "flow_pass": 2 if est.diagnostics.get("prewarp") else 1,
                       "alternative_omega_gap": _alternative_gap(est)}
                t1 = time.perf_counter()
                motion_w.write(row)
                for rr_ in region_results:
                    regions_w.write(rr_.row(pair.prev.index, pair.prev.time))
                tum_w.write(pair.frame.time, t_wc, quat)
                timings["write"] += time.perf_counter() - t1
                counts[est.status] = counts.get(est.status, 0) + 1
                if recorder:
                    t1 = time.perf_counter()
                    if gt is None and opts.gt:
                        gt = read_tum(opts.gt)
                    omega_gt = None
                    if gt is not None and pair.frame.index < len(gt):
                        Ra = rotation_from_quaternion(gt[pair.prev.index, 4:8])
                        Rb = rotation_from_quaternion(gt[pair.frame.index, 4:8])
                        omega_gt = log_so3(Ra.T @ Rb) / dt
                    recorder.set_frame(pair.prev.index, pair.prev.time)
                    recorder.log_flow(samples.points, samples.displacement, est.inliers)
                    recorder.log_regions(region_results, residual_scale_px=2.0)
                    recorder.log_motion(omega, est.v, inlier_ratio, row["residual_px"], est.status, R_wc, t_wc, omega_gt)
                    recorder.set_frame(pair.frame.index, pair.frame.time)
                    recorder.log_image(pair.frame.index, pos, pair.frame.gray)
                    timings["recording"] += time.perf_counter() - t1
                summary["frames_processed"] = pos
                if progress:
                    progress(pos, n_total)
            if stopped is not None:
                raise stopped
            if frame is None:
                break
            t0 = time.perf_counter()
        if position < 2:
            raise SourceError(f"{input_path}: fewer than two frames in the selected range")
        end_status = "completed"
    except KeyboardInterrupt:
        end_status = "interrupted"
        raise
    except Exception as exc:  # noqa: BLE001 - recorded, then re-raised
        error_message = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        for w in (motion_w, regions_w, tum_w):
            w.close()
        if recorder is not None:
            recorder.close()
        summary["status"] = end_status
        if error_message:
            summary["error"] = error_message
        summary["counts"] = counts
        summary["timings_s"] = {k: round(v, 4) for k, v in timings.items()}
        n = summary["frames_processed"]
        summary["fps"] = n / max(sum(timings.values()), 1e-9) if n else 0.0
        write_json_atomic(files["summary"], summary)
    return RunResult(out_dir, summary, {k: str(v) for k, v in files.items()})


@dataclass
class _Pair:
    """One estimated frame pair on its way to the writers."""

    prev: object  # Frame
    frame: object  # Frame
    dt: float
    position: int  # position of ``frame`` in the processed range
    samples: object  # FlowSamples
    x1: np.ndarray
    u: np.ndarray
    est: object  # Egomotion


class _StartLookahead:
    """The choice among equally good solutions at the start of a run, made by a later pair.

    Continuity chooses between the minima of a nearly planar or ambiguous frame by the
    previous frame's motion; the first pairs of a run have none. Such pairs (an estimate with
    alternatives, before any pair with an omega has been written) are held - at most
    LOOKAHEAD_PAIRS of them - until a pair arrives that has an omega and a single solution;
    its motion then chooses for the held ones, backwards (camera motion is as smooth
    backwards as forwards). When none comes within the limit (or the source ends), the held
    pairs are chosen forwards from the first, as continuity does everywhere else. Everything
    after the first released pair goes straight through: rows are written at most
    LOOKAHEAD_PAIRS pairs late, and only at the start of a run."""

    def __init__(self, focal_px: float):
        self.focal_px = focal_px
        self.held: list = []
        self.started = False  # a pair with an omega has been released

    def push(self, pair: Optional[_Pair]) -> list:
        """Pairs ready to be written, in order. ``None`` (end of the source) releases all."""
        if pair is not None and not self.started and pair.est.ok and pair.est.alternatives \
                and len(self.held) < LOOKAHEAD_PAIRS:
            self.held.append(pair)
            return []
        ready = self.held + ([pair] if pair is not None else [])
        self.held = []
        if not ready:
            return ready
        last = ready[-1].est
        if last.ok and not last.alternatives:
            anchor = last
            for p in reversed(ready[:-1]):
                later = _Continuity(focal_px=self.focal_px, last_omega=anchor.omega,
                                    last_v=anchor.v if np.all(np.isfinite(anchor.v)) else None)
                p.est = later.resolve(p.est, p.dt)
                anchor = p.est  # held pairs all have an omega
        else:
            forward = _Continuity(focal_px=self.focal_px)
            for p in ready:
                p.est = forward.resolve(p.est, p.dt)
                forward.update(p.est)
        self.started = self.started or any(p.est.ok for p in ready)
        return ready


def _measure_pair(flow, prev, frame, position: int, camera: Camera, opts: RunOptions, continuity: "_Continuity",
                  timings: dict) -> "_Pair":
    """Flow and ego-motion of one frame pair: the first pass, and on a fast turn the second
    pass on the pair derotated by the first estimate (kept when it fits its flow at least as
    well). Adds to ``timings["flow"]`` and ``timings["egomotion"]``."""
    dt = frame.time - prev.time
    if not dt > 0:
        raise SourceError(f"frame {frame.index}: time does not increase ({prev.time} -> {frame.time})")
    seed = opts.seed + frame.index
    t1 = time.perf_counter()
    samples = flow(prev.gray, frame.gray)
    t2 = time.perf_counter()
    est, x1, u = _estimate_pair(samples, camera, dt, opts, seed, continuity)
    H = _derotation_warp(camera, est, dt, opts.prewarp_min_px) if opts.prewarp == "auto" else None
    t3 = time.perf_counter()
    timings["flow"] += t2 - t1
    timings["egomotion"] += t3 - t2
    if H is not None:
        samples2 = flow(prev.gray, frame.gray, prewarp=H)
        t4 = time.perf_counter()
        est2, x1_2, u_2 = _estimate_pair(samples2, camera, dt, opts, seed, continuity)
        timings["flow"] += t4 - t3
        timings["egomotion"] += time.perf_counter() - t4
        if est2.ok and est2.residual_rms <= est.residual_rms:
            samples, x1, u = samples2, x1_2, u_2
            est = replace(est2, diagnostics={**est2.diagnostics, "prewarp": True})
    return _Pair(prev, frame, dt, position, samples, x1, u, est)


def _estimate_pair(samples, camera: Camera, dt: float, opts: RunOptions, seed: int, continuity: "_Continuity"):
    """Ego-motion of one frame pair from its flow samples, with the choice among equally good
    solutions made by continuity. Returns (estimate, normalized points, flow per second)."""
    x1 = camera.normalize(samples.points)
    x2 = camera.normalize(samples.points + samples.displacement)
    u = (x2 - x1) / dt
    if len(x1) >= 8 and opts.estimator == "flowmotion":
        est = estimate_egomotion(x1, u, dt=dt, weights=samples.weights, focal_px=camera.focal_px,
                                 threshold_px=opts.threshold_px, flow_precision_px=opts.flow_precision_px, seed=seed,
                                 ambiguity_px=opts.ambiguity_px)
    elif len(x1) >= 8:
        est = _baseline(opts.estimator, x1, u, dt, camera.focal_px, opts.threshold_px)
    else:
        est = _failure("degenerate", len(x1), "estimate_egomotion", f"only {len(x1)} flow samples (texture? exposure?)")
    return continuity.resolve(est, dt), x1, u


@dataclass
class _Continuity:
    """What the previous frames say about the next one: the last omega, and the last plane
    when the last frame was planar. Camera motion is smooth, so where several solutions fit
    about as well, the one that continues it is chosen."""

    focal_px: float = 500.0
    last_omega: Optional[np.ndarray] = None
    last_v: Optional[np.ndarray] = None
    last_normal: Optional[np.ndarray] = None  # plane normal of the last frame, if it was planar

    def resolve(self, est, dt: float):
        # A rotation difference that moves the image by AMBIGUITY_PX counts as one unit.
        scale = AMBIGUITY_PX / (self.focal_px * dt)
        if est.status == "planar" and est.alternatives:
            return _resolve_planar(est, self.last_normal, dt, self.last_omega, self.last_v, scale)[0]
        if est.status in ("ok", "ambiguous") and est.alternatives and self.last_omega is not None:
            # Nearly planar scenes: several minima fit about as well.
            return _closest(est, self.last_omega, self.last_v, scale)
        return est

    def update(self, est) -> None:
        if est.ok:
            self.last_omega = est.omega
            self.last_v = est.v if np.all(np.isfinite(est.v)) else self.last_v
        self.last_normal = est.diagnostics.get("plane_normal") if est.status == "planar" else None


def _departure(c, last_omega, last_v, omega_scale: float) -> float:
    """How far a candidate departs from the previous frame's motion: |omega - omega_last| in
    units of ``omega_scale`` (rad/s) plus the angle between the headings in units of
    HEADING_SCALE_DEG (when both are known). Infinite for a candidate without an omega."""
    if not np.all(np.isfinite(c.omega)):
        return np.inf
    d = float(np.linalg.norm(c.omega - last_omega)) / omega_scale
    if last_v is not None and np.all(np.isfinite(last_v)) and np.all(np.isfinite(c.v)):
        d += float(np.degrees(np.arccos(np.clip(c.v @ last_v, -1.0, 1.0)))) / HEADING_SCALE_DEG
    return d


def _resolve_planar(est, last_normal, dt, last_omega=None, last_v=None, omega_scale=1.0):
    """Choose among a planar estimate's solutions: the plane that continues the last frame's
    plane when the last frame was planar too, else the rotation closest to the last frame's,
    else the estimator's order (every sample in front of the camera first)."""
    from dataclasses import replace

    candidates = [est, *est.alternatives]
    planar = [c for c in candidates if c.status == "planar"]
    if last_normal is not None:
        def angle(c):
            n_pred = _rotation(c.omega, dt).T @ last_normal  # the plane's normal in the new camera frame
            n = c.diagnostics.get("plane_normal")
            return -abs(float(n @ n_pred)) if n is not None else 0.0
        chosen = min(planar, key=angle)
    elif last_omega is not None:
        chosen = min(candidates, key=lambda c: _departure(c, last_omega, last_v, omega_scale))
    else:
        chosen = candidates[0]
    others = tuple(replace(c, alternatives=()) for c in candidates if c is not chosen)
    chosen = replace(chosen, alternatives=others)
    return chosen, chosen.diagnostics.get("plane_normal") if chosen.status == "planar" else None


def _closest(est, last_omega, last_v=None, omega_scale=1.0):
    """Of an estimate and its alternatives that fit about as well, the one that departs least
    from the previous frame's motion (:func:`_departure`)."""
    from dataclasses import replace

    candidates = [est, *est.alternatives]
    costs = [c.diagnostics.get("robust_cost", np.nan) for c in candidates]
    best_cost = np.nanmin(costs) if np.any(np.isfinite(costs)) else np.nan
    # Only minima that fit about as well as the best compete (CONTINUITY_COST_RATIO).
    candidates = [c for c, k in zip(candidates, costs) if not np.isfinite(best_cost) or k <= CONTINUITY_COST_RATIO * best_cost]
    chosen = min(candidates, key=lambda c: _departure(c, last_omega, last_v, omega_scale))
    candidates = [est, *est.alternatives]
    if chosen is est:
        return est
    others = tuple(replace(c, alternatives=()) for c in candidates if c is not chosen)
    diagnostics = {**est.diagnostics, **chosen.diagnostics, "chosen_by": "continuity"}
    covariance = chosen.covariance if chosen.covariance is not None else est.covariance
    # The frame stays as ambiguous (or not) as the estimator found it.
    return replace(chosen, status=est.status, covariance=covariance, diagnostics=diagnostics, alternatives=others)


def rotation_prewarp(camera: Camera, omega, dt: float, min_px: float = 10.0) -> Optional[np.ndarray]:
    """The homography ``K R^T K^-1`` (pixels of the first frame to the second) of the camera
    rotation ``R = exp(omega dt)`` (``omega``: camera angular velocity, rad/s), or None when
    there is no prediction or it moves no image corner or the centre by more than ``min_px``
    pixels (then the flow method is run on the frames as they are). Lens distortion is
    ignored: the warp is only a prediction that the flow then corrects."""
    if omega is None or not np.all(np.isfinite(omega)):
        return None
    K = camera.K
    H = K @ _rotation(np.asarray(omega, float), dt).T @ np.linalg.inv(K)
    w, h = camera.width, camera.height
    pts = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1], [camera.cx, camera.cy, 1]], float)
    moved = pts @ H.T
    if np.any(moved[:, 2] <= 0):
        return None
    shift = np.linalg.norm(moved[:, :2] / moved[:, 2:3] - pts[:, :2], axis=1)
    return H if float(shift.max()) > min_px else None


def _derotation_warp(camera: Camera, est, dt: float, min_px: float) -> Optional[np.ndarray]:
    """The pre-warp for a second flow pass, or None: only for a rotation that moves the image
    by more than ``min_px`` and that every competing minimum (``est.alternatives``) predicts
    to within PREWARP_AGREEMENT_PX (a warp by a wrong basin's rotation would bias the flow
    towards it)."""
    if not est.ok:
        return None
    H = rotation_prewarp(camera, est.omega, dt, min_px)
    if H is None:
        return None
    corners = np.array([[0, 0, 1], [camera.width - 1, 0, 1], [0, camera.height - 1, 1],
                        [camera.width - 1, camera.height - 1, 1]], float)

    def moved(M):
        p = corners @ M.T
        return p[:, :2] / p[:, 2:3]

    for alt in est.alternatives:
        if not np.all(np.isfinite(alt.omega)):
            continue
        Ha = rotation_prewarp(camera, alt.omega, dt, 0.0)
        if Ha is None or np.max(np.linalg.norm(moved(Ha) - moved(H), axis=1)) > PREWARP_AGREEMENT_PX:
            return None
    return H


def _alternative_gap(est) -> float:
    """Largest |omega_alt - omega| (rad/s) over the alternatives; 0 when there are none."""
    if not est.ok:
        return np.nan
    gaps = [float(np.linalg.norm(a.omega - est.omega)) for a in est.alternatives if np.all(np.isfinite(a.omega))]
    return max(gaps, default=0.0)


def _rotation(omega, dt):
    from .core.lie import exp_so3

    return exp_so3(np.nan_to_num(omega) * dt)


def _versions() -> dict:
    import cv2
    import scipy

    out = {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
           "opencv": cv2.__version__}
    try:
        import rerun

        out["rerun"] = rerun.__version__
    except ImportError:  # pragma: no cover
        pass
    return out
