"""fit_planar_flow: exactness, units, conditioning, robustness and degenerate samples."""

import numpy as np
import pytest

import flowmotion as fm
from tests.render import image_grid, plane_flow, random_plane_motion


def test_exact_recovery_in_pixels_and_normalized_units_agree():
    rng = np.random.default_rng(0)
    fpx = 480.0
    p, q, r, t, w = random_plane_motion(rng)
    truth = fm.planar_flow_from_motion(p, q, r, t, w, 1.0)
    x, y = image_grid(n=9, half=0.45)
    u, v = plane_flow(p, q, r, t, w, x, y)
    fit_n = fm.fit_planar_flow(x, y, u, v)
    fit_p = fm.fit_planar_flow(x * fpx, y * fpx, u * fpx, v * fpx, f=fpx)
    np.testing.assert_allclose(fit_n.params.as_array(), truth.as_array(), rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(fm.vector_part(fit_p.params, fpx), fm.vector_part(fit_n.params), rtol=1e-10)
    np.testing.assert_allclose(fm.tensor_part(fit_p.params, fpx), fm.tensor_part(fit_n.params), rtol=1e-9, atol=1e-12)
    assert fit_n.residual_rms < 1e-8 and fit_p.residual_rms < 1e-8 * fpx
    assert fit_n.n_inliers == x.size


def test_small_off_centre_region_is_conditioned():
    """A 40x40 px region near the image corner: the naive normal equations lose ~8 digits,
    the centred-and-scaled fit keeps the parameters to 1e-6."""
    fpx = 600.0
    truth = fm.PlanarFlow(3.0, -2.0, 0.02, -0.01, 0.015, 0.03, 2e-5, -1e-5)
    gx, gy = np.meshgrid(np.linspace(280, 320, 12), np.linspace(200, 240, 12))
    x, y = gx.ravel(), gy.ravel()
    u, v = fm.planar_flow_field(truth, x, y, fpx)
    fit = fm.fit_planar_flow(x, y, u, v, f=fpx)
    np.testing.assert_allclose(fit.params.as_array(), truth.as_array(), rtol=1e-6)
    assert fit.condition > 1e3  # the intrinsic conditioning is reported


def test_weights_select_samples():
    rng = np.random.default_rng(1)
    truth = fm.PlanarFlow.from_array(rng.normal(size=8) * 0.1)
    x, y = image_grid(n=8)
    u, v = fm.planar_flow_field(truth, x, y)
    bad = np.zeros(x.size, bool)
    bad[::5] = True
    u = np.where(bad, u + 5.0, u)
    weights = np.where(bad, 0.0, 1.0)
    fit = fm.fit_planar_flow(x, y, u, v, weights=weights)
    np.testing.assert_allclose(fit.params.as_array(), truth.as_array(), atol=1e-12)
    assert not fit.inliers[bad].any()


@pytest.mark.parametrize("kind", ["huber", "cauchy", "tukey"])
def test_robust_fit_rejects_outliers(kind):
    rng = np.random.default_rng(2)
    fpx = 500.0
    p, q, r, t, w = random_plane_motion(rng)
    x, y = image_grid(n=15, half=0.4, f=fpx)
    u, v = plane_flow(p, q, r, t, w, x, y, fpx)
    sigma = 0.3  # px/s
    u = u + rng.normal(size=u.size) * sigma
    v = v + rng.normal(size=v.size) * sigma
    out = rng.random(x.size) < 0.3
    u[out] += rng.uniform(-30, 30, out.sum())
    v[out] += rng.uniform(-30, 30, out.sum())
    truth = fm.planar_flow_from_motion(p, q, r, t, w, fpx)
    plain = fm.fit_planar_flow(x, y, u, v, f=fpx)
    robust = fm.fit_planar_flow(x, y, u, v, f=fpx, robust=kind)
    clean = fm.fit_planar_flow(x[~out], y[~out], u[~out], v[~out], f=fpx)

    def err(fit):
        return np.linalg.norm(fm.vector_part(fit.params, fpx) - fm.vector_part(truth, fpx))

    assert err(plain) > 5 * err(clean)
    limit = {"huber": 3.0, "cauchy": 1.6, "tukey": 1.3}[kind]
    assert err(robust) <= limit * err(clean) + 1e-9
    assert abs(robust.scale - sigma) < 0.35 * sigma
    if kind == "tukey":
        assert robust.inliers[out].mean() < 0.2 and robust.inliers[~out].mean() > 0.95


def test_degenerate_samples_are_flagged():
    nan8 = np.isnan
    few = fm.fit_planar_flow([0, 1, 2], [0, 1, 0], [0, 0, 0], [0, 0, 0])
    assert few.status == "too_few" and nan8(few.params.as_array()).all() and not few.ok
    t = np.linspace(-1, 1, 20)
    line = fm.fit_planar_flow(t, 2 * t + 0.1, t, t)
    assert line.status == "degenerate" and "collinear" in line.message
    same = fm.fit_planar_flow(np.ones(10), np.ones(10), np.zeros(10), np.zeros(10))
    assert same.status == "degenerate"
    gx, gy = np.meshgrid(np.linspace(0.5, 0.5 + 1e-4, 5), np.linspace(0.3, 0.3 + 1e-4, 5))
    tiny = fm.fit_planar_flow(gx.ravel(), gy.ravel(), np.zeros(25), np.zeros(25))
    assert tiny.status == "ill_conditioned" and tiny.ok and "too small" in tiny.message


def test_nan_samples_are_ignored_and_bad_arguments_raise():
    rng = np.random.default_rng(4)
    truth = fm.PlanarFlow.from_array(rng.normal(size=8))
    x, y = image_grid(n=6)
    u, v = fm.planar_flow_field(truth, x, y)
    u[3] = np.nan
    fit = fm.fit_planar_flow(x, y, u, v)
    np.testing.assert_allclose(fit.params.as_array(), truth.as_array(), atol=1e-10)
    assert not fit.inliers[3]
    with pytest.raises(ValueError, match="same length"):
        fm.fit_planar_flow(x, y[:-1], u, v)
    with pytest.raises(ValueError, match="robust"):
        fm.fit_planar_flow(x, y, u, v, robust="l1")
    with pytest.raises(ValueError, match="non-negative"):
        fm.fit_planar_flow(x, y, u, v, weights=-np.ones(x.size))
    with pytest.raises(ValueError, match="must both have shape"):
        fm.fit_planar_flows(np.column_stack([x, y]), np.column_stack([u, v])[:-1], np.zeros(x.size, int))
    with pytest.raises(TypeError, match="PlanarFitOptions"):
        fm.fit_planar_flow(x, y, u, v, options={"tol": 1e-3})
    with pytest.raises(ValueError, match="max_condition must be a finite number > 0"):
        fm.PlanarFitOptions(max_condition=0)


def test_the_options_bound_the_iterations_and_flag_the_condition():
    rng = np.random.default_rng(6)
    truth = fm.PlanarFlow.from_array(rng.normal(size=8) * 0.1)
    x, y = image_grid(n=12)
    u, v = fm.planar_flow_field(truth, x, y)
    u = u + rng.normal(0, 1e-3, u.shape)
    once = fm.fit_planar_flow(x, y, u, v, robust="huber", options=fm.PlanarFitOptions(max_iter=1))
    assert once.iterations <= 1 < fm.fit_planar_flow(x, y, u, v, robust="huber").iterations
    assert fm.fit_planar_flow(x, y, u, v, options=fm.PlanarFitOptions(max_condition=1.0)).status == "ill_conditioned"


def test_covariance_matches_monte_carlo():
    rng = np.random.default_rng(5)
    truth = fm.PlanarFlow.from_array(rng.normal(size=8) * 0.2)
    x, y = image_grid(n=10)
    u, v = fm.planar_flow_field(truth, x, y)
    sigma = 1e-3
    fits = [fm.fit_planar_flow(x, y, u + rng.normal(size=u.size) * sigma, v + rng.normal(size=v.size) * sigma)
            for _ in range(400)]
    est = np.array([fit.params.as_array() for fit in fits])
    empirical = np.cov(est.T)
    predicted = np.mean([fit.covariance for fit in fits], axis=0)
    np.testing.assert_allclose(np.sqrt(np.diag(predicted)), np.sqrt(np.diag(empirical)), rtol=0.15)
