"""planar_motion_from_flow (Kanatani Appendix H, corrected) against rendered planes."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import flowmotion as fm
from tests.render import image_grid, plane_flow, random_plane_motion

seeds = st.integers(min_value=0, max_value=2**32 - 1)


def matching(sols, p, q, t_over_r, w, atol):
    return [s for s in sols if np.allclose([s.p, s.q], [p, q], atol=atol)
            and np.allclose(s.translation, t_over_r, atol=atol) and np.allclose(s.rotation, w, atol=atol)]


@pytest.mark.parametrize("f", [1.0, 450.0])
@given(seed=seeds)
@settings(max_examples=40, deadline=None)
def test_one_of_two_solutions_is_the_rendered_plane(f, seed):
    rng = np.random.default_rng(seed)
    p, q, r, t, w = random_plane_motion(rng)
    x, y = image_grid(f=f)
    params = fm.fit_planar_flow(x, y, *plane_flow(p, q, r, t, w, x, y, f), f=f).params
    sols = fm.planar_motion_from_flow(params, f)
    assert sols.status == "ok" and len(sols) == 2
    assert len(matching(sols, p, q, t / r, w, atol=1e-5)) == 1
    # Both interpretations reproduce the flow, and share the translation (footnote 8).
    for s in sols:
        np.testing.assert_allclose(s.flow(f).as_array(), params.as_array(),
                                   atol=1e-7 * np.abs(params.as_array()).max())
    np.testing.assert_allclose(sols[0].translation, sols[1].translation, atol=1e-9)
    # The depth rate c/r is the middle root of the cubic (H.3).
    np.testing.assert_allclose(sols.cubic_roots[1], t[2] / r, atol=1e-6)


def test_transcribed_h4_gives_the_mirrored_gradient():
    """With the transcription's P = (L +- sqrt(.))/alpha, neither solution has the true (p, q)."""
    p, q, r, t, w = 0.3, -0.2, 3.0, np.array([0.2, -0.1, 0.5]), np.array([0.1, 0.2, -0.3])
    params = fm.planar_flow_from_motion(p, q, r, t, w)
    sols = fm.planar_motion_from_flow(params)
    B = fm.tensor_part(params)
    S = (B[0, 0] - B[1, 1]) + 2j * B[0, 1]
    L = B[2, 0] + 1j * B[2, 1]
    alpha = sols.cubic_roots[1]
    root = np.sqrt(L * L - alpha * S + 0j)
    transcribed = [(L + s * root) / alpha for s in (1, -1)]
    assert min(abs(P - (p + 1j * q)) for P in transcribed) > 0.1
    assert min(abs(P + (p + 1j * q)) for P in transcribed) < 1e-9
    assert len(matching(sols, p, q, t / r, w, atol=1e-9)) == 1


def test_vector_part_shift_7_5_and_7_6():
    rng = np.random.default_rng(8)
    params = fm.planar_flow_from_motion(*random_plane_motion(rng))
    orbit = rng.normal(size=3)  # scene orbiting the lens centre: adds hat(orbit) to C
    shifted = fm.planar_flow_from_matrix(fm.flow_matrix(params) + fm.hat(orbit))
    base = fm.planar_motion_from_flow(params)
    moved = fm.planar_motion_from_flow(shifted)
    for s0 in base:
        s1 = min(moved, key=lambda s: abs(s.p - s0.p) + abs(s.q - s0.q))
        np.testing.assert_allclose([s1.p, s1.q], [s0.p, s0.q], atol=1e-9)
        np.testing.assert_allclose(s1.translation, s0.translation + [orbit[1], -orbit[0], 0], atol=1e-9)
        np.testing.assert_allclose(s1.rotation, s0.rotation + orbit, atol=1e-9)


def test_degenerate_cases_are_reported():
    # Zero tensor part: pure rotation about the lens centre.
    rot = fm.rotation_flow([0.1, -0.2, 0.05])
    sols = fm.planar_motion_from_flow(rot)
    assert sols.status == "zero_tensor" and len(sols) == 1 and np.isnan(sols[0].p)
    np.testing.assert_allclose(sols[0].rotation, [-0.1, 0.2, -0.05])
    # Lens centre translating along the plane normal: the two interpretations coincide.
    # (The translation (a, b, c) is the reference point's: add w x (0, 0, r).)
    p, q, r, w = 0.2, -0.3, 2.0, np.array([0.1, 0.2, 0.3])
    normal = np.array([-p, -q, 1.0])
    t = 0.7 * normal + np.cross(w, [0.0, 0.0, r])
    sols = fm.planar_motion_from_flow(fm.planar_flow_from_motion(p, q, r, t, w))
    assert sols.status == "coincident" and len(sols) == 1
    assert np.allclose([sols[0].p, sols[0].q], [p, q], atol=1e-6)
    # No motion in depth at the reference point: one interpretation is at infinity.
    sols = fm.planar_motion_from_flow(fm.planar_flow_from_motion(0.1, 0.2, 2.0, [0.3, -0.2, 0.0], [0.1, 0.0, 0.2]))
    assert sols.status == "one_at_infinity" and len(sols) == 1
    assert np.allclose([sols[0].p, sols[0].q], [0.1, 0.2], atol=1e-9)
    with pytest.raises(ValueError):
        fm.planar_motion_from_flow(np.full(8, np.nan))


def test_noisy_fit_end_to_end():
    """Fit noisy rendered flow in pixels, recover the plane: errors scale with the noise."""
    rng = np.random.default_rng(9)
    fpx = 500.0
    p, q, r, t, w = 0.25, -0.15, 4.0, np.array([0.4, 0.2, -0.8]), np.array([0.05, -0.1, 0.2])
    x, y = image_grid(n=20, half=0.5, f=fpx)
    u, v = plane_flow(p, q, r, t, w, x, y, fpx)
    u += rng.normal(size=u.size) * 0.2
    v += rng.normal(size=v.size) * 0.2
    fit = fm.fit_planar_flow(x, y, u, v, f=fpx, robust="tukey")
    sols = fm.planar_motion_from_flow(fit.params, fpx)
    best = min(sols, key=lambda s: np.linalg.norm(s.rotation - w))
    assert abs(best.p - p) < 0.02 and abs(best.q - q) < 0.02
    np.testing.assert_allclose(best.translation, t / r, atol=2e-3)
    np.testing.assert_allclose(best.rotation, w, atol=2e-3)
