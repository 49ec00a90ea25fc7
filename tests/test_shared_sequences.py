"""flowmotion run on the real sequences of ../shared/data (skipped where that folder is absent).

Thresholds are what the current pipeline achieves with margin (docs/sequences.md); the
accuracy targets of the accuracy issue are tracked by benchmarks/accuracy.py, not here.
"""

import csv
import json

import numpy as np
import pytest

import flowmotion as fm
from flowmotion.io.camera import load_camera
from flowmotion.core.egomotion import OMEGA_STATUSES
from flowmotion.pipeline import RunOptions, ground_truth_rates


def omega_errors(out, gt_path):
    rows = list(csv.DictReader(open(out / "motion.csv")))
    frames = [int(r["frame"]) for r in rows]
    times = [float(r["t"]) for r in rows]
    frames.append(frames[-1] + 1)
    times.append(times[-1] + float(rows[-1]["dt"]))
    gt = ground_truth_rates(gt_path, frames, times)
    return np.array([np.degrees(np.linalg.norm(np.array([float(r[c]) for c in ("wx", "wy", "wz")]) - gt[int(r["frame"])][0]))
                     * float(r["dt"]) for r in rows]), rows


@pytest.mark.shared_data
def test_tum_fr1_xyz(shared_data, tmp_path):
    seq = shared_data / "tum_fr1_xyz"
    fm.run(seq / "rgb", tmp_path / "tum", load_camera(seq / "camera.json"), RunOptions())
    summary = json.loads((tmp_path / "tum" / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["frames_processed"] == 9
    err, rows = omega_errors(tmp_path / "tum", seq / "groundtruth.tum")
    assert np.median(err) < 0.4  # deg/frame; hand-held motion is 0.3-1.1 deg/frame
    # The first pair fits a plane about as well as the desk scene: its solution is chosen by
    # the next pair's motion (start-up look-ahead). Measured 0.15-0.29; 0.76 without look-ahead.
    assert err[0] < 0.4, err
    assert all(r["status"] in OMEGA_STATUSES for r in rows)
    # The last pairs look at the desk alone: planar, with two interpretations. Which one the
    # plane's continuity keeps depends on the sampled flow (over seeds the last pair is 0.14
    # or 1.2 deg/frame, with the previous version as with this one: docs/accuracy.md), so a
    # large error there must not come as `ok`.
    for r, e in zip(rows, err):
        assert e < 0.4 or r["status"] in ("planar", "ambiguous"), (r["frame"], r["status"], e)


@pytest.mark.shared_data
def test_tartanair_factory_first_frames(shared_data, tmp_path):
    seq = shared_data / "tartanair_factory"
    fm.run(seq / "frames_000-099.mkv", tmp_path / "ta", load_camera(seq / "camera.json"),
           RunOptions(end=25, recording=False))
    err, rows = omega_errors(tmp_path / "ta", seq / "groundtruth.tum")
    assert len(rows) == 24 and np.median(err) < 0.2


@pytest.mark.shared_data
def test_ecd_slider_with_frame_times(shared_data, tmp_path):
    seq = shared_data / "ecd_slider_hdr_close"
    times = [float(line.split()[-1]) for line in (seq / "frame_times.txt").read_text().splitlines()
             if line.strip() and not line.startswith("#")]
    fm.run(seq / "images", tmp_path / "ecd", load_camera(seq / "camera.json"),
           RunOptions(timestamps=times, end=40, recording=False))
    err, rows = omega_errors(tmp_path / "ecd", seq / "groundtruth.tum")
    assert len(rows) == 39
    # The time base is the file's: dt is the frame-time difference, not a nominal rate.
    np.testing.assert_allclose([float(r["dt"]) for r in rows], np.diff(times[:40]), rtol=1e-9)
    np.testing.assert_allclose([float(r["t"]) for r in rows], times[:39], rtol=1e-9)
    assert np.all(np.isfinite(err))
    # Accuracy on this pure-translation, nearly planar, dark sequence is the accuracy issue's
    # planar-degeneracy test (docs/accuracy.md); here: every pair gets an answer, and a frame
    # whose flow fits a second, distant minimum as well says so (`ambiguous`) instead of `ok`.
    assert all(r["status"] in OMEGA_STATUSES for r in rows)
    assert np.median(err) < 0.4  # measured 0.34 deg/frame over these first, hardest 39 pairs (all 148: 0.125)
    status = np.array([r["status"] for r in rows])
    assert (status == "ambiguous").any()
    assert not np.any((status == "ok") & (err > 5 * np.median(err))), err[status == "ok"]
    # --ambiguity-px sets where a competing minimum makes a frame `ambiguous`: with a gap
    # larger than any rotation here no frame is, and the rows that were keep their answer.
    # (With the cheap check alone: the default check measures an ambiguous pair again, so its
    # answer depends on the label by design.)
    strict, lax = tmp_path / "ecd_strict", tmp_path / "ecd_lax"
    for out, gap in ((strict, 2.0), (lax, 1e6)):
        fm.run(seq / "images", out, load_camera(seq / "camera.json"),
               RunOptions(timestamps=times, end=16, recording=False, ambiguity_px=gap, fb_check="dis-ultrafast"))
    rows = list(csv.DictReader(open(strict / "motion.csv")))
    status = np.array([r["status"] for r in rows])
    lax_rows = list(csv.DictReader(open(lax / "motion.csv")))
    assert "ambiguous" in status[:15] and all(r["status"] != "ambiguous" for r in lax_rows)
    # (relabelled `ok` or, where its sigma is above the run's precision, `uncertain`)
    relabelled = [r["status"] == "ambiguous" and l["status"] in ("ok", "uncertain") for r, l in zip(rows, lax_rows)]
    assert any(relabelled)
    for r, l, changed in zip(rows, lax_rows, relabelled):
        if changed:
            assert [r[c] for c in ("wx", "wy", "wz")] == [l[c] for c in ("wx", "wy", "wz")]


@pytest.mark.shared_data
def test_tartanair_smoothed_is_closer_to_the_ground_truth(shared_data, tmp_path):
    """--smooth at its defaults on TartanAir's first 40 frames: the smoothed omega's median error
    is below the raw one's (measured 0.093 -> 0.078 deg/frame; docs/smoothing.md for all sequences)."""
    seq = shared_data / "tartanair_factory"
    res = fm.run(seq / "frames_000-099.mkv", tmp_path / "ta", load_camera(seq / "camera.json"),
                 RunOptions(end=40, recording=False, smooth=True, gt=str(seq / "groundtruth.tum")))
    err, rows = omega_errors(tmp_path / "ta", seq / "groundtruth.tum")
    frames = [int(r["frame"]) for r in rows] + [int(rows[-1]["frame"]) + 1]
    times = [float(r["t"]) for r in rows] + [float(rows[-1]["t"]) + float(rows[-1]["dt"])]
    gt = ground_truth_rates(seq / "groundtruth.tum", frames, times)
    smoothed = np.array([np.degrees(np.linalg.norm(np.array([float(r[f"w{a}_smooth"]) for a in "xyz"])
                                                   - gt[int(r["frame"])][0])) * float(r["dt"]) for r in rows])
    assert len(rows) == 39 and np.median(smoothed) < 0.9 * np.median(err)
    acc = res.summary["accuracy"]
    assert acc["smoothed"]["omega_error_median_deg_per_frame"] == pytest.approx(np.median(smoothed))


@pytest.mark.shared_data
def test_tartanair_ok_and_sigma_are_honest(shared_data, tmp_path):
    """Issue 13's targets on a real sequence: the truth inside the 95 % ellipsoid for 85-99 % of
    the `ok` pairs, median normalized squared error 1.5-5, no `ok` pair above 5x the median error
    (measured 89 %, 3.4, none: docs/calibration.md)."""
    seq = shared_data / "tartanair_factory"
    fm.run(seq / "frames_000-099.mkv", tmp_path / "ta", load_camera(seq / "camera.json"), RunOptions(recording=False))
    err, rows = omega_errors(tmp_path / "ta", seq / "groundtruth.tum")
    frames = [int(r["frame"]) for r in rows] + [int(rows[-1]["frame"]) + 1]
    times = [float(r["t"]) for r in rows] + [float(rows[-1]["t"]) + float(rows[-1]["dt"])]
    gt = ground_truth_rates(seq / "groundtruth.tum", frames, times)
    nees = []
    for r in rows:
        if r["status"] != "ok":
            continue
        e = np.array([float(r[c]) for c in ("wx", "wy", "wz")]) - gt[int(r["frame"])][0]
        sigma = np.array([float(r[c]) for c in ("wx_sigma", "wy_sigma", "wz_sigma")])
        nees.append(float(np.sum((e / sigma) ** 2)))  # diagonal: the csv holds the sigmas
    nees = np.array(nees)
    status = np.array([r["status"] for r in rows])
    assert len(nees) >= 40 and np.mean(np.isfinite(err)) == 1.0
    assert not np.any((status == "ok") & (err > 5 * np.median(err))), err[status == "ok"]
    assert 0.85 <= np.mean(nees <= 7.815) <= 0.99 and 1.0 <= np.median(nees) <= 5.0, (np.mean(nees <= 7.815),
                                                                                       np.median(nees))
    assert (status == "uncertain").any()  # its first, poorly textured pairs say so


@pytest.mark.shared_data
def test_kitti_trajectory_carries_its_scale(shared_data, tmp_path):
    """KITTI 07, 0.9 to 8.2 m/s: the step-length ratios between pairs keep the trajectory at one
    scale (ATE after Sim(3) 7.7 % of the path at constant speed, 0.18 % with the ratios:
    docs/trajectory.md)."""
    from flowmotion.evaluate import evaluate_run

    seq = shared_data / "kitti_07"
    times = [float(line.split()[-1]) for line in (seq / "frame_times.txt").read_text().splitlines()
             if line.strip() and not line.startswith("#")]
    out = tmp_path / "kitti"
    fm.run(seq / "frames_000-079.mkv", out, load_camera(seq / "camera.json"),
           RunOptions(timestamps=times, recording=False, regions="none"))
    res = evaluate_run(out, gt=str(seq / "groundtruth.tum"), plots=False)
    scale = res["scale"]
    assert scale["ate_rmse_share_of_path"] < 0.01, scale
    assert scale["sources"].get("ratio", 0) >= 0.9 * res["pairs"], scale["sources"]
    assert scale["ratio_error"]["median_abs"] < 0.02 and abs(scale["ratio_error"]["mean"]) < 0.003, scale
