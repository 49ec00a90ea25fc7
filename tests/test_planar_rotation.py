"""rotation_between (Kanatani Section VI): every case, against rotated geometry."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import flowmotion as fm
from tests.render import image_grid, plane_flow, random_plane_motion, random_rotation

seeds = st.integers(min_value=0, max_value=2**32 - 1)


def flow_from_parts(a, B, f=1.0):
    return fm.planar_flow_from_matrix(fm.hat(a) + B, f)





@given(seed=seeds)
@settings(max_examples=30, deadline=None)
def test_recovers_random_rotation_from_two_rendered_views(seed):
    rng = np.random.default_rng(seed)
    f = 500.0
    p, q, r, t, w = random_plane_motion(rng, tilt=0.4)
    R = random_rotation(rng, 0.5)
    x, y = image_grid(half=0.3, f=f)
    view1 = fm.fit_planar_flow(x, y, *plane_flow(p, q, r, t, w, x, y, f), f=f).params
    view2 = fm.fit_planar_flow(x, y, *plane_flow(p, q, r, t, w, x, y, f, R), f=f).params
    sols = fm.rotation_between(view1, view2, f)
    assert sols.kind == "unique" and sols.equivalent
    np.testing.assert_allclose(sols[0], R, atol=1e-6)


def test_four_frames_when_the_vector_part_vanishes():
    rng = np.random.default_rng(1)
    B = np.diag([0.3, -0.1, -0.2])
    Q = random_rotation(rng)
    B = Q @ B @ Q.T
    p1 = flow_from_parts(np.zeros(3), B)
    R = random_rotation(rng)
    p2 = fm.rotate_planar_flow(p1, R)
    sols = fm.rotation_between(p1, p2)
    assert sols.kind == "four" and len(sols) == 4
    assert np.all(sols.residuals < 1e-10)
    assert min(np.abs(S - R).max() for S in sols) < 1e-9


def _double_root_tensor(rng, axis):
    axis = axis / np.linalg.norm(axis)
    return 0.4 * (np.outer(axis, axis) - np.eye(3) / 3)


def test_double_principal_value_generic_vector_is_unique():
    rng = np.random.default_rng(2)
    e1 = rng.normal(size=3)
    B = _double_root_tensor(rng, e1)
    a = rng.normal(size=3)
    p1 = flow_from_parts(a, B)
    R = random_rotation(rng)
    p2 = fm.rotate_planar_flow(p1, R)
    sols = fm.rotation_between(p1, p2)
    assert sols.kind == "unique"
    np.testing.assert_allclose(sols[0], R, atol=1e-8)


def test_double_principal_value_vector_perpendicular_gives_two():
    rng = np.random.default_rng(3)
    e1 = rng.normal(size=3)
    e1 /= np.linalg.norm(e1)
    B = _double_root_tensor(rng, e1)
    a = np.cross(e1, rng.normal(size=3))
    p1 = flow_from_parts(a, B)
    R = random_rotation(rng)
    p2 = fm.rotate_planar_flow(p1, R)
    sols = fm.rotation_between(p1, p2)
    assert sols.kind == "two" and len(sols) == 2
    assert np.all(sols.residuals < 1e-9)
    assert min(np.abs(S - R).max() for S in sols) < 1e-8
    assert np.abs(sols[0] - sols[1]).max() > 0.1


def test_family_when_vector_parallel_to_axis_or_tensor_zero():
    rng = np.random.default_rng(4)
    e1 = rng.normal(size=3)
    e1 /= np.linalg.norm(e1)
    R = random_rotation(rng)
    for a, B in [(0.7 * e1, _double_root_tensor(rng, e1)), (rng.normal(size=3), np.zeros((3, 3)))]:
        p1 = flow_from_parts(a, B)
        p2 = fm.rotate_planar_flow(p1, R)
        sols = fm.rotation_between(p1, p2)
        assert sols.kind == "family" and sols.residuals[0] < 1e-9
        np.testing.assert_allclose(sols.axis, a / np.linalg.norm(a), atol=1e-9)
        # Every member of the family fits, and the true rotation is one of them.
        for angle in (0.3, -1.2, 2.5):
            member = fm.exp_so3(angle * sols.axis) @ sols[0]
            np.testing.assert_allclose(fm.rotate_planar_flow(p1, member).as_array(), p2.as_array(), atol=1e-9)
        rel = R @ sols[0].T  # = exp(theta hat(axis)) for some theta
        np.testing.assert_allclose(rel @ sols.axis, sols.axis, atol=1e-8)
    zero = fm.rotation_between(np.zeros(8), np.zeros(8))
    assert zero.kind == "any"


def test_non_equivalent_flows_are_reported():
    rng = np.random.default_rng(5)
    p1 = rng.normal(size=8)
    p2 = rng.normal(size=8)
    sols = fm.rotation_between(p1, p2)
    assert not sols.equivalent and sols.residuals[0] > 1e-3
