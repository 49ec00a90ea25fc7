"""Temporal smoothing: the Kalman/RTS smoother against simulated ground truth with honest
covariances, the fixed-lag variant against the batch smoother, the noise fit, and --smooth
through the pipeline and the command line."""

import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

import flowmotion as fm
from flowmotion.core import smoothing as sm
from flowmotion.io.camera import load_camera
from flowmotion.io.writers import MOTION_COLUMNS, SMOOTH_COLUMNS, read_tum

CHI2_95_3DOF = 7.814727903251178
MODELS = [("random_walk", 0.05), ("constant_acceleration", 1.0)]


def simulate(rng, n, model, q, missing=0.15):
    """A run drawn from the model: irregular times, per-pair covariances of varying size and
    shape, honest noise, some pairs without omega and some with an unusable covariance."""
    dt = (1.0 + 0.6 * rng.random(n)) / 30.0
    t = np.cumsum(dt)
    d = 3 if model == "random_walk" else 6
    x = np.zeros(d)
    x[:3] = rng.normal(size=3) * 0.5
    truth = []
    for k in range(n):
        if k:
            F, Q = sm.process_model(t[k] - t[k - 1], q, model)
            x = F @ x + np.linalg.cholesky(Q[0]) @ rng.normal(size=d)
        truth.append(x[:3].copy())
    truth = np.array(truth)
    A = rng.normal(size=(n, 3, 3)) * (0.002 + 0.02 * rng.random((n, 1, 1)))
    R = A @ np.swapaxes(A, 1, 2) + 1e-7 * np.eye(3)
    y = truth + np.einsum("nij,nj->ni", np.linalg.cholesky(R), rng.normal(size=(n, 3)))
    drop = rng.random(n) < missing
    y[drop] = np.nan
    bad = ~drop & (rng.random(n) < 0.05)  # an unusable covariance: prediction only as well
    R[bad] = np.where(rng.random() < 0.5, np.nan, -1.0) * np.eye(3)
    return t, truth, y, R


def nees(err, cov):
    return np.einsum("ni,ni->n", err, np.linalg.solve(cov, err[..., None])[..., 0])


@pytest.mark.parametrize("model,q", MODELS)
def test_smoother_beats_raw_and_its_sigma_is_honest(model, q):
    """Many simulated runs with honest covariances: the smoothed omega is closer to the truth
    than the measurements, and its normalized squared error is chi-squared with 3 degrees of
    freedom (mean 3, 5 % beyond the 95 % quantile) - for measured and predicted pairs alike."""
    rng = np.random.default_rng(7)
    all_nees, raw_err, smooth_err, predicted = [], [], [], []
    for _ in range(30):
        t, truth, y, R = simulate(rng, 120, model, q)
        s = sm.smooth_omega(t, y, R, q, model)
        measured = sm.valid_measurements(y, R)
        assert np.array_equal(s.measured, measured) and (~measured).sum() > 0
        all_nees.append(nees(s.mean - truth, s.covariance))
        raw_err.append(np.linalg.norm(y - truth, axis=1)[measured])
        smooth_err.append(np.linalg.norm(s.mean - truth, axis=1)[measured])
        predicted.append(nees(s.mean - truth, s.covariance)[~measured])
    all_nees = np.concatenate(all_nees)
    assert abs(all_nees.mean() - 3.0) < 0.25, all_nees.mean()
    assert 0.03 < np.mean(all_nees > CHI2_95_3DOF) < 0.075
    assert abs(np.concatenate(predicted).mean() - 3.0) < 0.6  # the prediction-only pairs are honest too
    assert np.median(np.concatenate(smooth_err)) < 0.8 * np.median(np.concatenate(raw_err))


def test_smooth_path_error_and_sigma_against_ground_truth():
    """A smooth omega(t) that is not drawn from the model, irregular steps, varying honest
    covariances and a gap of 6 pairs: at the maximum-likelihood noise the smoothed error is
    well below the raw one, sigma is not overconfident, and sigma grows inside the gap."""
    rng = np.random.default_rng(3)
    n = 240
    t = np.cumsum((1.0 + 0.5 * rng.random(n)) / 30.0)
    truth = np.stack([0.6 * np.sin(1.7 * t), 0.3 * np.cos(0.9 * t), 0.2 * np.sin(0.5 * t + 1.0)], axis=1)
    sig = 0.01 * (0.5 + 2.0 * rng.random(n))
    R = sig[:, None, None] ** 2 * np.eye(3)
    y = truth + sig[:, None] * rng.normal(size=(n, 3))
    y[100:106] = np.nan
    fit = sm.fit_noise(t, y, R, "constant_acceleration")
    assert not fit.at_bound and fit.n_terms == n - 6 - 2
    s = sm.smooth_omega(t, y, R, fit.noise, "constant_acceleration")
    raw = np.nanmedian(np.linalg.norm(y - truth, axis=1))
    smoothed = np.median(np.linalg.norm(s.mean - truth, axis=1))
    assert smoothed < 0.5 * raw
    assert nees(s.mean - truth, s.covariance).mean() < 3.6
    gap_sigma = s.sigma[100:106].max(axis=1)
    assert s.sigma[99].max() < gap_sigma[0] < gap_sigma[1] < gap_sigma[2] and gap_sigma[2] > 1.3 * s.sigma[99].max()
    assert not s.measured[100:106].any() and s.measured[94:100].all()


@pytest.mark.parametrize("model,q", MODELS)
def test_maximum_likelihood_recovers_the_process_noise(model, q):
    rng = np.random.default_rng(11)
    fits = []
    for _ in range(12):
        t, _truth, y, R = simulate(rng, 150, model, q)
        fits.append(sm.fit_noise(t, y, R, model))
    estimates = np.array([f.refined for f in fits])
    assert abs(np.log(np.median(estimates) / q)) < np.log(1.3), estimates
    assert all(f.noise in f.grid for f in fits)


@pytest.mark.parametrize("model,q", MODELS)
def test_fixed_lag_equals_the_batch_smoother(model, q):
    """With lag >= the run's length every value comes from finish() and equals the batch RTS
    bitwise; with a shorter lag each value is emitted lag pairs late and stays close."""
    rng = np.random.default_rng(5)
    t, truth, y, R = simulate(rng, 80, model, q)
    batch = sm.smooth_omega(t, y, R, q, model)
    for lag in (80, 200):
        f = sm.FixedLagSmoother(lag, q, model)
        assert all(f.push(t[k], y[k], R[k]) == [] for k in range(len(t)))
        steps = f.finish()
        assert [s.index for s in steps] == list(range(len(t)))
        assert np.array_equal(np.array([s.mean for s in steps]), batch.mean)
        assert np.array_equal(np.array([s.covariance for s in steps]), batch.covariance)
        assert [s.measured for s in steps] == list(batch.measured)
        assert f.finish() == []
    f = sm.FixedLagSmoother(25, q, model)
    steps = []
    for k in range(len(t)):
        out = f.push(t[k], y[k], R[k])
        assert [s.index for s in out] == ([k - 25] if k >= 25 else [])
        assert all(s.lag == 25 for s in out)
        steps += out
    tail = f.finish()
    assert [s.index for s in tail] == list(range(len(t) - 25, len(t)))
    # The last pairs are the whole run's values exactly; the others within a small part of sigma.
    assert np.array_equal(tail[0].mean, batch.mean[len(t) - 25])
    means = np.array([s.mean for s in steps + tail])
    assert np.max(np.abs(means - batch.mean) / batch.sigma) < 0.3


def test_heading_smoothing_on_the_sphere():
    """A slowly turning unit heading measured with tangent-plane (rank 2) covariances, with
    pure-rotation stretches (NaN): the smoothed heading is a unit vector closer to the truth,
    its covariance tangent, its angular sigma not overconfident."""
    rng = np.random.default_rng(2)
    n = 200
    t = np.arange(n) / 30.0
    a = 0.4 * np.sin(0.8 * t)
    truth = np.stack([np.sin(a), 0.1 * np.cos(0.5 * t), np.cos(a)], axis=1)
    truth /= np.linalg.norm(truth, axis=1, keepdims=True)
    y, R = np.empty((n, 3)), np.empty((n, 3, 3))
    for k in range(n):
        P = np.eye(3) - np.outer(truth[k], truth[k])
        s = np.radians(2.0 + 3.0 * rng.random())
        noisy = truth[k] + s * P @ rng.normal(size=3)
        y[k] = noisy / np.linalg.norm(noisy)
        Py = np.eye(3) - np.outer(y[k], y[k])
        R[k] = s ** 2 * Py
    y[60:75] = np.nan  # pure rotation: no heading
    fit = sm.fit_noise(t, y, R, heading=True)
    res = sm.smooth_heading(t, y, R, fit.noise)
    assert np.allclose(np.linalg.norm(res.mean, axis=1), 1.0)
    assert np.allclose(np.einsum("nij,nj->ni", res.covariance, res.mean), 0.0, atol=1e-12)  # tangent
    angle = lambda u: np.degrees(np.arccos(np.clip(np.sum(u * truth, axis=1), -1, 1)))  # noqa: E731
    assert np.median(angle(res.mean)) < 0.5 * np.nanmedian(angle(y))
    err2 = np.radians(angle(res.mean)) ** 2
    assert np.mean(err2 / np.trace(res.covariance, axis1=1, axis2=2)) < 1.3  # E[angle^2] = trace (2 dof)
    assert not res.measured[60:75].any() and res.measured[:60].all()


def test_no_measurement_gives_nan_and_bad_shapes_are_refused():
    t = np.arange(5) / 30.0
    s = sm.smooth_omega(t, np.full((5, 3), np.nan), None, 0.1)
    assert np.all(np.isnan(s.mean)) and not s.measured.any()
    f = sm.FixedLagSmoother(1, 0.1)
    out = [x for k in range(5) for x in f.push(t[k], [0.1, 0, 0], None)] + f.finish()
    assert len(out) == 5 and all(np.all(np.isnan(x.mean)) and not x.measured for x in out)
    h = sm.smooth_heading(t, np.full((5, 3), np.nan), None, 0.1)
    assert np.all(np.isnan(h.mean))
    with pytest.raises(ValueError, match="shape"):
        sm.smooth_omega(t, np.zeros((4, 3)), None, 0.1)
    with pytest.raises(ValueError, match="shape"):
        sm.smooth_omega(t, np.zeros((5, 2)), None, 0.1)
    with pytest.raises(ValueError, match="covariance"):
        sm.smooth_omega(t, np.zeros((5, 3)), np.zeros((5, 2, 2)), 0.1)
    with pytest.raises(ValueError, match="non-decreasing"):
        sm.smooth_omega(t[::-1], np.zeros((5, 3)), None, 0.1)
    with pytest.raises(ValueError, match="noise"):
        sm.smooth_omega(t, np.zeros((5, 3)), None, -1.0)
    with pytest.raises(ValueError, match="model"):
        sm.process_model(0.1, 1.0, "spline")
    with pytest.raises(ValueError, match="lag"):
        sm.FixedLagSmoother(-1, 0.1)
    F, Q = sm.process_model(0.5, 2.0, "constant_acceleration")
    assert Q.shape == (1, 6, 6) and np.allclose(F[:3, 3:], 0.5 * np.eye(3))
    np.testing.assert_allclose(Q[0, :3, :3], 4.0 * 0.5 ** 3 / 3 * np.eye(3))
    np.testing.assert_allclose(sm.process_model(0.5, 2.0)[1][0], 4.0 * 0.5 * np.eye(3))


def test_fixed_lag_with_a_noise_grid_is_the_maximum_likelihood_smoother():
    """``noise`` as a grid (the pipeline's ``auto``): each value is emitted with the grid value of
    highest likelihood so far; with lag >= n that is the batch smoother at fit_noise's choice."""
    rng = np.random.default_rng(9)
    t, truth, y, R = simulate(rng, 90, "constant_acceleration", 3.0)
    fit = sm.fit_noise(t, y, R, "constant_acceleration")
    f = sm.FixedLagSmoother(100, sm.JERK_NOISE_GRID, "constant_acceleration")
    steps = [x for k in range(len(t)) for x in f.push(t[k], y[k], R[k])] + f.finish()
    assert f.best_noise == fit.noise and all(s.noise == fit.noise for s in steps)
    batch = sm.smooth_omega(t, y, R, fit.noise, "constant_acceleration")
    np.testing.assert_allclose(np.array([s.mean for s in steps]), batch.mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(f.log_likelihood, fit.log_likelihood, rtol=1e-12)


# --------------------------------------------------------------------------- the pipeline


def read_rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def plain_and_smoothed(synth_clips, tmp_path_factory):
    paths = synth_clips["corridor"]
    root = tmp_path_factory.mktemp("smooth-runs")
    cam = load_camera(paths["camera"])
    plain = fm.run(paths["video"], root / "plain", cam, fm.RunOptions(recording=False, jobs=1, gt=paths["groundtruth"]))
    smoothed = fm.run(paths["video"], root / "smooth", cam,
                      fm.RunOptions(recording=False, jobs=1, gt=paths["groundtruth"], smooth=True, smooth_lag=4))
    return paths, plain, smoothed


def test_without_smooth_nothing_changes_and_with_it_the_raw_columns_stay(plain_and_smoothed):
    """Without --smooth motion.csv has exactly the columns it always had and no smoothed file is
    written; with it every raw column, trajectory.tum and regions.csv are byte for byte the same,
    and the smoothed columns follow the raw ones."""
    paths, plain, smoothed = plain_and_smoothed
    a, b = plain.out_dir, smoothed.out_dir
    header = (a / "motion.csv").read_text().splitlines()[0].split(",")
    assert header == MOTION_COLUMNS and not (a / "trajectory_smoothed.tum").exists()
    assert "smoothing" not in plain.summary and plain.summary["settings"]["smooth"] is False
    lines_a, lines_b = (a / "motion.csv").read_text().splitlines(), (b / "motion.csv").read_text().splitlines()
    assert lines_b[0].split(",") == MOTION_COLUMNS + SMOOTH_COLUMNS
    assert len(lines_a) == len(lines_b)
    for x, y in zip(lines_a[1:], lines_b[1:]):
        assert y.startswith(x + ",")
    for name in ("trajectory.tum", "regions.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes()


def test_smoothed_outputs(plain_and_smoothed):
    paths, plain, smoothed = plain_and_smoothed
    out = smoothed.out_dir
    rows = read_rows(out / "motion.csv")
    for r in rows:
        assert r["omega_smooth_measured"] == "1" and r["v_smooth_measured"] == "1"  # corridor: all ok
        w = np.array([float(r[f"w{a}_smooth"]) for a in "xyz"])
        sig = np.array([float(r[f"w{a}_smooth_sigma"]) for a in "xyz"])
        raw_sig = np.array([float(r[f"w{a}_sigma"]) for a in "xyz"])
        v = np.array([float(r[f"v{a}_smooth"]) for a in "xyz"])
        assert np.all(np.isfinite(w)) and np.all(sig > 0) and np.all(sig <= raw_sig * 1.0001)
        assert abs(np.linalg.norm(v) - 1) < 1e-9 and 0 < float(r["v_smooth_sigma_deg"]) < 5
    tum, smooth_tum = read_tum(out / "trajectory.tum"), read_tum(out / "trajectory_smoothed.tum")
    assert smooth_tum.shape == tum.shape and np.array_equal(smooth_tum[:, 0], tum[:, 0])
    np.testing.assert_allclose(smooth_tum[0, 1:], [0, 0, 0, 0, 0, 0, 1])
    # The smoothed trajectory is the integration of the smoothed columns (trajectory.tum's code).
    from flowmotion.core.trajectory import integrate_step, quaternion_xyzw

    R, p = np.eye(3), np.zeros(3)
    for r, pose in zip(rows, smooth_tum[1:]):
        w = np.array([float(r[f"w{a}_smooth"]) for a in "xyz"])
        v = np.array([float(r[f"v{a}_smooth"]) for a in "xyz"])
        R, p = integrate_step(R, p, w, v, float(r["dt"]), float(r["speed"]))
        np.testing.assert_allclose(pose[1:4], p, atol=2e-9)
        np.testing.assert_allclose(np.abs(pose[4:] @ quaternion_xyzw(R)), 1.0, atol=1e-8)
    s = smoothed.summary["smoothing"]
    assert s["model"] == "constant_acceleration" and s["lag_pairs"] == 4
    assert s["omega_noise"]["setting"] == "auto" and s["heading_noise"]["setting"] == 0.15
    assert s["omega_noise"]["maximum_likelihood"] in sm.JERK_NOISE_GRID
    assert s["pairs"] == s["pairs_omega_measured"] == len(rows)
    chi2 = np.array([[float(r["omega_smooth_chi2"]), float(r["v_smooth_chi2"])] for r in rows])
    flags = np.array([int(r["smooth_disagrees"]) for r in rows])
    assert np.all(np.isfinite(chi2)) and np.all(chi2 >= 0)
    np.testing.assert_array_equal(flags, (chi2[:, 0] > sm.DISAGREEMENT_CHI2[3]) | (chi2[:, 1] > sm.DISAGREEMENT_CHI2[2]))
    assert s["pairs_disagreeing"] == flags.sum()
    acc = smoothed.summary["accuracy"]
    assert acc["smoothed"]["pairs_compared"] == acc["pairs_compared"] == len(rows)
    assert acc["smoothed"]["omega_error_median_deg_per_frame"] < 1.1 * acc["omega_error_median_deg_per_frame"]
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["smoothing"] == s and on_disk["files"]["trajectory_smoothed"].endswith("trajectory_smoothed.tum")


def test_stage_values_are_the_fixed_lag_smoother_on_the_pairs(synth_clips, tmp_path):
    """The smoothed columns are FixedLagSmoother's on the pairs' times (t + dt/2), omega and
    covariance blocks; with a lag longer than the run, the batch smoother's."""
    from flowmotion.sinks import Sink, register_sink

    kept = []

    class Keep(Sink):
        def write(self, pair):
            kept.append(pair)

    register_sink("test_keep", Keep)
    paths = synth_clips["corridor"]
    res = fm.run(paths["video"], tmp_path / "o", load_camera(paths["camera"]),
                 fm.RunOptions(recording=False, jobs=1, smooth=True, smooth_lag=500, extra_sinks=("test_keep",)))
    assert res.summary["status"] == "completed"
    t = np.array([p.measurement.t + p.measurement.dt / 2 for p in kept])
    w = np.array([p.motion.omega for p in kept])
    cov = np.array([p.motion.covariance[:3, :3] for p in kept])
    # the default process noise: the maximum likelihood over the run (here: every pair)
    fit = sm.fit_noise(t, w, cov, "constant_acceleration")
    assert res.summary["smoothing"]["omega_noise"]["maximum_likelihood"] == fit.noise
    batch = sm.smooth_omega(t, w, cov, fit.noise, "constant_acceleration")
    rows = read_rows(tmp_path / "o" / "motion.csv")
    written = np.array([[float(r[f"w{a}_smooth"]) for a in "xyz"] for r in rows])
    np.testing.assert_allclose(written, batch.mean, rtol=1e-12, atol=1e-15)
    chi2 = np.array([float(r["omega_smooth_chi2"]) for r in rows])
    np.testing.assert_allclose(chi2, sm.measurement_chi2(w, cov, batch.mean, batch.covariance), rtol=1e-9)


def test_interrupted_smoothed_run_keeps_every_pair_with_its_smoothed_values(synth_clips, tmp_path, monkeypatch):
    """Rows wait lag pairs for the smoother; an interruption writes the waiting ones (smoothed
    with the pairs there are) into valid files that agree with each other and summary.json."""
    import flowmotion.pipeline as pipeline

    paths = synth_clips["corridor"]
    out = tmp_path / "int"
    real = pipeline.measure_pair
    calls = []

    def measure_then_interrupt(*args, **kwargs):
        calls.append(len(read_rows(out / "motion.csv")))
        if len(calls) == 8:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(pipeline, "measure_pair", measure_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        fm.run(paths["video"], out, load_camera(paths["camera"]),
               fm.RunOptions(recording=True, jobs=1, smooth=True, smooth_lag=5))
    assert calls == [0] * 6 + [1, 2]  # rows are written 5 pairs late
    rows = read_rows(out / "motion.csv")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["frames_processed"] == len(rows) == 7
    assert summary["smoothing"]["pairs"] == 7
    assert all(np.isfinite(float(r["wx_smooth"])) for r in rows)
    assert read_tum(out / "trajectory.tum").shape == read_tum(out / "trajectory_smoothed.tum").shape == (8, 8)
    assert len(read_rows(out / "regions.csv")) == 16 * 7
    from rerun.chunk import RrdReader

    assert RrdReader(str(out / "recording.rrd")).recordings()


def test_options_are_checked():
    from flowmotion.errors import OptionsError
    from flowmotion.pipeline import validate_options

    for bad in ({"smooth_lag": -1}, {"smooth_lag": 2.5}, {"smooth_model": "spline"}, {"smooth_omega_noise": 0},
                {"smooth_heading_noise": "fast"}, {"smooth": "yes"}):
        with pytest.raises(OptionsError):
            validate_options(fm.RunOptions(**{"smooth": True, **bad}))
    validate_options(fm.RunOptions(smooth=True, smooth_omega_noise="auto", smooth_heading_noise=0.2, smooth_lag=0))


def test_cli_smooth_on_a_synth_clip(tmp_path):
    from flowmotion.config import setting
    from flowmotion.core.smoothing import MODELS as CORE_MODELS
    from flowmotion_cli import main as cli

    assert set(setting("smooth_model").choices) == set(CORE_MODELS)  # the defaults: tests/test_config.py
    runner = CliRunner()

    def invoke(*args):
        return runner.invoke(cli.app, [str(a) for a in args])

    res = invoke("synth", "pan", "--out", tmp_path / "sc", "--frames", 10, "--size", "320x240", "-q")
    assert res.exit_code == 0, res.stderr
    video, cam, gt = tmp_path / "sc" / "pan.mkv", tmp_path / "sc" / "camera.json", tmp_path / "sc" / "groundtruth.tum"
    res = invoke("run", video, "--camera", cam, "--gt", gt, "--out", tmp_path / "out", "--no-recording",
                 "--samples", 500, "--smooth", "--smooth-lag", 3, "--smooth-omega-noise", "auto")
    assert res.exit_code == 0, res.stderr
    assert "trajectory_smoothed.tum" in res.stdout and "smoothed: omega error median" in res.stdout
    rows = read_rows(tmp_path / "out" / "motion.csv")
    rotation = [r["status"] == "pure_rotation" for r in rows]
    assert len(rows) == 9 and sum(rotation) >= 6
    # Pure rotation: omega measured, no heading - the smoothed heading there is the others', its sigma
    # growing away from them.
    assert all(r["omega_smooth_measured"] == "1" and r["v_smooth_measured"] == "0"
               for r, rot in zip(rows, rotation) if rot)
    sigma = [float(r["v_smooth_sigma_deg"]) for r in rows]
    measured = [k for k, rot in enumerate(rotation) if not rot]
    if measured:  # after the last pair with a heading, its sigma only grows
        last_measured = max(measured)
        assert all(a < b for a, b in zip(sigma[last_measured:], sigma[last_measured + 1:]))
    else:  # no pair ever measured a heading: the smoothed one is unknown, not invented
        assert all(np.isnan(s) or s > 0 for s in sigma)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["smoothing"]["omega_noise"]["setting"] == "auto"
    assert summary["smoothing"]["omega_noise"]["maximum_likelihood"] > 0
    assert summary["smoothing"]["pairs_heading_measured"] == 9 - sum(rotation)
    # The smoothed trajectory turns, and does not move over the pure-rotation pairs.
    tum = read_tum(tmp_path / "out" / "trajectory_smoothed.tum")
    assert abs(tum[-1, 7]) < 0.99999
    for k, rot in enumerate(rotation):
        if rot:
            assert np.array_equal(tum[k + 1, 1:4], tum[k, 1:4])
    res = invoke("run", video, "--camera", cam, "--out", tmp_path / "o2", "--smooth-lag", 3)
    assert res.exit_code == 2 and "--smooth-lag needs --smooth" in res.stderr and not (tmp_path / "o2").exists()
    res = invoke("run", video, "--camera", cam, "--out", tmp_path / "o3", "--smooth", "--smooth-heading-noise", "x")
    assert res.exit_code == 2 and "--smooth-heading-noise" in res.stderr


def test_a_run_without_covariances_says_so(synth_clips, tmp_path):
    """A baseline estimator gives no covariance: nothing to smooth, NaN smoothed columns, a
    smoothed trajectory that stays at the start, and a notice."""
    paths = synth_clips["corridor"]
    said = []
    res = fm.run(paths["video"], tmp_path / "d", load_camera(paths["camera"]),
                 fm.RunOptions(recording=False, jobs=1, smooth=True, estimator="linear", end=8), notice=said.append)
    rows = read_rows(tmp_path / "d" / "motion.csv")
    assert rows and all(r["omega_smooth_measured"] == "0" for r in rows)
    assert all(r["wx_smooth"] == "nan" and r["vx_smooth"] == "nan" for r in rows)
    assert any("no pair had an omega with a covariance" in m for m in said)
    assert said[-1] in res.summary["notices"] and res.summary["smoothing"]["pairs_omega_measured"] == 0
    tum = read_tum(tmp_path / "d" / "trajectory_smoothed.tum")
    assert np.allclose(tum[:, 1:7], 0) and np.allclose(tum[:, 7], 1)


def test_planar_pairs_are_smoothed(synth_clips, tmp_path):
    """The drone's pairs are all planar; they carry a covariance (Kanatani's closed form's) and are smoothed."""
    paths = synth_clips["drone"]
    fm.run(paths["video"], tmp_path / "d", load_camera(paths["camera"]), fm.RunOptions(recording=False, jobs=1, smooth=True))
    rows = read_rows(tmp_path / "d" / "motion.csv")
    assert rows and all(r["status"] == "planar" and r["omega_smooth_measured"] == "1" for r in rows)
    assert all(np.isfinite(float(r["wx_smooth"])) and float(r["wx_smooth_sigma"]) < float(r["wx_sigma"]) * 1.01
               for r in rows)


def test_disagreement_quantiles_are_chi_square_s():
    from scipy.stats import chi2

    for dof, value in sm.DISAGREEMENT_CHI2.items():
        assert value == pytest.approx(chi2.ppf(1 - sm.DISAGREEMENT_PROBABILITY, dof), rel=1e-12)


def test_measurement_chi2_is_the_leave_one_out_statistic_and_chi_square_on_honest_runs():
    """d^2 = e^T (R - P)^-1 e of the smoothed residual equals the measurement against the
    smoother run without it, (y - x_-k)^T (R + P_-k)^-1 (y - x_-k); on simulated runs with honest
    covariances it is chi-square with 3 degrees of freedom (mean 3, 0.1 % above the 0.999
    quantile), and one corrupted measurement stands out."""
    rng = np.random.default_rng(11)
    model, q = "constant_acceleration", 1.0
    t, truth, y, R = simulate(rng, 80, model, q, missing=0.0)
    R[~sm.valid_measurements(y, R)] = 1e-4 * np.eye(3)
    s = sm.smooth_omega(t, y, R, q, model)
    d2 = sm.measurement_chi2(y, R, s.mean, s.covariance)
    exact = []
    for k in range(len(t)):
        held = y.copy()
        held[k] = np.nan
        loo = sm.smooth_omega(t, held, R, q, model)
        e = y[k] - loo.mean[k]
        exact.append(e @ np.linalg.solve(R[k] + loo.covariance[k], e))
    exact = np.array(exact)
    # equal, except where the smoother follows a measurement to within 10 % of its sigma in some
    # direction: there the floor makes the distance smaller (conservative), never larger
    assert np.all(d2 <= exact * (1 + 1e-9))
    assert np.mean(np.isclose(d2, exact, rtol=1e-6)) > 0.8  # 70 of 80 here
    values = []
    for _ in range(60):
        t, truth, y, R = simulate(rng, 120, model, q, missing=0.0)
        ok = sm.valid_measurements(y, R)
        s = sm.smooth_omega(t, y, R, q, model)
        values.append(sm.measurement_chi2(y, R, s.mean, s.covariance)[ok])
    values = np.concatenate(values)
    assert np.mean(values) == pytest.approx(3.0, rel=0.05)
    assert np.mean(values > sm.DISAGREEMENT_CHI2[3]) < 0.004
    t, truth, y, R = simulate(rng, 120, model, q, missing=0.0)
    R[~sm.valid_measurements(y, R)] = 1e-4 * np.eye(3)
    y[60] += 12 * np.sqrt(np.diag(R[60]))
    s = sm.smooth_omega(t, y, R, q, model)
    d2 = sm.measurement_chi2(y, R, s.mean, s.covariance)
    assert d2[60] > sm.DISAGREEMENT_CHI2[3] and int(np.argmax(d2)) == 60


def test_measurement_chi2_of_headings():
    """Headings: two degrees of freedom in the tangent plane; an antipodal measurement is far;
    invalid inputs give NaN and mismatched shapes are refused."""
    rng = np.random.default_rng(5)
    n, sigma = 4000, np.radians(2.0)
    truth = np.array([0.0, 0.0, 1.0])
    tangent = rng.normal(size=(n, 2)) * sigma
    v = np.column_stack([tangent, np.ones(n)])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    T = np.eye(3) - v[:, :, None] * v[:, None, :]
    R = sigma ** 2 * T
    # the smoothed value: the truth, known far better than each measurement
    d2 = sm.measurement_chi2(v, R, np.broadcast_to(truth, (n, 3)), 1e-6 * sigma ** 2 * np.broadcast_to(np.eye(3), (n, 3, 3)),
                             heading=True)
    assert np.mean(d2) == pytest.approx(2.0, rel=0.06)
    far = sm.measurement_chi2([[0, 0, -1.0]], R[:1], [truth], 1e-8 * np.eye(3)[None], heading=True)
    assert far[0] == pytest.approx((np.pi / sigma) ** 2, rel=0.01)  # 180° at σ 2°
    assert np.isnan(sm.measurement_chi2([[np.nan, 0, 1.0]], R[:1], [truth], np.eye(3)[None], heading=True)[0])
    with pytest.raises(ValueError):
        sm.measurement_chi2(v[:3], R[:2], v[:3], R[:3])
