"""`--smooth` on every sequence: the process noise by maximum likelihood, the model, the lag,
and the omega and heading errors raw against smoothed.

    python benchmarks/smoothing.py [--shared ../shared/data] [--frames 60] [--out docs]

Every sequence in ../shared/data and every `flowmotion synth` scene (as benchmarks/sequences.py),
each run once through `flowmotion.run` with `--smooth` at its defaults and a sink that keeps the
tracked pairs (with their 6x6 covariances); the other variants are the same smoothing stage
(`flowmotion.smooth.PairSmoother`) or the batch smoother (`flowmotion.core.smoothing`) on those
pairs. Writes docs/smoothing.md (the tables) and docs/smoothing.json.

Errors per pair against ground truth as benchmarks/sequences.py: |omega - omega_gt| dt in
degrees per frame, the heading's angle to R_k^T (t_k+1 - t_k).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import flowmotion as fm  # noqa: E402
from flowmotion.core import smoothing as sm  # noqa: E402
from flowmotion.core.evaluation import angle_between  # noqa: E402
from flowmotion.core.egomotion import Status  # noqa: E402
from flowmotion.io.camera import load_camera  # noqa: E402
from flowmotion.pipeline import RunOptions, ground_truth_rates  # noqa: E402
from flowmotion.sinks import Sink, register_sink  # noqa: E402
from flowmotion.smooth import (DEFAULT_HEADING_NOISE, DEFAULT_LAG, DEFAULT_MODEL, DEFAULT_OMEGA_NOISE,  # noqa: E402
                               PairSmoother, SmoothSettings, pair_time)
from sequences import collect_jobs  # noqa: E402

SCALE_GRID = 10.0 ** np.arange(-1.0, 4.0 + 1e-9, 0.125)  # factors on the pairs' covariances (variance)
LAGS = (5, 10, 20, 30, 40)
HEADING_CA_GRID = 10.0 ** np.arange(-3.0, 3.0 + 1e-9, 0.125)
KEPT: list = []
FIXED_OMEGA_NOISE = 0.13  # rad/s^3/sqrt(Hz): the default until issue 25 (the median of the sequences' ML values)
CLAIM_TOLERANCE = 0.02  # "no worse than raw": median and RMS within +2 %


def claim(row) -> list:
    """Where the default is worse than raw by more than the tolerance: ["omega median", ...]."""
    out = []
    for kind in ("omega", "heading"):
        raw, smoothed = row[kind]["raw"], row[kind]["default"]
        for i, stat in enumerate(("median", "RMS")):
            if np.isfinite(raw[i]) and not smoothed[i] <= raw[i] * (1 + CLAIM_TOLERANCE):
                out.append(f"{kind} {stat}")
    return out


class KeepPairs(Sink):
    """Keeps every tracked pair as written (samples, regions and images dropped)."""

    def write(self, pair) -> None:
        m = pair.measurement
        KEPT.append(replace(pair, measurement=replace(m, samples=None, regions=None, image=None)))


register_sink("keep_pairs", KeepPairs)


def arrays(pairs):
    """t (pair middles), dt, omega, its covariance, heading, its covariance, statuses."""
    t = np.array([pair_time(p) for p in pairs])
    dt = np.array([p.measurement.dt for p in pairs])
    omega, v, Rw, Rv, status = [], [], [], [], []
    for p in pairs:
        est = p.motion
        cov = est.covariance if est.covariance is not None else np.full((6, 6), np.nan)
        omega.append(est.omega if est.ok else np.full(3, np.nan))
        v.append(est.v if est.status != Status.PURE_ROTATION else np.full(3, np.nan))
        Rw.append(cov[:3, :3])
        Rv.append(cov[3:, 3:])
        status.append(str(est.status))
    return t, dt, np.array(omega), np.array(Rw), np.array(v), np.array(Rv), status


def truth(pairs, gt_path):
    frames = [p.measurement.index for p in pairs]
    times = [p.measurement.t for p in pairs]
    frames.append(pairs[-1].measurement.next_index)
    times.append(pairs[-1].measurement.t + pairs[-1].measurement.dt)
    gt = ground_truth_rates(gt_path, frames, times)
    wg = np.array([gt[f][0] if f in gt else np.full(3, np.nan) for f in frames[:-1]])
    vg = np.array([gt[f][1] if f in gt else np.full(3, np.nan) for f in frames[:-1]])
    with np.errstate(invalid="ignore", divide="ignore"):
        vg = vg / np.linalg.norm(vg, axis=1, keepdims=True)
    return wg, vg


def omega_errors(w, wg, dt) -> np.ndarray:
    """|omega - omega_gt| dt per pair, degrees per frame."""
    return np.degrees(np.linalg.norm(w - wg, axis=1)) * dt


def median_rms(e, where) -> list:
    """[median, RMS] of the finite errors among the pairs ``where`` ([NaN, NaN] without any)."""
    e = e[where & np.isfinite(e)]
    return [float(np.median(e)), float(np.sqrt(np.mean(e ** 2)))] if len(e) else [float("nan")] * 2


def joint_fit(t, y, R, grid, model, prior=sm.OMEGA_PRIOR_SIGMA):
    """Maximum likelihood over (process noise, covariance scale): (ll, noise, scale, ll per noise
    maximised over the scale)."""
    L = np.array([sm.log_likelihood(t, y, R * s, grid, model, prior) for s in SCALE_GRID])
    i, j = np.unravel_index(np.argmax(L), L.shape)
    return float(L[i, j]), float(grid[j]), float(SCALE_GRID[i]), L.max(axis=0)


def stage(pairs, **settings):
    s = PairSmoother(SmoothSettings(**settings))
    out = s.push(pairs) + s.finish()
    return out, s


def smoothed_arrays(out):
    return (np.array([p.smoothed.omega for p in out]), np.array([p.smoothed.v for p in out]))


def nees(err, cov):
    ok = np.all(np.isfinite(err), axis=1) & np.all(np.isfinite(cov), axis=(1, 2))
    return float(np.mean([e @ np.linalg.solve(c, e) for e, c in zip(err[ok], cov[ok])])) if ok.any() else float("nan")


def log_median(values) -> float:
    """Median in log scale (for an even count the geometric mean of the middle two)."""
    x = np.sort(np.log(np.asarray(values, float)))
    n = len(x)
    return float(np.exp(x[n // 2] if n % 2 else 0.5 * (x[n // 2 - 1] + x[n // 2])))


def sequence(name, inp, cam_path, gt_path, times, work: Path) -> dict:
    KEPT.clear()
    out_dir = work / "runs" / name.replace(":", "_")
    t0 = time.perf_counter()
    res = fm.run(inp, out_dir, load_camera(cam_path), RunOptions(timestamps=times, recording=False, rescale_camera=True,
                                                                 smooth=True, extra_sinks=("keep_pairs",)))
    wall = time.perf_counter() - t0
    pairs = list(KEPT)
    t, dt, w, Rw, v, Rv, status = arrays(pairs)
    wg, vg = truth(pairs, gt_path)
    mw, mv = sm.valid_measurements(w, Rw), sm.valid_measurements(v, Rv)
    row = {"name": name, "pairs": len(pairs), "omega_measured": int(mw.sum()), "heading_measured": int(mv.sum()),
           "statuses": {s: status.count(s) for s in sorted(set(status))},
           "smooth_ms_per_pair": 1000 * res.summary["timings_s"].get("smooth", 0.0) / max(len(pairs), 1),
           "wall_s": wall}
    # What the run wrote (the defaults, fixed lag) - and the same stage offline, as a check.
    import csv

    with open(out_dir / "motion.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    w_run = np.array([[float(r[f"w{a}_smooth"]) for a in "xyz"] for r in rows])
    v_run = np.array([[float(r[f"v{a}_smooth"]) for a in "xyz"] for r in rows])
    default_out, default_stage = stage(pairs)
    w_def, v_def = smoothed_arrays(default_out)
    assert np.allclose(w_def, w_run, equal_nan=True, rtol=1e-12, atol=1e-15), name
    assert np.allclose(v_def, v_run, equal_nan=True, rtol=1e-12, atol=1e-15), name
    fixed_out, _ = stage(pairs, omega_noise=FIXED_OMEGA_NOISE)
    w_fixed, _ = smoothed_arrays(fixed_out)
    auto_out, auto = stage(pairs, omega_noise="auto", heading_noise="auto")
    w_auto, v_auto = smoothed_arrays(auto_out)
    rw_out, _ = stage(pairs, model="random_walk", omega_noise="auto")
    w_rw, _ = smoothed_arrays(rw_out)
    # Raw and smoothed on the same pairs: those with a raw value (the smoothed value of a pair
    # without one - pure_rotation's heading, a failed pair's omega - is a prediction, reported apart).
    with_w, with_v = np.all(np.isfinite(w), axis=1), np.all(np.isfinite(v), axis=1)
    ew = {"raw": w, "default": w_def, "fixed": w_fixed, "auto": w_auto, "rw": w_rw}
    ev = {"raw": v, "default": v_def, "auto": v_auto}
    row["omega"] = {k: median_rms(omega_errors(x, wg, dt), with_w) for k, x in ew.items()}
    row["heading"] = {k: median_rms(angle_between(x, vg), with_v) for k, x in ev.items()}
    row["heading_predicted"] = {"pairs": int((~with_v).sum()),
                                "default": median_rms(angle_between(v_def, vg), ~with_v)}
    row["disagreeing"] = sum(int(r["smooth_disagrees"]) for r in rows)
    row["default_noise"] = default_stage.summary()["omega_noise"].get("maximum_likelihood")
    row.update(omega_raw=row["omega"]["raw"][0], omega_default=row["omega"]["default"][0],
               heading_raw=row["heading"]["raw"][0], heading_default=row["heading"]["default"][0],
               auto_heading_noise=auto.summary()["heading_noise"].get("maximum_likelihood"))
    row["claim"] = claim(row)
    row["accuracy_summary"] = res.summary.get("accuracy")
    if mw.sum() >= 3:
        e = w - wg
        row["nees_raw"] = nees(e, Rw)
        ok = mw & np.all(np.isfinite(wg), axis=1)
        c = e[ok] - e[ok].mean(axis=0)
        row["error_autocorrelation"] = float(np.mean([np.corrcoef(c[:-1, i], c[1:, i])[0, 1] for i in range(3)]))
        for model, grid in (("constant_acceleration", sm.JERK_NOISE_GRID), ("random_walk", sm.OMEGA_NOISE_GRID)):
            key = "ca" if model == "constant_acceleration" else "rw"
            fit = sm.fit_noise(t, w, Rw, model, grid)
            ll, q, s, profile = joint_fit(t, w, Rw, grid, model)
            row[f"{key}_ml"] = fit.refined
            row[f"{key}_ml_at_bound"] = fit.at_bound
            row[f"{key}_joint"] = {"ll": ll, "noise": q, "scale": s, "profile": profile.tolist()}
            gt_ok = np.all(np.isfinite(wg), axis=1)
            g = sm.fit_noise(t[gt_ok], wg[gt_ok], np.broadcast_to(1e-12 * np.eye(3), (gt_ok.sum(), 3, 3)), model, grid)
            row[f"{key}_truth"] = g.refined
            b = sm.smooth_omega(t, w, Rw * s, q, model)
            row[f"{key}_joint_error"] = median_rms(omega_errors(b.mean, wg, dt), np.all(np.isfinite(w), axis=1))
            row[f"{key}_joint_nees"] = nees(b.mean - wg, b.covariance)
            if model == DEFAULT_MODEL:  # the fixed lag against the whole run, with covariances scaled by s
                q0 = fit.noise  # what the default (auto) settles on
                batch = sm.smooth_omega(t, w, Rw * s, q0, model)
                lag_dev = {}
                for lag in LAGS:
                    f = sm.FixedLagSmoother(lag, q0, model)
                    steps = [x for k in range(len(t)) for x in f.push(t[k], w[k], Rw[k] * s)] + f.finish()
                    m = np.array([x.mean for x in steps])
                    lag_dev[lag] = float(np.nanmax(np.abs(m - batch.mean) / batch.sigma))
                row["lag_deviation_sigma"] = lag_dev
    if mv.sum() >= 3:
        fit = sm.fit_noise(t, v, Rv, heading=True)
        ll, q, s, profile = joint_fit(t, v, Rv, sm.HEADING_NOISE_GRID, "random_walk", sm.HEADING_PRIOR_SIGMA)
        row["heading_ml"] = fit.refined
        row["heading_joint"] = {"ll": ll, "noise": q, "scale": s, "profile": profile.tolist()}
        llc, qc, sc, _ = joint_fit(t, v, Rv, HEADING_CA_GRID, "constant_acceleration", sm.HEADING_PRIOR_SIGMA)
        row["heading_ca_joint"] = {"ll": llc, "noise": qc, "scale": sc}
        b = sm.smooth_heading(t, v, Rv * s, q)
        row["heading_joint_error"] = median_rms(angle_between(b.mean, vg), np.all(np.isfinite(v), axis=1))
    return row


def fmt(x, spec=".4f") -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "–"
    return format(x, spec)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--frames", type=int, default=60, help="frames per synth scene")
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="flowmotion-smooth-"))
    rows = []
    for job in collect_jobs(args.shared, args.frames, work):
        rows.append(sequence(*job, work))
        r = rows[-1]
        print(f"{r['name']}: omega raw {fmt(r['omega']['raw'][0])}/{fmt(r['omega']['raw'][1])} default "
              f"{fmt(r['omega']['default'][0])}/{fmt(r['omega']['default'][1])} deg/frame; heading raw "
              f"{fmt(r['heading']['raw'][0], '.2f')}/{fmt(r['heading']['raw'][1], '.2f')} default "
              f"{fmt(r['heading']['default'][0], '.2f')}/{fmt(r['heading']['default'][1], '.2f')}; worse than raw: "
              f"{', '.join(r['claim']) or 'nowhere'}", flush=True)
    fitted = [r for r in rows if "ca_joint" in r]
    headed = [r for r in rows if "heading_joint" in r]
    ll_ca = sum(r["ca_joint"]["ll"] for r in fitted)
    ll_rw = sum(r["rw_joint"]["ll"] for r in fitted)
    wins_ca = sum(r["ca_joint"]["ll"] > r["rw_joint"]["ll"] for r in fitted)
    pooled_ca = sm.JERK_NOISE_GRID[int(np.argmax(np.sum([r["ca_joint"]["profile"] for r in fitted], axis=0)))]
    pooled_rw = sm.OMEGA_NOISE_GRID[int(np.argmax(np.sum([r["rw_joint"]["profile"] for r in fitted], axis=0)))]
    pooled_h = sm.HEADING_NOISE_GRID[int(np.argmax(np.sum([r["heading_joint"]["profile"] for r in headed], axis=0)))]
    med_ca = log_median([r["ca_joint"]["noise"] for r in fitted])
    med_h = log_median([r["heading_joint"]["noise"] for r in headed])
    worse_ca = [r["name"] for r in fitted if r["ca_joint_error"][0] > r["rw_joint_error"][0] + 5e-5]
    ll_hca = sum(r["heading_ca_joint"]["ll"] for r in headed)
    ll_hrw = sum(r["heading_joint"]["ll"] for r in headed)
    nees_s = [r["ca_joint_nees"] for r in fitted]

    def truth_ratio(key, floor):
        """Largest factor between the joint fit's q and the truth's, where the motion is not constant."""
        return max(max(r[f"{key}_joint"]["noise"] / r[f"{key}_truth"], r[f"{key}_truth"] / r[f"{key}_joint"]["noise"])
                   for r in fitted if r[f"{key}_truth"] > floor)

    q0 = FIXED_OMEGA_NOISE
    spread = ", ".join(f"{r['ca_joint']['noise'] / q0:.2g}× {q0} on {r['name']}"
                       for r in sorted(fitted, key=lambda r: r["ca_joint"]["noise"]))
    ratio_ca, ratio_rw = truth_ratio("ca", 10 * sm.JERK_NOISE_GRID[0]), truth_ratio("rw", 10 * sm.OMEGA_NOISE_GRID[0])

    lines = ["# Temporal smoothing (`--smooth`): measured", "",
             f"Command: `python benchmarks/smoothing.py --frames {args.frames}` (every sequence in ../shared/data and "
             f"every `flowmotion synth` scene at 320×240, 30 fps, {args.frames} frames; default settings otherwise, "
             f"no recording). Machine: {platform.processor() or platform.machine()}, Python "
             f"{platform.python_version()}. What the smoother is: [the method](#the-method) below; the options: "
             "[cli.md](cli.md); the columns: [conventions.md](conventions.md#smoothed-motion---smooth).", ""]
    lines += USE.splitlines() + [""]
    def pair_cell(x, spec=".4f"):
        return f"{fmt(x[0], spec)} / {fmt(x[1], spec)}"

    failing = [f"{r['name']} ({', '.join(r['claim'])})" for r in rows if r["claim"]]
    lines += ["## ω and heading errors, raw and smoothed", "",
              "Median / RMS per pair against ground truth, raw and smoothed on the same pairs (those with a raw "
              "value): ω in °/frame (|ω − ω_gt|·dt), heading in degrees. *default*: `--smooth` as shipped "
              f"({DEFAULT_MODEL}, ω noise `{DEFAULT_OMEGA_NOISE}`: the run's own maximum likelihood, heading noise "
              f"{DEFAULT_HEADING_NOISE} 1/s/√Hz, lag {DEFAULT_LAG}: what `flowmotion run --smooth` wrote); "
              f"*fixed 0.13*: the default before (ω noise {FIXED_OMEGA_NOISE} rad/s³/√Hz, the median of the "
              "sequences' ML values); *auto both*: `--smooth-heading-noise auto` too; *random walk*: "
              "`--smooth-model random_walk` (auto); *ML (q, s)*: the whole-run smoother at the joint "
              "maximum-likelihood process noise q and covariance scale s (below) - what the smoother gives once "
              "the covariances are honest (s = 1) and the noise is right. *worse than raw*: where the default's "
              f"median or RMS exceeds raw's by more than {100 * CLAIM_TOLERANCE:.0f} %.", "",
              "| sequence | pairs | ω raw | ω default | ω fixed 0.13 | ω auto both | ω random walk | ω ML (q, s) | "
              "heading raw | heading default | heading auto both | heading ML (q, s) | worse than raw |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['name']} | {r['pairs']} | {pair_cell(r['omega']['raw'])} | "
                     f"**{pair_cell(r['omega']['default'])}** | {pair_cell(r['omega']['fixed'])} | "
                     f"{pair_cell(r['omega']['auto'])} | {pair_cell(r['omega']['rw'])} | "
                     f"{pair_cell(r.get('ca_joint_error', [None, None]))} | {pair_cell(r['heading']['raw'], '.2f')} | "
                     f"**{pair_cell(r['heading']['default'], '.2f')}** | {pair_cell(r['heading']['auto'], '.2f')} | "
                     f"{pair_cell(r.get('heading_joint_error', [None, None]), '.2f')} | "
                     f"{', '.join(r['claim']) or 'no'} |")
    predicted = [r for r in rows if r["heading_predicted"]["pairs"] and np.isfinite(r["heading_predicted"]["default"][0])]
    lines += ["", ("The default is no worse than raw on every sequence." if not failing else
                   "The default is worse than raw on: " + "; ".join(failing) + "."), "",
              "Headings of pairs without a raw one (`pure_rotation`: no heading is measured; the smoothed value is "
              "the other pairs' prediction, `v_smooth_measured` 0), against ground truth, median / RMS: "
              + ("; ".join(f"{r['name']} {r['heading_predicted']['pairs']} pairs, "
                           f"{pair_cell(r['heading_predicted']['default'], '.2f')}°" for r in predicted) or "none") + ".",
              "", "Pairs whose smoothed value disagrees with their own measurement (`smooth_disagrees`: χ² of the "
              "residual above its 0.999 quantile; 0.1 % of the pairs if the covariances were honest): "
              + ", ".join(f"{r['name']} {r['disagreeing']} of {r['pairs']}" for r in rows) + ".", ""]
    lines += ["", "Pairs without an ω covariance (`degenerate`, `failed`, "
              "`duplicate`, and the baseline estimators' pairs) are prediction-only: their smoothed value comes "
              "from the pairs around them. A run without any has NaN smoothed columns and a smoothed trajectory that "
              "does not move. `planar` pairs have a covariance (Kanatani's closed form's) and are smoothed.", "",
              "## The process noise by maximum likelihood", "",
              "Per sequence, the filter's marginal log-likelihood of the pairs' ω (prediction-error decomposition, "
              "`flowmotion.core.smoothing.log_likelihood`) maximised over the process noise q alone (*q, s = 1*: "
              "the covariances as they are), and jointly over q and a factor s on every pair's covariance "
              "(*q, s*; s on a grid 0.1 … 10⁴): s near 1 where the covariances are honest (raw NEES: "
              "mean of eᵀ Σ⁻¹ e, 3 if honest; they are calibrated on the synth scenes: [calibration.md](calibration.md)); "
              "where they are too small, with s = 1 the likelihood explains the excess noise as motion (q too large, "
              "too little smoothing). *truth*: the same fit to "
              "the ground truth's own ω (the motion's q). NEES smoothed: of the whole-run smoother at (q, s), "
              "against ground truth (3 if its σ is honest). *error autocorr.*: the raw ω error's correlation between "
              "consecutive pairs (mean over the axes; 0 for independent errors).", "",
              "| sequence | raw NEES | error autocorr. | CA q, s = 1 | CA q (s) | CA truth | CA NEES smoothed | RW q, s = 1 | RW q (s) | "
              "RW truth | log-lik CA | log-lik RW | heading q, s = 1 | heading q (s) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in fitted:
        h = r.get("heading_joint")
        lines.append(f"| {r['name']} | {fmt(r['nees_raw'], '.0f')} | {fmt(r['error_autocorrelation'], '.2f')} | "
                     f"{fmt(r['ca_ml'], '.3g')} | "
                     f"{fmt(r['ca_joint']['noise'], '.3g')} ({fmt(r['ca_joint']['scale'], '.3g')}) | "
                     f"{fmt(r['ca_truth'], '.3g')} | {fmt(r['ca_joint_nees'], '.2f')} | {fmt(r['rw_ml'], '.3g')} | "
                     f"{fmt(r['rw_joint']['noise'], '.3g')} ({fmt(r['rw_joint']['scale'], '.3g')}) | "
                     f"{fmt(r['rw_truth'], '.3g')} | {fmt(r['ca_joint']['ll'], '.1f')} | {fmt(r['rw_joint']['ll'], '.1f')} | "
                     f"{fmt(r.get('heading_ml'), '.3g')} | "
                     + (f"{fmt(h['noise'], '.3g')} ({fmt(h['scale'], '.3g')})" if h else "–") + " |")
    lines += ["", "Units: CA (constant angular acceleration) q in rad/s³/√Hz (angular jerk), RW (random walk) q in "
              "rad/s²/√Hz (angular acceleration), heading q in 1/s/√Hz. Grid ends: CA 10⁻³ … 10⁴, RW 10⁻⁴ … 10², "
              "heading 10⁻⁴ … 10 (8 values per decade; the values here are refined by a parabola in log q).", ""]
    lines += ["The NEES of the smoothed ω at (q, s) is "
              f"{min(nees_s):.0f}–{max(nees_s):.0f}, not 3: the per-pair errors are correlated from pair to pair "
              "(*error autocorr.* above; the flow's error on a given texture persists while the camera moves slowly), which a smoother "
              "that takes them as independent cannot know, so averaging shrinks σ faster than the error. A "
              "covariance recalibration that only rescales the per-pair covariances will leave the smoothed σ "
              "too small by about √(NEES/3); the smoother itself is honest on data whose errors are what their "
              "covariances say (tests/test_smoothing.py: NEES 3.0 on simulated runs).", ""]
    lines += ["## Choices made from these numbers", "",
              f"- **Model: constant angular acceleration.** Summed over the {len(fitted)} sequences with ω "
              f"covariances, its joint log-likelihood is {ll_ca:.0f} against {ll_rw:.0f} for the random walk "
              f"(higher on {wins_ca} of {len(fitted)}; both have the same two parameters: q and s), and at the "
              "ML values its ω error is lower than or within 0.00005°/frame of the random walk's on every "
              "sequence" + (f" but {', '.join(worse_ca)}" if worse_ca else "") + " (table above, the two *ML (q, s)* "
              "columns). The random walk stays an option (`--smooth-model random_walk`). The heading is "
              "smoothed as a random walk: a constant-acceleration model of the heading gave a summed "
              f"log-likelihood of {ll_hca:.0f} against {ll_hrw:.0f}, "
              + ("no better than" if ll_hca <= ll_hrw else "about the same as") + " the random walk, for a "
              "model with no physical meaning on the sphere.",
              "- **Default process noise of ω: `auto`, the run's own maximum likelihood** (s = 1, on the grid "
              "above, updated with every pair: each row uses the value of highest likelihood over the pairs seen "
              "when it is written, at least the lag's 31). A fixed value cannot hold across footage: the joint ML "
              f"q is {spread}. The fixed default used before ({FIXED_OMEGA_NOISE}, the median of the joint ML "
              f"values of the sequences there were then; over today's {len(fitted)} it is {med_ca:.3g}) made raw ω worse where the motion is rougher than the median (the *fixed 0.13* "
              "column), and on footage outside ../shared/data (issue 25: a hand-held 30 fps phone clip 2.7× worse). "
              "`auto` is robust in one direction: covariances that are too small make its q larger, i.e. less "
              "smoothing, never a worse ω than the raw one here. It costs one filter per grid value (57).",
              f"- **Heading: a fixed process noise, {DEFAULT_HEADING_NOISE} 1/s/√Hz** (the median of the joint ML "
              f"values, {med_h:.3g}): on the same pairs it is no worse than raw on every sequence, while `auto` "
              "is on some (the *heading auto both* column). The pooled ML (one q for all sequences, the "
              f"likelihoods summed, s per sequence) is {pooled_ca:.3g} for ω (random walk {pooled_rw:.3g}) and "
              f"{pooled_h:.3g} for the heading, where one sequence with many outlying headings, the slider, "
              "dominates the sum. The joint fit's q is the motion's own (within a factor "
              f"{ratio_ca:.1f} of the *truth* column where the motion is not constant; random walk {ratio_rw:.1f}).",
              ""]
    lag_rows = [r for r in fitted if "lag_deviation_sigma" in r]
    lines += ["## The lag", "",
              "Largest difference over the run between the fixed-lag value (what the run writes, `lag` pairs "
              "late) and the whole-run RTS value, in units of the latter's σ, with the default noise and every "
              "covariance scaled by the sequence's s (honest σ make the smoother's memory longer than today's):", "",
              "| sequence | " + " | ".join(f"lag {k}" for k in LAGS) + " |",
              "|---|" + "---|" * len(LAGS)]
    for r in lag_rows:
        lines.append(f"| {r['name']} | " + " | ".join(fmt(r["lag_deviation_sigma"][str(k)] if str(k) in r["lag_deviation_sigma"]
                                                         else r["lag_deviation_sigma"][k], ".2f") for k in LAGS) + " |")
    ms = [r["smooth_ms_per_pair"] for r in rows]
    lines += ["", f"Default lag: {DEFAULT_LAG} pairs (1 s at 30 fps). With lag ≥ the run's length the values are "
              "the whole-run smoother's exactly (tests/test_smoothing.py). Cost of the stage: "
              f"{min(ms):.2f}–{max(ms):.2f} ms per pair (`summary.json` → `timings_s.smooth`).", ""]
    lines += METHOD.splitlines()
    (args.out / "smoothing.md").write_text("\n".join(lines) + "\n")
    (args.out / "smoothing.json").write_text(json.dumps(
        [{k: (v if not isinstance(v, dict) or "profile" not in v else {a: b for a, b in v.items() if a != "profile"})
          for k, v in r.items()} for r in rows], indent=1, default=float))


USE = """## Use

```
flowmotion run clip.mp4 --camera camera.json --smooth
flowmotion run clip.mp4 --camera camera.json --smooth --smooth-omega-noise 0.13 --smooth-heading-noise auto
```

motion.csv keeps its raw columns and gains `wx_smooth..wz_smooth` (rad/s), their sigmas,
`vx_smooth..vz_smooth`, `v_smooth_sigma_deg`, two 0/1 columns saying whether the pair's own
value was used, and how far each pair's own ω and heading lie from their smoothed values
(`omega_smooth_chi2`, `v_smooth_chi2`: χ² with 3 and 2 degrees of freedom when the covariances are
honest; `smooth_disagrees` 1 beyond the 0.999 quantile); `trajectory_smoothed.tum` is integrated from them as `trajectory.tum` is from the
raw ones; `summary.json` → `smoothing` says what ran, `accuracy.smoothed` (with `--gt`) how well.
Every file's rows are written `--smooth-lag` (30) pairs late; an interruption writes the waiting
ones. From Python, on your own series:

```python
from flowmotion.core.smoothing import FixedLagSmoother, fit_noise, smooth_heading, smooth_omega

q = fit_noise(t, omega, cov[:, :3, :3], "constant_acceleration").noise  # maximum likelihood (the default)
s = smooth_omega(t, omega, cov[:, :3, :3], noise=q, model="constant_acceleration")
s.mean, s.sigma, s.measured                      # (n, 3) rad/s, (n, 3) rad/s, (n,) bool
h = smooth_heading(t, v, cov[:, 3:, 3:], noise=0.15)                # unit vectors, tangent covariance
```

Not (yet) covered: `flowmotion eval` evaluates the raw
columns (the smoothed errors are in `summary.json` → `accuracy.smoothed`).
"""

METHOD = """## The method

`flowmotion.core.smoothing` (pure numpy): a Kalman filter over the pairs in time order and a
Rauch–Tung–Striebel backward pass (Rauch, Tung, Striebel 1965; Särkkä 2013, *Bayesian Filtering
and Smoothing*, Theorem 8.2).

- **Time of a pair**: the middle of its row's interval, `t + dt/2`; the steps are the actual
  differences (a variable frame rate, dropped frames and duplicates give their own steps).
- **ω**, state `(ω, α)` (constant angular acceleration, the Wiener acceleration model):
  `F = [[I, Δ I], [0, I]]`, `Q = q² [[Δ³/3 I, Δ²/2 I], [Δ²/2 I, Δ I]]`, q the angular jerk's
  spectral density, rad/s³/√Hz. Random walk: state `ω`, `F = I`, `Q = q² Δ I`, q in rad/s²/√Hz.
- **Measurement**: each pair's ω with the 3×3 block `Egomotion.covariance[:3, :3]`; a pair without
  ω (`degenerate`, `failed`, `duplicate`) or without a finite, symmetric, positive semi-definite
  covariance (the baseline estimators give none) is prediction-only: its smoothed value comes from the others
  and its σ grows with the distance to them.
- **Heading**: the unit vector `v` with the block `[3:6, 3:6]` (rank 2, tangent to the sphere), a
  random walk in R³ (`Q = q² Δ I`, q in 1/s/√Hz), then normalized with its covariance carried
  through the normalization (`J P Jᵀ`, `J = (I − u uᵀ)/|x|`); `pure_rotation` pairs are
  prediction-only (no heading to speak of).
- **Prior**: zero mean, σ 10 rad/s (and rad/s²) for ω, 1 per axis for the heading (diffuse); a run
  without any measurement has NaN smoothed values.
- **Likelihood** (for the ML fits and `auto`): `Σ log N(e_k; 0, S_k)` over the measured pairs but
  the first one (two with the constant-acceleration model) that the diffuse prior decides.
- **Fixed lag** (`FixedLagSmoother`, what the pipeline runs): the filter runs as the pairs come; when
  pair k + lag has arrived, the RTS pass over the window gives pair k's value,
  `E[x_k | pairs 0 … k + lag]` exactly; at the end (or on an interruption) the rest come from the RTS
  pass over the remaining window, i.e. the whole-run smoother's values.
"""


if __name__ == "__main__":
    main()
