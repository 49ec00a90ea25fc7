"""Accuracy on real footage: flowmotion against its other estimators and the OpenCV route.

    python benchmarks/accuracy.py [--frames 60]   # writes docs/accuracy.md

On every sequence in ../shared/data and each synth scene: flowmotion at default settings,
flowmotion's linear and Heeger-Jepson estimators and OpenCV's findEssentialMat (USAC_MAGSAC) +
recoverPose on the same flow samples, and OpenCV on its own LK tracks. Per sequence and method:
omega median / RMS / p95 (deg/frame), translation-direction median (deg), share of frame pairs
without an omega, frames per second (whole pipeline, one run on this machine).
"""

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
import flowmotion as fm  # noqa: E402
from flowmotion.io.camera import load_camera  # noqa: E402
from flowmotion.pipeline import RunOptions  # noqa: E402
from flowmotion.synth import SCENES, render_scene, write_scene  # noqa: E402
from sequences import evaluate, find_input  # noqa: E402

METHODS = {
    "flowmotion": dict(estimator="flowmotion"),
    "linear": dict(estimator="linear"),
    "heeger_jepson": dict(estimator="heeger_jepson"),
    "opencv (same flow)": dict(estimator="opencv"),
    "opencv (own LK tracks)": dict(estimator="opencv", flow="lk"),
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=60, help="frames per synth scene")
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="flowmotion-acc-"))
    jobs = []
    if args.shared.is_dir():
        for folder in sorted(p for p in args.shared.iterdir() if p.is_dir()):
            inp, times = find_input(folder)
            jobs.append((folder.name, inp, folder / "camera.json", folder / "groundtruth.tum", times))
    for scene in SCENES:
        p = write_scene(render_scene(scene, n_frames=args.frames), work / "synth" / scene)
        jobs.append((f"synth:{scene}", Path(p["video"]), Path(p["camera"]), Path(p["groundtruth"]), None))
    table = []
    for name, inp, cam, gt, times in jobs:
        for method, opts in METHODS.items():
            out = work / "runs" / f"{name.replace(':', '_')}-{method.split()[0]}-{len(table)}"
            t0 = time.perf_counter()
            fm.run(inp, out, load_camera(cam), RunOptions(timestamps=times, recording=False, regions="none",
                                                         rescale_camera=True, **opts))
            elapsed = time.perf_counter() - t0
            ew, ev, _, statuses = evaluate(out, gt, times)
            finite = ew[np.isfinite(ew)]
            fin_med = float(np.median(finite)) if len(finite) else np.nan
            ok_outliers = int(np.sum((np.array(statuses)[: len(ew)] == "ok") & (ew > 5 * fin_med)))
            row = {"sequence": name, "method": method, "pairs": len(statuses),
                   "med": float(np.median(finite)) if len(finite) else np.nan,
                   "rms": float(np.sqrt(np.mean(finite ** 2))) if len(finite) else np.nan,
                   "p95": float(np.percentile(finite, 95)) if len(finite) else np.nan,
                   "v_med": float(np.nanmedian(ev)) if len(ev) else np.nan,
                   "none": float(np.mean(~np.isfinite(ew))), "fps": len(statuses) / elapsed,
                   "ok_above_5x": ok_outliers}
            table.append(row)
            print(f"{name:24s} {method:24s} med {row['med']:.4f} rms {row['rms']:.4f} p95 {row['p95']:.4f} "
                  f"v {row['v_med']:.2f} none {100 * row['none']:.1f}% {row['fps']:.1f} fps", flush=True)
    lines = ["# Accuracy on real and synthetic footage", "",
             f"Command: `python benchmarks/accuracy.py --frames {args.frames}`; machine: "
             f"{platform.processor() or platform.machine()}, Python {platform.python_version()}. Flow: DIS medium "
             "(2000 samples) for all but the last method, which tracks its own Shi-Tomasi corners with pyramidal LK. "
             "ω error per frame pair = |ω − ω_gt|·dt (°/frame); v = translation-direction error (°); "
             "none = share of pairs without an ω; fps = whole pipeline (no regions, no recording).", "",
             "| sequence | method | ω median | ω RMS | ω p95 | v median ° | none | fps |", "|---|---|---|---|---|---|---|---|"]
    for r in table:
        lines.append(f"| {r['sequence']} | {r['method']} | {r['med']:.4f} | {r['rms']:.4f} | {r['p95']:.4f} | "
                     f"{r['v_med']:.2f} | {100 * r['none']:.1f} % | {r['fps']:.1f} |")
    lines += ["", "## Targets (flowmotion against the OpenCV route on the same flow and on its own tracks)", "",
              "| sequence | median ≤ OpenCV's | RMS ≤ OpenCV's | OpenCV flips (RMS > 3× median) → ours ≤ 0.5× its RMS "
              "| no ω ≤ 5 % | no `ok` frame > 5× median | sequence target |", "|---|---|---|---|---|---|---|"]
    by = {}
    for r in table:
        by.setdefault(r["sequence"], {})[r["method"]] = r
    for seq, rows in by.items():
        ours = rows["flowmotion"]
        cv = [rows["opencv (same flow)"], rows["opencv (own LK tracks)"]]
        med_ok = all(ours["med"] <= c["med"] for c in cv)
        rms_ok = all(ours["rms"] <= c["rms"] for c in cv)
        flips = [c for c in cv if c["rms"] > 3 * c["med"]]
        flip_ok = all(ours["rms"] <= 0.5 * c["rms"] for c in flips) if flips else None
        target = ""
        if seq == "ecd_slider_hdr_close":
            target = f"ω ≤ 0.2: {ours['med']:.3f}, v ≤ 10°: {ours['v_med']:.1f}"
        elif seq.startswith("synth:"):
            lim_w, lim_v = (0.1, 5.0) if seq in ("synth:fast_turn", "synth:moving_object") else (0.02, 2.0)
            target = f"ω ≤ {lim_w}: {ours['med']:.4f}, v ≤ {lim_v}°: {ours['v_med']:.2f}"
        yes = lambda b: "—" if b is None else ("yes" if b else "NO")  # noqa: E731
        lines.append(f"| {seq} | {yes(med_ok)} | {yes(rms_ok)} | {yes(flip_ok)} | {yes(ours['none'] <= 0.05)} | "
                     f"{yes(ours['ok_above_5x'] == 0)} ({ours['ok_above_5x']}) | {target} |")
    lines.append("")
    (ROOT / "docs" / "accuracy.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
