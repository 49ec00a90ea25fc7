"""Are `ok` and sigma honest? Per sequence: how often omega's 95 % ellipsoid holds the truth,
the normalized squared error, `ok` pairs far off, and the omega error by status.

    python benchmarks/calibration.py [--shared ../shared/data] [--frames 60]

Every sequence in ../shared/data and every `flowmotion synth` scene, default settings, through
the library API (measure, then track: the chosen estimate with its full covariance). Writes
docs/calibration.md and the same table into docs/accuracy.md (between its calibration markers). What issue 13 asks of these numbers (per sequence): 85-99 % of `ok`
pairs inside their 95 % ellipsoid, median normalized squared error 1.5-5 (chi-squared with 3
degrees of freedom: median 2.37), no `ok` pair above 5x the median omega error.

The normalized squared error of a pair is ``e^T S^-1 e`` with ``e = omega - omega_gt``
(rad/s, camera axes) and ``S`` the omega block of the estimate's covariance.
"""

from __future__ import annotations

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

from flowmotion.flow import flow_error_model  # noqa: E402
from flowmotion.io.camera import load_camera  # noqa: E402
from flowmotion.io.video import read_timestamps  # noqa: E402
from flowmotion.io.writers import read_tum  # noqa: E402
from flowmotion.pipeline import RunOptions, measure_video, plan_run  # noqa: E402
from sequences import collect_jobs  # noqa: E402

READING = """
## Reading

**The covariance.** An independent-sample covariance `σ²(JᵀWJ)⁻¹` was 4–15× too small in
variance on every sequence (median NEES 89–5156 before issue 13's work; 0–3 % of `ok` pairs inside
their 95 % ellipsoid). flowmotion now reports the spatial sandwich of
`flowmotion.core.uncertainty`: a Gaussian kernel of 32 px between the samples' scores (DIS's
patches, its variational smoothing and its pyramid correlate a dense field's errors), times a
calibration factor κ² for the slowly varying part of the error that a fit absorbs and no residual
shows. κ² is fitted here, on the synth scenes only (exact ground truth): the value for which 95 % of
their pairs with a covariance lie inside their 95 % ellipsoid (printed as "fitted" above; the
registry's `DIS_MEDIUM_ERROR_MODEL` holds it). The real sequences are not used in the fit: they are
the test of it.

**Statuses.** `uncertain` (ω's σ moves the image by more than 0.5 px per frame, or by more than 2.5×
the run's median) takes the weakly determined pairs out of `ok` with their honest σ: TartanAir's
first 20 pairs (600–1000 samples, residuals 1–2 px) and its fast turns. A translation is accepted
only when the flow it explains exceeds twice the flow's precision (0.1 px), and a pair whose
translation explains less than 0.5 px gets the derotated flow pass: DIS errs smoothly by tenths
of a pixel on a rotation's displacement on sharp-edged textures (the `rotation_planes` scene), and
a translation soaks that up with F statistics 25–65× their critical value. Frames whose flow does
not explain them (patch correlation after the flow below 0.5: `noise`) are `degenerate`.

**What is not met, and why.** KITTI 07 (NEES 58): mostly its reference, shown out of sample in
[reference_check.md](reference_check.md) (a clock offset of 8.6–12.2 ms against frame_times.txt and
single frames' pitch errors take it to 12.6 with nothing of flowmotion's changed, while the same
fit leaves every exact-reference control where it was); what is left of flowmotion's own is σ
some 1.6–1.7× too small on yaw and roll there. TUM fr1/xyz (9 pairs): its ground truth is at nominal 30 Hz times
(the data's README) while the Kinect's frames are not; the errors of consecutive pairs partly
cancel (NEES of two pairs summed about half that of one), and the rest is of the size of the
hand-held camera's rolling shutter and motion blur, which the rigid model does not describe. ECD's
slider: its later half barely moves in the images (median flow 0.06–0.1 px) while the interpolated
ground truth keeps 7 mm/frame; those pairs are `pure_rotation` with ω right to 0.01°/frame.
Other cameras than the fit's (120 fps, a 40° lens) are not calibrated by it:
[calibration_setups.md](calibration_setups.md).
"""

CHI2_95_3DOF = 7.814727903251178
CHI2_MEDIAN_3DOF = 2.365973884375338
CHI2_95_2DOF = 5.991464547107979  # the heading: a unit vector, 2 degrees of freedom
CHI2_MEDIAN_2DOF = 1.3862943611198906


def heading_nees(est, R_a, t_a, t_b) -> float:
    """``e^T C^+ e`` of the heading's error in the tangent plane at the estimate (NaN without
    a heading, its covariance block, or a ground-truth translation)."""
    d = R_a.T @ (t_b - t_a)
    if est.covariance is None or not np.all(np.isfinite(est.v)) or np.linalg.norm(d) < 1e-12:
        return float("nan")
    C = est.covariance[3:, 3:]
    if not np.all(np.isfinite(C)):
        return float("nan")
    e = d / np.linalg.norm(d) - est.v
    e -= (e @ est.v) * est.v
    return float(e @ np.linalg.pinv(C, rcond=1e-9) @ e)


def pairs_of(video, camera, times, opts):
    """(measurement, chosen estimate) of every pair, as flowmotion run tracks them."""
    plan = plan_run(video, camera, opts)
    tracker = plan.tracker()
    for m in measure_video(video, camera, opts):
        yield from ((p.measurement, p.motion) for p in tracker.push(m))
    yield from ((p.measurement, p.motion) for p in tracker.finish())


def sequence_row(name, video, camera_path, gt_path, times, opts) -> dict:
    from flowmotion.core.lie import log_so3
    from flowmotion.core.trajectory import rotation_from_quaternion

    camera = load_camera(camera_path)
    gt = read_tum(gt_path)
    if times is not None:
        opts = RunOptions(**{**opts.__dict__, "timestamps": times})
    nees, err, status, rot, hnees = [], [], [], [], []
    t0 = time.perf_counter()
    n_pairs = 0
    for m, est in pairs_of(video, camera, times, opts):
        n_pairs += 1
        a, b = m.first_image_index, m.next_index
        if b >= len(gt):
            continue
        Ra, Rb = rotation_from_quaternion(gt[a, 4:8]), rotation_from_quaternion(gt[b, 4:8])
        hnees.append(heading_nees(est, Ra, gt[a, 1:4], gt[b, 1:4]) if est.ok else float("nan"))
        truth = log_so3(Ra.T @ Rb) / m.interval
        status.append(str(est.status))
        rot.append((m.first_image_index, b, est.omega * m.interval, truth * m.interval,
                    est.covariance[:3, :3] * m.interval ** 2 if est.covariance is not None else None, str(est.status)))
        if not est.ok:
            err.append(np.nan)
            nees.append(np.nan)
            continue
        e = est.omega - truth
        err.append(float(np.degrees(np.linalg.norm(e)) * m.dt))
        S = est.covariance[:3, :3] if est.covariance is not None else None
        if S is None or not np.all(np.isfinite(S)):
            nees.append(np.nan)
            continue
        try:
            nees.append(float(e @ np.linalg.solve(S, e)))
        except np.linalg.LinAlgError:
            nees.append(np.inf)
    elapsed = time.perf_counter() - t0
    # Two consecutive ok pairs summed (rotation vectors over both intervals): an error in the
    # ground truth's time of the middle frame cancels in the sum, the estimate's does not.
    nees2 = []
    for (a0, b0, r0, g0, S0, s0), (a1, b1, r1, g1, S1, s1) in zip(rot[:-1], rot[1:]):
        if b0 == a1 and s0 == s1 == "ok" and S0 is not None and S1 is not None:
            e2 = (r0 + r1) - (g0 + g1)
            nees2.append(float(e2 @ np.linalg.solve(S0 + S1, e2)))
    err, nees, status = np.array(err), np.array(nees), np.array(status)
    ok = status == "ok"
    finite = np.isfinite(err)
    median = float(np.median(err[finite])) if finite.any() else np.nan
    ok_n = ok & np.isfinite(nees)
    by_status = {s: (int((status == s).sum()), float(np.median(err[(status == s) & finite]))
                     if ((status == s) & finite).any() else np.nan) for s in sorted(set(status))}
    return {
        "name": name, "pairs": n_pairs, "median_deg_per_frame": median,
        "no_omega": float(np.mean(~finite)) if len(err) else np.nan,
        "ok_inside_95": float(np.mean(nees[ok_n] <= CHI2_95_3DOF)) if ok_n.any() else np.nan,
        "nees_median_ok": float(np.median(nees[ok_n])) if ok_n.any() else np.nan,
        "nees_median_all": float(np.nanmedian(nees[np.isfinite(nees)])) if np.isfinite(nees).any() else np.nan,
        "all_inside_95": float(np.mean(nees[np.isfinite(nees)] <= CHI2_95_3DOF)) if np.isfinite(nees).any() else np.nan,
        "with_covariance": int(np.isfinite(nees).sum()),
        "ok_above_5x": int(np.sum(ok & finite & (err > 5 * median))) if np.isfinite(median) else 0,
        "ok_pairs": int(ok.sum()), "by_status": by_status, "seconds": elapsed,
        "nees": nees, "status": status, "errors": err, "heading_nees": np.array(hnees),
        "nees_two_pairs": float(np.median(nees2)) if nees2 else np.nan, "two_pairs": len(nees2),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--out", default=str(ROOT / "docs" / "calibration.md"))
    args = ap.parse_args()
    opts = RunOptions(recording=False, jobs=1)
    rows = []
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        for name, video, cam, gt, times in collect_jobs(Path(args.shared), args.frames, Path(tmp)):
            row = sequence_row(name, video, cam, gt, times, opts)
            rows.append(row)
            print(f"{name:28s} median {row['median_deg_per_frame']:.4f} deg/frame, ok inside 95 % "
                  f"{100 * row['ok_inside_95']:.0f} %, NEES median (ok) {row['nees_median_ok']:.1f}, "
                  f"ok above 5x median {row['ok_above_5x']}", flush=True)
    # The inflation kappa^2 that makes the pooled median NEES of the synth scenes' pairs with
    # a covariance (exact ground truth) that of chi-squared(3): NEES scales as 1 / kappa^2.
    inflation = flow_error_model(opts.flow).inflation
    pooled = np.concatenate([r["nees"][np.isfinite(r["nees"])] for r in rows if r["name"].startswith("synth:")])
    fitted = inflation * float(np.median(pooled)) / CHI2_MEDIAN_3DOF if len(pooled) else float("nan")
    fitted95 = inflation * float(np.percentile(pooled, 95)) / CHI2_95_3DOF if len(pooled) else float("nan")
    print(f"inflation in use {inflation:.3f}; fitted on {len(pooled)} synth pairs: median {fitted:.3f}, "
          f"95 % ellipsoid {fitted95:.3f}")
    h_inflation = flow_error_model(opts.flow).heading_inflation
    h_pooled = np.concatenate([r["heading_nees"][np.isfinite(r["heading_nees"])] for r in rows
                               if r["name"].startswith("synth:")])
    h_fitted95 = h_inflation * float(np.percentile(h_pooled, 95)) / CHI2_95_2DOF if len(h_pooled) else float("nan")
    h_fitted = h_inflation * float(np.median(h_pooled)) / CHI2_MEDIAN_2DOF if len(h_pooled) else float("nan")
    print(f"heading inflation in use {h_inflation:.3f}; fitted on {len(h_pooled)} synth pairs: median {h_fitted:.3f}, "
          f"95 % ellipsoid {h_fitted95:.3f}")
    for group in (("ok", "ambiguous", "uncertain"), ("pure_rotation",), ("planar",)):
        sel = [r["nees"][np.isfinite(r["nees"]) & np.isin(r["status"], group)] for r in rows if r["name"].startswith("synth:")]
        sel = np.concatenate(sel) if sel else np.zeros(0)
        real = [r["nees"][np.isfinite(r["nees"]) & np.isin(r["status"], group)] for r in rows if not r["name"].startswith("synth:")]
        real = np.concatenate(real) if real else np.zeros(0)
        print(f"  {'/'.join(group)}: synth {len(sel)} pairs, fitted {inflation * np.median(sel) / CHI2_MEDIAN_3DOF if len(sel) else np.nan:.3f}; "
              f"real {len(real)} pairs, fitted {inflation * np.median(real) / CHI2_MEDIAN_3DOF if len(real) else np.nan:.3f}")
    lines = ["# Calibration: are `ok` and σ honest?", "",
             f"`python benchmarks/calibration.py --frames {args.frames}` ({time.time() - t0:.0f} s; "
             f"{platform.processor() or platform.machine()}, Python {platform.python_version()}, "
             f"{time.strftime('%Y-%m-%d')}); default settings, synth scenes {args.frames} frames at 320×240.", "",
             "NEES: `eᵀ S⁻¹ e` of ω's error with the ω block `S` of the estimate's covariance (χ² with 3 degrees "
             "of freedom when σ is honest: median 2.37, 95 % below 7.81). Targets of issue 13: 85–99 % of `ok` "
             "pairs inside their 95 % ellipsoid, median NEES 1.5–5, no `ok` pair above 5 × the median error.", "",
             "| sequence | pairs | ω median (°/frame) | no ω | `ok` inside 95 % | NEES median (`ok`) | "
             "all with a covariance: inside 95 %, NEES median | NEES median, two `ok` pairs summed | "
             "`ok` above 5 × median | heading: inside 95 %, NEES median (2 dof: 1.39) | ω median by status (°/frame) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        statuses = ", ".join(f"{s} {n}: {m:.4f}" for s, (n, m) in r["by_status"].items())
        h = r["heading_nees"][np.isfinite(r["heading_nees"])]
        lines.append(f"| {r['name']} | {r['pairs']} | {r['median_deg_per_frame']:.4f} | {100 * r['no_omega']:.1f} % | "
                     + (f"{100 * r['ok_inside_95']:.0f} % of {r['ok_pairs']} | {r['nees_median_ok']:.1f} | "
                        if r["ok_pairs"] else "– (no `ok` pair) | – | ")
                     + (f"{100 * r['all_inside_95']:.0f} %, {r['nees_median_all']:.1f} ({r['with_covariance']} pairs) | "
                        if r["with_covariance"] else "– (0 pairs) | ")
                     + (f"{r['nees_two_pairs']:.1f} ({r['two_pairs']}) | " if r["two_pairs"] else "– | ")
                     + f"{r['ok_above_5x']} | "
                     + (f"{100 * np.mean(h <= CHI2_95_2DOF):.0f} %, {np.median(h):.1f} ({len(h)})" if len(h) else "–")
                     + f" | {statuses} |")
    lines.insert(3, "")
    lines.insert(4, f"Error model: DIS medium, kernel {flow_error_model(opts.flow).correlation_px:g} px, κ² in use "
                    f"{inflation:.2f}; fitted on the synth scenes' {len(pooled)} pairs with a covariance: "
                    f"{fitted95:.2f} (95 % inside the 95 % ellipsoid; {fitted:.2f} by the median). The heading's "
                    f"factor in use {h_inflation:.2f}; fitted on the synth scenes' {len(h_pooled)} pairs with a heading "
                    f"by the median: {h_fitted:.2f} ({h_fitted95:.2f} for 95 % inside: the heading's errors are "
                    f"heavy-tailed, a moving object biases it, and that factor would make every other pair's "
                    f"ellipse several times too large).")
    lines.append(READING)
    Path(args.out).write_text("\n".join(lines) + "\n")
    # The same table in docs/accuracy.md, between its markers.
    accuracy = Path(args.out).with_name("accuracy.md")
    if accuracy.is_file():
        text = accuracy.read_text()
        start, end = "<!-- calibration:start -->", "<!-- calibration:end -->"
        table = "\n".join(lines[2:])
        block = f"{start}\n{table}\n{end}"
        if start in text and end in text:
            text = text[:text.index(start)] + block + text[text.index(end) + len(end):]
        else:
            text = text.rstrip("\n") + "\n\n## Calibration: are `ok` and σ honest? (`benchmarks/calibration.py`)\n\n" + block + "\n"
        accuracy.write_text(text)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
