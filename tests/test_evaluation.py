"""Evaluation metrics and flowmotion eval against constructed ground truth."""

import fcntl
import json
import os
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import flowmotion as fm
from flowmotion.core.evaluation import (
    AXIS_MAPPINGS,
    absolute_trajectory_error,
    estimate_gyro_alignment,
    integrate_gyro,
    pair_and_frame_errors,
    reference_misfit,
    rates_from_poses,
    relative_pose_error,
    umeyama,
)
from flowmotion.evaluate import GroundTruthReference, GyroReference, evaluate_run, parse_axes
from flowmotion.errors import OptionsError
from flowmotion.io.camera import load_camera
from flowmotion.io.groundtruth import GroundTruthError, read_ground_truth
from flowmotion.pipeline import RunOptions


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(50, 3))
    R = Rotation.random(random_state=1).as_matrix()
    Y = 2.5 * X @ R.T + [1.0, -2.0, 0.5]
    s, R_est, t = umeyama(X, Y)
    assert abs(s - 2.5) < 1e-12 and np.allclose(R_est, R) and np.allclose(t, [1, -2, 0.5])
    ate = absolute_trajectory_error(X, Y)
    assert ate["rmse"] < 1e-12
    assert absolute_trajectory_error(X, Y, with_scale=False)["rmse"] > 0.1


def test_rates_and_rpe_of_a_known_motion():
    times = np.arange(20) / 10.0
    omega = np.array([0.1, -0.2, 0.3])
    R = np.stack([fm.exp_so3(omega * t) for t in times])
    p = np.stack([R[k] @ [0, 0, 0.0] + [0.5 * t, 0, 0] for k, t in enumerate(times)])
    w, v = rates_from_poses(R, p, times)
    assert np.allclose(w, omega)
    assert np.allclose(np.einsum("nij,nj->ni", R[:-1], v), [1, 0, 0])
    rpe = relative_pose_error(R, p, R, p)
    assert np.allclose(rpe["rotation_deg"], 0, atol=1e-6) and np.allclose(rpe["direction_deg"], 0, atol=1e-5)


def test_gyro_integration_and_alignment():
    rng = np.random.default_rng(3)
    tg = np.arange(0, 6, 0.005)  # 200 Hz
    w_cam = np.column_stack([np.sin(2.1 * tg), 0.5 * np.cos(1.3 * tg + 1), 0.3 * np.sin(3.7 * tg + 2)])
    M = AXIS_MAPPINGS[7]  # camera = M gyro
    offset = 0.084  # gyro time = camera time - offset
    w_gyro = w_cam @ M  # = M^T w_cam
    tg_log = tg - offset
    frames = np.arange(0.5, 5.0, 1 / 30)
    rot = integrate_gyro(tg_log, w_gyro, frames[:-1], frames[1:], axis_map=M, offset=offset)
    exact = np.column_stack([np.interp(frames[:-1] + 1 / 60, tg, w_cam[:, i]) for i in range(3)]) / 30
    assert np.abs(rot - exact).max() < 2e-4
    est_rates = rot * 30 + rng.normal(size=rot.shape) * 0.02
    found = estimate_gyro_alignment(tg_log, w_gyro, frames, est_rates)
    assert np.allclose(found["axis_map"], M)
    assert abs(found["offset"] - offset) < 0.004 and found["correlation"] > 0.95
    assert np.allclose(parse_axes("x,-y,-z"), np.diag([1, -1, -1]))
    with pytest.raises(ValueError, match="rotation"):
        parse_axes("x,y,-z")


def test_ground_truth_formats(tmp_path):
    R = Rotation.from_rotvec([0.1, 0.2, -0.3]).as_matrix()
    t = np.array([1.0, 2.0, 3.0])
    q = Rotation.from_matrix(R).as_quat()
    (tmp_path / "a.tum").write_text(f"# c\n0.5 {t[0]} {t[1]} {t[2]} {q[0]} {q[1]} {q[2]} {q[3]}\n")
    (tmp_path / "a.kitti").write_text(" ".join(str(v) for v in np.column_stack([R, t]).ravel()) + "\n")
    (tmp_path / "a.csv").write_text("#timestamp,p_x,p_y,p_z,q_w,q_x,q_y,q_z\n"
                                    f"500000000,{t[0]},{t[1]},{t[2]},{q[3]},{q[0]},{q[1]},{q[2]}\n")
    for name, fmt in (("a.tum", "tum"), ("a.kitti", "kitti"), ("a.csv", "euroc")):
        traj = read_ground_truth(tmp_path / name, fmt)
        assert np.allclose(traj.R[0], R) and np.allclose(traj.t[0], t)
        assert (traj.times is None) == (fmt == "kitti")
        if traj.times is not None:
            assert abs(traj.times[0] - 0.5) < 1e-9
    with pytest.raises(GroundTruthError):
        read_ground_truth(tmp_path / "missing.tum")


def test_eval_on_a_synthetic_run_with_gyro(synth_clips, tmp_path):
    paths, clip = synth_clips["corridor"], synth_clips["corridor"]["clip"]
    out = tmp_path / "run"
    fm.run(paths["video"], out, load_camera(paths["camera"]), RunOptions(recording=False))
    # A gyroscope at 400 Hz in other axes, 50 ms late: from the ground-truth rotation.
    gt = read_ground_truth(paths["groundtruth"])
    times = gt.times
    w, _ = rates_from_poses(gt.R, gt.t, times)
    tg = np.arange(times[0], times[-1], 1 / 400)
    w_cam = np.column_stack([np.interp(tg, times[:-1] + np.diff(times) / 2, w[:, i]) for i in range(3)])
    M = parse_axes("y,-x,z")
    np.savetxt(tmp_path / "gyro.csv", np.column_stack([tg - 0.05, w_cam @ M]), delimiter=",",
               header="t,wx,wy,wz", comments="")
    res = evaluate_run(out, gt=paths["groundtruth"], gyro=str(tmp_path / "gyro.csv"))
    assert res["ground_truth"]["match"] == "timestamp" and res["ground_truth"]["matched"] == len(clip.frames) - 1
    assert res["ground_truth"]["omega_error_deg_per_frame"]["all"]["median"] < 0.03
    assert res["ground_truth"]["sign_flips"] == 0
    assert res["gyroscope"]["axes"] == "y,-x,z" and abs(res["gyroscope"]["offset_s"] - 0.05) < 0.005
    assert res["gyroscope"]["omega_error_deg_per_frame"]["all"]["median"] < 0.05
    assert res["rpe"]["rotation_deg"]["median"] < 0.03 and res["ate_sim3"]["rmse"] < 0.05
    assert res["warnings"] == []
    assert not res["gyroscope"]["bias_measured"]["significant"], res["gyroscope"]["bias_measured"]
    # A MEMS bias of 0.5 deg/s about the camera's y: every pair leans one way; measured, said, and
    # with --gyro-bias auto subtracted (the per-pair errors back to the unbiased log's).
    bias = np.radians([0.0, 0.5, 0.0])
    np.savetxt(tmp_path / "biased.csv", np.column_stack([tg - 0.05, (w_cam + bias) @ M]), delimiter=",",
               header="t,wx,wy,wz", comments="")
    biased = evaluate_run(out, gyro=str(tmp_path / "biased.csv"), plots=False)
    measured = biased["gyroscope"]["bias_measured"]
    assert measured["significant"], measured
    assert np.all(np.abs(np.array(measured["rad_s"]) - bias) <= 3 * np.array(measured["sigma_rad_s"])), measured
    assert any("a gyroscope bias?" in w and "deg/s more than the estimates" in w for w in biased["warnings"]), biased["warnings"]
    removed = evaluate_run(out, gyro=GyroReference(str(tmp_path / "biased.csv"), bias="auto"), plots=False)
    clean = res["gyroscope"]["omega_error_deg_per_frame"]["all"]["median"]
    leaning = biased["gyroscope"]["omega_error_deg_per_frame"]["all"]["median"]
    assert leaning > 1.3 * clean  # 0.5 deg/s at 30 fps: 0.0167 deg/frame on every pair
    assert removed["gyroscope"]["omega_error_deg_per_frame"]["all"]["median"] < min(leaning, 1.2 * clean + 1e-3)
    assert not [w for w in removed["warnings"] if "bias" in w]
    saved = json.loads((out / "eval.json").read_text())
    assert saved["pairs"] == len(clip.frames) - 1
    for name in ("eval.md", "eval_omega.png", "eval_errors.png", "eval_trajectory.png"):
        assert (out / name).stat().st_size > 0

    # A log in nanoseconds, one 1000 s away, one of a single line: refused, no numbers.
    good = np.loadtxt(tmp_path / "gyro.csv", delimiter=",", skiprows=1)
    for name, rows, said in (("ns.csv", np.column_stack([(good[:, 0] + 1.7e9) * 1e9, good[:, 1:]]), "(nanoseconds?"),
                             ("far.csv", np.column_stack([good[:, 0] + 1000, good[:, 1:]]), "do not overlap"),
                             ("one.csv", good[:1], "1 gyroscope sample")):
        np.savetxt(tmp_path / name, rows, delimiter=",", header="t,wx,wy,wz", comments="")
        with pytest.raises(GroundTruthError, match=re.escape(said)):
            evaluate_run(out, gyro=str(tmp_path / name), plots=False)
    # Noise for a log: its best correlation is low, and said; a clock 0.6 s off: the bound, said.
    rng = np.random.default_rng(0)
    np.savetxt(tmp_path / "noise.csv", np.column_stack([good[:, 0], rng.normal(0, 0.3, (len(good), 3))]),
               delimiter=",", header="t,wx,wy,wz", comments="")
    noisy = evaluate_run(out, gyro=str(tmp_path / "noise.csv"), plots=False)
    assert any("correlates" in w and "not to be trusted" in w for w in noisy["warnings"]), noisy["warnings"]
    np.savetxt(tmp_path / "late.csv", np.column_stack([good[:, 0] - 0.6, good[:, 1:]]), delimiter=",",
               header="t,wx,wy,wz", comments="")
    late = evaluate_run(out, gyro=str(tmp_path / "late.csv"), plots=False)
    assert any("search's bound" in w for w in late["warnings"]), late["warnings"]
    # A ground truth that covers a quarter of the pairs: the statistics say whose they are.
    rows = np.loadtxt(paths["groundtruth"])
    np.savetxt(tmp_path / "part.tum", rows[: len(rows) // 4], fmt="%.9f")
    part = evaluate_run(out, gt=str(tmp_path / "part.tum"), plots=False)
    assert any(f"covers {len(rows) // 4 - 1} of the run's {len(clip.frames) - 1} pairs" in w
               for w in part["warnings"]), part["warnings"]


def test_align_trajectories_takes_what_the_positions_leave_free_from_the_orientations():
    """A straight path: Umeyama on positions leaves the turn about the line free; the
    orientations decide it. A pure rotation: the first poses coincide."""
    from flowmotion.core.evaluation import align_trajectories
    from flowmotion.core.lie import exp_so3

    rng = np.random.default_rng(4)
    n = 20
    R_true = exp_so3([0.3, -1.2, 2.0])
    s_true, t_true = 2.5, np.array([1.0, -2.0, 0.5])
    est_p = np.outer(np.linspace(0, 3, n), [1.0, 0.2, -0.1])  # a line
    est_R = np.array([exp_so3(rng.normal(size=3) * 0.1) for _ in range(n)])
    gt_p = s_true * est_p @ R_true.T + t_true
    gt_R = R_true @ est_R
    s, R, t = align_trajectories(est_p, gt_p, est_R, gt_R)
    np.testing.assert_allclose(R, R_true, atol=1e-9)
    assert abs(s - s_true) < 1e-9 and np.allclose(t, t_true, atol=1e-9)
    still = np.zeros((n, 3))
    s, R, t = align_trajectories(still, still + t_true, est_R, gt_R)
    np.testing.assert_allclose(R, R_true, atol=1e-9)
    assert s == 1.0 and np.allclose(t, t_true)


def test_ground_truth_of_another_format_or_order_is_refused_by_name(tmp_path):
    """A TUM reader that took 12-number KITTI lines or EuRoC's commas gave heading errors of
    160 degrees with exit 0: exactly 8 numbers, spaces, increasing times, or a refusal that
    names the likely format and the line."""
    from flowmotion.io.writers import read_tum

    good = "0.0 0 0 0 0 0 0 1\n0.1 0 0 0.1 0 0 0 1\n"
    cases = {
        "kitti.txt": ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0.1 0 1 0 0 0 0 1 0\n", "line 1: 12 numbers, a KITTI pose"),
        "euroc.csv": ("#timestamp,p_x\n1403636579758555392,4.688,-1.786,0.783,0.534,-0.153,-0.827,-0.082,0,0\n",
                      "line 2: TUM lines are numbers separated by spaces, this one by commas (EuRoC"),
        "nine.tum": ("0.0 0 0 0 0 0 0 1 7\n", "line 1: a TUM line has exactly 8 numbers"),
        "repeated.tum": (good + "0.1 0 0 0.2 0 0 0 1\n", "line 3: time 0.1 is not after line 2's"),
        "unsorted.tum": ("0.2 0 0 0 0 0 0 1\n" + good, "line 2: time 0.0 is not after line 1's"),
    }
    for name, (text, said) in cases.items():
        (tmp_path / name).write_text(text)
        for reader in (read_tum, lambda p: read_ground_truth(p, "tum")):
            with pytest.raises(GroundTruthError, match=re.escape(said)):
                reader(tmp_path / name)
    (tmp_path / "good.tum").write_text(good)
    assert read_tum(tmp_path / "good.tum").shape == (2, 8)
    (tmp_path / "euroc_back.csv").write_text("2000000000,0,0,0,1,0,0,0\n1000000000,0,0,0,1,0,0,0\n")
    with pytest.raises(GroundTruthError, match="data line 2's timestamp is not after"):
        read_ground_truth(tmp_path / "euroc_back.csv", "euroc")


def test_a_ground_truth_given_as_another_format_names_the_format_it_looks_like(synth_clips, tmp_path):
    """Review: `--gt-format euroc` on a TUM file read its seconds as nanoseconds and said the
    clocks did not overlap; `--gt-format kitti` on EuRoC's state CSV said only '17 numbers';
    `--gt-format euroc` on KITTI poses read a rotation entry as the time. A file that is clearly
    another format (or a gyroscope log) is refused naming that format, run --gt and eval alike."""
    from flowmotion.io.writers import read_tum

    paths = synth_clips["pan"]
    tum = paths["groundtruth"]
    rows = read_tum(tum)
    R = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    kitti = tmp_path / "poses.txt"
    np.savetxt(kitti, np.concatenate([R, rows[:, 1:4, None]], axis=2).reshape(len(rows), 12), fmt="%.9f")
    euroc = tmp_path / "data.csv"
    euroc.write_text("#timestamp,p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z [],"
                     "v_x,v_y,v_z,bw_x,bw_y,bw_z,ba_x,ba_y,ba_z\n" + "".join(
                         f"{int(round(r[0] * 1e9))},{r[1]},{r[2]},{r[3]},{r[7]},{r[4]},{r[5]},{r[6]},0,0,0,0,0,0,0,0,0\n"
                         for r in rows))
    gyro = tmp_path / "gyro.csv"
    gyro.write_text("t,wx,wy,wz\n" + "".join(f"{0.01 * k},0.1,0.0,-0.1\n" for k in range(20)))
    for path, fmt in ((tum, "tum"), (kitti, "kitti"), (euroc, "euroc")):  # each read as what it is
        assert len(read_ground_truth(path, fmt)) == len(rows)
    cases = ((tum, "euroc", "looks like TUM (t tx ty tz qx qy qz qw, times in seconds): use --gt-format tum"),
             (kitti, "euroc", "looks like KITTI poses (12 numbers a line, a 3x4 [R|t]): use --gt-format kitti"),
             (euroc, "kitti", "looks like EuRoC's state CSV (a nanosecond timestamp, the position, the quaternion "
                              "w x y z): use --gt-format euroc"),
             (gyro, "tum", "a gyroscope log (t, wx, wy, wz)? give it as --gyro"),
             (gyro, "kitti", "a gyroscope log (t, wx, wy, wz)? give it as --gyro"),
             (gyro, "euroc", "a gyroscope log (t, wx, wy, wz)? give it as --gyro"))
    for path, fmt, said in cases:
        with pytest.raises(GroundTruthError, match=re.escape(said)):
            read_ground_truth(path, fmt)
    run_dir = tmp_path / "run"
    fm.run(paths["video"], run_dir, load_camera(paths["camera"]), RunOptions(recording=False, jobs=1, end=6))
    res = _cli(["eval", run_dir, "--gt", tum, "--gt-format", "euroc"])
    assert res.exit_code == 3 and "use --gt-format tum" in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert res.stderr.count("\n") == 1 and not (run_dir / "eval.json").exists()


def test_eval_refuses_ground_truth_on_another_clock(synth_clips, tmp_path):
    """Times that do not overlap the run's (a +100 s offset) were matched by index without a
    word (0.33 deg/frame reported against a true 0.012): refused, unless --match index."""
    paths = synth_clips["corridor"]
    run_dir = tmp_path / "run"
    fm.run(paths["video"], run_dir, load_camera(paths["camera"]), RunOptions(recording=False, end=8, jobs=1))
    shifted = tmp_path / "shifted.tum"
    rows = np.loadtxt(paths["groundtruth"])
    rows[:, 0] += 100.0
    np.savetxt(shifted, rows, fmt="%.9f")
    with pytest.raises(GroundTruthError, match=r"do not overlap: another clock\? Give --gt-match index"):
        evaluate_run(run_dir, gt=str(shifted), plots=False)
    by_index = evaluate_run(run_dir, gt=GroundTruthReference(str(shifted), match="index"), plots=False)
    assert by_index["ground_truth"]["match"] == "index" and by_index["ground_truth"]["matched"] > 0


def _resampled(rows: np.ndarray, times: np.ndarray) -> np.ndarray:
    """TUM rows at other times: positions linear, rotations slerped (the corridor's motion is smooth)."""
    from scipy.spatial.transform import Slerp

    slerp = Slerp(rows[:, 0], Rotation.from_quat(rows[:, 4:8]))
    positions = np.column_stack([np.interp(times, rows[:, 0], rows[:, k]) for k in (1, 2, 3)])
    return np.column_stack([times, positions, slerp(times).as_quat()])


def test_run_gt_and_eval_match_a_60_hz_ground_truth_by_time(synth_clips, tmp_path):
    """A 60 Hz ground truth on the video's (30 fps) clock: run --gt paired line k with frame k
    (0.310 deg/frame reported against a true 0.012) while eval matched by time. One rule, by
    time: run's accuracy is eval's and what the ground truth at the frames' own times gives."""
    paths = synth_clips["corridor"]
    rows = np.loadtxt(paths["groundtruth"])
    fast = tmp_path / "gt60.tum"
    np.savetxt(fast, _resampled(rows, np.arange(0.0, rows[-1, 0] + 1e-9, 1 / 60)), fmt="%.9f")
    cam = load_camera(paths["camera"])
    at_frames = fm.run(paths["video"], tmp_path / "frames", cam,
                       RunOptions(recording=False, jobs=1, gt=paths["groundtruth"])).summary["accuracy"]
    res = fm.run(paths["video"], tmp_path / "sixty", cam, RunOptions(recording=False, jobs=1, gt=str(fast)))
    acc = res.summary["accuracy"]
    assert acc["matched_by"] == "timestamp" and acc["pairs_compared"] == at_frames["pairs_compared"] == 15
    assert acc["omega_error_median_deg_per_frame"] == pytest.approx(at_frames["omega_error_median_deg_per_frame"],
                                                                    rel=0.05, abs=2e-3)
    assert acc["omega_error_median_deg_per_frame"] < 0.05
    evaluated = evaluate_run(tmp_path / "sixty", gt=str(fast), plots=False)
    assert evaluated["ground_truth"]["match"] == "timestamp"
    ok = evaluated["ground_truth"]["omega_error_deg_per_frame"]["by_status"]["ok"]
    assert ok["n"] == acc["pairs_compared"]
    assert ok["median"] == pytest.approx(acc["omega_error_median_deg_per_frame"], rel=1e-9)
    # Pairing line k with frame k (what the file says only where asked): the wrong poses' numbers.
    indexed = fm.run(paths["video"], tmp_path / "index", cam, RunOptions(recording=False, jobs=1, gt=str(fast),
                                                                         gt_match="index"))
    by_index = indexed.summary["accuracy"]
    assert by_index["matched_by"] == "index"
    # ... said (review: 0.42 deg/frame with no hint), by run and by eval
    said = "the ground truth's poses are 0.01667 s apart and the frames 0.03333 s: pose k is probably not frame k"
    assert any(said in n for n in indexed.summary["notices"]), indexed.summary["notices"]
    assert any(said in w for w in evaluate_run(tmp_path / "index", gt=GroundTruthReference(str(fast), match="index"), plots=False)["warnings"])
    assert by_index["omega_error_median_deg_per_frame"] > 5 * acc["omega_error_median_deg_per_frame"]


def test_run_gt_on_another_clock_is_refused_before_any_output(synth_clips, tmp_path):
    """Times 100 s away: run refuses (exit 3, both ranges and the ways out named) before it writes
    anything; --gt-match index pairs line k with frame k, --gt-offset puts the file on the clock."""
    from typer.testing import CliRunner

    from flowmotion_cli.main import app

    paths = synth_clips["corridor"]
    rows = np.loadtxt(paths["groundtruth"])
    rows[:, 0] += 100.0
    shifted = tmp_path / "shifted.tum"
    np.savetxt(shifted, rows, fmt="%.9f")
    base = ["run", paths["video"], "--camera", paths["camera"], "--no-recording", "--jobs", "1", "--end", "8",
            "--gt", shifted]
    res = CliRunner().invoke(app, [str(a) for a in base + ["--out", tmp_path / "refused"]])
    assert res.exit_code == 3, res.output
    message = res.stderr.strip()
    assert "\n" not in message and "Traceback" not in res.output
    assert "100.000 to 100.500 s" in message and "0.000 to 0.233 s" in message
    assert "--gt-match index" in message and "--gt-offset" in message
    assert not (tmp_path / "refused").exists() or not any((tmp_path / "refused").iterdir())
    reference = fm.run(paths["video"], tmp_path / "plain", load_camera(paths["camera"]),
                       RunOptions(recording=False, jobs=1, end=8, gt=paths["groundtruth"])).summary["accuracy"]
    for extra, name, how in ((["--gt-match", "index"], "index", "index"), (["--gt-offset", "-100"], "offset", "timestamp")):
        res = CliRunner().invoke(app, [str(a) for a in base + extra + ["--out", tmp_path / name, "-q"]])
        assert res.exit_code == 0, res.output
        acc = json.loads((tmp_path / name / "summary.json").read_text())["accuracy"]
        assert acc["matched_by"] == how and acc["pairs_compared"] == reference["pairs_compared"]
        assert acc["omega_error_median_deg_per_frame"] == pytest.approx(reference["omega_error_median_deg_per_frame"])
    evaluated = evaluate_run(tmp_path / "offset", gt=GroundTruthReference(str(shifted), offset=-100.0), plots=False)
    assert evaluated["ground_truth"]["match"] == "timestamp" and evaluated["ground_truth_offset_s"] == -100.0


def test_reference_misfit_finds_a_late_and_turned_reference_and_says_what_it_cannot_see():
    # A driving camera: mostly yaw (about y) with some pitch and roll; a reference 8 ms late
    # and turned 0.4 deg about x. omega_est = exp(delta) omega_ref(t + o) exactly, plus noise.
    rng = np.random.default_rng(3)
    t = np.arange(300) * 0.1
    def rates(tt):
        return np.column_stack([0.02 * np.sin(1.3 * tt), -0.2 + 0.15 * np.sin(0.7 * tt), 0.01 * np.cos(2.1 * tt)])
    def accelerations(tt):
        return np.column_stack([0.026 * np.cos(1.3 * tt), 0.105 * np.cos(0.7 * tt), -0.021 * np.sin(2.1 * tt)])
    turn = Rotation.from_rotvec(np.radians([0.4, 0.0, 0.0])).as_matrix()
    sigma = 2e-4
    estimated = rates(t + 0.008) @ turn.T + rng.normal(0, sigma, (300, 3))
    errors = estimated - rates(t)
    errors[7] = np.nan  # a pair without an estimate is left out
    C = np.broadcast_to(sigma ** 2 * np.eye(3), (300, 3, 3))
    fit = reference_misfit(errors, rates(t), accelerations(t), C)
    assert fit["n"] == 299
    assert fit["offset_s"] == pytest.approx(0.008, abs=3 * fit["offset_sigma_s"] + 2e-4)
    assert np.degrees(fit["turn_rad"][0]) == pytest.approx(0.4, abs=0.03)
    assert np.degrees(abs(fit["turn_rad"][2])) < 0.1
    # Constant rates about one axis: the offset and the turn about that axis are not observable;
    # they stay at the prior's 0 with the prior's sigma.
    still = np.tile([0.0, -0.2, 0.0], (50, 1))
    blind = reference_misfit(rng.normal(0, sigma, (50, 3)), still, np.zeros((50, 3)), C[:50],
                             prior_offset_s=0.02, prior_turn_rad=0.0175)
    assert blind["offset_sigma_s"] == pytest.approx(0.02) and blind["turn_sigma_rad"][1] == pytest.approx(0.0175)
    assert blind["turn_sigma_rad"][0] < 0.001 and abs(blind["offset_s"]) < 1e-12
    with pytest.raises(ValueError, match="reference_rates"):
        reference_misfit(errors, rates(t)[:, :2], accelerations(t))


def test_pair_and_frame_errors_separates_a_frames_error_from_a_pairs():
    # 20000 consecutive pairs: each pair's own error (sigma 0.004) plus the difference of its two
    # frames' reference errors (sigma 0.01, on x only), as KITTI 07's pitch shows it. Where the frame
    # part dominates, the pair part is a small difference of large moments (its variance's standard
    # error about 2.2 gamma_0 / sqrt(n): 15 % in sigma at this n; 80 pairs leave it undetermined).
    rng = np.random.default_rng(4)
    n = 20000
    frame = np.column_stack([rng.normal(0, 0.01, n + 1), np.zeros(n + 1), np.zeros(n + 1)])
    own = rng.normal(0, 0.004, (n, 3))
    split = pair_and_frame_errors(own + np.diff(frame, axis=0))
    assert split["n_pairs"] == n and split["n_lags"] == n - 1
    assert np.sqrt(split["frame_var"][0]) == pytest.approx(0.01, rel=0.08)
    assert np.sqrt(split["pair_var"][0]) == pytest.approx(0.004, rel=0.3)
    assert np.sqrt(split["pair_var"][1:]) == pytest.approx([0.004] * 2, rel=0.05)
    assert split["lag1_correlation"][0] == pytest.approx(-1e-4 / (1.6e-5 + 2e-4), abs=0.05)
    assert np.all(np.sqrt(split["frame_var"][1:]) < 0.001)  # independent errors: no frame part
    assert split["frame_significant"].tolist() == [True, False, False]
    # A missing pair breaks the chain: its neighbours are not a lag.
    broken = own + np.diff(frame, axis=0)
    broken[10] = np.nan
    assert pair_and_frame_errors(broken)["n_lags"] == n - 3
    assert np.all(np.isnan(pair_and_frame_errors(broken[:3])["frame_var"]))


def _cli(args):
    from typer.testing import CliRunner

    from flowmotion_cli.main import app

    return CliRunner().invoke(app, [str(a) for a in args])


def test_eval_of_a_strided_run_pairs_frame_k_plus_stride_and_says_per_pair(synth_clips, tmp_path):
    """Review: by index on a --stride 3 run, eval paired pose line k with output row k
    (0.84 deg against run's 0.0126) and called per-pair errors per frame."""
    paths = synth_clips["corridor"]
    kitti = tmp_path / "gt.kitti"
    rows = np.loadtxt(paths["groundtruth"])
    R = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    np.savetxt(kitti, np.concatenate([R, rows[:, 1:4, None]], axis=2).reshape(len(rows), 12), fmt="%.9f")
    res = _cli(["run", paths["video"], "--camera", paths["camera"], "--gt", paths["groundtruth"], "--gt-match",
                "index", "--stride", 3, "--out", tmp_path / "s3", "--no-recording", "--jobs", 1])
    assert res.exit_code == 0, res.output
    acc = json.loads((tmp_path / "s3" / "summary.json").read_text())["accuracy"]
    for gt, fmt in ((paths["groundtruth"], "tum"), (kitti, "kitti")):
        evaluated = evaluate_run(tmp_path / "s3", gt=GroundTruthReference(str(gt), fmt, match="index"), plots=False)
        assert evaluated["frames_per_pair"] == 3
        ok = evaluated["ground_truth"]["omega_error_deg_per_frame"]["all"]
        assert ok["n"] == acc["pairs_compared"] and ok["median"] == pytest.approx(acc["omega_error_median_deg_per_frame"])
    table = _cli(["eval", tmp_path / "s3", "--gt", paths["groundtruth"], "--gt-match", "index"])
    assert table.exit_code == 0 and "°/pair (3 fr)" in table.stdout and "°/frame" not in table.stdout
    # Without its summary.json (deleted, cut) the stride is read from motion.csv's frames (0, 3, 6):
    # review: 2.58 deg/frame reported against 0.0213.
    (tmp_path / "s3" / "summary.json").write_text("{")
    blind = evaluate_run(tmp_path / "s3", gt=GroundTruthReference(str(kitti), "kitti", match="index"), plots=False)
    assert blind["frames_per_pair"] == 3
    assert blind["ground_truth"]["omega_error_deg_per_frame"]["all"]["median"] == pytest.approx(
        acc["omega_error_median_deg_per_frame"])
    # A correct file matched by index over part of the input (--end): no 'pose k is not frame k'.
    part = _cli(["run", paths["video"], "--camera", paths["camera"], "--gt", paths["groundtruth"], "--gt-match",
                 "index", "--end", 8, "--out", tmp_path / "part", "--no-recording", "--jobs", 1])
    assert part.exit_code == 0 and "probably not frame k" not in part.stderr, part.stderr
    # KITTI lines of 13 numbers (a time and a pose?) are refused, as TUM lines of 9 are.
    thirteen = tmp_path / "gt13.kitti"
    thirteen.write_text("".join(line.rstrip("\n") + " 0.5\n" for line in open(kitti)))
    with pytest.raises(GroundTruthError, match="exactly 12 numbers .* these have 13"):
        read_ground_truth(thirteen, "kitti")


def test_run_reads_kitti_poses_and_refuses_gt_settings_without_gt(synth_clips, tmp_path):
    """Review: run's refusal of a KITTI file named --gt-format, which run did not have; --gt-match
    without --gt crashed after the run (KeyError, exit 1); --gt-offset stopped at 1e9 s (a Unix
    epoch is 1.3e9) and called nan 'less than or equal to 1e9'."""
    paths = synth_clips["corridor"]
    rows = np.loadtxt(paths["groundtruth"])
    kitti = tmp_path / "gt.kitti"
    R = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    np.savetxt(kitti, np.concatenate([R, rows[:, 1:4, None]], axis=2).reshape(len(rows), 12), fmt="%.9f")
    base = ["run", paths["video"], "--camera", paths["camera"], "--no-recording", "--jobs", 1, "--end", 8]
    tum = _cli(base + ["--gt", paths["groundtruth"], "--out", tmp_path / "tum", "-q"])
    res = _cli(base + ["--gt", kitti, "--gt-format", "kitti", "--out", tmp_path / "kitti"])
    assert tum.exit_code == 0 and res.exit_code == 0, res.output
    a, b = (json.loads((tmp_path / n / "summary.json").read_text())["accuracy"] for n in ("tum", "kitti"))
    assert b["matched_by"] == "index" and b["omega_error_median_deg_per_frame"] == pytest.approx(a["omega_error_median_deg_per_frame"])
    assert f"flowmotion eval {tmp_path / 'kitti'} --gt {kitti} --gt-format kitti" in res.stdout
    for flag, value in (("--gt-match", "index"), ("--gt-offset", "0.1"), ("--gt-format", "kitti")):
        refused = _cli(base + [flag, value, "--out", tmp_path / "no"])
        assert refused.exit_code == 2 and f"{flag} needs --gt" in refused.stderr, refused.output
        assert "Traceback" not in refused.output and not (tmp_path / "no").exists()
    epoch = tmp_path / "epoch.tum"
    shifted = rows.copy()
    shifted[:, 0] += 1305031102.1658
    np.savetxt(epoch, shifted, fmt="%.6f")
    res = _cli(base + ["--gt", epoch, "--gt-offset", "-1305031102.1658", "--out", tmp_path / "epoch", "-q"])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "epoch" / "summary.json").read_text())["accuracy"]["pairs_compared"] == a["pairs_compared"]
    for bad in ("nan", "inf", "1e308"):
        for command in (base + ["--gt", paths["groundtruth"], "--out", tmp_path / "bad"],
                        ["eval", tmp_path / "tum", "--gt", paths["groundtruth"]]):
            refused = _cli(command + ["--gt-offset", bad])
            assert refused.exit_code == 2 and "--gt-offset must be a finite number of seconds" in refused.stderr


def test_eval_says_when_shifted_times_fit_far_better_and_when_summary_is_unreadable(synth_clips, tmp_path):
    """Review: a ground truth 0.1 s late overlaps the run, so it was matched by time and its
    error (many times the true one) reported with a coverage warning only; a corrupt summary.json
    was ignored without a word."""
    paths = synth_clips["corridor"]
    run_dir = tmp_path / "run"
    fm.run(paths["video"], run_dir, load_camera(paths["camera"]), RunOptions(recording=False, jobs=1))
    rows = np.loadtxt(paths["groundtruth"])
    rows[:, 0] += 0.1
    late = tmp_path / "late.tum"
    np.savetxt(late, rows, fmt="%.9f")
    res = evaluate_run(run_dir, gt=str(late), plots=False)
    hint = [w for w in res["warnings"] if "better" in w]
    assert len(hint) == 1 and "shifted by -0.100 s" in hint[0] and "(--gt-offset -0.1)" in hint[0], res["warnings"]
    assert res["ground_truth"]["better_offset_s"] == pytest.approx(-0.1)
    short = tmp_path / "short"  # a short run whose overlap with the late file is a few pairs (review)
    fm.run(paths["video"], short, load_camera(paths["camera"]), RunOptions(recording=False, jobs=1, end=6))
    assert any("shifted by -0.100 s" in w for w in evaluate_run(short, gt=str(late), plots=False)["warnings"])
    right = evaluate_run(run_dir, gt=GroundTruthReference(str(late), offset=-0.1), plots=False)
    assert not [w for w in right["warnings"] if "better" in w]
    assert not [w for w in evaluate_run(run_dir, gt=paths["groundtruth"], plots=False)["warnings"]]
    (run_dir / "summary.json").write_text('{"status": "comp')
    broken = evaluate_run(run_dir, gt=paths["groundtruth"], plots=False)
    assert any("summary.json cannot be read" in w for w in broken["warnings"]), broken["warnings"]


def test_run_says_when_the_ground_truth_matches_no_pair(synth_clips, tmp_path):
    """Review: a 10 Hz ground truth of a 30 fps clip matches no pair (a pose near both frames):
    run exited 0 with a coverage line and suggested an eval that then refused it."""
    paths = synth_clips["corridor"]
    lines = [line for line in open(paths["groundtruth"]).read().splitlines() if line and not line.startswith("#")]
    sparse = tmp_path / "gt10.tum"
    sparse.write_text("\n".join(lines[::3]) + "\n")
    res = _cli(["run", paths["video"], "--camera", paths["camera"], "--gt", sparse, "--no-recording", "--jobs", 1,
                "--out", tmp_path / "r"])
    assert res.exit_code == 0, res.output
    assert "the ground truth matches none of the run's 15 pairs" in res.stderr
    assert f"--gt {sparse}" not in res.stdout and "GROUND_TRUTH" in res.stdout
    with pytest.raises(GroundTruthError, match="no frame pair of the run matches"):
        evaluate_run(tmp_path / "r", gt=str(sparse), plots=False)


def test_messages_count_poses_from_zero_and_print_plain_numbers(synth_clips, tmp_path):
    """Review: the matching notice named 'line 2' of a 60 Hz file for the pose at 0.033 s (the
    file's third line); decreasing --timestamps printed 'np.float64(0.1)'."""
    paths = synth_clips["corridor"]
    rows = np.loadtxt(paths["groundtruth"])
    fast = tmp_path / "gt60.tum"
    np.savetxt(fast, _resampled(rows, np.arange(0.0, rows[-1, 0] + 1e-9, 1 / 60)), fmt="%.9f")
    res = _cli(["run", paths["video"], "--camera", paths["camera"], "--gt", fast, "--no-recording", "--jobs", 1,
                "--end", 4, "--out", tmp_path / "r"])
    assert res.exit_code == 0, res.output
    assert "the nearest pose in time is pose 2 (counting poses from 0, as frames are; at 0.033 s)" in res.stderr
    times = tmp_path / "times.txt"
    times.write_text("0\n0.033\n0.1\n0.1\n0.2\n")
    res = _cli(["run", paths["video"], "--camera", paths["camera"], "--timestamps", times, "--end", 5,
                "--no-recording", "--out", tmp_path / "t"])
    assert res.exit_code != 0 and "frame 3 at 0.1 s after frame 2 at 0.1 s" in res.stderr, res.output
    assert "np.float64" not in res.output


def test_a_closed_output_pipe_ends_eval_as_it_ends_cat(synth_clips, tmp_path):
    """Review: `flowmotion eval RUN | head -1` ended with exit 1 (a bug, by the docs) and no
    message; it now ends as cat does, by SIGPIPE, quietly."""
    import subprocess
    import sys
    from pathlib import Path

    paths = synth_clips["corridor"]
    fm.run(paths["video"], tmp_path / "r", load_camera(paths["camera"]), RunOptions(recording=False, jobs=1))
    flowmotion = Path(sys.executable).with_name("flowmotion")
    proc = subprocess.run(f"'{flowmotion}' eval '{tmp_path / 'r'}' --gt '{paths['groundtruth']}' | true; "
                          "echo \" ${PIPESTATUS[0]}\"", shell=True, executable="/bin/bash", capture_output=True, text=True,
                          timeout=120)
    code = int(proc.stdout.split()[-1])
    assert code == 141, (proc.stdout, proc.stderr)  # killed by SIGPIPE at its first line, as cat is
    assert "Traceback" not in proc.stderr and "Error" not in proc.stderr, proc.stderr


def test_the_references_are_checked_before_the_run_is_read(tmp_path):
    with pytest.raises(TypeError, match="GroundTruthReference, got dict"):
        evaluate_run(tmp_path, gt={"path": "gt.tum"})
    with pytest.raises(OptionsError, match=r"tolerance \(--tolerance, s\) must be a finite number >= 0"):
        GroundTruthReference("gt.tum", tolerance=-1.0)
    with pytest.raises(TypeError, match="tolerance"):
        GroundTruthReference("gt.tum", tolerance=True)
    with pytest.raises(OptionsError, match="format must be one of tum, kitti, euroc"):
        GroundTruthReference("gt.tum", "csv")
    with pytest.raises(OptionsError, match="match must be one of"):
        GroundTruthReference("gt.tum", match="nearest")
    with pytest.raises(OptionsError, match="camera_from_body must be a 3x3 rotation"):
        GroundTruthReference("gt.tum", camera_from_body=np.eye(4))
    assert GroundTruthReference("gt.tum", camera_from_body=np.eye(3)) == GroundTruthReference("gt.tum",
                                                                                             camera_from_body=np.eye(3))
    with pytest.raises(OptionsError, match="gyroscope log's path"):
        GyroReference("")
    for change, message in ((dict(offset="abc"), "offset"), (dict(offset=float("nan")), "offset"),
                            (dict(bias="foo"), "bias must be 'none', 'auto' or three numbers"),
                            (dict(bias=[0.0, 0.0]), "bias must be three numbers"),
                            (dict(bias=[float("nan"), 0, 0]), "bias")):
        with pytest.raises((OptionsError, TypeError), match=message):
            GyroReference("gyro.csv", **change)
    assert GyroReference("gyro.csv", bias=np.zeros(3)).bias == (0.0, 0.0, 0.0)


def test_eval_json_keeps_the_warning_that_the_run_did_not_complete(synth_clips, tmp_path):
    """Review: eval said on stderr that the run was interrupted (or killed, or still running)
    but eval.json's warnings had nothing of it, and -q said nothing at all: the file read later
    gave numbers of part of the input without a word."""
    from typer.testing import CliRunner

    from flowmotion_cli.main import app

    paths = synth_clips["pan"]
    run_dir = tmp_path / "run"
    fm.run(paths["video"], run_dir, load_camera(paths["camera"]), RunOptions(recording=False, jobs=1, end=6))
    summary = json.loads((run_dir / "summary.json").read_text())
    cases = (("interrupted", None, False, "summary.json says 'interrupted': 5 pairs evaluated, not the whole input"),
             ("error", None, False, "summary.json says 'error' (cannot write run/recording.rrd: disk full): 5 pairs "
              "evaluated, not the whole input"),  # the run's own error said (second review: only 'error')
             ("running", 2 ** 22 + 1, False, "the run was killed"),  # a pid above Linux's pid_max: gone
             ("running", None, False, "the run was killed"),  # this process's pid, but the folder's lock is free
             ("running", None, True, None))  # the folder locked, as a running run holds it: refused, nothing written
    for status, pid, locked, said in cases:
        error = "cannot write run/recording.rrd: disk full" if status == "error" else None
        (run_dir / "summary.json").write_text(json.dumps({**summary, "status": status, "pid": pid or summary["pid"],
                                                          "error": error}))
        holder = os.open(run_dir, os.O_RDONLY)
        if locked:
            fcntl.flock(holder, fcntl.LOCK_EX)  # another open file description: eval's own lock attempt fails
        try:
            res = CliRunner().invoke(app, ["eval", str(run_dir), "--gt", str(paths["groundtruth"]), "-q"])
        finally:
            os.close(holder)
        if said is None:  # a live run's folder: its eval.* would be stale when it ends
            assert res.exit_code == 4 and "is being written by a live run" in res.stderr, res.stderr
            assert json.loads((run_dir / "eval.json").read_text())["run_process"] == "gone"  # the last eval's, kept
            continue
        assert res.exit_code == 0, res.stderr
        warnings = json.loads((run_dir / "eval.json").read_text())["warnings"]
        assert [w for w in warnings if said in w], (status, warnings)
        assert said in res.stderr  # also with -q: the numbers are of part of the input
    (run_dir / "summary.json").write_text(json.dumps(summary))
    assert evaluate_run(run_dir, gt=paths["groundtruth"], plots=False)["warnings"] == []
