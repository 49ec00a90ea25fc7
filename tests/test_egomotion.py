"""Ego-motion estimators against rendered static scenes seen by a moving camera."""

import numpy as np
import pytest

import flowmotion as fm
from tests.render import frame_displacement, instantaneous_flow, point_cloud, random_rotation


def angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def motion(rng):
    omega = rng.normal(size=3) * 0.3  # rad/s, camera
    v = rng.normal(size=3)
    return omega, v / np.linalg.norm(v) * rng.uniform(0.5, 2.0)


@pytest.mark.parametrize("estimator", ["linear", "default", "heeger_jepson"])
@pytest.mark.parametrize("spherical", [False, True])
def test_noise_free_flow_is_recovered_exactly_with_camera_signs(estimator, spherical):
    rng = np.random.default_rng(1)
    for _ in range(5):
        X = point_cloud(rng, 60)
        omega, V = motion(rng)
        x, u = instantaneous_flow(X, omega, V, spherical)
        projection = "spherical" if spherical else "perspective"
        fn = {"linear": fm.egomotion_linear, "default": fm.estimate_egomotion,
              "heeger_jepson": fm.egomotion_heeger_jepson}[estimator]
        est = fn(x, u, projection=projection)
        assert est.status == "ok"
        assert np.linalg.norm(est.omega - omega) <= 1e-6 * np.linalg.norm(omega)
        assert angle_deg(est.v, V) <= 1e-4  # the camera's own direction, sign included
        assert abs(np.linalg.norm(est.v) - 1) < 1e-12


def test_gyroscope_sign_convention():
    """A camera panning right (yaw about +y, OpenCV axes) reads +y angular velocity; the
    scene then flows left in the image."""
    rng = np.random.default_rng(2)
    X = point_cloud(rng, 80)
    x, u = instantaneous_flow(X, [0.0, 0.2, 0.0], [0.0, 0.0, 1.0])
    assert np.mean(u[:, 0]) < 0
    est = fm.estimate_egomotion(x, u)
    np.testing.assert_allclose(est.omega, [0.0, 0.2, 0.0], atol=1e-9)
    np.testing.assert_allclose(est.v, [0.0, 0.0, 1.0], atol=1e-9)


def test_vehicle_model_with_three_flows():
    rng = np.random.default_rng(3)
    X = point_cloud(rng, 3)
    omega = np.array([0.05, -0.1, 0.02])
    x, u = instantaneous_flow(X, omega, [0.0, 0.0, 2.0])
    est = fm.egomotion_vehicle(x, u, axis=[0, 0, 1])
    assert est.status == "ok"
    np.testing.assert_allclose(est.omega, omega, atol=1e-8)
    np.testing.assert_allclose(est.v, [0, 0, 1], atol=1e-12)
    # Backwards motion: the sign comes from positive depth.
    x, u = instantaneous_flow(point_cloud(rng, 20), omega, [0.0, 0.0, -1.0])
    np.testing.assert_allclose(fm.egomotion_vehicle(x, u).v, [0, 0, -1], atol=1e-12)
    assert fm.egomotion_vehicle(x[:2], u[:2]).status == "degenerate"


def test_robust_to_thirty_percent_outliers():
    rng = np.random.default_rng(4)
    errors = []
    for _ in range(10):
        X = point_cloud(rng, 140)
        omega, V = motion(rng)
        x, u = instantaneous_flow(X, omega, V)
        u = u + rng.normal(size=u.shape) * 1e-3
        bad = rng.random(len(x)) < 0.3
        u[bad] = rng.uniform(-1, 1, (bad.sum(), 2)) * np.abs(u).max()
        est = fm.estimate_egomotion(x, u)
        assert est.status == "ok"
        errors.append(np.linalg.norm(est.omega - omega))
        assert est.inliers[~bad].mean() > 0.9 and est.inliers[bad].mean() < 0.4
    assert np.median(errors) < 5e-3
    plain = fm.egomotion_linear(x, u)
    assert np.linalg.norm(plain.omega - omega) > 5 * np.median(errors)


def test_pure_rotation_is_detected():
    rng = np.random.default_rng(5)
    for _ in range(5):
        X = point_cloud(rng, 100)
        omega = rng.normal(size=3) * 0.2
        x, u = instantaneous_flow(X, omega, [0.0, 0.0, 0.0])
        u = u + rng.normal(size=u.shape) * 5e-4
        est = fm.estimate_egomotion(x, u)
        assert est.status == "pure_rotation"
        assert np.all(np.isnan(est.v))
        assert np.linalg.norm(est.omega - omega) < 3e-4
        assert est.covariance is not None and np.all(np.isfinite(est.covariance[:3, :3]))


def test_planar_scene_returns_both_interpretations():
    rng = np.random.default_rng(6)
    hits = 0
    for _ in range(5):
        n = np.array([0.2, -0.3, 1.0])  # plane n . X = 4 in front of the camera
        xy = rng.uniform(-0.5, 0.5, (150, 2))
        rays = np.column_stack([xy, np.ones(150)])
        X = rays * (4.0 / (rays @ n))[:, None]
        omega, V = motion(rng)
        x, u = instantaneous_flow(X, omega, V)
        u = u + rng.normal(size=u.shape) * 5e-4
        est = fm.estimate_egomotion(x, u)
        assert est.status == "planar"
        # The plane's second interpretation, then the general model's solution.
        assert [a.status for a in est.alternatives] == ["planar", "ok"]
        candidates = [est, *est.alternatives]
        best = min(candidates, key=lambda e: np.linalg.norm(e.omega - omega))
        hits += np.linalg.norm(best.omega - omega) < 5e-3 and angle_deg(best.v, V) < 2.0
        assert est.plane is not None and abs(np.linalg.norm(est.plane.normal) - 1) < 1e-9
    assert hits == 5


@pytest.mark.parametrize("degrees_per_frame", [2.0, 8.0])
def test_finite_displacements_with_large_rotations(degrees_per_frame):
    rng = np.random.default_rng(7)
    dt = 1 / 30
    for _ in range(3):
        X = point_cloud(rng, 200, depth=(3, 10))
        axis = rng.normal(size=3)
        rotation = np.radians(degrees_per_frame) * axis / np.linalg.norm(axis)
        translation = rng.normal(size=3) * 0.05
        x, d = frame_displacement(X, rotation, translation)
        est = fm.estimate_egomotion(x, d / dt, dt=dt)
        first_order = fm.estimate_egomotion(x, d / dt)
        assert est.status == "ok"
        err = np.degrees(np.linalg.norm(est.omega * dt - rotation))
        err_first = np.degrees(np.linalg.norm(first_order.omega * dt - rotation))
        assert err < 1e-5
        assert angle_deg(est.v, translation) < 1e-3
        if degrees_per_frame > 5:
            assert err_first > 100 * err


def test_opencv_baseline_on_displacements():
    rng = np.random.default_rng(8)
    X = point_cloud(rng, 100)
    rotation = np.radians([1.0, -0.5, 0.3])
    translation = np.array([0.1, 0.02, 0.05])
    x, d = frame_displacement(X, rotation, translation)
    est = fm.egomotion_opencv(x, d)
    assert est.status == "ok"
    assert np.degrees(np.linalg.norm(est.omega - rotation)) < 1e-3
    assert angle_deg(est.v, translation) < 0.1


def test_covariance_is_consistent_with_the_scatter():
    rng = np.random.default_rng(9)
    X = point_cloud(rng, 300)
    omega, V = np.array([0.1, -0.2, 0.05]), np.array([0.5, 0.1, 1.0])
    x, u0 = instantaneous_flow(X, omega, V)
    sigma = 2e-3
    ests = [fm.estimate_egomotion(x, u0 + rng.normal(size=u0.shape) * sigma) for _ in range(60)]
    om = np.array([e.omega for e in ests])
    predicted = np.sqrt(np.diag(np.mean([e.covariance for e in ests], axis=0))[:3])
    np.testing.assert_allclose(om.std(axis=0), predicted, rtol=0.35)
    assert abs(np.median([e.sigma for e in ests]) / sigma - 1) < 0.1


def test_bad_input():
    rng = np.random.default_rng(10)
    x, u = instantaneous_flow(point_cloud(rng, 30), [0.1, 0, 0], [0, 0, 1])
    assert fm.estimate_egomotion(x[:5], u[:5]).status == "degenerate"
    assert np.all(np.isnan(fm.estimate_egomotion(x[:5], u[:5]).omega))
    u_nan = u.copy()
    u_nan[:3] = np.nan
    est = fm.estimate_egomotion(x, u_nan)
    assert est.status == "ok" and not est.inliers[:3].any()
    with pytest.raises(ValueError, match="shape"):
        fm.estimate_egomotion(x, u[:, :1])
    with pytest.raises(ValueError, match="projection"):
        fm.estimate_egomotion(x, u, projection="fisheye")
    with pytest.raises(ValueError, match="unit"):
        fm.estimate_egomotion(np.column_stack([x, np.ones(30)]), np.zeros((30, 3)), projection="spherical")


def test_every_setting_of_the_estimator_is_checked_where_it_is_made():
    import dataclasses

    from flowmotion.core.egomotion.types import _CONFIG_RULES

    fields = {f.name for f in dataclasses.fields(fm.EstimatorConfig)}
    assert fields - set(_CONFIG_RULES) == {"seed", "policy", "flow_error"} and set(_CONFIG_RULES) <= fields
    for change, error, message in ((dict(select_model="no"), TypeError, "select_model must be True or False"),
                                   (dict(select_model=None), TypeError, "select_model"),
                                   (dict(threshold_px=True), TypeError, "threshold_px must be a number"),
                                   (dict(threshold_px=float("inf")), ValueError, "threshold_px must be a finite"),
                                   (dict(max_hypotheses="256"), TypeError, "max_hypotheses must be an integer"),
                                   (dict(max_hypotheses=0), ValueError, "max_hypotheses must be an integer >= 1"),
                                   (dict(rotation_iterations=2.0), TypeError, "rotation_iterations"),
                                   (dict(seed="3"), TypeError, "seed must be an integer or None"),
                                   (dict(seed=-1), ValueError, "seed must be an integer >= 0"),
                                   (dict(confidence=1.0), ValueError, "confidence must be a finite number > 0 and < 1"),
                                   (dict(cauchy_c=float("nan")), ValueError, "cauchy_c"),
                                   (dict(warm_start="no"), TypeError, "warm_start")):
        with pytest.raises(error, match=message):
            fm.EstimatorConfig(**change)
    assert fm.EstimatorConfig(max_hypotheses=np.int64(64), threshold_px=np.float32(1.5)).max_hypotheses == 64
    assert fm.EstimatorConfig(threshold_px=1.5).with_seed(7) == fm.EstimatorConfig(threshold_px=1.5, seed=7)
    with pytest.raises(TypeError, match="seed must be an integer or None"):
        fm.EstimatorConfig().with_seed("7")
    x = np.random.default_rng(0).uniform(-0.5, 0.5, (50, 2))
    with pytest.raises(TypeError, match="start must be an Egomotion"):
        fm.estimate_egomotion(x, 0.01 * x, dt=1 / 30, start="x")
    with pytest.raises(TypeError, match="focal_px must be a number"):
        fm.estimate_egomotion(x, 0.01 * x, focal_px=True)
