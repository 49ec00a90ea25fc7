"""Where σ does not hold: is it the estimate or the reference? Per sequence, the NEES of the `ok`
pairs against the ground truth as matched, then with three properties of the reference fitted on the
same pairs: a clock offset, a turn of its body frame against the camera's, and errors of single
frames' poses (or times).

    python benchmarks/reference_check.py [--shared ../shared/data] [--frames 60]

Every sequence in ../shared/data (with its frame_times.txt where it has one) and every `flowmotion
synth` scene (exact ground truth: the control; the fits must find nothing there), default settings,
through the library API. Writes docs/reference_check.md and .json.

1. **Clock offset** ``o`` and 2. **frame misalignment** ``delta``: ``omega_est ~ exp(delta) omega_ref(t + o)``,
   fitted jointly by generalised least squares with each pair's covariance
   (:func:`flowmotion.core.evaluation.reference_misfit`, 4 parameters, zero-mean priors of 20 ms and 1°
   for the directions the motion does not show; Gauss-Newton, the reference re-interpolated by slerp at
   each step). The table gives each with its σ.
3. **Single frames' errors**: consecutive pairs share a frame, and an error of that frame's reference
   pose enters both with opposite signs; the lag-1 autocovariance of the errors measures it
   (:func:`flowmotion.core.evaluation.pair_and_frame_errors`). The NEES is then taken against the
   covariance of the comparison, ``S + 2 diag(var f)``: the estimate's and the reference's.

Each step fits its parameters on the pairs it then scores (1, 3 and 3 parameters over 3 × N errors):
these are diagnoses of the reference, not calibrations of flowmotion's σ, which stays fitted on the
synth scenes only (benchmarks/calibration.py).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from calibration import CHI2_95_3DOF, pairs_of  # noqa: E402
from flowmotion.core.evaluation import pair_and_frame_errors, reference_misfit  # noqa: E402
from flowmotion.core.lie import exp_so3  # noqa: E402
from flowmotion.core.lie import log_so3  # noqa: E402
from flowmotion.io.camera import load_camera  # noqa: E402
from flowmotion.io.video import read_timestamps  # noqa: E402
from flowmotion.io.writers import read_tum  # noqa: E402
from flowmotion.pipeline import RunOptions  # noqa: E402
from sequences import collect_jobs  # noqa: E402


READING = """
## Reading

**The controls.** The synth scenes and TartanAir are rendered: exact poses at exact times. The
in-sample fits still find offsets of −7 to +8 ms and turns up to 0.7° there: flowmotion's own
errors are correlated from pair to pair (yaw's lag-1 correlation +0.4 to +0.8 on every sequence:
the same scene, the same flow errors), and a fit of 4 parameters absorbs part of them. What
carries over to the other half is the test: the offset and the single frames' errors (no turn)
fitted on one half leave every control's NEES where it was (TartanAir 3.4 → 3.4, the synth scenes
within ±0.2), while the turn does not carry over (TartanAir's halves disagree by 1–2°; with it,
3.4 → 7.8). No control shows single frames' errors (their lag-1 correlations are ≥ −0.12).

**KITTI 07.** Out of sample, with nothing of flowmotion's changed, its median NEES goes from 58.2
to 12.6 (8 % → 36 % inside): a clock offset of +8.6 ms (first half) and +12.2 ms (second) against
frame_times.txt, and, once it is removed, pitch errors of consecutive pairs anticorrelated at
−0.53 (an error of single frames, σ 0.009°, shared with opposite signs by the two pairs of a
frame: the reference's pose at a frame's time, or a vibration of the camera that the INS on the
car body does not feel; pairs measured independently cannot make it). In sample, a turn of the
reference's frame of −0.42° about x (the car's yaw then shows as a roll bias of +0.01°/frame)
brings it to 3.1 (78 % inside), but that part is not shown out of sample with 79 pairs. What stays
flowmotion's: after all three, yaw's error variance is 2.6× what σ² says, and its errors persist
from pair to pair (lag-1 +0.47; the lag-1 model's "pair part", 5.0× [2.5–7.3], counts that
persistence too), roll's 7.4×, of which single frames' errors (σ 0.007°) leave 3.0× [1.1–5.0]
to each pair: σ some 1.6–1.7× too small on yaw and roll there, on this sequence; pitch's own part
is within its σ.

**TUM fr1/xyz (6 `ok` pairs) and the ECD slider (none).** Too few pairs for a split: TUM's lag-1
correlations of −0.5 to −1.1 over 6 pairs say single frames' errors dominate (its reference times
are nominal 30 Hz while the Kinect's frames are not; a rolling shutter), without a number to trust.
"""


def collect(video, camera_path, times, opts) -> list:
    """Per pair: time, interval, omega (rad/s), omega's covariance (rad^2/s^2), status."""
    camera = load_camera(camera_path)
    if times is not None:
        opts = RunOptions(**{**opts.__dict__, "timestamps": times})
    rows = []
    for m, est in pairs_of(video, camera, times, opts):
        S = est.covariance[:3, :3] if est.covariance is not None else np.full((3, 3), np.nan)
        rows.append((m.t, m.interval, np.asarray(est.omega, float), np.asarray(S, float), str(est.status)))
    return rows


def truth_rates(gt, rows, offset):
    """Reference ω (rad/s) of every pair at the frames' times + offset; NaN outside the reference."""
    slerp = Slerp(gt[:, 0], Rotation.from_quat(gt[:, 4:8]))
    out = np.full((len(rows), 3), np.nan)
    for i, (t, dt, _, _, _) in enumerate(rows):
        a, b = t + offset, t + dt + offset
        if a < gt[0, 0] or b > gt[-1, 0]:
            continue
        Ra, Rb = slerp([a, b]).as_matrix()
        out[i] = log_so3(Ra.T @ Rb) / dt
    return out


def nees_of(rows, truth, R=np.eye(3), frame_var=None, select=None) -> tuple:
    """NEES and error (deg/frame) of the ok pairs with a covariance (and ``select``)."""
    nees, err = [], []
    for i, ((t, dt, omega, S, status), g) in enumerate(zip(rows, truth)):
        if status != "ok" or not np.all(np.isfinite(S)) or not np.all(np.isfinite(g)):
            continue
        if select is not None and not select[i]:
            continue
        e = (omega - R @ g) * dt
        C = S * dt * dt + (2 * np.diag(frame_var) if frame_var is not None else 0.0)
        nees.append(float(e @ np.linalg.solve(C, e)))
        err.append(float(np.degrees(np.linalg.norm(e))))
    return np.array(nees), np.array(err)


def scores(rows, truth, R=np.eye(3), frame_var=None, select=None, pooled=None) -> dict:
    """Inside-95 %, median NEES and median error (deg/frame) of the ok pairs with a covariance."""
    nees, err = pooled if pooled is not None else nees_of(rows, truth, R, frame_var, select)
    return {"n": len(nees), "inside_95": float(np.mean(nees <= CHI2_95_3DOF)) if len(nees) else np.nan,
            "nees_median": float(np.median(nees)) if len(nees) else np.nan,
            "median_deg_per_frame": float(np.median(err)) if len(err) else np.nan}


def fit_reference(rows, gt, select, fit_turn: bool = True) -> dict:
    """Clock offset and turn (Gauss-Newton on :func:`reference_misfit`, the reference
    re-interpolated exactly at each step), then the single frames' errors, on ``select``."""
    omega = np.array([r[2] for r in rows])
    S = np.array([r[3] for r in rows])
    offset, turn = 0.0, np.zeros(3)
    for _ in range(3):
        truth = truth_rates(gt, rows, offset)
        h = 0.005
        accel = (truth_rates(gt, rows, offset + h) - truth_rates(gt, rows, offset - h)) / (2 * h)
        R = exp_so3(turn)
        use = select & np.all(np.isfinite(truth), axis=1) & np.all(np.isfinite(accel), axis=1)
        fit = reference_misfit(np.where(use[:, None], omega - truth @ R.T, np.nan), truth @ R.T, accel @ R.T,
                               np.where(use[:, None, None], S, np.nan),
                               prior_turn_rad=0.0175 if fit_turn else 1e-12)
        turn = log_so3(exp_so3(fit["turn_rad"]) @ R)
        offset += fit["offset_s"]
    truth = truth_rates(gt, rows, offset)
    R = exp_so3(turn)
    use = select & np.all(np.isfinite(truth), axis=1)
    dts = np.array([r[1] for r in rows])
    errors = np.where(use[:, None], (omega - truth @ R.T) * dts[:, None], np.nan)
    split = pair_and_frame_errors(errors)
    frame_var = np.where(split["frame_significant"], split["frame_var"], 0.0)
    return {"offset": offset, "turn": turn, "R": R, "truth": truth, "fit": fit, "use": use, "errors": errors,
            "split": split, "frame_var": frame_var}


def sequence(name, video, camera_path, gt_path, times, opts) -> dict:
    rows = collect(video, camera_path, times, opts)
    gt = read_tum(gt_path)
    ok = np.array([r[4] == "ok" and np.all(np.isfinite(r[3])) for r in rows])
    out = {"name": name, "pairs": len(rows), "ok": int(ok.sum())}
    if ok.sum() < 5:
        return out
    matched = truth_rates(gt, rows, 0.0)
    out["as_matched"] = scores(rows, matched)
    dts = np.array([r[1] for r in rows])
    omega = np.array([r[2] for r in rows])
    usable = ok & np.all(np.isfinite(matched), axis=1)
    mean_S = np.mean([np.diag(r[3]) * r[1] ** 2 for r, k in zip(rows, usable) if k], axis=0)
    raw = np.where(usable[:, None], (omega - matched) * dts[:, None], np.nan)
    out["as_matched_var_over_sigma2"] = (np.nanmean(raw ** 2, axis=0) / mean_S).tolist()
    out["as_matched_lag1"] = pair_and_frame_errors(raw)["lag1_correlation"].tolist()
    # Only the single frames' errors, nothing else fitted, out of sample: each half (in time)
    # scored with the frame part the other half's lag-1 autocovariance measured.
    order = np.flatnonzero(ok)
    first = np.zeros(len(rows), bool)
    first[order[: len(order) // 2]] = True
    pooled = ([], [])
    for fit_on, score_on in ((first, ok & ~first), (ok & ~first, first)):
        split_half = pair_and_frame_errors(np.where(fit_on[:, None], raw, np.nan))
        var = np.where(split_half["frame_significant"], split_half["frame_var"], 0.0)
        n_, e_ = nees_of(rows, matched, np.eye(3), var, score_on)
        pooled[0].append(n_)
        pooled[1].append(e_)
    out["frames_only_out_of_sample"] = scores(rows, None, pooled=(np.concatenate(pooled[0]), np.concatenate(pooled[1])))
    ref = fit_reference(rows, gt, ok)
    truth, R, frame_var, split, errors, use = (ref[k] for k in ("truth", "R", "frame_var", "split", "errors", "use"))
    out["offset_ms"] = 1000 * ref["offset"]
    out["offset_sigma_ms"] = 1000 * ref["fit"]["offset_sigma_s"]
    out["misalignment_deg"] = np.degrees(ref["turn"]).tolist()
    out["misalignment_sigma_deg"] = np.degrees(ref["fit"]["turn_sigma_rad"]).tolist()
    out["offset"] = scores(rows, truth_rates(gt, rows, ref["offset"]))
    out["misaligned"] = scores(rows, truth, R)
    out["lag1_correlation"] = split["lag1_correlation"].tolist()
    out["frame_significant"] = split["frame_significant"].tolist()
    out["frame_sigma_deg"] = np.degrees(np.sqrt(frame_var)).tolist()
    # Out of sample: each half of the ok pairs (in time) scored with what the other half fitted.
    # Properties of the reference carry over; a fit of the estimate's own slowly varying
    # errors does not.
    halves = [(first, ok & ~first), (ok & ~first, first)]
    pooled_n, pooled_e, per_half = [], [], []
    for fit_on, score_on in halves:
        other = fit_reference(rows, gt, fit_on)
        n_, e_ = nees_of(rows, truth_rates(gt, rows, other["offset"]), other["R"], other["frame_var"], score_on)
        pooled_n.append(n_)
        pooled_e.append(e_)
        per_half.append({"offset_ms": 1000 * other["offset"], "misalignment_deg": np.degrees(other["turn"]).tolist(),
                         "frame_sigma_deg": np.degrees(np.sqrt(other["frame_var"])).tolist()})
    out["halves"] = per_half
    out["out_of_sample"] = scores(rows, None, pooled=(np.concatenate(pooled_n), np.concatenate(pooled_e)))
    # The same without the turn (its three parameters are the weakly determined ones: the
    # halves of an exact reference disagree by up to 2 degrees).
    pooled_n, pooled_e = [], []
    for fit_on, score_on in halves:
        other = fit_reference(rows, gt, fit_on, fit_turn=False)
        n_, e_ = nees_of(rows, truth_rates(gt, rows, other["offset"]), np.eye(3), other["frame_var"], score_on)
        pooled_n.append(n_)
        pooled_e.append(e_)
    out["offset_frames_out_of_sample"] = scores(rows, None, pooled=(np.concatenate(pooled_n), np.concatenate(pooled_e)))
    mean_S = np.mean([np.diag(r[3]) * r[1] ** 2 for r, k in zip(rows, use) if k], axis=0)
    out["pair_part_over_sigma2"] = (split["pair_var"] / mean_S).tolist()
    # How well 'pair part / sigma^2' is known from this many pairs: a moving-block bootstrap
    # (blocks of 8 consecutive pairs keep the lag-1 structure), its 5-95 % range.
    rng = np.random.default_rng(0)
    boot = []
    n, block = len(errors), 8
    if n > 2 * block:
        for _ in range(400):
            starts = rng.integers(0, n - block + 1, size=n // block)
            sample = np.concatenate([np.vstack([errors[s:s + block], np.full((1, 3), np.nan)]) for s in starts])
            boot.append(pair_and_frame_errors(sample)["pair_var"] / mean_S)
        boot = np.array(boot)
        out["pair_part_over_sigma2_5_95"] = [np.nanpercentile(boot, 5, axis=0).tolist(),
                                             np.nanpercentile(boot, 95, axis=0).tolist()]
    out["raw_var_over_sigma2"] = (np.nanmean(errors ** 2, axis=0) / mean_S).tolist()
    out["frame_errors"] = scores(rows, truth, R, frame_var) if np.all(np.isfinite(split["frame_var"])) else {}
    return out


def fmt(score) -> str:
    if not score:
        return "–"
    return f"{100 * score['inside_95']:.0f} %, {score['nees_median']:.1f}, {score['median_deg_per_frame']:.4f}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--out", default=str(ROOT / "docs" / "reference_check.md"))
    args = ap.parse_args()
    opts = RunOptions(recording=False, jobs=1)
    results = []
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        for name, video, cam, gt, times in collect_jobs(Path(args.shared), args.frames, Path(tmp)):
            folder = Path(cam).parent
            if times is None and not name.startswith("synth:"):
                # The reference's clock, not the video's nominal rate: frame_times.txt, else the ground
                # truth's own times (../shared/data's README: one pose per frame; TUM's are nominal 30 Hz).
                times = (read_timestamps(folder / "frame_times.txt") if (folder / "frame_times.txt").is_file()
                         else read_tum(gt)[:, 0].tolist())
            res = sequence(name, video, cam, gt, times, opts)
            results.append(res)
            print(json.dumps(res), flush=True)
    lines = ["# Is it σ or the reference? (`benchmarks/reference_check.py`)", "",
             f"`python benchmarks/reference_check.py --frames {args.frames}` ({time.time() - t0:.0f} s; "
             f"{platform.processor() or platform.machine()}, Python {platform.python_version()}, "
             f"{time.strftime('%Y-%m-%d')}); default settings, synth scenes {args.frames} frames at 320×240.", "",
             "Each cell of the `ok` pairs with a covariance: inside their 95 % ellipsoid, median NEES (χ²₃: 2.37), "
             "median ω error (°/frame). Steps are cumulative; each fits its parameters on the pairs it scores "
             "(see the script's docstring).", "",
             "| sequence | `ok` | as matched | single frames' errors only, out of sample | + clock offset | "
             "+ frame misalignment | + single frames' errors | all three out of sample: each half with the other half's fit | "
             "offset and single frames' errors (no turn), out of sample |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        if "as_matched" not in r:
            lines.append(f"| {r['name']} | {r['ok']} | fewer than 5 `ok` pairs | | | | | | |")
            continue
        lines.append(f"| {r['name']} | {r['ok']} | {fmt(r['as_matched'])} | {fmt(r['frames_only_out_of_sample'])} | "
                     f"{fmt(r['offset'])} | {fmt(r['misaligned'])} | "
                     f"{fmt(r['frame_errors'])} | {fmt(r['out_of_sample'])} | {fmt(r['offset_frames_out_of_sample'])} |")
    lines += ["", "What was fitted (all `ok` pairs; in brackets the two halves' own fits). Frame σ: the single frames' "
              "error, where the lag-1 correlation is below −2/√n (else 0). Pair part / σ²: the variance of each pair's "
              "own error against the mean σ² the covariance reports (1: honest), 5–95 % by a block bootstrap; all "
              "error / σ²: the same for the whole error after the offset and the turn.", "",
              "| sequence | as matched: error² / σ², lag-1 correlation (x, y, z) | offset ± σ (ms) [halves] | "
              "misalignment ± σ (x, y, z; °) [halves] | lag-1 correlation (x, y, z) | "
              "frame σ (x, y, z; °) | pair part / σ² (x, y, z) [5–95 %] | all error / σ² (x, y, z) |",
              "|---|---|---|---|---|---|---|---|"]
    three = lambda v, f: ", ".join(format(x, f) for x in v)  # noqa: E731
    for r in results:
        if "as_matched" not in r:
            continue
        halves = r["halves"]
        lines.append(f"| {r['name']} | {three(r['as_matched_var_over_sigma2'], '.1f')}; "
                     f"{three(r['as_matched_lag1'], '+.2f')} | {r['offset_ms']:+.2f} ± {r['offset_sigma_ms']:.2f} "
                     f"[{halves[0]['offset_ms']:+.1f}, {halves[1]['offset_ms']:+.1f}] | "
                     + ", ".join(f"{m:+.3f} ± {sd:.3f}" for m, sd in zip(r['misalignment_deg'], r['misalignment_sigma_deg']))
                     + f" [{three(halves[0]['misalignment_deg'], '+.2f')}; {three(halves[1]['misalignment_deg'], '+.2f')}] | "
                     f"{three(r['lag1_correlation'], '+.2f')} | {three(r['frame_sigma_deg'], '.4f')} | "
                     f"{three(r['pair_part_over_sigma2'], '.1f')} "
                     + (f"[{three(r['pair_part_over_sigma2_5_95'][0], '.1f')} – {three(r['pair_part_over_sigma2_5_95'][1], '.1f')}]"
                        if "pair_part_over_sigma2_5_95" in r else "")
                     + f" | {three(r['raw_var_over_sigma2'], '.1f')} |")
    lines.append(READING)
    Path(args.out).write_text("\n".join(lines) + "\n")
    Path(args.out).with_suffix(".json").write_text(json.dumps(results, indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
