"""Kanatani's planar-flow algebra against the projection model (eq. 2.1, A.1-A.5)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import flowmotion as fm
from tests.render import (
    camera_rotation_flow,
    image_grid,
    linear_field_flow,
    plane_flow,
    random_plane_motion,
    random_rotation,
)

seeds = st.integers(min_value=0, max_value=2**32 - 1)


def fit_exact(x, y, u, v, f=1.0):
    fit = fm.fit_planar_flow(x, y, u, v, f=f)
    assert fit.status == "ok"
    return fit.params


@pytest.mark.parametrize("f", [1.0, 525.0])
@given(seed=seeds)
@settings(max_examples=25, deadline=None)
def test_proposition_2_matches_projected_motion(f, seed):
    rng = np.random.default_rng(seed)
    p, q, r, t, w = random_plane_motion(rng)
    x, y = image_grid(f=f)
    u, v = plane_flow(p, q, r, t, w, x, y, f)
    params = fm.planar_flow_from_motion(p, q, r, t, w, f)
    um, vm = fm.planar_flow_field(params, x, y, f)
    scale = np.abs(np.concatenate([u, v])).max()
    assert np.abs(um - u).max() <= 1e-6 * scale
    assert np.abs(vm - v).max() <= 1e-6 * scale


def test_planar_flow_array_roundtrip_and_batches():
    rng = np.random.default_rng(0)
    arr = rng.normal(size=(5, 4, 8))
    flow = fm.PlanarFlow.from_array(arr)
    assert flow.shape == (5, 4)
    np.testing.assert_array_equal(flow.as_array(), arr)
    assert len(flow) == 5 and flow[2, 3].shape == ()
    single = fm.PlanarFlow(*range(8))
    assert single.as_array().tolist() == list(map(float, range(8)))
    # A batch of 5 flows evaluated at 30 points each, no Python loop.
    x = rng.normal(size=(5, 30))
    y = rng.normal(size=(5, 30))
    u, v = fm.planar_flow_field(fm.PlanarFlow.from_array(arr[:, 0][:, None, :]), x, y)
    assert u.shape == (5, 30)
    for k in range(5):
        uk, vk = fm.planar_flow_field(arr[k, 0], x[k], y[k])
        np.testing.assert_allclose(u[k], uk)
        np.testing.assert_allclose(v[k], vk)
    with pytest.raises(ValueError, match="shape"):
        fm.PlanarFlow.from_array(np.zeros(7))


@given(seed=seeds)
@settings(max_examples=25, deadline=None)
def test_flow_of_linear_field_and_matrix_roundtrip(seed):
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(3, 3)) * 0.3
    x, y = image_grid()
    u, v = linear_field_flow(M, x, y)
    params = fm.planar_flow_from_matrix(M)
    um, vm = fm.planar_flow_field(params, x, y)
    np.testing.assert_allclose(um, u, atol=1e-7)
    np.testing.assert_allclose(vm, v, atol=1e-7)
    # flow_matrix is the traceless part of M (the corrected eq. 4.9).
    C = fm.flow_matrix(params)
    np.testing.assert_allclose(C, M - np.trace(M) / 3 * np.eye(3), atol=1e-12)
    np.testing.assert_allclose(fm.planar_flow_from_matrix(C).as_array(), params.as_array(), atol=1e-12)


def test_transcribed_proposition_3_is_inconsistent():
    """(4.9) as transcribed puts v0/f at c32 and -fF at c23; that C does not transform as a
    tensor under camera rotation (checked against the rendered flow)."""
    rng = np.random.default_rng(3)
    p, q, r, t, w = random_plane_motion(rng)
    R = random_rotation(rng, 0.4)
    params = fm.planar_flow_from_motion(p, q, r, t, w)
    x, y = image_grid(half=0.3)
    u2, v2 = plane_flow(p, q, r, t, w, x, y, 1.0, R)
    truth = fit_exact(x, y, u2, v2).as_array()
    C = fm.flow_matrix(params)
    C_transcribed = C.copy()
    C_transcribed[1, 2], C_transcribed[2, 1] = C[2, 1], C[1, 2]
    Ct = R.T @ C_transcribed @ R
    Ct[1, 2], Ct[2, 1] = Ct[2, 1], Ct[1, 2]  # (4.11) as transcribed reads v0' = f c'32, F' = -c'23/f
    transcribed = fm.planar_flow_from_matrix(Ct).as_array()
    assert np.abs(transcribed - truth).max() > 1e-2
    np.testing.assert_allclose(fm.rotate_planar_flow(params, R).as_array(), truth, atol=1e-6)


@pytest.mark.parametrize("f", [1.0, 600.0])
@given(seed=seeds)
@settings(max_examples=25, deadline=None)
def test_rotate_planar_flow_matches_rotated_geometry(f, seed):
    rng = np.random.default_rng(seed)
    p, q, r, t, w = random_plane_motion(rng, tilt=0.4)
    R = random_rotation(rng, 0.5)
    x, y = image_grid(half=0.3, f=f)
    params = fm.fit_planar_flow(x, y, *plane_flow(p, q, r, t, w, x, y, f), f=f).params
    u2, v2 = plane_flow(p, q, r, t, w, x, y, f, R)
    rotated = fm.rotate_planar_flow(params, R, f)
    um, vm = fm.planar_flow_field(rotated, x, y, f)
    scale = np.abs(np.concatenate([u2, v2])).max()
    assert np.abs(um - u2).max() <= 1e-6 * scale
    assert np.abs(vm - v2).max() <= 1e-6 * scale


def test_rotate_planar_flow_is_batched():
    rng = np.random.default_rng(1)
    params = rng.normal(size=(6, 8))
    Rs = np.stack([random_rotation(rng) for _ in range(6)])
    out = fm.rotate_planar_flow(params, Rs).as_array()
    for k in range(6):
        np.testing.assert_allclose(out[k], fm.rotate_planar_flow(params[k], Rs[k]).as_array(), atol=1e-12)
    with pytest.raises(ValueError, match="rotation"):
        fm.rotate_planar_flow(params[0], np.diag([1.0, 1.0, -1.0]))


@given(seed=seeds)
@settings(max_examples=30, deadline=None)
def test_homomorphism_and_transformation_of_parts(seed):
    rng = np.random.default_rng(seed)
    R1, R2 = random_rotation(rng), random_rotation(rng)
    f = float(rng.uniform(0.5, 800))
    T1, T2, T21 = (fm.rotation_representation(R, f) for R in (R1, R2, R2 @ R1))
    np.testing.assert_allclose(T1 @ T2, T21, atol=1e-9 * np.abs(T21).max())
    params = rng.normal(size=8)
    rotated = T1 @ params
    np.testing.assert_allclose(fm.rotate_planar_flow(params, R1, f).as_array(), rotated, atol=1e-9 * np.abs(rotated).max())
    a, B = fm.vector_part(params, f), fm.tensor_part(params, f)
    np.testing.assert_allclose(fm.vector_part(rotated, f), R1.T @ a, atol=1e-9 * np.abs(a).max())
    np.testing.assert_allclose(fm.tensor_part(rotated, f), R1.T @ B @ R1, atol=1e-9 * np.abs(B).max())
    assert abs(np.trace(B)) < 1e-12 * np.abs(B).max()
    np.testing.assert_allclose(B, B.T)


def test_vector_and_tensor_part_formulas_match_kanatani_4_5_and_4_6():
    u0, v0, A, B, C, D, E, F = params = np.array([0.3, -0.2, 0.05, -0.1, 0.2, 0.07, 0.4, -0.3]) * 7
    f = 3.0
    a = fm.vector_part(params, f)
    np.testing.assert_allclose(a, [-(v0 / f + f * F) / 2, (u0 / f + f * E) / 2, (C - B) / 2])
    Bt = fm.tensor_part(params, f)
    np.testing.assert_allclose(np.diag(Bt), [(2 * A - D) / 3, (2 * D - A) / 3, -(A + D) / 3])
    np.testing.assert_allclose([Bt[0, 1], Bt[1, 2], Bt[2, 0]],
                               [(B + C) / 2, (v0 / f - f * F) / 2, (u0 / f - f * E) / 2])


@given(seed=seeds)
@settings(max_examples=30, deadline=None)
def test_invariants_are_invariant_and_mirror_images_are_not_equivalent(seed):
    rng = np.random.default_rng(seed)
    params = rng.normal(size=8)
    R = random_rotation(rng)
    rotated = fm.rotate_planar_flow(params, R)
    i0, i1 = fm.flow_invariants(params), fm.flow_invariants(rotated)
    np.testing.assert_allclose(i1, i0, rtol=1e-9, atol=1e-12)
    assert fm.equivalent_flows(params, rotated)
    np.testing.assert_allclose(fm.flow_orientation(rotated), fm.flow_orientation(params), rtol=1e-8, atol=1e-14)
    # A mirror image (a, B) -> (Q a, Q B Q^T), Q improper, shares the five invariants of (5.6)...
    Q = R @ np.diag([1.0, 1.0, -1.0])
    a, B = fm.vector_part(params), fm.tensor_part(params)
    mirror = fm.planar_flow_from_matrix(fm.hat(Q @ a) + Q @ B @ Q.T)
    np.testing.assert_allclose(fm.flow_invariants(mirror), i0, rtol=1e-9, atol=1e-12)
    # ... but it is not a rotated view unless the orientation invariant vanishes.
    orient = fm.flow_orientation(params) / np.sum(fm.flow_matrix(params) ** 2) ** 3
    if abs(orient) > 1e-4:
        assert not fm.equivalent_flows(params, mirror)
        assert fm.rotation_between(params, mirror).residuals[0] > 1e-6
    # Different flows are not equivalent.
    other = params + rng.normal(size=8) * 0.1
    assert not fm.equivalent_flows(params, other)


def test_equivalent_flows_tolerance_and_batches():
    rng = np.random.default_rng(7)
    params = rng.normal(size=(10, 8))
    Rs = np.stack([random_rotation(rng) for _ in range(10)])
    rotated = fm.rotate_planar_flow(params, Rs).as_array()
    noisy = rotated + rng.normal(size=rotated.shape) * 1e-5
    assert np.all(fm.equivalent_flows(params, rotated))
    assert not np.any(fm.equivalent_flows(params, noisy, rtol=1e-9))
    assert np.all(fm.equivalent_flows(params, noisy, rtol=1e-3))


@given(seed=seeds)
@settings(max_examples=25, deadline=None)
def test_decomposition_and_vector_part_is_a_camera_rotation(seed):
    rng = np.random.default_rng(seed)
    f = 400.0
    params = fm.planar_flow_from_motion(*random_plane_motion(rng), f=f)
    x, y = image_grid(f=f)
    dec = fm.flow_decomposition(params, x, y, f)
    u, v = fm.planar_flow_field(params, x, y, f)
    np.testing.assert_allclose(dec.u_vector + dec.u_tensor, u, atol=1e-9 * np.abs(u).max())
    np.testing.assert_allclose(dec.v_vector + dec.v_tensor, v, atol=1e-9 * np.abs(v).max())
    # (7.4): the vector part is what a camera rotating with -a sees of any static scene.
    a = fm.vector_part(params, f)
    ur, vr = camera_rotation_flow(-a, x, y, f)
    np.testing.assert_allclose(dec.u_vector, ur, atol=1e-6 * np.abs(ur).max())
    np.testing.assert_allclose(dec.v_vector, vr, atol=1e-6 * np.abs(vr).max())
    np.testing.assert_allclose(fm.tensor_part(dec.vector_params, f), 0, atol=1e-12)
    np.testing.assert_allclose(fm.vector_part(dec.tensor_params, f), 0, atol=1e-12)


@given(seed=seeds)
@settings(max_examples=25, deadline=None)
def test_derotation_removes_a_gyro_rate_and_leaves_the_tensor_part(seed):
    rng = np.random.default_rng(seed)
    f = 500.0
    p, q, r, t, w = random_plane_motion(rng)
    x, y = image_grid(f=f)
    u, v = plane_flow(p, q, r, t, w, x, y, f)
    gyro = rng.normal(size=3)  # camera angular velocity, rad/s
    ur, vr = camera_rotation_flow(gyro, x, y, f)
    with_rotation = fm.fit_planar_flow(x, y, u + ur, v + vr, f=f).params
    derotated = fm.derotate_planar_flow(with_rotation, gyro, f)
    clean = fm.planar_flow_from_motion(p, q, r, t, w, f)
    # The fit is exact up to float64 rounding of the flow it fitted: the rotation's flow is up to
    # hundreds of px, so the tolerance scales with it (an element-wise rtol on a parameter near 0
    # failed at 4e-7 absolute with seed 483404, 3e-9 of the fitted flow's scale).
    scale = max(1.0, float(np.abs(u + ur).max()), float(np.abs(v + vr).max()))
    np.testing.assert_allclose(derotated.as_array(), clean.as_array(), rtol=1e-6, atol=1e-8 * scale)
    ud, vd = fm.planar_flow_field(derotated, x, y, f)
    uc, vc = fm.planar_flow_field(clean, x, y, f)
    np.testing.assert_allclose(ud, uc, atol=1e-8 * scale)
    np.testing.assert_allclose(vd, vc, atol=1e-8 * scale)
    np.testing.assert_allclose(fm.tensor_part(with_rotation, f), fm.tensor_part(clean, f), atol=1e-7)
    np.testing.assert_allclose(fm.vector_part(with_rotation, f), fm.vector_part(clean, f) - gyro, atol=1e-7)


def test_pixel_and_normalized_units_agree():
    rng = np.random.default_rng(11)
    fpx = 520.0
    p, q, r, t, w = random_plane_motion(rng)
    norm = fm.planar_flow_from_motion(p, q, r, t, w, 1.0)
    x, y = image_grid(f=fpx)
    px = fm.fit_planar_flow(x, y, *plane_flow(p, q, r, t, w, x, y, fpx), f=fpx).params
    np.testing.assert_allclose(fm.vector_part(px, fpx), fm.vector_part(norm), rtol=1e-7)
    np.testing.assert_allclose(fm.tensor_part(px, fpx), fm.tensor_part(norm), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(fm.flow_invariants(px, fpx), fm.flow_invariants(norm), rtol=1e-6)
    # Parameters scale as u0 ~ f, A..D ~ 1, E, F ~ 1/f.
    scale = np.array([fpx, fpx, 1, 1, 1, 1, 1 / fpx, 1 / fpx])
    np.testing.assert_allclose(px.as_array(), norm.as_array() * scale, rtol=1e-6, atol=1e-9 * fpx)


def test_lie_algebra_of_the_representation():
    """Appendix E: generators from finite differences of T(exp(t e_k)); commutators and Casimir."""
    f = 2.5
    gens = fm.infinitesimal_generators(f)
    h = 1e-6
    for k in range(3):
        e = np.eye(3)[k]
        numeric = (fm.rotation_representation(fm.exp_so3(h * e), f)
                   - fm.rotation_representation(fm.exp_so3(-h * e), f)) / (2 * h)
        np.testing.assert_allclose(numeric, gens[k], atol=1e-6)
    A1, A2, A3 = gens
    np.testing.assert_allclose(A2 @ A3 - A3 @ A2, -A1, atol=1e-12)
    np.testing.assert_allclose(A3 @ A1 - A1 @ A3, -A2, atol=1e-12)
    np.testing.assert_allclose(A1 @ A2 - A2 @ A1, -A3, atol=1e-12)
    casimir = -(A1 @ A1 + A2 @ A2 + A3 @ A3)
    eig = np.sort(np.linalg.eigvals(casimir).real)
    np.testing.assert_allclose(eig, [2, 2, 2, 6, 6, 6, 6, 6], atol=1e-9)
    # The weight-1 eigenspace is exactly the flows with zero tensor part (rotations).
    vals, vecs = np.linalg.eig(casimir)
    for k in np.flatnonzero(np.isclose(vals.real, 2)):
        np.testing.assert_allclose(fm.tensor_part(vecs[:, k].real, f), 0, atol=1e-9)
    # Vector and tensor representations alone: Casimir 2 and 6 (E.4, E.8).
    vec_gens = [-fm.hat(np.eye(3)[k]) for k in range(3)]
    np.testing.assert_allclose(-sum(g @ g for g in vec_gens), 2 * np.eye(3), atol=1e-12)


def test_lemma_1_first_rows_against_generators():
    """(B.5): du0 = W3 v0 + f W2 A - f W1 B, dv0 = -W3 u0 + f W2 C - f W1 D (verified, not assumed)."""
    f = 1.7
    gens = fm.infinitesimal_generators(f)
    rng = np.random.default_rng(2)
    params = rng.normal(size=8)
    omega = rng.normal(size=3) * 1e-3
    delta = np.tensordot(omega, gens, axes=1) @ params
    u0, v0, A, B, C, D, E, F = params
    W1, W2, W3 = omega
    np.testing.assert_allclose(delta[0], W3 * v0 + f * W2 * A - f * W1 * B, rtol=1e-10)
    np.testing.assert_allclose(delta[1], -W3 * u0 + f * W2 * C - f * W1 * D, rtol=1e-10)
