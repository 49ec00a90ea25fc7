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
from sequences import collect_jobs, evaluate  # noqa: E402


FINDINGS = """## Findings (what moved the numbers, and what is left)

- **ecd_slider_hdr_close** (the planar-degeneracy test). Three causes, each measured with
  `flowmotion run` on the sequence: (1) the frames are 8-bit with gray levels 0-27 (median 0):
  DIS on them gave omega 0.29 deg/frame; stretching the contrast of such frames (one gain for
  both frames of a pair, then a 1-px blur) brought 0.17. (2) With 2000 samples the model tests
  rejected the planar model for sub-pixel, spatially correlated flow errors: a 0.05 px precision
  floor. (3) The general cost of a nearly planar scene keeps the basin of the plane's second
  interpretation: a lateral translation passes for a 0.67 rad/s rotation with a forward
  translation (v 85 deg off), and in those frames the truth has a lower robust cost than the
  estimate (e.g. 338 vs 441 in frame 20) while 10-46 % of the inliers sit behind the camera (the
  true basin: under 2.5 %). Restarting the refinement from both Kanatani solutions when more than
  5 % are behind, and choosing among the minima within 1.5x of the best cost by continuity of
  omega, gave 0.125 deg/frame (RMS 0.36) and a 7.0 deg heading. Left: 9 `ok` frames above 5x the
  median, all among the first 45 pairs (4-6, 10-13, 20, 43): the chain starts, or restarts, in a
  twin basin (omega_y = -0.83 or +0.66 rad/s) before continuity holds it; frames 100-148 are
  mostly the sensor's static row pattern (flow 0.08 px) with a few moving objects at the bottom.
- **tartanair_factory**: median 0.070 and RMS 0.18 against OpenCV's 0.18 / 0.59 (same flow) and
  0.22 / 0.40 (own tracks). The RMS came down from 0.35 when planar frames stopped trusting a
  stale plane: the two worst pairs (65, 67: 2 deg/frame) were `planar` in a scene that is not, and
  the plane-continuity rule compared them with a plane from 30 frames earlier; now plane continuity
  is used only right after a planar frame, otherwise the rotation's continuity chooses among both
  planar solutions and the general one. Left: 5 `ok` pairs above 5x the median (pairs 10-20: fewer
  samples, 1-2.6 px residuals, a predicted 0.1 deg/frame uncertainty against 0.5-0.7 actual: the
  flow is biased there, not noisy). Not fixed.
- **tum_fr1_xyz**: only 9 pairs. The plain linear (0.20) and Heeger-Jepson (0.196) estimators beat
  the default (0.226) here; the planar model is selected for 3 of the 9 pairs and gives the worst
  frames (e.g. pair 8: 0.079 vs -0.545 rad/s about x). Untested hypotheses: the Kinect's rolling
  shutter, and the nominal ground-truth timestamps. An unconditional planar-basin search made this
  sequence worse (0.53), which is why it is gated by the behind-the-camera test.
- **synth:fast_turn** (6 deg/frame while moving 1 cm/frame): omega 0.035 deg/frame meets its target,
  the heading (7.9 deg) does not (<= 5): the translational flow is about 1 px against 25 px of
  rotation, so the heading rests on sub-pixel flow accuracy. With `--flow deepflow` it is 2.8 deg
  (docs/flow_methods.md, 20 frames) at a third of the speed; the default stays DIS medium.
"""


METHODS = {
    "flowmotion": dict(estimator="flowmotion"),
    "flowmotion --prewarp off": dict(estimator="flowmotion", prewarp="off"),
    "linear": dict(estimator="linear"),
    "heeger_jepson": dict(estimator="heeger_jepson"),
    "opencv (same flow)": dict(estimator="opencv"),
    "opencv (own LK tracks)": dict(estimator="opencv", flow="lk"),
}


def _above(row) -> str:
    """Pairs above 5x the median, by status: what the status told the user about them."""
    if not row["above_5x"]:
        return "none above 5x"
    return "above 5x: " + ", ".join(f"{v} {k}" for k, v in row["above_5x"].items())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=60, help="frames per synth scene")
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="flowmotion-acc-"))
    jobs = collect_jobs(args.shared, args.frames, work)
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
            st = np.array(statuses)[: len(ew)]
            above = ew > 5 * fin_med
            ok_outliers = int(np.sum((st == "ok") & above))
            above_by_status = {k: int(np.sum((st == k) & above)) for k in sorted(set(st[above]))}
            row = {"sequence": name, "method": method, "pairs": len(statuses),
                   "med": float(np.median(finite)) if len(finite) else np.nan,
                   "rms": float(np.sqrt(np.mean(finite ** 2))) if len(finite) else np.nan,
                   "p95": float(np.percentile(finite, 95)) if len(finite) else np.nan,
                   "v_med": float(np.nanmedian(ev)) if len(ev) else np.nan,
                   "none": float(np.mean(~np.isfinite(ew))), "fps": len(statuses) / elapsed,
                   "ok_above_5x": ok_outliers, "above_5x": above_by_status,
                   "statuses": {k: statuses.count(k) for k in sorted(set(statuses))}}
            table.append(row)
            print(f"{name:24s} {method:24s} med {row['med']:.4f} rms {row['rms']:.4f} p95 {row['p95']:.4f} "
                  f"v {row['v_med']:.2f} none {100 * row['none']:.1f}% {row['fps']:.1f} fps", flush=True)
    lines = ["# Accuracy on real and synthetic footage", "",
             f"Command: `python benchmarks/accuracy.py --frames {args.frames}`; machine: "
             f"{platform.processor() or platform.machine()}, Python {platform.python_version()}. Flow: DIS medium "
             "(2000 samples) for all but the last method, which tracks its own Shi-Tomasi corners with pyramidal LK. "
             "ω error per frame pair = |ω − ω_gt|·dt (°/frame); v = translation-direction error (°); "
             "none = share of pairs without an ω; fps = whole pipeline (no regions, no recording).", "",
             "| sequence | method | ω median | ω RMS | ω p95 | v median ° | none | fps | statuses |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in table:
        st = ", ".join(f"{k} {v}" for k, v in r["statuses"].items())
        lines.append(f"| {r['sequence']} | {r['method']} | {r['med']:.4f} | {r['rms']:.4f} | {r['p95']:.4f} | "
                     f"{r['v_med']:.2f} | {100 * r['none']:.1f} % | {r['fps']:.1f} | {st} |")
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
                     f"{yes(ours['ok_above_5x'] == 0)} ({_above(ours)}) | {target} |")
    lines += ["", FINDINGS]
    (ROOT / "docs" / "accuracy.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
