"""`flowmotion run` on every sequence in ../shared/data and on each synth scene.

Writes docs/sequences.md (median omega error in deg/frame and translation-direction error
per sequence, statuses, speed) and docs/sequences_omega.png (omega against ground truth).

    python benchmarks/sequences.py [--shared ../shared/data] [--frames 60]
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import flowmotion as fm  # noqa: E402
from flowmotion.io.camera import load_camera  # noqa: E402
from flowmotion.pipeline import RunOptions, ground_truth_rates  # noqa: E402
from flowmotion.synth import SCENES, render_scene, write_scene  # noqa: E402


def find_input(folder: Path):
    for pattern in ("*.mkv", "*.mp4", "*.avi"):
        videos = sorted(folder.glob(pattern))
        if videos:
            return videos[0], None
    for sub in ("images", "rgb"):
        if (folder / sub).is_dir():
            times = None
            if (folder / "frame_times.txt").is_file():
                times = [float(line.split()[-1]) for line in (folder / "frame_times.txt").read_text().splitlines()
                         if line.strip() and not line.startswith("#")]
            return folder / sub, times
    raise FileNotFoundError(folder)


def collect_jobs(shared: Path, frames: int, work: Path) -> list:
    """(name, input, camera.json, groundtruth.tum, timestamps) for every shared sequence and synth scene."""
    jobs = []
    if shared.is_dir():
        for folder in sorted(p for p in shared.iterdir() if p.is_dir()):
            inp, times = find_input(folder)
            jobs.append((folder.name, inp, folder / "camera.json", folder / "groundtruth.tum", times))
    for scene in SCENES:
        clip = render_scene(scene, n_frames=frames, size=(320, 240))
        paths = write_scene(clip, work / "synth" / scene)
        jobs.append((f"synth:{scene}", Path(paths["video"]), Path(paths["camera"]), Path(paths["groundtruth"]), None))
    return jobs


def evaluate(run_dir: Path, gt_path: Path, times_all):
    rows = list(csv.DictReader(open(run_dir / "motion.csv")))
    frames = [int(r["frame"]) for r in rows]
    frames_all = frames + [frames[-1] + 1] if frames else []
    times = [float(r["t"]) for r in rows] + ([float(rows[-1]["t"]) + float(rows[-1]["dt"])] if rows else [])
    gt = ground_truth_rates(gt_path, frames_all, times)
    ew, ev, series = [], [], []
    for r in rows:
        k = int(r["frame"])
        if k not in gt:
            continue
        w = np.array([float(r[c]) for c in ("wx", "wy", "wz")])
        v = np.array([float(r[c]) for c in ("vx", "vy", "vz")])
        wg, vg = gt[k]
        dt = float(r["dt"])
        err = np.degrees(np.linalg.norm(w - wg)) * dt
        ew.append(err)
        if np.all(np.isfinite(v)) and np.all(np.isfinite(vg)):
            ev.append(np.degrees(np.arccos(np.clip(v @ vg, -1, 1))))
        series.append((float(r["t"]), w, wg, r["status"]))
    return np.array(ew), np.array(ev), series, [r["status"] for r in rows]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    ap.add_argument("--frames", type=int, default=60, help="frames per synth scene")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="flowmotion-seq-"))
    jobs = collect_jobs(args.shared, args.frames, work)
    results = []
    for name, inp, cam_path, gt_path, times in jobs:
        cam = load_camera(cam_path)
        out = work / "runs" / name.replace(":", "_")
        t0 = time.perf_counter()
        res = fm.run(inp, out, cam, RunOptions(timestamps=times, recording=False, rescale_camera=True))
        elapsed = time.perf_counter() - t0
        ew, ev, series, statuses = evaluate(out, gt_path, times)
        fin = ew[np.isfinite(ew)]
        results.append({"name": name, "pairs": len(statuses), "omega_med": float(np.median(fin)),
                        "omega_rms": float(np.sqrt(np.mean(fin ** 2))), "omega_p95": float(np.percentile(fin, 95)),
                        "none": float(np.mean(~np.isfinite(ew))),
                        "v_med": float(np.median(ev)) if len(ev) else float("nan"),
                        "statuses": {s: statuses.count(s) for s in sorted(set(statuses))},
                        "fps": len(statuses) / elapsed, "series": series})
        print(f"{name}: omega median {results[-1]['omega_med']:.4f} deg/frame, v median {results[-1]['v_med']:.2f} deg, "
              f"{results[-1]['statuses']}, {results[-1]['fps']:.1f} fps", flush=True)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(results), 1, figsize=(9, 2.2 * len(results)), squeeze=False)
    for ax, r in zip(axes[:, 0], results):
        t = np.array([s[0] for s in r["series"]])
        w = np.degrees(np.array([s[1] for s in r["series"]]))
        wg = np.degrees(np.array([s[2] for s in r["series"]]))
        for k, (c, lab) in enumerate(zip("rgb", "xyz")):
            ax.plot(t, wg[:, k], c + "-", lw=2.5, alpha=0.35, label=f"w{lab} ground truth")
            ax.plot(t, w[:, k], c + ".", ms=3, label=f"w{lab} flowmotion")
        ax.set_title(r["name"], fontsize=9)
        ax.set_ylabel("deg/s")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(ncol=6, fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(args.out / "sequences_omega.png", dpi=80)
    plt.close(fig)

    lines = ["# `flowmotion run` on real and synthetic sequences", "",
             f"Command: `python benchmarks/sequences.py --frames {args.frames}`; default settings "
             f"(`--flow dis-medium`, 2000 samples, 4x4 regions), no recording. Machine: {platform.processor() or platform.machine()}, "
             f"Python {platform.python_version()}.", "",
             "Errors per frame pair against ground truth: ω error = |ω − ω_gt|·dt in degrees per frame "
             "(ω_gt = rotvec(R_kᵀ R_k+1)/dt); translation-direction error = angle between v and R_kᵀ(t_k+1 − t_k). "
             "Synth scenes: 320×240, 70° field of view, 30 fps.", "",
             "| sequence | pairs | ω median °/frame | ω RMS | ω p95 | v median ° | no ω | statuses | fps |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        st = ", ".join(f"{k} {v}" for k, v in r["statuses"].items())
        lines.append(f"| {r['name']} | {r['pairs']} | {r['omega_med']:.4f} | {r['omega_rms']:.4f} | {r['omega_p95']:.4f} | "
                     f"{r['v_med']:.2f} | {100 * r['none']:.1f} % | {st} | {r['fps']:.1f} |")
    lines += ["", "![omega against ground truth](sequences_omega.png)", ""]
    (args.out / "sequences.md").write_text("\n".join(lines))
    (args.out / "sequences.json").write_text(json.dumps([{k: v for k, v in r.items() if k != "series"} for r in results],
                                                        indent=2))


if __name__ == "__main__":
    main()
