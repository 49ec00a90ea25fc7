"""Covariances that mean what they say: the spatial sandwich, its use in the estimator, the
calibrated pipeline against rendered ground truth, and the `uncertain` status."""

from dataclasses import replace

import numpy as np
import pytest

import flowmotion as fm
from tests.render import instantaneous_flow
from flowmotion.core.uncertainty import (INDEPENDENT, FlowErrorModel, hidden_translation_covariance,
                                         sandwich_covariance, spatial_meat)
from flowmotion.io.camera import load_camera
from flowmotion.pipeline import ground_truth_rates
from flowmotion.core.status_policy import DEFAULT_POLICY, StatusPolicy
from flowmotion.track import Tracker, grade_by_uncertainty, omega_sigma_px

CHI2_95_3DOF = 7.814727903251178


def test_spatial_meat_is_the_kernel_sum():
    """On distinct integer pixels with 1-px cells the grid sum is the truncated kernel sum exactly."""
    rng = np.random.default_rng(0)
    pix = rng.choice(60 * 40, 300, replace=False)
    p = np.column_stack([pix % 60, pix // 60]).astype(float)
    s = rng.normal(size=(300, 4))
    h = 3.0
    radius = int(np.ceil(3 * h))
    d = p[:, None, :] - p[None, :, :]
    K = np.exp(-0.5 * np.sum(d * d, axis=-1) / h ** 2) * np.all(np.abs(d) <= radius, axis=-1)
    np.testing.assert_allclose(spatial_meat(s, p, h, cell_px=1.0), s.T @ K @ s, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(spatial_meat(s, p, 0.0), s.T @ s)
    with pytest.raises(ValueError, match="pixels"):
        spatial_meat(s, p[:, :1], h)


def test_sandwich_of_independent_noise_is_the_classical_covariance():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(5000, 3))
    r = rng.normal(size=5000) * 0.3
    cov = sandwich_covariance(X.T @ X, X * r[:, None], rng.random((5000, 2)) * 500, INDEPENDENT)
    expected = 0.09 * np.linalg.inv(X.T @ X)
    np.testing.assert_allclose(cov, expected, atol=0.1 * expected[0, 0])
    assert sandwich_covariance(np.zeros((3, 3)), X * r[:, None], np.zeros((5000, 2)), INDEPENDENT) is None
    with pytest.raises(ValueError):
        FlowErrorModel(correlation_px=-1)
    with pytest.raises(TypeError, match="correlation_px must be a number"):
        FlowErrorModel(correlation_px="32")
    with pytest.raises(TypeError, match="flow_error must be"):
        fm.EstimatorConfig(flow_error={"correlation_px": 32})


def _smooth_noise(rng, shape, blur_px, std):
    import cv2

    field = cv2.GaussianBlur(rng.normal(size=shape), (0, 0), blur_px)
    return field * (std / field.std())


def test_estimator_covariance_with_correlated_flow_noise():
    """Flow errors correlated over ~10 px (white noise blurred): the independent covariance is
    several times too small; the spatial sandwich with a kernel twice the field's correlation
    length holds the truth in its 95 % ellipsoid about as often as it should. (With the kernel
    as wide as the correlation, the kernel tapers the correlation it should count: median NEES
    4.1, 77 % inside, over 150 trials.)"""
    rng = np.random.default_rng(2)
    f, w, h = 250.0, 320, 240
    gx, gy = np.meshgrid(np.arange(8, w - 8, 6.0), np.arange(8, h - 8, 6.0))
    pix = np.column_stack([gx.ravel(), gy.ravel()])
    x = (pix - [w / 2, h / 2]) / f
    depth = 2.0 + 3.0 * (x[:, 0] > 0) + rng.random(len(x))
    X = np.column_stack([x * depth[:, None], depth])
    omega, V = np.array([0.2, -0.1, 0.05]), np.array([0.3, 0.0, 1.0])
    _, u0 = instantaneous_flow(X, omega, V)
    blur = 5.0  # the field's autocorrelation is Gaussian with sigma blur * sqrt(2)
    model = FlowErrorModel(correlation_px=2 * blur * np.sqrt(2), inflation=1.0, cell_px=2.0)
    nees_hac, nees_indep = [], []
    for _ in range(60):
        noise = np.stack([_smooth_noise(rng, (h, w), blur, 0.2) for _ in range(2)], axis=-1)
        du = noise[pix[:, 1].astype(int), pix[:, 0].astype(int)] / f  # 0.2 px per second, normalized
        for flow_error, out in ((model, nees_hac), (None, nees_indep)):
            est = fm.estimate_egomotion(x, u0 + du, focal_px=f, config=fm.EstimatorConfig(flow_error=flow_error))
            e = est.omega - omega
            out.append(float(e @ np.linalg.solve(est.covariance[:3, :3], e)))
    nees_hac, nees_indep = np.array(nees_hac), np.array(nees_indep)
    assert np.median(nees_indep) > 4 * 2.37, np.median(nees_indep)  # the independent model is far too confident
    assert 1.5 < np.median(nees_hac) < 4.0, np.round(nees_hac, 1)
    assert np.mean(nees_hac <= CHI2_95_3DOF) >= 0.8


def _pairs(paths, opts=None):
    cam = load_camera(paths["camera"])
    opts = opts or fm.RunOptions(recording=False, jobs=1)
    tracker = Tracker(cam.focal_px, policy=StatusPolicy.from_settings(opts), principal_point=(cam.cx, cam.cy))
    pairs = []
    for m in fm.measure_video(paths["video"], cam, opts):
        pairs += tracker.push(m)
    return pairs + tracker.finish(), cam


def _nees(pairs, gt_path):
    frames = [p.measurement.index for p in pairs] + [pairs[-1].measurement.next_index]
    times = [p.measurement.t for p in pairs] + [pairs[-1].measurement.t + pairs[-1].measurement.dt]
    truth = ground_truth_rates(gt_path, frames, times)
    out = []
    for p in pairs:
        if p.motion.covariance is None:  # a degenerate pair states no motion
            out.append(float("nan"))
            continue
        S = p.motion.covariance[:3, :3]
        e = p.motion.omega - truth[p.measurement.index][0]
        out.append(float(e @ np.linalg.solve(S, e)))
    return np.array(out)


def test_calibrated_covariance_on_a_rendered_corridor(synth_clips):
    """The pipeline's covariance (DIS medium's calibrated error model) against exact ground truth."""
    pairs, _ = _pairs(synth_clips["corridor"])
    assert all(p.status == "ok" for p in pairs)
    nees = _nees(pairs, synth_clips["corridor"]["groundtruth"])
    assert 0.7 < np.median(nees) < 6.0, np.round(nees, 1)
    assert np.mean(nees <= CHI2_95_3DOF) >= 0.75


def test_planar_pairs_have_an_honest_covariance(synth_clips):
    pairs, _ = _pairs(synth_clips["drone"])
    assert all(p.status == "planar" for p in pairs)
    nees = _nees(pairs, synth_clips["drone"]["groundtruth"])
    assert np.all(np.isfinite(nees))
    assert 0.5 < np.median(nees) < 8.0, np.round(nees, 1)
    for p in pairs:  # the heading's block too: v is a unit vector, its covariance is tangent to it
        C = p.motion.covariance
        assert np.all(np.isfinite(C)) and abs(p.motion.v @ C[3:, 3:] @ p.motion.v) < 1e-3 * np.trace(C[3:, 3:])


def test_pure_rotation_pairs_have_an_honest_covariance(synth_clips):
    pairs, _ = _pairs(synth_clips["pan"])
    assert all(p.status == "pure_rotation" for p in pairs)
    nees = _nees(pairs, synth_clips["pan"]["groundtruth"])
    assert 0.5 < np.median(nees) < 8.0, np.round(nees, 1)


def _ok(sigma_rad_s):
    return fm.Egomotion(np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), "ok", np.ones(200, bool),
                        np.diag([sigma_rad_s ** 2] * 3 + [1e-4] * 3))


def test_uncertain_when_sigma_moves_the_image_too_much():
    f, dt = 500.0, 1 / 30
    per_px = 1 / (f * dt * np.sqrt(3))  # rad/s per axis whose sqrt(trace) is 1 px per frame
    small, large = _ok(0.2 * DEFAULT_POLICY.max_sigma_px * per_px), _ok(2 * DEFAULT_POLICY.max_sigma_px * per_px)
    assert omega_sigma_px(small, dt, f) == pytest.approx(0.2 * DEFAULT_POLICY.max_sigma_px)
    assert grade_by_uncertainty(small, dt, f).status == "ok"
    graded = grade_by_uncertainty(large, dt, f)
    assert graded.status == "uncertain" and graded.status.has_omega and np.all(graded.omega == large.omega)
    assert "above" in graded.message
    # relative to the run's typical precision
    typical = 0.01 * DEFAULT_POLICY.max_sigma_px
    assert grade_by_uncertainty(small, dt, f, typical_sigma_px=typical).status == "uncertain"
    assert grade_by_uncertainty(small, dt, f, typical_sigma_px=0.2 * DEFAULT_POLICY.max_sigma_px / DEFAULT_POLICY.max_sigma_ratio * 1.01).status == "ok"
    # a fit on a handful of flows: its covariance is not to be trusted
    few = fm.Egomotion(small.omega, small.v, "ok", np.ones(DEFAULT_POLICY.min_ok_inliers - 1, bool), small.covariance)
    assert grade_by_uncertainty(few, dt, f).status == "uncertain" and "inlier" in grade_by_uncertainty(few, dt, f).message
    # the relative rule has its own switch
    relaxed = replace(DEFAULT_POLICY, max_sigma_ratio=1e12)
    assert grade_by_uncertainty(small, dt, f, typical_sigma_px=typical, policy=relaxed).status == "ok"
    # no covariance (a baseline estimator): nothing is stated, nothing is graded
    bare = fm.Egomotion(small.omega, small.v, "ok", small.inliers)
    assert grade_by_uncertainty(bare, dt, f).status == "ok"
    assert grade_by_uncertainty(fm.Egomotion(small.omega, small.v, "planar", small.inliers), dt, f).status == "planar"


def test_covariance_csv_holds_the_full_covariance(synth_clips, tmp_path):
    import csv

    paths = synth_clips["corridor"]
    fm.run(paths["video"], tmp_path / "r", load_camera(paths["camera"]), fm.RunOptions(end=6, recording=False, jobs=1))
    motion = list(csv.DictReader(open(tmp_path / "r" / "motion.csv")))
    cov = list(csv.DictReader(open(tmp_path / "r" / "covariance.csv")))
    assert len(cov) == len(motion) == 5
    axes = ("wx", "wy", "wz", "vx", "vy", "vz")
    for m, c in zip(motion, cov):
        assert c["frame"] == m["frame"] and c["status"] == m["status"]
        C = np.array([[float(c[f"c_{axes[min(i, j)]}_{axes[max(i, j)]}"]) for j in range(6)] for i in range(6)])
        assert np.all(np.linalg.eigvalsh(C) > -1e-12 * np.trace(C))
        np.testing.assert_allclose(np.sqrt(np.diag(C)[:3]), [float(m[k]) for k in ("wx_sigma", "wy_sigma", "wz_sigma")],
                                   rtol=1e-9)
        v = np.array([float(m[k]) for k in ("vx", "vy", "vz")])
        assert abs(v @ C[3:, 3:] @ v) < 1e-6 * np.trace(C[3:, 3:])  # tangent to the unit sphere


def test_rotation_planes_is_pure_rotation():
    """Another texture and an antialiased renderer (the rotation_planes scene): pure rotation is
    flagged on at least 90 % of the pairs, with no heading and omega right."""
    from flowmotion.synth import render_scene, write_scene
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        clip = render_scene("rotation_planes", n_frames=14, size=(320, 240))
        paths = write_scene(clip, tmp)
        pairs, cam = _pairs(paths)
        rotation = [p.status == "pure_rotation" for p in pairs]
        assert np.mean(rotation) >= 0.9, [str(p.status) for p in pairs]
        assert all(np.all(np.isnan(p.motion.v)) for p, r in zip(pairs, rotation) if r)
        nees = _nees(pairs, paths["groundtruth"])
        assert np.median(nees) < 8.0


def test_effective_patches_count_the_independent_patches():
    """Kish's N^2 / sum K: samples far apart count each, samples within a kernel count once;
    2000 samples of a 320x240 frame span ~14 patches of 32 px, of a 32x32 frame ~1.2."""
    from flowmotion.core.uncertainty import effective_patches

    rng = np.random.default_rng(3)
    spans = {}
    for w, h in ((320, 240), (160, 120), (32, 32), (1226, 370)):
        pixels = np.column_stack([rng.uniform(0, w, 2000), rng.uniform(0, h, 2000)])
        spans[(w, h)] = effective_patches(pixels, 32.0)
    assert 12 < spans[(320, 240)] < 17 and 3.5 < spans[(160, 120)] < 5.5 and spans[(32, 32)] < 1.5
    assert spans[(1226, 370)] > 60
    assert spans[(32, 32)] < DEFAULT_POLICY.min_effective_patches < spans[(160, 120)] < DEFAULT_POLICY.min_ok_patches < spans[(320, 240)]
    assert effective_patches(np.zeros((0, 2)), 32.0) == 0.0 and effective_patches(np.zeros((7, 2)), 0.0) == 7.0
    with pytest.raises(ValueError, match="pixels"):
        effective_patches(np.zeros((3, 3)), 32.0)


def test_flows_on_too_few_patches_give_no_covariance_and_no_ok():
    """The same motion seen on a 320x240 and a 32x32 frame: on the small one the samples span
    one patch of the flow's error, the residuals cannot show it (the scores sum to zero) and
    the sandwich collapsed (NEES 300-13852 measured at 32x32): no covariance, uncertain."""

    rng = np.random.default_rng(4)
    omega, V = np.array([0.2, -0.1, 0.05]), np.array([0.3, 0.0, 1.0])
    model = FlowErrorModel(correlation_px=32.0, inflation=4.1)
    results = {}
    for w, f in ((320, 250.0), (32, 25.0)):
        h = w * 3 // 4
        pix = np.column_stack([rng.uniform(0, w, 1500), rng.uniform(0, h, 1500)])
        x = (pix - [w / 2, h / 2]) / f
        depth = 2.0 + 3.0 * rng.random(len(x))
        _, u = instantaneous_flow(np.column_stack([x * depth[:, None], depth]), omega, V)
        u = u + rng.normal(0, 0.05 / f, u.shape)
        results[w] = fm.estimate_egomotion(x, u, focal_px=f, config=fm.EstimatorConfig(flow_error=model))
    big, small = results[320], results[32]
    assert big.status == "ok" and np.all(np.linalg.eigvalsh(big.covariance[:3, :3]) > 0)  # a covariance, reported
    assert big.diagnostics["effective_patches"] >= DEFAULT_POLICY.min_effective_patches
    assert small.status == "uncertain" and small.covariance is None and small.status.has_omega
    assert small.diagnostics["effective_patches"] < 2 and "independent" in small.message
    assert np.all(np.isfinite(small.omega))


def test_saturated_frames_are_not_ok():
    """Frames saturated over more than 55 % of their pixels (DEFAULT_POLICY.max_saturated_share): the flow's
    errors outgrow the covariance (gain sweeps: NEES up to 6220): ok becomes uncertain and says
    why, with its sigma as it was."""
    from flowmotion.measure import saturated_share

    f, dt = 500.0, 1 / 30
    small = _ok(0.2 * DEFAULT_POLICY.max_sigma_px / (f * dt * np.sqrt(3)))
    assert grade_by_uncertainty(small, dt, f, saturated_share=DEFAULT_POLICY.max_saturated_share).status == "ok"
    graded = grade_by_uncertainty(small, dt, f, saturated_share=0.93)
    assert graded.status == "uncertain" and "93 % of the frame saturated" in graded.message
    assert np.array_equal(graded.covariance, small.covariance) and np.all(graded.omega == small.omega)
    # flows over too few independent patches (a 200x150 frame: 6): uncertain, sigma kept
    patchy = fm.Egomotion(small.omega, small.v, "ok", small.inliers, small.covariance,
                          diagnostics={"effective_patches": 6.0})
    graded = grade_by_uncertainty(patchy, dt, f)
    assert graded.status == "uncertain" and "6.0 independent patches" in graded.message
    assert np.array_equal(graded.covariance, small.covariance)
    assert grade_by_uncertainty(patchy, dt, f, policy=replace(DEFAULT_POLICY, min_ok_patches=5.0)).status == "ok"
    image = np.zeros((10, 10), np.uint8)
    image[:3] = 255
    assert saturated_share(image) == pytest.approx(0.3)


def test_frames_of_few_grey_levels_are_not_ok():
    """A clip at 2-5 % brightness (5-12 grey levels): the flow is measured on quantised texture
    (ok pairs 71-76 % inside, above 5x the clean median): ok becomes uncertain and says why."""
    from flowmotion.measure import grey_levels

    f, dt = 500.0, 1 / 30
    small = _ok(0.2 * DEFAULT_POLICY.max_sigma_px / (f * dt * np.sqrt(3)))
    assert grade_by_uncertainty(small, dt, f, grey_levels=DEFAULT_POLICY.min_grey_levels).status == "ok"
    graded = grade_by_uncertainty(small, dt, f, grey_levels=5)
    assert graded.status == "uncertain" and "5 grey levels" in graded.message
    assert np.array_equal(graded.covariance, small.covariance)
    ramp = np.tile(np.arange(200, dtype=np.uint8), (10, 1))
    assert grey_levels(ramp) == pytest.approx(198.0, abs=1.5)
    assert grey_levels(np.rint(ramp * 0.02).astype(np.uint8)) <= 4


def test_degraded_clips_are_not_ok(synth_clips, tmp_path):
    """The corridor (all ok clean) saturated by a gain of 6 (93 % of the pixels at 255: ok pairs
    at 3x the clean error and NEES up to 13 before) and resized to 32x32 (1.2 patches: NEES
    300+): no pair is ok; the general-motion pairs are uncertain, with their omega; at 32x32
    no row has a sigma, and none is planar or pure_rotation."""
    import csv

    import cv2

    paths = synth_clips["corridor"]
    cam = load_camera(paths["camera"])
    folder = tmp_path / "gain6"
    folder.mkdir()
    times = []
    capture = cv2.VideoCapture(paths["video"])
    k = 0
    while True:
        good, image = capture.read()
        if not good:
            break
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        cv2.imwrite(str(folder / f"{k:04d}.png"), np.clip(gray.astype(np.int32) * 6, 0, 255).astype(np.uint8))
        times.append(k / cam.fps)
        k += 1
    runs = {"gain6": fm.run(folder, tmp_path / "o_gain6", cam, fm.RunOptions(recording=False, jobs=1, timestamps=times)),
            "32x32": fm.run(paths["video"], tmp_path / "o_small", cam,
                            fm.RunOptions(recording=False, jobs=1, resize=(32, 32), rescale_camera=True))}
    for name, result in runs.items():
        rows = list(csv.DictReader(open(result.out_dir / "motion.csv")))
        statuses = {r["status"] for r in rows}
        assert "ok" not in statuses and len(rows) == 15, (name, statuses)
        with_omega = [r for r in rows if np.isfinite(float(r["wx"]))]
        assert len(with_omega) >= 12, (name, statuses)  # kept, with what was measured
        if name == "gain6":
            assert {r["status"] for r in with_omega} == {"uncertain"}
        else:  # one patch: no status claims a precision, nor a model (the review: 79 of 89 corridor
            # pairs at 32x32 were planar at 24x the clean error), and no row has a sigma
            assert all(np.isnan(float(r["wx_sigma"])) for r in with_omega)
            assert not statuses & {"planar", "pure_rotation"}, statuses


def _narrow_wall(width=640, height=480, hfov_deg=40.0, depth_m=5.0):
    f = width / 2 / np.tan(np.radians(hfov_deg / 2))
    gx, gy = np.meshgrid(np.arange(10, width - 10, 16.0), np.arange(10, height - 10, 16.0))
    x = (np.column_stack([gx.ravel(), gy.ravel()]) - [width / 2, height / 2]) / f
    return f, x, np.column_stack([x * depth_m, np.full(len(x), depth_m)])


def test_hidden_translation_is_what_a_rotation_fit_absorbs_of_the_projected_flow():
    """Against the projection model: the flow of a camera translating past a far wall
    (perspective projection, central differences), fitted by a rotation alone (its basis also
    from projected flows), moves omega by exactly what hidden_translation_covariance counts
    per axis while the translation hides; a larger one hides only the share whose leftover
    flow is the detectable one."""
    f, x, X = _narrow_wall()
    basis = np.stack([instantaneous_flow(X, axis, np.zeros(3))[1].reshape(-1) for axis in np.eye(3)], axis=1)

    def absorbed(V):
        u = instantaneous_flow(X, np.zeros(3), V)[1].reshape(-1)
        d = np.linalg.lstsq(basis, u, rcond=None)[0]
        return d, f * np.median(np.linalg.norm((u - basis @ d).reshape(-1, 2), axis=1))

    step = 1e-4  # m per frame at 5 m: every axis' leftover is below 0.1 px, all of it hides
    biases = [absorbed(step * axis) for axis in np.eye(3)]
    assert max(left for _, left in biases) < 0.1
    expected = sum(np.outer(d, d) for d, _ in biases) / 3
    cov = hidden_translation_covariance(x, np.full(len(x), step / 5.0), 0.1, f)
    np.testing.assert_allclose(cov, expected, rtol=1e-4, atol=1e-6 * np.trace(expected))
    # a lateral step hides in a turn about the other axis, nearly all of it (yaw ~ step / Z)
    assert np.sqrt(3 * cov[1, 1]) > 0.9 * step / 5.0 and cov[2, 2] < 1e-3 * cov[1, 1]

    step = 0.05  # 5 cm: its leftover is 0.35 px, only 0.1 px's worth can hide
    d_x, left_x = absorbed(step * np.eye(3)[0])
    assert left_x > 0.3
    cov = hidden_translation_covariance(x, np.full(len(x), step / 5.0), 0.1, f)
    lateral = np.sqrt(3 * cov[1, 1])  # omega_y: the x-step's (the y-step moves omega_x, the z-step neither)
    np.testing.assert_allclose(lateral, abs(d_x[1]) * 0.1 / left_x, rtol=0.02)
    with pytest.raises(ValueError, match="inverse_depth"):
        hidden_translation_covariance(x, np.ones(3), 0.1, f)
    with pytest.raises(ValueError, match="positive"):
        hidden_translation_covariance(x, np.ones(len(x)), 0.0, f)
    assert not np.any(hidden_translation_covariance(x[:2], np.ones(2), 0.1, f))


def test_a_turn_past_a_far_wall_through_a_narrow_lens_is_not_a_confident_pure_rotation(tmp_path):
    """The fast turn through a 40 degree lens: while the camera faces the far wall its 1 cm
    per frame is lateral, the flow it makes is a turn's to 0.1 px, and the rotation-only fit
    carries it in its yaw (0.1 deg per frame, 15x the ok pairs' error). Those pairs said
    pure_rotation at NEES 190-9600; with the translation the last moving pair's depths allow
    in their covariance they are uncertain, and their NEES is honest."""
    from flowmotion.synth import render_scene, write_scene

    paths = write_scene(render_scene("fast_turn", n_frames=50, size=(320, 240), hfov_deg=40.0), tmp_path / "ft")
    pairs, _ = _pairs(paths)
    nees = _nees(pairs, paths["groundtruth"])
    hidden = [k for k, p in enumerate(pairs) if p.status == "uncertain" and "could hide" in p.motion.message]
    rotations = [k for k, p in enumerate(pairs) if p.status == "pure_rotation"]
    assert len(hidden) >= 10, [(p.measurement.index, str(p.status)) for p in pairs]
    assert np.all(nees[hidden] < 11.34), np.round(nees[hidden], 1)  # chi-square 3 dof, 99 %
    assert np.all(nees[rotations] < 11.34), np.round(nees[rotations], 1)


def test_a_camera_that_stops_and_turns_is_a_pure_rotation_again_after_a_quarter_second(tmp_path, monkeypatch):
    """Drive along a corridor, stop, turn in place (a ground robot): the hidden translation is
    carried only DEFAULT_POLICY.hidden_carry_s past the last moving pair, so the turn is 'uncertain' for its
    first quarter second and 'pure_rotation' after it, each pair within its ellipsoid."""
    import flowmotion.synth as synth

    corridor = synth._scene_definition

    def drive_stop_turn(name):
        planes, moving, _, _ = corridor("corridor")

        def path(t):
            if t < 0.5:
                return synth.look_rotation(synth._forward(0.0, 0.0)), np.array([1.2 * t, 0.0, 1.5])
            return synth.look_rotation(synth._forward(np.radians(25.0) * (t - 0.5), 0.0)), np.array([0.6, 0.0, 1.5])
        return planes, moving, path, "drive, stop, turn"

    monkeypatch.setattr(synth, "_scene_definition", drive_stop_turn)
    paths = synth.write_scene(synth.render_scene("corridor", n_frames=36, size=(320, 240), hfov_deg=50.0),
                              tmp_path / "dst")
    pairs, _ = _pairs(paths)
    nees = _nees(pairs, paths["groundtruth"])
    turning = [k for k, p in enumerate(pairs) if p.measurement.t >= 0.5]
    stopped_since = [pairs[k].measurement.t - 0.5 for k in turning]
    early = [k for k, s in zip(turning, stopped_since) if s <= DEFAULT_POLICY.hidden_carry_s - 1e-9]
    late = [k for k, s in zip(turning, stopped_since) if s > DEFAULT_POLICY.hidden_carry_s + 1e-9]
    assert len(late) >= 10 and all(pairs[k].status == "pure_rotation" for k in late), \
        [(pairs[k].measurement.index, str(pairs[k].status)) for k in late]
    assert all(pairs[k].status in ("pure_rotation", "uncertain") for k in early)
    assert np.all(nees[turning] < 11.34), np.round(nees[turning], 2)
