"""Accuracy on real footage: flowmotion against its other estimators and the OpenCV route.

    python benchmarks/accuracy.py [--frames 60] [--seeds 5] [--baseline REV]   # writes docs/accuracy.md

On every sequence in ../shared/data and each synth scene: flowmotion at default settings,
flowmotion's linear and Heeger-Jepson estimators and OpenCV's findEssentialMat (USAC_MAGSAC) +
recoverPose on the same flow samples, and OpenCV on its own LK tracks. Per sequence and method:
omega median / RMS / p95 (deg/frame), translation-direction median (deg), share of frame pairs
without an omega, frames per second (whole pipeline, one run on this machine).

With ``--seeds N`` flowmotion's default is also run with seeds 0..N-1 (the seed draws the flow
samples and the RANSAC hypotheses), and with ``--baseline REV`` so is the flowmotion of git
revision REV (exported with ``git archive``, run from its own source beside this one): the
seed-to-seed spread shows how much of a difference between versions is noise.
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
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

- **Issue 13 (statuses and sigma a user can trust), against the table before it** (845f821, the
  same command without seeds). omega is unchanged on TartanAir, TUM, the corridor, the pan, the
  drone; the slider's median 0.1533 -> 0.1547 (+0.9 %, RMS +0.6 %) and its heading 7.1 -> 4.4 deg;
  moving_object 0.0141 -> 0.0123 and fast_turn's RMS 0.0131 -> 0.0110 (the derotated flow pass
  on pairs whose translation explains less than 0.5 px). The statuses changed: `uncertain`
  (omega's calibrated sigma above 0.5 px of image motion per frame, or 2.5x the run's median)
  on TartanAir's poorly determined pairs (39) and some of the slider's; `pure_rotation` on the
  slider's second half, whose images barely move (median flow 0.06-0.1 px) while the
  interpolated ground truth keeps 7 mm/frame; the new rendered scenes `rotation_planes` (pure
  rotation, another texture, antialiased: 59 of 59 `pure_rotation`, was 18 of 89 at 320x240) and
  `noise` (59 of 59 `degenerate`, was `ok`/`ambiguous`/`planar` with 0.2-14 deg/frame). The
  covariance is calibrated: docs/calibration.md and the last section here.
- **This version against 748c47a (before the throughput reshaping), five seeds each** (table
  above). Within the seeds' spread on every synthetic scene. Worse on the real footage: the
  slider's median 0.133 -> 0.147 deg/frame (+10 %), TartanAir's RMS 0.188 -> 0.242 (+29 %; its
  median is better, 0.059 -> 0.056), TUM's median 0.180 -> 0.224 (+24 %; 9 pairs) with its heading
  14.0 -> 18.8 deg. The throughput issue asked for every row within +5 %: not met on these three.
  What was measured of the causes: on TUM the converged refinement (5 final LM iterations, needed
  with 256 hypotheses so that the slider does not lock into its planar twin) lands further from
  the truth than the old 3-iteration stop, and 3 iterations bring the lock back (docs/estimators.md);
  the TartanAir RMS is carried by a handful of pairs on untextured panels (below), whose errors move
  with the sampling. Not yet separated: the forward-backward check's share (DIS ultrafast instead of
  a second full pass) on the real sequences.
- **synth:fast_turn** (6 deg/frame while moving 1 cm/frame: about 1 px of translational flow
  against 30 px of rotation). The heading rests on sub-pixel flow accuracy, and DIS's error grows
  with the displacement and with the perspective distortion of its patches. Now a second
  flow pass runs where the first estimate's rotation moves the image by more than 10 px (and every
  competing minimum agrees on that motion to 2 px): the second frame is resampled by the
  rotation's homography K R^T K^-1, the flow measured again (only the translation and the
  estimate's error are left to find), the end points mapped back, and the motion estimated again
  (kept if it fits its flow at least as well). Same run, `--prewarp off` vs default: omega
  0.0348 -> 0.0060 deg/frame, heading 7.91 -> 2.35 deg (target 5). The flow's end-point error on
  a rendered 8 deg/frame rotation: median 0.081 -> 0.041 px, 95th percentile 0.33 -> 0.16 px
  (tests/test_flow_prewarp.py). It also helps TUM (0.180 -> 0.151 deg/frame, heading 13.9 -> 9.5 deg)
  and TartanAir (0.075 -> 0.057; RMS 0.181 -> 0.176). It costs time where it runs: fast turn
  11.6 -> 6.9 fps, TartanAir 8.7 -> 6.0 fps. Below 10 px it is not used: warping one frame costs
  accuracy of its own (bicubic resampling; the corridor with the true rotation: 0.013 -> 0.018),
  and a warp by a wrong basin's rotation biases the flow towards it (the slider, when the gate
  was a prediction from the previous frame: heading 7 -> 72 deg).
- **`ambiguous` status; no `ok` frame above 5x the median on the slider.** All of the slider's
  outliers (0.66-2.1 deg/frame) were frames whose cost has a second minimum within 1.5x of the
  best, with a rotation 0.8-3.5 deg/frame away (the planar twin, or the lateral-translation /
  rotation ambiguity of a narrow field of view on a nearly flat scene): continuity had to choose,
  and at the start of the sequence it had nothing to go by. Such frames now say `ambiguous`
  (estimate_egomotion: an alternative's omega more than 2 px of image motion away) instead of
  `ok`; omega and v are still given (the continuity choice), and `alternative_omega_gap` in
  motion.csv gives the distance. On the slider 70 of 148 pairs are `ambiguous`; the frames
  without a competing minimum had errors below 0.2 deg/frame. The covariance cannot say this: the
  predicted sigma was 0.01-0.12 deg/frame in the frames that were 0.66-2.1 off.
- **ecd_slider_hdr_close** (the planar-degeneracy test), what made 0.125 deg/frame and a 7 deg
  heading (the plain linear estimator: 1.5 and 89): (1) the frames are 8-bit with gray levels
  0-27: DIS on them gave 0.29 deg/frame, contrast stretching (one gain for both frames of a pair,
  then a 1-px blur) 0.17; (2) with 2000 samples the model tests rejected the planar model for
  sub-pixel, correlated flow errors: a 0.05 px precision floor; (3) the general cost keeps the
  basin of the plane's second interpretation (10-46 % of the inliers behind the camera there, under
  2.5 % in the true one): refinement restarted from both Kanatani solutions, and the minima within
  1.5x of the best cost chosen by continuity of omega.
- **Continuity weighs the heading too** (|d omega| f dt / 2 px + heading change / 30 deg): the planar
  twin's heading is typically tens of degrees off, and with omega alone a slightly wrong previous
  omega could pick it. TUM: omega RMS 0.34 -> 0.30 deg/frame, heading 11.3 -> 9.5 deg; fast turn
  0.0074 -> 0.0060; TartanAir median 0.063 -> 0.057 (which lowers its 5x line, see below).
- **The slider's last 60 frames** (88-148) are nearly saturated (gray 117-125 with the sensor's row
  pattern) while the slider still moves 7 mm/frame: the flow is 0.08 px, mostly the static
  pattern, and the heading there flips between +z and -z (omega stays right: no rotation is the
  answer either way). Tried: calling such frames `pure_rotation` when the inliers' translational
  flow (flow minus the rotation's) has a median below 2 flow precisions (0.05 px). It caught
  50 of them (heading median 6.9 -> 4.3 deg) but the fast turn's derotated passes hold true
  translational flow of only 2-4 precisions (and give a 2.35 deg heading from it): the ranges
  touch, a magnitude test against a fixed precision cannot separate a small true translation
  from a flow bias, and it was not kept.
- **tartanair_factory: not met, 4 `ok` pairs above 5x the median** (0 and 90: 0.36 deg/frame;
  27 and 79: 0.29 and 0.30, just over the 0.283 line of a 0.057 median). The cause is the flow,
  not the estimator: (1) in frame 0 the robust cost
  of the ground-truth motion is higher than that of the estimate (127.9 vs 105.1; refined from the
  truth it stops 0.05 deg/frame away at 119.5), so the flow itself prefers a wrong motion; the
  result depends on the RANSAC seed (0.14-0.36 deg/frame, several minima); (2) frames 78-88 show
  the same error vector, about (0, +0.2, -0.15) deg/frame, with DIS medium, DIS fine and dense RLOF:
  the view is of white, untextured panels crossed by straight lines (the aperture problem: every
  flow method interpolates along the lines); (3) the estimates from forward and from backward flow
  agree in such frames (frames 5, 9, 83, 87: 0.002-0.07 deg/frame apart while 0.28-0.31 off), the
  residuals are normal and the covariance is 5-10x too optimistic: no internal signal separates
  them. Tried and measured, not kept: a better flow (`dis-fine`: median 0.035, RMS 0.144, heading
  1.2 deg, but 10 `ok` pairs above 5x its lower median; dense RLOF: 0.052 / 0.110 / 5 pairs, 10x
  slower), structure-tensor sample selection (no better), more LM iterations on all flows (RMS
  0.18 -> 0.13 here but TUM 0.16 -> 0.22, and 8.6 ms instead of 5.4 per estimate), a second,
  linear start (median 0.056 but TUM 0.16 -> 0.20). Nor does agreement with the neighbouring
  frames separate them: |omega_k - mean(omega_k-1, omega_k+1)| is 0.26-0.32 deg/frame for frames 0,
  27 and 90 but 0.07 for 79 (its neighbours share its error), and 0.27-0.64 for good frames next to
  the ambiguous 13 and 20 (the ground truth's own is below 0.05 except in turns, up to 0.22).
  Weighting each sample's epipolar residual by the flow's variance across the line of allowed
  flows (the inverse structure tensor over 7 or 15 px, the aperture problem's own model; measured
  by re-estimating 12 pairs, the four among them, with those weights): median 0.18 -> 0.07-0.21, RMS
  0.20 -> 0.24-0.30 (frame 79: 0.28 -> 0.76), no consistent gain. Otherwise TartanAir meets every target:
  median 0.057 and RMS 0.18 against OpenCV's 0.19 / 0.46 (same flow) and 0.22 / 0.40 (own tracks).
- **tum_fr1_xyz**: 9 pairs. The first pair fits a plane about as well as the desk scene, and the
  planar solution chosen without history was the worst pair (0.76 deg/frame, heading 51 deg). The
  first pairs of a run are now held (at most 3) until a pair with a single solution arrives, whose
  motion chooses for them backwards: that pair 0.76 -> 0.15, the sequence's RMS 0.30 -> 0.16 deg/frame
  (now below Heeger-Jepson's 0.19). The slider's first pairs all have several solutions (no pair
  decides within the limit) and are chosen forwards as before. Rolling shutter and the nominal
  ground-truth times are untested suspects for the rest.
"""


METHODS = {
    "flowmotion": dict(estimator="flowmotion"),
    "flowmotion --prewarp off": dict(estimator="flowmotion", prewarp="off"),
    "linear": dict(estimator="linear"),
    "heeger_jepson": dict(estimator="heeger_jepson"),
    "opencv (same flow)": dict(estimator="opencv"),
    "opencv (own LK tracks)": dict(estimator="opencv", flow="lk"),
}


RUNNER = r"""
import json, sys
args = json.loads(sys.argv[1])
sys.path.insert(0, args["repo"])
import flowmotion as fm
from flowmotion.io.camera import load_camera
from flowmotion.pipeline import RunOptions
fm.run(args["input"], args["out"], load_camera(args["camera"]), RunOptions(**args["options"]))
"""


def export_revision(rev: str, work: Path) -> Path:
    """The flowmotion package of git revision ``rev``, unpacked under ``work``."""
    dest = work / f"rev-{rev}"
    dest.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "flowmotion"], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive.stdout, check=True)
    return dest


def seed_runs(jobs: list, versions: dict, seeds: int, work: Path) -> dict:
    """version -> sequence -> [(median, RMS, heading median) per seed], two runs at a time
    (each single-threaded: ``jobs=1`` where the version knows it)."""
    tasks = []
    for version, repo in versions.items():
        for name, inp, cam, gt, times in jobs:
            for seed in range(seeds):
                options = {"timestamps": times, "recording": False, "regions": "none", "rescale_camera": True,
                           "seed": seed}
                if version == "this version":
                    options["jobs"] = 1
                out = work / "seeds" / f"{version.replace(' ', '_')}-{name.replace(':', '_')}-{seed}"
                tasks.append((version, name, seed, repo, inp, cam, gt, times, out, options))
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")

    def one(task):
        version, name, seed, repo, inp, cam, gt, times, out, options = task
        args = {"repo": str(repo), "input": str(inp), "camera": str(cam), "out": str(out), "options": options}
        subprocess.run([sys.executable, "-c", RUNNER, json.dumps(args)], check=True, env=env, capture_output=True)
        ew, ev, _, _ = evaluate(out, gt, times)
        fin = ew[np.isfinite(ew)]
        return version, name, (float(np.median(fin)), float(np.sqrt(np.mean(fin ** 2))),
                               float(np.nanmedian(ev)) if len(ev) else np.nan)

    results: dict = {}
    with ThreadPoolExecutor(2) as pool:
        for version, name, row in pool.map(one, tasks):
            results.setdefault(version, {}).setdefault(name, []).append(row)
    return results


def seed_table(results: dict, seeds: int) -> list:
    versions = list(results)
    lines = ["", f"## Across seeds ({seeds} seeds: mean ± standard deviation of each statistic)", "",
             "The seed draws the flow samples and the RANSAC hypotheses; a version's number in the first table "
             "is one draw from this spread.", "",
             "| sequence | " + " | ".join(f"{v}: ω median | ω RMS | v median °" for v in versions) + " |",
             "|---|" + "---|---|---|" * len(versions)]
    for name in results[versions[0]]:
        cells = []
        for v in versions:
            a = np.array(results[v][name])
            cells += [f"{a[:, 0].mean():.4f} ± {a[:, 0].std():.4f}", f"{a[:, 1].mean():.4f} ± {a[:, 1].std():.4f}",
                      f"{np.nanmean(a[:, 2]):.2f}" if np.any(np.isfinite(a[:, 2])) else "nan"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def _above(row) -> str:
    """Pairs above 5x the median, by status: what the status told the user about them."""
    if not row["above_5x"]:
        return "none above 5x"
    return "above 5x: " + ", ".join(f"{v} {k}" for k, v in row["above_5x"].items())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=60, help="frames per synth scene")
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--seeds", type=int, default=0, help="also run flowmotion's default with this many seeds")
    ap.add_argument("--baseline", default=None, help="git revision to compare with across seeds")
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
    command = f"python benchmarks/accuracy.py --frames {args.frames}"
    command += f" --seeds {args.seeds}" if args.seeds else ""
    command += f" --baseline {args.baseline}" if args.baseline else ""
    lines = ["# Accuracy on real and synthetic footage", "",
             f"Command: `{command}`; machine: "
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
    if args.seeds:
        versions = {"this version": ROOT}
        if args.baseline:
            versions[f"{args.baseline}"] = export_revision(args.baseline, work)
        lines += seed_table(seed_runs(jobs, versions, args.seeds, work), args.seeds)
    lines += ["", FINDINGS]
    # benchmarks/calibration.py's section (between its markers) is its own: kept as it is.
    path = ROOT / "docs" / "accuracy.md"
    old = path.read_text() if path.is_file() else ""
    start, end = "<!-- calibration:start -->", "<!-- calibration:end -->"
    if start in old and end in old:
        lines += ["", "## Calibration: are `ok` and σ honest? (`benchmarks/calibration.py`)", "",
                  old[old.index(start):old.index(end) + len(end)], ""]
    path.write_text("\n".join(lines))


if __name__ == "__main__":
    main()
