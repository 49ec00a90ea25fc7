"""Self-calibration (``--camera auto``, ``flowmotion calibrate``) against the true focal length.

    python benchmarks/self_calibration.py [--shared ../shared/data] [--frames 90] [--no-colmap]
    python benchmarks/self_calibration.py --cost      # the issue's cost targets
    python benchmarks/self_calibration.py --routes    # poselib's shared-focal route on the same windows

For every sequence of ../shared/data, the shipped sample, and synth scenes rendered at 40, 60, 90
and 120 degree horizontal fields of view (pinhole; pan, fast turn, corridor, drone: ``--frames``
frames, 320x240) and one fisheye (Kannala-Brandt, 120 degrees, fast turn):

- the estimate against the true focal length: the error, sigma, the error in sigmas, the pairs
  used, or the not-observable reason;
- the omega error (median, deg/frame, against the ground truth) of a default run with the true
  camera and with the estimated one (exactly what ``run --camera auto`` uses), and their ratio;
- the estimate's wall time (decode, tracks, fit), and COLMAP's (pycolmap's incremental mapping
  with one shared SIMPLE_RADIAL camera, self-calibrating, on at most 40 frames spread over the
  clip) focal length and wall time, the anchor a user would compare against.

Writes docs/self_calibration.json, the tables into docs/self_calibration.md (between its
markers) and docs/self_calibration.png (the errors with their sigmas).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from accuracy_gate import SHARED, shared_sequences, statistics  # noqa: E402

MARK_START, MARK_END = "<!-- self_calibration table start -->", "<!-- self_calibration table end -->"
SCENES = ("pan", "fast_turn", "corridor", "drone")
FIELDS_OF_VIEW = (40, 60, 90, 120)
COLMAP_FRAMES = 40


def render(scene: str, hfov: float, frames: int, folder: Path, lens: str = "pinhole") -> Path:
    from flowmotion.synth import render_scene, write_scene

    if not (folder / "groundtruth.tum").is_file():
        write_scene(render_scene(scene, n_frames=frames, size=(320, 240), hfov_deg=hfov, lens=lens), folder)
    return next(p for p in sorted(folder.iterdir()) if p.suffix in (".mkv", ".mp4"))


def sequences(shared: Path, frames: int, cache: Path) -> list:
    """(name, input, camera.json, groundtruth.tum, frame times or None, kind)."""
    jobs = [(*j, "real") for j in shared_sequences(shared)] if shared.is_dir() else []
    sample = ROOT / "sample_data" / "corridor"
    jobs.append(("sample:corridor", sample / "corridor.mp4", sample / "camera.json", sample / "groundtruth.tum", None,
                 "sample"))
    for scene in SCENES:
        for hfov in FIELDS_OF_VIEW:
            d = cache / f"{scene}_{hfov}"
            jobs.append((f"synth:{scene}@{hfov}", render(scene, hfov, frames, d), d / "camera.json",
                         d / "groundtruth.tum", None, "synth"))
    d = cache / "fast_turn_fisheye_120"
    jobs.append(("synth:fast_turn@120 fisheye", render("fast_turn", 120, frames, d, "fisheye"), d / "camera.json",
                 d / "groundtruth.tum", None, "fisheye"))
    return jobs


def colmap_focal(inp, times, work: Path) -> dict:
    """pycolmap's self-calibrated focal length (one shared SIMPLE_RADIAL camera) on at most
    :data:`COLMAP_FRAMES` frames spread over the clip, and its wall time."""
    try:
        import pycolmap
    except ImportError:
        return {"error": "pycolmap not installed (pip install pycolmap)"}
    import cv2

    from flowmotion.io.video import SourceSpec, open_source

    images = work / "images"
    images.mkdir(parents=True, exist_ok=True)
    info, frames = open_source(inp, SourceSpec(timestamps=times, fallback_fps=30.0))
    total = info.n_frames or 0
    step = max(1, total // COLMAP_FRAMES) if total else 1
    for k, frame in enumerate(frames):
        if k % step == 0:
            cv2.imwrite(str(images / f"{k:06d}.png"), frame.gray)
    began = time.perf_counter()
    db = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    try:
        pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  device=pycolmap.Device.cpu)
        pycolmap.match_sequential(db, device=pycolmap.Device.cpu)
        maps = pycolmap.incremental_mapping(db, images, work / "sparse")
    except Exception as exc:  # noqa: BLE001 - reported in the table
        return {"error": f"{type(exc).__name__}: {exc}"[:200], "seconds": time.perf_counter() - began}
    seconds = time.perf_counter() - began
    if not maps:
        return {"error": "no reconstruction", "seconds": seconds}
    rec = max(maps.values(), key=lambda r: r.num_reg_images())
    camera = next(iter(rec.cameras.values()))
    return {"focal_px": float(camera.params[0]), "seconds": seconds, "images": rec.num_reg_images(),
            "of_images": len(list(images.iterdir()))}


def one(job, work: Path, colmap: bool) -> dict:
    from flowmotion.calibrate import auto_camera
    from flowmotion.io.camera import load_camera
    from flowmotion.pipeline import RunOptions, run

    name, inp, cam_path, gt, times, kind = job
    true_cam = load_camera(cam_path)
    f_true = true_cam.fx
    estimate = auto_camera(inp, timestamps=times)
    f = estimate.focal
    row = {"name": name, "kind": kind, "model": true_cam.model, "f_true_px": f_true, "observable": f.observable,
           "weak": f.weak, "reason": f.reason, "f_px": f.focal_px if f.observable else None,
           "sigma_px": f.sigma_px if f.observable else None, "pairs": f.n_pairs, "pairs_used": f.n_informative,
           "seconds": estimate.seconds, "frames_read": estimate.frames}
    if f.observable:
        row["error_pct"] = 100 * (f.focal_px / f_true - 1)
        row["sigma_pct"] = 100 * f.sigma_px / f.focal_px
        row["z"] = (f.focal_px - f_true) / f.sigma_px
    out = work / name.replace(":", "_").replace("@", "_").replace(" ", "_")
    opts = dict(timestamps=times, recording=False, jobs=1, rescale_camera=True)
    began = time.perf_counter()
    run(inp, out / "calibrated", true_cam, RunOptions(**opts, gt=str(gt), gt_match="index"))
    row["run_seconds"] = time.perf_counter() - began
    row["omega_calibrated"] = statistics(out / "calibrated", gt, times)["omega_med"]
    if f.observable:
        run(inp, out / "auto", estimate.camera, RunOptions(**opts, gt=str(gt), gt_match="index"))
        row["omega_auto"] = statistics(out / "auto", gt, times)["omega_med"]
        if row["omega_calibrated"] and row["omega_auto"] is not None:
            row["omega_ratio"] = row["omega_auto"] / row["omega_calibrated"]
    if colmap and kind != "synth" or colmap and name.endswith("@60"):
        row["colmap"] = colmap_focal(inp, times, out / "colmap")
        if "focal_px" in row["colmap"]:
            row["colmap"]["error_pct"] = 100 * (row["colmap"]["focal_px"] / f_true - 1)
    shutil.rmtree(out, ignore_errors=True)
    return row


def _f(x, fmt="{:+.1f}") -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)


def table(rows: list) -> str:
    lines = ["| sequence | true f (px) | estimate (px) | error | σ | error/σ | pairs used | time (s) | "
             "ω median calibrated → auto (°/frame) | ratio | COLMAP f (error, s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["observable"]:
            est = f"{r['f_px']:.1f}" + (" (weak)" if r["weak"] else "")
            err, sig, z = _f(r["error_pct"], "{:+.2f} %"), _f(r["sigma_pct"], "{:.2f} %"), _f(r["z"], "{:+.1f}")
        else:
            est, err, sig, z = f"not observable: {r['reason']}", "–", "–", "–"
        omega = f"{_f(r.get('omega_calibrated'), '{:.4f}')} → {_f(r.get('omega_auto'), '{:.4f}')}"
        c = r.get("colmap")
        col = "–" if not c else (c.get("error", "")[:60] if "focal_px" not in c else
                                 f"{c['focal_px']:.1f} ({c['error_pct']:+.1f} %, {c['seconds']:.0f} s, "
                                 f"{c['images']}/{c['of_images']} images)")
        lines.append(f"| {r['name']} | {r['f_true_px']:.1f} | {est} | {err} | {sig} | {z} | {r['pairs_used']}/{r['pairs']} "
                     f"| {r['seconds']:.1f} | {omega} | {_f(r.get('omega_ratio'), '{:.3f}')} | {col} |")
    observed = [r for r in rows if r["observable"] and r["kind"] != "fisheye"]
    inside = [abs(r["z"]) <= 2 for r in observed]
    real = [abs(r["error_pct"]) for r in observed if r["kind"] in ("real", "sample")]
    synth = [abs(r["error_pct"]) for r in observed if r["kind"] == "synth"]
    ratios = [r["omega_ratio"] for r in observed if r.get("omega_ratio") is not None]
    lines += ["", f"Pinhole sequences with an estimate: {len(observed)}; |error| within 2 σ: {sum(inside)} of "
                  f"{len(inside)}; synth |error| median {_f(np.median(synth) if synth else None, '{:.2f}')} %, "
                  f"max {_f(max(synth) if synth else None, '{:.2f}')} %; real |error| median "
                  f"{_f(np.median(real) if real else None, '{:.2f}')} %, max {_f(max(real) if real else None, '{:.2f}')} %; "
                  f"ω ratio auto/calibrated max {_f(max(ratios) if ratios else None, '{:.3f}')}."]
    return "\n".join(lines)


def plot(rows: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [r for r in rows if r["observable"]]
    fig, ax = plt.subplots(figsize=(10, 4.5))
    y = np.arange(len(shown))
    colors = {"real": "tab:blue", "sample": "tab:green", "synth": "tab:orange", "fisheye": "tab:red"}
    for i, r in enumerate(shown):
        ax.errorbar(r["error_pct"], i, xerr=2 * r["sigma_pct"], fmt="o", color=colors[r["kind"]], capsize=3)
    ax.axvline(0, color="k", lw=0.8)
    ax.set_yticks(y, [r["name"] for r in shown], fontsize=7)
    ax.set_xlabel("focal length error (%), bars: ±2σ")
    ax.set_title("--camera auto against the true focal length")
    ax.invert_yaxis()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


COST_START, COST_END = "<!-- self_calibration cost start -->", "<!-- self_calibration cost end -->"


def cost(cache: Path, repeats: int = 3) -> str:
    """The issue's cost targets on a 300-frame 640x480 render (the corridor walk): a default run
    with the true camera (B), ``run --camera auto`` and ``calibrate`` (A), whole processes, in
    turn B A A' B A A' ...; the ratios pair by pair, their medians."""
    import subprocess

    from flowmotion.synth import render_scene, write_scene

    clip = cache / "corridor_640x480_300"
    if not (clip / "groundtruth.tum").is_file():
        write_scene(render_scene("corridor", n_frames=300, size=(640, 480)), clip)
    video = next(p for p in sorted(clip.iterdir()) if p.suffix in (".mkv", ".mp4"))
    exe = str(Path(sys.executable).with_name("flowmotion"))
    out = Path(tempfile.mkdtemp(prefix="fm-selfcal-cost-"))
    commands = {"run (camera.json)": [exe, "run", str(video), "--camera", str(clip / "camera.json"), "-o",
                                      str(out / "b"), "--overwrite", "-q", "--no-recording"],
                "run --camera auto": [exe, "run", str(video), "--camera", "auto", "-o", str(out / "a"), "--overwrite",
                                      "-q", "--no-recording"],
                "calibrate": [exe, "calibrate", str(video), "-q"]}
    times = {k: [] for k in commands}
    try:
        subprocess.run(commands["run --camera auto"], check=True, capture_output=True)  # warm: kernels, caches
        for _ in range(repeats):
            for name, cmd in commands.items():
                began = time.perf_counter()
                subprocess.run(cmd, check=True, capture_output=True)
                times[name].append(time.perf_counter() - began)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    base = np.array(times["run (camera.json)"])
    lines = [f"`python benchmarks/self_calibration.py --cost` ({time.strftime('%Y-%m-%d')}): 300 frames of the "
             f"corridor render at 640x480, whole processes, {repeats} rounds in turn; ratios to the calibrated run "
             f"of the same round, their median.", "",
             "| command | wall s (median) | ratio to the calibrated run | target |", "|---|---|---|---|"]
    targets = {"run (camera.json)": "", "run --camera auto": "≤ 1.5", "calibrate": "≤ 2"}
    for name, t in times.items():
        lines.append(f"| `{name}` | {np.median(t):.1f} | {np.median(np.array(t) / base):.2f} | {targets[name]} |")
    return "\n".join(lines)


ROUTES_START, ROUTES_END = "<!-- self_calibration routes start -->", "<!-- self_calibration routes end -->"


def routes(jobs: list) -> str:
    """Issue 24's third route, measured on the same tracks: poselib's shared-focal relative pose
    (Kocur et al., CVPR 2024: a minimal solver in RANSAC, then refinement) on every window, the
    median over the windows (and 1.4826 MAD / sqrt(n) as its sigma), against this estimate."""
    import poselib

    from flowmotion.calibrate import track_calibration_pairs
    from flowmotion.core.self_calibration import estimate_focal
    from flowmotion.io.camera import load_camera
    from flowmotion.io.video import SourceSpec, open_source

    lines = ["| sequence | flowmotion: error ± σ | poselib, median of windows: error ± σ | windows | "
             "poselib's per-window spread |", "|---|---|---|---|---|"]
    for name, inp, cam_path, _, times, kind in jobs:
        true_cam = load_camera(cam_path)
        info, frames = open_source(inp, SourceSpec(timestamps=times, fallback_fps=30.0))
        pairs, _ = track_calibration_pairs(frames, info.width, info.height, info.n_frames)
        ours = estimate_focal(pairs, info.width)
        focal = []
        for pair in pairs:
            image_pair, _ = poselib.estimate_shared_focal_relative_pose(pair.first_px, pair.second_px, np.zeros(2),
                                                                        {"max_epipolar_error": 1.0}, {})
            f = image_pair.camera1.focal()
            if np.isfinite(f) and f > 0:
                focal.append(f)
        f_true = true_cam.fx
        mine = (f"{100 * (ours.focal_px / f_true - 1):+.1f} ± {100 * ours.sigma_px / f_true:.1f} %" if ours.observable
                else "not observable")
        if focal:
            focal = np.array(focal)
            med = float(np.median(focal))
            sig = 1.4826 * float(np.median(np.abs(focal - med))) / np.sqrt(len(focal))
            theirs = f"{100 * (med / f_true - 1):+.1f} ± {100 * sig / f_true:.1f} %"
            spread = f"{100 * float(np.std(focal / f_true)):.0f} %"
        else:
            theirs, spread = "no estimate", "–"
        lines.append(f"| {name} | {mine} | {theirs} | {len(pairs)} | {spread} |")
    return "\n".join(lines)


def _write_between(start_mark: str, end_mark: str, text: str) -> None:
    doc = ROOT / "docs" / "self_calibration.md"
    body = doc.read_text()
    start, end = body.index(start_mark) + len(start_mark), body.index(end_mark)
    doc.write_text(body[:start] + "\n" + text + "\n" + body[end:])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", type=Path, default=SHARED)
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--no-colmap", action="store_true")
    ap.add_argument("--only", help="comma-separated names (then nothing is written into docs/)")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "flowmotion-self-calibration")
    ap.add_argument("--cost", action="store_true", help="only the cost table (written into the doc's cost markers)")
    ap.add_argument("--routes", action="store_true", help="only poselib's shared-focal route on the same windows")
    args = ap.parse_args(argv)
    if args.cost:
        text = cost(args.cache)
        print(text)
        _write_between(COST_START, COST_END, text)
        return
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("GLOG_minloglevel", "2")  # COLMAP: warnings and errors only
    jobs = sequences(args.shared, args.frames, args.cache)
    if args.routes:
        text = (f"`python benchmarks/self_calibration.py --routes` ({time.strftime('%Y-%m-%d')}, poselib "
                f"{__import__('poselib').__version__}): the same windows for both\n\n" + routes(jobs))
        print(text)
        _write_between(ROUTES_START, ROUTES_END, text)
        return
    if args.only:
        keep = set(args.only.split(","))
        jobs = [j for j in jobs if j[0] in keep]
    work = Path(tempfile.mkdtemp(prefix="fm-selfcal-"))
    rows = []
    try:
        for job in jobs:
            row = one(job, work, not args.no_colmap)
            rows.append(row)
            print(f"{row['name']}: " + (f"{row['error_pct']:+.2f} % +- {row['sigma_pct']:.2f} %" if row["observable"]
                                        else f"not observable ({row['reason']})")
                  + f", omega {row.get('omega_calibrated')} -> {row.get('omega_auto')}, {row['seconds']:.1f} s", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    text = table(rows)
    print(text)
    if args.only:
        return
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    (ROOT / "docs" / "self_calibration.json").write_text(json.dumps(
        {"command": "python benchmarks/self_calibration.py", "machine": machine, "frames": args.frames,
         "rows": rows}, indent=1, default=float) + "\n")
    stamp = (f"`python benchmarks/self_calibration.py` ({time.strftime('%Y-%m-%d')}, {machine}; synth scenes "
             f"{args.frames} frames, 320x240)\n\n")
    _write_between(MARK_START, MARK_END, stamp + text)
    plot(rows, ROOT / "docs" / "self_calibration.png")


if __name__ == "__main__":
    main()
