"""The compiled kernels (flowmotion.core.kernels) against the numpy code they replaced.

The references are the numpy implementations of the commit before the compiled hot path
(tests/reference/), or the public numpy functions of flowmotion.core where those compute the
same thing. The kernels reassociate sums (vectorised reductions), so agreement is to rounding:
relative 1e-9 on well-conditioned quantities.
"""

import os
from pathlib import Path

import numpy as np
import pytest

from flowmotion.core import kernels as K
from flowmotion.core.epipolar import (best_omega_for_directions, depths_from_flow, eigh_symmetric_3x3,
                                      epipolar_residuals, to_rays)
from flowmotion.core.lie import exp_so3, log_so3
from flowmotion.core.planar_fit import PLANAR_MOMENT_MAPS, PlanarFitOptions, fit_planar_flows
from flowmotion.core.robust import MAD_GAUSS
from tests.reference import egomotion_numpy as ref
from tests.reference import planar_fit_numpy as planar_ref
from tests.reference.uncertainty_numpy import spatial_meat as meat_ref


def flow_problem(seed, n=400, noise=1e-3, outliers=0.1):
    """Perspective rays and the flow of a random scene motion (Ma's convention), with noise
    and outliers: x, y, u1, u2 and the true (omega, v)."""
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-0.6, 0.6, n), rng.uniform(-0.45, 0.45, n)
    omega = rng.normal(0, 0.05, 3)
    v = rng.normal(0, 1, 3)
    v /= np.linalg.norm(v)
    depth = rng.uniform(2, 8, n)
    X = np.column_stack([x, y, np.ones(n)]) * depth[:, None]
    Xdot = np.cross(omega, X) + v
    u1 = (Xdot[:, 0] - x * Xdot[:, 2]) / X[:, 2] + rng.normal(0, noise, n)
    u2 = (Xdot[:, 1] - y * Xdot[:, 2]) / X[:, 2] + rng.normal(0, noise, n)
    bad = rng.random(n) < outliers
    u1[bad] += rng.normal(0, 0.05, bad.sum())
    u2[bad] += rng.normal(0, 0.05, bad.sum())
    return x, y, u1, u2, omega, v


def rays_of(x, y, u1, u2):
    return to_rays(np.column_stack([x, y]), np.column_stack([u1, u2]))


@pytest.mark.parametrize("seed", range(5))
def test_residuals_and_jacobian_equal_numpy(seed):
    x, y, u1, u2, omega, v = flow_problem(seed)
    q, u = rays_of(x, y, u1, u2)
    om, vv = omega + 0.01, v + 0.05
    np.testing.assert_allclose(K.epipolar_residuals(x, y, u1, u2, om, vv), epipolar_residuals(q, u, om, vv),
                               rtol=1e-10, atol=1e-14)
    r, J = K.residuals_jacobian(x, y, u1, u2, om, vv)
    r_ref, J_ref = ref._Rays(q, u, True).residuals_and_jacobian(om, vv)
    np.testing.assert_allclose(r, r_ref, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(J, J_ref, rtol=1e-9, atol=1e-12)
    # and the Jacobian is the derivative (central differences)
    h = 1e-7
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        plus = K.epipolar_residuals(x, y, u1, u2, om + d[:3], vv + d[3:])
        minus = K.epipolar_residuals(x, y, u1, u2, om - d[:3], vv - d[3:])
        np.testing.assert_allclose(J[k], (plus - minus) / (2 * h), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("loss", ["mixture", "cauchy", None])
def test_refine_equals_numpy_levenberg_marquardt(seed, loss):
    x, y, u1, u2, omega, v = flow_problem(seed)
    q, u = rays_of(x, y, u1, u2)
    w = np.random.default_rng(seed + 100).uniform(0.2, 1.0, len(x))
    start_w, start_v = omega + 0.01, (v + 0.1) / np.linalg.norm(v + 0.1)
    scale = 2e-3 if loss else None
    code = {None: K.LOSS_FIXED, "cauchy": K.LOSS_CAUCHY, "mixture": K.LOSS_MIXTURE}[loss]
    om_k, v_k, r_k, J_k, B_k = K.refine(x, y, u1, u2, start_w, start_v, w, 12, code, scale or 0.0, 0.05, 1e-10)
    om_r, v_r, r_r, J_r, B_r = ref._refine(ref._Rays(q, u, True), start_w, start_v, w, iterations=12,
                                           robust_scale=scale, loss=loss or "cauchy", outlier_span=0.05)
    # 12 iterations from the same start: the same path to rounding (the sums are reassociated)
    np.testing.assert_allclose(om_k, om_r, atol=1e-8)
    np.testing.assert_allclose(v_k, v_r, atol=1e-8)
    np.testing.assert_allclose(r_k, r_r, atol=1e-8)
    np.testing.assert_allclose(np.abs(B_k), np.abs(B_r), atol=1e-9)
    if loss:  # a robust fit finds the motion despite the outliers (plain least squares does not)
        assert np.linalg.norm(om_k - omega) < 5e-3


@pytest.mark.parametrize("seed", range(4))
def test_ransac_batch_scores_like_numpy(seed):
    x, y, u1, u2, _, _ = flow_problem(seed, n=300, noise=2e-4, outliers=0.05)
    q, u = rays_of(x, y, u1, u2)
    rng = np.random.default_rng(seed)
    w = rng.uniform(0.1, 1.0, len(x))
    cumulative = np.cumsum(w / w.sum())
    draws = rng.random((256, 8))
    score = np.arange(0, 300, 3)
    thr2 = (3e-3) ** 2
    om_k, v_k, cost_k, inside_k = K.ransac_batch(x, y, u1, u2, cumulative, draws, x[score].copy(),
                                                 y[score].copy(), u1[score].copy(), u2[score].copy(), thr2)
    idx = np.minimum(np.searchsorted(cumulative, draws * cumulative[-1]), len(x) - 1)
    from flowmotion.core.epipolar import essential_design

    A = essential_design(q[idx].reshape(-1, 3), u[idx].reshape(-1, 3)).reshape(256, 8, 9)
    om_r, v_r = ref._linear_solve(A)[:2]
    r2 = ref._HypothesisScores(q[score], u[score], True).squared_residuals(om_r, v_r)
    cost_r = np.sum(np.minimum(r2, thr2), axis=1)
    # Hypotheses that explain some flows; those that explain none come from nearly singular
    # minimal systems, whose null vector is determined by rounding alone.
    good = np.isfinite(cost_r) & (cost_r < 0.5 * thr2 * len(score))
    assert good.sum() > 25
    np.testing.assert_allclose(cost_k[good], cost_r[good], rtol=1e-6, atol=1e-14)
    np.testing.assert_allclose(om_k[good], om_r[good], rtol=1e-6, atol=1e-9)
    # the null vector's sign is arbitrary: v up to sign (the cost is even in v)
    sign = np.sign(np.sum(v_k * v_r, axis=1))[:, None]
    np.testing.assert_allclose((v_k * sign)[good], v_r[good], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(inside_k[good], np.mean(r2 < thr2, axis=1)[good], atol=0.011)
    assert int(np.argmin(cost_k)) == int(np.argmin(np.where(good, cost_r, np.inf)))


@pytest.mark.parametrize("seed", range(4))
def test_linear_motion_equals_the_svd_route(seed):
    x, y, u1, u2, omega, v = flow_problem(seed, noise=1e-5, outliers=0.0)
    q, u = rays_of(x, y, u1, u2)
    w = np.random.default_rng(seed).uniform(0.5, 1.0, len(x))
    om_k, v_k, sv_k, lam_k, ok = K.linear_motion(x, y, u1, u2, w)
    from flowmotion.core.epipolar import essential_design

    om_r, v_r, sv_r, lam_r = ref._linear_solve(essential_design(q, u) * np.sqrt(w)[:, None])[:4]
    assert ok
    np.testing.assert_allclose(sv_k, sv_r, rtol=1e-8, atol=1e-12 * sv_r[0])
    sign = np.sign(v_k @ v_r)
    np.testing.assert_allclose(v_k * sign, v_r, atol=1e-8)
    np.testing.assert_allclose(om_k, om_r, atol=1e-8)
    # s changes sign with the null vector: its eigenvalues are negated and reversed
    np.testing.assert_allclose(lam_k if sign > 0 else -lam_k[::-1], lam_r, atol=1e-8)
    assert np.linalg.norm(om_k - omega) < 1e-3


def test_null_vector_and_eigh_sym3():
    rng = np.random.default_rng(1)
    for _ in range(50):
        A = rng.normal(size=(8, 9))
        e = np.empty(9)
        assert K.null_vector_8x9(A, np.empty((8, 9)), e)
        assert abs(np.linalg.norm(e) - 1) < 1e-12 and np.linalg.norm(A @ e) < 1e-10
        e_ref = ref._null_vectors(A[None])[0]
        np.testing.assert_allclose(e * np.sign(e @ e_ref), e_ref, atol=1e-10)
        S = rng.normal(size=(3, 3))
        S = S + S.T
        V = np.empty((3, 3))
        lam = np.array(K.eigh_sym3(S[0, 0], S[0, 1], S[0, 2], S[1, 1], S[1, 2], S[2, 2], V))
        lam_r, V_r = eigh_symmetric_3x3(S[None])
        np.testing.assert_allclose(lam, lam_r[0], atol=1e-12)
        np.testing.assert_allclose(V, V_r[0], atol=1e-9)
        np.testing.assert_allclose(S @ V, V * lam, atol=1e-9)


def test_rotations_equal_lie():
    rng = np.random.default_rng(2)
    vectors = [rng.normal(size=3) * s for s in (1e-9, 1e-5, 1e-3, 0.1, 1.0, 3.0)]
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    vectors += [axis * (np.pi - 1e-9), axis * (np.pi - 1e-4), np.zeros(3)]
    for w in vectors:
        R = K.rotation_matrix(w)
        np.testing.assert_allclose(R, exp_so3(w), atol=1e-14)
        np.testing.assert_allclose(K.rotation_vector(R), log_so3(R), atol=1e-12)


def test_noise_scale_and_medians_equal_numpy():
    rng = np.random.default_rng(3)
    r = rng.standard_t(3, 1000) * 1e-3
    used = rng.random(1000) > 0.1
    w = rng.uniform(0.1, 1, 1000)
    assert K.noise_scale(r, used, w, MAD_GAUSS, 3.0, 3, 8) == pytest.approx(ref._noise_scale(r, used, w),
                                                                           rel=1e-12)
    assert K.masked_abs_median(r, used) == np.median(np.abs(r[used]))


def test_depths_rotation_fit_and_global_costs_equal_numpy():
    x, y, u1, u2, omega, v = flow_problem(7, outliers=0.0)
    q, u = rays_of(x, y, u1, u2)
    np.testing.assert_allclose(K.depths(x, y, u1, u2, omega, v), depths_from_flow(q, u, omega, v), rtol=1e-9)
    w = np.random.default_rng(7).uniform(0.1, 1, len(x))
    om_k, res_k, ok = K.fit_rotation(x, y, u1, u2, w)
    om_r, res_r = ref._fit_rotation(q, u, w, True)
    assert ok
    np.testing.assert_allclose(om_k, om_r, rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(res_k, res_r, rtol=1e-8, atol=1e-13)
    grid = np.random.default_rng(8).normal(size=(30, 3))
    grid /= np.linalg.norm(grid, axis=1, keepdims=True)
    grid[:, 2] = np.abs(grid[:, 2])
    om_g, cost_g = K.global_costs(x, y, u1, u2, w, grid, 5e-3)
    om_gr, r_gr = best_omega_for_directions(q, u, grid, w)
    np.testing.assert_allclose(om_g, om_gr, rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(cost_g, np.sum(w * np.log1p((r_gr / 5e-3) ** 2), axis=1), rtol=1e-8)


def test_planar_flow_residuals_equal_numpy():
    rng = np.random.default_rng(4)
    x, y = rng.uniform(-0.5, 0.5, 300), rng.uniform(-0.4, 0.4, 300)
    u, v = rng.normal(size=300) * 0.01, rng.normal(size=300) * 0.01
    w = rng.uniform(0, 1, 300)
    res, ok = K.planar_flow_residuals(x, y, u, v, w, *PLANAR_MOMENT_MAPS)
    assert ok
    np.testing.assert_allclose(res, planar_ref.planar_flow_residuals(x, y, u, v, w), rtol=1e-8, atol=1e-14)


@pytest.mark.parametrize("robust", [None, "huber", "cauchy", "tukey"])
def test_fit_planar_flows_equals_the_numpy_fit(robust):
    rng = np.random.default_rng(5)
    n, G = 1200, 9
    x, y = rng.uniform(-0.6, 0.6, n), rng.uniform(-0.45, 0.45, n)
    groups = rng.integers(-1, G, n)
    params = rng.normal(0, 0.05, (G, 8))
    u = np.empty(n)
    v = np.empty(n)
    for g in range(-1, G):
        m = groups == g
        p = params[max(g, 0)]
        u[m] = p[0] + p[2] * x[m] + p[3] * y[m] + p[6] * x[m] ** 2 + p[7] * x[m] * y[m]
        v[m] = p[1] + p[4] * x[m] + p[5] * y[m] + p[6] * x[m] * y[m] + p[7] * y[m] ** 2
    u += rng.normal(0, 1e-3, n)
    v += rng.normal(0, 1e-3, n)
    bad = rng.random(n) < 0.1
    u[bad] += 0.05
    groups[:3] = 3  # a group with few samples near others
    weights = rng.uniform(0.2, 1, n)
    kw = dict(weights=weights, robust=robust, max_iter=10, tol=1e-6)
    fits = fit_planar_flows(np.column_stack([x, y]), np.column_stack([u, v]), groups, G, weights=weights, robust=robust,
                            options=PlanarFitOptions(max_iter=10, tol=1e-6))
    expected = planar_ref.fit_planar_flows(x, y, u, v, groups, G, **kw)
    assert fits.status.tolist() == expected.status.tolist()
    np.testing.assert_allclose(fits.params, expected.params, rtol=1e-7, atol=1e-11)
    np.testing.assert_allclose(fits.residual_rms, expected.residual_rms, rtol=1e-7)
    np.testing.assert_allclose(fits.scale, expected.scale, rtol=1e-7)
    np.testing.assert_allclose(fits.covariance, expected.covariance, rtol=1e-5, atol=1e-16)
    np.testing.assert_allclose(fits.condition, expected.condition, rtol=1e-6)
    np.testing.assert_array_equal(fits.iterations, expected.iterations)
    np.testing.assert_array_equal(fits.inliers, expected.inliers)
    np.testing.assert_allclose(fits.weights, expected.weights, rtol=1e-7, atol=1e-12)


def test_spatial_meat_equals_the_filtered_grid():
    rng = np.random.default_rng(6)
    pixels = rng.uniform(0, [640, 480], (1500, 2))
    scores = rng.normal(size=(1500, 5))
    for h, cell in ((32.0, 8.0), (10.0, 4.0), (100.0, 16.0)):
        np.testing.assert_allclose(K.spatial_meat(scores, pixels, h, cell), meat_ref(scores, pixels, h, cell),
                                   rtol=1e-9, atol=1e-9)


def test_patch_correlation():
    rng = np.random.default_rng(9)
    image = (rng.random((60, 80)) * 255).astype(np.uint8)
    moved = np.roll(image, 3, axis=1)
    p = rng.uniform(10, 50, (50, 2))
    assert K.patch_ncc_median(image.astype(np.float64), moved.astype(np.float64), p[:, 0].copy(),
                              p[:, 1].copy(), np.full(50, 3.0), np.zeros(50), 2) == pytest.approx(1.0)


def test_planar_motion_equals_the_numpy_closed_form():
    from flowmotion.core.planar_flow import planar_flow_from_motion
    from flowmotion.core.planar_motion import planar_motion_from_flow
    from tests.reference.planar_motion_numpy import planar_motion_from_flow as closed_form_ref

    rng = np.random.default_rng(10)
    flows = [planar_flow_from_motion(*rng.normal(0, 0.3, 2), rng.uniform(1, 5), rng.normal(0, 1, 3),
                                     rng.normal(0, 0.1, 3)).as_array() for _ in range(200)]
    flows += [rng.normal(0, 0.05, 8) for _ in range(100)]  # not planar: complex roots, some
    flows += [planar_flow_from_motion(0.0, 0.0, 2.0, [0, 0, 1.0], [0, 0, 0]).as_array(),  # along the normal
              planar_flow_from_motion(0.3, 0.1, 2.0, [-0.3, -0.1, 1.0], [0, 0, 0]).as_array(),
              np.array([0.1, -0.2, 0, 0.3, -0.3, 0, 0.1, -0.2])]  # a pure rotation: zero tensor part
    statuses = set()
    for p in flows:
        ours, theirs = planar_motion_from_flow(p), closed_form_ref(p)
        assert (ours.status, ours.message) == (theirs.status, theirs.message)
        statuses.add(ours.status)
        # a double root moves by sqrt(rounding) between eigen-solvers: 1e-8 of the flow's scale
        repeated = np.min(np.diff(theirs.cubic_roots)) <= 1e-6 * max(np.max(np.abs(theirs.cubic_roots)), 1e-12)
        tol = dict(rtol=1e-6, atol=1e-6) if repeated else dict(rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(ours.cubic_roots, theirs.cubic_roots, **tol)
        assert len(ours) == len(theirs)
        for a, b in zip(ours, theirs):
            np.testing.assert_allclose([a.p, a.q, *a.translation, *a.rotation],
                                       [b.p, b.q, *b.translation, *b.rotation], **tol)
    assert {"ok", "zero_tensor", "coincident"} <= statuses


def test_region_membership_and_kanatani_parts():
    from flowmotion.core.planar_flow import flow_invariants, tensor_part, vector_part
    from flowmotion.regions import Region, grid_regions, region_membership

    rng = np.random.default_rng(11)
    pixels = rng.uniform(-5, [645, 485], (3000, 2))
    regions = grid_regions("4x3", 640, 480) + [Region(99, 100, 100, 300, 250)]  # one overlapping the grid
    samples, region = region_membership(regions, pixels)
    inside = np.stack([r.contains(pixels) for r in regions], axis=1)
    s_ref, r_ref = np.nonzero(inside)
    np.testing.assert_array_equal(samples, s_ref)
    np.testing.assert_array_equal(region, r_ref)
    params = rng.normal(0, 0.1, (7, 8))
    vec, ten, inv = K.kanatani_parts(params, 1.0)
    np.testing.assert_allclose(vec, vector_part(params), atol=1e-15)
    np.testing.assert_allclose(ten, tensor_part(params), atol=1e-15)
    np.testing.assert_allclose(inv, flow_invariants(params), rtol=1e-12, atol=1e-17)


def test_node_gradients_and_dense_candidates_are_the_numpy_sampler():
    """The sampler's texture test and candidate nodes: bit for bit what its numpy code gave
    (uint8 frames: integer differences; NaN flows, end points outside, masked pixels)."""
    from flowmotion.samples import Sampler
    from tests.reference import samples_numpy as sampler_ref

    rng = np.random.default_rng(5)
    h, w = 96, 128
    image = (rng.random((h, w)) * 255).astype(np.uint8)
    image[:, :40] = 7  # a flat part: no texture there
    sampler = Sampler(w, h, max_samples=500)
    grad = K.node_gradients(image, sampler.grid_x, sampler.grid_y)
    assert grad.dtype == np.float32
    assert np.array_equal(grad, sampler_ref.node_gradients(image, sampler.grid_x, sampler.grid_y))
    border_x, border_y = np.array([0, w - 1, 0, w - 1], np.int32), np.array([0, 0, h - 1, h - 1], np.int32)
    assert np.array_equal(K.node_gradients(image, border_x, border_y),
                          sampler_ref.node_gradients(image, border_x, border_y))
    texture = sampler.grid_texture(image)
    assert 0 < texture.sum() < len(texture)
    field = rng.normal(0, 6, (h, w, 2)).astype(np.float32)
    field[rng.random((h, w)) < 0.05] = np.nan
    valid = rng.random((h, w)) < 0.9
    for mask in (None, valid):
        idx, end = K.dense_candidates(field, sampler.grid_x, sampler.grid_y, texture,
                                      valid if mask is not None else np.zeros((1, 1), bool), mask is not None)
        with np.errstate(invalid="ignore"):  # the reference casts NaN end points before masking them
            idx_ref, end_ref = sampler_ref.dense_candidates(field, sampler.grid_x, sampler.grid_y, texture, mask)
        assert len(idx) > 0 and np.array_equal(idx, idx_ref) and np.array_equal(end, end_ref)


def test_a_cache_where_numba_finds_none(tmp_path, monkeypatch):
    """No writable cache for the kernels (a read-only install, a HOME that does not exist):
    numba refused to decorate them ("no locator available"); the cache then goes to this
    user's private folder in the temporary directory, never to one another user can write."""
    import numba.core.caching as caching
    from numba.core import config

    def no_locator(py_func):
        raise RuntimeError("cannot cache function: no locator available")

    monkeypatch.setattr(caching, "FunctionCache", no_locator)
    monkeypatch.setattr(K.tempfile, "gettempdir", lambda: str(tmp_path))
    monkeypatch.setattr(config, "CACHE_DIR", config.CACHE_DIR)
    K._ensure_cache_location()
    private = tmp_path / f"flowmotion-numba-cache-{os.getuid()}"
    assert config.CACHE_DIR == str(private) and private.is_dir() and (private.stat().st_mode & 0o777) == 0o700
    private.chmod(0o777)  # someone else could plant compiled code there: not used
    K._ensure_cache_location()
    assert config.CACHE_DIR != str(private) and Path(config.CACHE_DIR).parent == tmp_path
    assert (Path(config.CACHE_DIR).stat().st_mode & 0o777) == 0o700


def test_a_cut_cache_file_is_compiled_again(tmp_path):
    """A kernel's cache index or data emptied or cut (a full disk, a killed write) made every
    later run fail with EOFError: it is compiled again, in a fresh process, and rewritten."""
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    script = ("import numpy as np; from flowmotion.core import kernels as K; "
              "print(K.masked_rms(np.array([3.0, 4.0]), np.array([True, True])))")

    def call():
        return subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600)

    first = call()
    assert first.returncode == 0, first.stderr[-2000:]
    index = list(tmp_path.rglob("kernels.masked_rms-*.nbi"))
    data = list(tmp_path.rglob("kernels.masked_rms-*.nbc"))
    assert index and data
    for damage in ((index[0], b""), (data[0], data[0].read_bytes()[:20])):
        damage[0].write_bytes(damage[1])
        again = call()
        assert again.returncode == 0 and again.stdout == first.stdout, again.stderr[-2000:]
        assert call().stdout == first.stdout  # rewritten: the next process loads it


def test_segment_sum_is_numpy_reduceat():
    """The cells' mean parallax sums their values in np.add.reduceat's order (its first value,
    then numpy's pairwise sum of the rest), so the kernel's sums are numpy's bit for bit."""
    rng = np.random.default_rng(11)
    for n in list(range(1, 300)) + [511, 512, 513, 1000, 4097]:
        a = rng.lognormal(0, 2, n + 3)
        assert K.segment_sum(a, 3, n) == np.add.reduceat(a[3:], [0])[0], n


def structure_problem(seed, n=3000):
    """A pair's samples from a random scene seen by a moving camera (640x480, f = 320 px):
    positions, displacements, both ends' normalized coordinates, the motion and inliers;
    with NaN flows, ends leaving the image and far points (no parallax)."""
    rng = np.random.default_rng(seed)
    width, height, focal = 640, 480, 320.0
    px = np.column_stack([rng.uniform(0, width, n), rng.uniform(0, height, n)])
    x1 = (px - [width / 2, height / 2]) / focal
    depth = rng.uniform(1.5, 12, n)
    depth[rng.random(n) < 0.05] = 1e6  # no parallax
    R = exp_so3(rng.normal(0, 0.02, 3))
    t = rng.normal(0, 1, 3)
    t /= np.linalg.norm(t)
    X = np.column_stack([x1, np.ones(n)]) * depth[:, None]
    X2 = (X - 0.2 * t) @ R  # second camera at 0.2 t, rotated by R (columns: its axes)
    x2 = X2[:, :2] / X2[:, 2:] + rng.normal(0, 2e-4, (n, 2))
    displacement = x2 * focal + [width / 2, height / 2] - px
    displacement[rng.random(n) < 0.02] = np.nan
    inliers = rng.random(n) < 0.9
    return px, displacement, x1, x2, R, t, inliers, focal, (width, height)


def test_pair_structure_cells_are_the_numpy_code():
    """pair_structure's cells (log inverse depth medians, counts, mean parallax, kept samples,
    their median parallax and inverse depth): bit for bit what its numpy code gave, dtypes
    too, with and without inliers, on scenes with NaN flows, ends outside the image, points
    without parallax; cell_log_medians alone likewise, with tied values of different parallax
    in a cell (their order, lexsort's, decides the parallax sum's)."""
    from flowmotion.core.scale import StructureOptions, StructureSolution, cell_log_medians, pair_structure
    from tests.reference import scale_numpy as scale_ref

    for seed in range(6):
        px, displacement, x1, x2, R, t, inliers, focal, size = structure_problem(seed)
        for usable in (inliers, None):
            for cells in (48, 300):
                got = pair_structure(px, displacement, x1, x2, StructureSolution(R, t, usable, 0.3, 0.01), focal, size,
                                     StructureOptions(cells=cells))
                want = scale_ref.pair_structure(px, displacement, x1, x2, R, t, usable, 0.3, 0.01, focal, *size,
                                                cells, StructureOptions().min_parallax_px)
                assert got.n_samples > 100
                for field in ("cell_px", "columns", "n_samples", "parallax_px", "rotation_log_sigma",
                              "median_inverse_depth"):
                    assert getattr(got, field) == getattr(want, field), field
                for field in ("first_cells", "first_log_inverse_depth", "second_cells", "second_log_inverse_depth",
                              "first_weights", "second_weights"):
                    a, b = getattr(got, field), getattr(want, field)
                    assert a.dtype == b.dtype and np.array_equal(a, b), field
        values = np.where(np.random.default_rng(seed).random(len(px)) < 0.1, np.nan, 1 / (1 + np.floor(px[:, 0] / 8)))
        values[:50] = -1.0
        points = px.copy()
        points[50:60] = np.nan
        for parallax in (None, np.random.default_rng(seed).uniform(0, 9, len(px))):
            got = cell_log_medians(points, values, 37, 17, parallax)
            want = scale_ref.cell_log_medians(points, values, 37, 17, parallax)
            for a, b in zip(got, want):
                assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    empty = cell_log_medians(np.zeros((0, 2)), np.zeros(0), 10, 4)
    assert [a.dtype for a in empty] == [np.int32, np.float32, np.int32, np.float32] and all(len(a) == 0 for a in empty)
