"""The focal length from the clip (flowmotion.core.self_calibration, flowmotion.calibrate):
rendered geometry projected at a known focal length, then estimated back."""

from __future__ import annotations

import numpy as np
import pytest

from flowmotion.calibrate import calibration_pair
from flowmotion.core.lie import exp_so3
from flowmotion.core.self_calibration import (CalibrationPair, estimate_focal, focal_profiles, ray_residuals,
                                              refine_pair_motions)

W, H = 640, 480
CENTRE = np.array([(W - 1) / 2, (H - 1) / 2])


def focal_of(hfov_deg: float, width: int = W) -> float:
    return 0.5 * width / np.tan(np.radians(hfov_deg) / 2)


def project(points: np.ndarray, f: float) -> np.ndarray:
    return f * points[:, :2] / points[:, 2:3]


def rendered_pair(rng, f, rotvec, translation, n=250, noise_px=0.2, depth=(2.0, 12.0)):
    """Points of a random scene seen by two cameras ``X_2 = R X_1 + t``; pixels of both views
    (image coordinates), inside both images, with Gaussian noise."""
    rays = np.c_[rng.uniform(-W / 2, W / 2, 4 * n) / f, rng.uniform(-H / 2, H / 2, 4 * n) / f, np.ones(4 * n)]
    X1 = rays * rng.uniform(*depth, 4 * n)[:, None]
    X2 = X1 @ exp_so3(np.asarray(rotvec, float)).T + np.asarray(translation, float)
    x1, x2 = project(X1, f), project(X2, f)
    inside = (X2[:, 2] > 0.1) & np.all(np.abs(x2) < [W / 2, H / 2], axis=1)
    x1, x2 = x1[inside][:n], x2[inside][:n]
    x1 = x1 + rng.normal(0, noise_px, x1.shape)
    x2 = x2 + rng.normal(0, noise_px, x2.shape)
    return x1 + CENTRE, x2 + CENTRE


def clip_pairs(rng, f, motions, **kw):
    pairs = []
    for k, (rotvec, t) in enumerate(motions):
        x1, x2 = rendered_pair(rng, f, rotvec, t, **kw)
        pair = calibration_pair(2 * k, 2 * k + 1, x1.astype(np.float32), x2.astype(np.float32), CENTRE)
        assert pair is not None
        pairs.append(pair)
    return pairs


def turning_motions(rng, n=10, angle_deg=8.0, translation=0.0):
    out = []
    for _ in range(n):
        axis = np.r_[rng.normal(size=2), 0.3 * rng.normal()]
        rotvec = np.radians(angle_deg) * axis / np.linalg.norm(axis)
        t = translation * np.r_[rng.normal(size=2) * 0.5, -1.0]
        out.append((rotvec, t))
    return out


# ------------------------------------------------------------------ the residual
def test_ray_residuals_vanish_for_exact_points_and_measure_the_epipolar_distance():
    rng = np.random.default_rng(1)
    f = focal_of(70)
    rotvec, t = np.array([0.02, -0.05, 0.01]), np.array([0.3, -0.1, -1.0])
    x1, x2 = rendered_pair(rng, f, rotvec, t, noise_px=0.0)
    u1, u2 = x1 - CENTRE, x2 - CENTRE
    res = ray_residuals(rotvec[None], t[None], [f], u1[None], u2[None])[0]
    assert np.abs(res).max() < 1e-8
    # moved across the epipolar line by d: the first component is d (the distance to the line)
    Kinv = np.diag([1 / f, 1 / f, 1.0])
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = Kinv.T @ tx @ exp_so3(rotvec) @ Kinv
    line = np.c_[u1, np.ones(len(u1))] @ F.T
    normal = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    moved = u2 + 0.7 * normal
    res = ray_residuals(rotvec[None], t[None], [f], u1[None], moved[None])[0]
    assert np.allclose(np.abs(res[:, 0]), 0.7, atol=1e-6)
    assert np.abs(res[:, 1]).max() < 1e-8


def test_a_point_that_would_need_a_negative_depth_is_penalised_along_its_line():
    f = focal_of(60)
    u1 = np.array([[50.0, -20.0]])
    rotvec, t = np.zeros(3), np.array([0.0, 0.0, -1.0])  # forward: points move away from the centre
    inward = u1 * 0.9  # towards the epipole: a negative depth
    outward = u1 * 1.1
    r_in = ray_residuals(rotvec[None], t[None], [f], u1[None], inward[None])[0, 0]
    r_out = ray_residuals(rotvec[None], t[None], [f], u1[None], outward[None])[0, 0]
    assert abs(r_in[1]) == pytest.approx(np.linalg.norm(u1) * 0.1, rel=1e-9) and abs(r_in[0]) < 1e-9
    assert np.abs(r_out).max() < 1e-9


def test_rotation_only_residual_is_the_whole_distance_from_the_point_at_infinity():
    f = focal_of(60)
    rng = np.random.default_rng(2)
    u1 = rng.uniform(-200, 200, (30, 2))
    rotvec = np.array([0.03, 0.05, -0.02])
    x = np.c_[u1 / f, np.ones(len(u1))] @ exp_so3(rotvec).T
    u2 = f * x[:, :2] / x[:, 2:]
    shift = np.array([0.4, -0.3])
    res = ray_residuals(rotvec[None], np.array([[0, 0, 1.0]]), [f], u1[None], (u2 + shift)[None],
                        rotation_only=[True])[0]
    assert np.allclose(res, shift, atol=1e-9)


def test_the_compiled_fit_follows_the_numpy_reference():
    rng = np.random.default_rng(3)
    f = focal_of(70)
    pairs = clip_pairs(rng, f, turning_motions(rng, n=4, translation=0.1))
    grid = f * np.exp(np.linspace(-0.2, 0.2, 5))
    compiled = focal_profiles(pairs, grid, rotation_only=[True, False, True, False])
    reference = focal_profiles(pairs, grid, rotation_only=[True, False, True, False], compiled=False)
    assert np.allclose(compiled.cost, reference.cost, rtol=1e-6, atol=1e-6)
    assert np.allclose(compiled.rotation_rad, reference.rotation_rad, atol=1e-6)


def test_refine_pair_motions_recovers_the_motion_from_a_perturbed_start():
    rng = np.random.default_rng(4)
    f = focal_of(60)
    rotvec, t = np.array([0.05, -0.08, 0.02]), np.array([0.5, 0.2, -1.0])
    x1, x2 = rendered_pair(rng, f, rotvec, t, noise_px=0.1)
    u1, u2 = x1 - CENTRE, x2 - CENTRE
    rot, trans, cost = refine_pair_motions((rotvec + 0.01)[None], (t + [0.2, -0.1, 0])[None], [f], u1[None], u2[None],
                                           np.ones((1, len(u1)), bool), [0.1])
    assert np.abs(rot[0] - rotvec).max() < 2e-3
    assert np.degrees(np.arccos(np.clip(trans[0] @ (t / np.linalg.norm(t)), -1, 1))) < 1.0


# ------------------------------------------------------------------ the estimate
@pytest.mark.parametrize("hfov", [40, 60, 90, 120])
def test_pure_rotation_gives_f_within_one_percent_at_every_field_of_view(hfov):
    rng = np.random.default_rng(hfov)
    f = focal_of(hfov)
    est = estimate_focal(clip_pairs(rng, f, turning_motions(rng, angle_deg=0.06 * hfov + 2)), W)
    assert est.observable, est.reason
    assert abs(est.focal_px / f - 1) < 0.01
    assert abs(est.focal_px - f) < 3 * est.sigma_px
    assert est.n_informative == 10


@pytest.mark.parametrize("hfov", [50, 80])
def test_rotation_with_translation_gives_f_within_two_percent(hfov):
    rng = np.random.default_rng(10 + hfov)
    f = focal_of(hfov)
    est = estimate_focal(clip_pairs(rng, f, turning_motions(rng, n=12, angle_deg=6, translation=0.3)), W)
    assert est.observable, est.reason
    assert abs(est.focal_px / f - 1) < 0.02
    assert abs(est.focal_px - f) < 3 * est.sigma_px


def test_pure_translation_is_not_observable():
    rng = np.random.default_rng(5)
    f = focal_of(60)
    motions = [(np.zeros(3), np.r_[rng.normal(size=2) * 0.5, -1.0] * 0.4) for _ in range(10)]
    est = estimate_focal(clip_pairs(rng, f, motions), W)
    assert not est.observable
    assert np.isnan(est.focal_px) and np.isnan(est.sigma_px)
    assert est.reason


def test_rotation_about_the_optical_axis_alone_is_not_observable():
    rng = np.random.default_rng(6)
    f = focal_of(60)
    motions = [(np.array([0, 0, np.radians(8)]) * rng.choice([-1, 1]), np.zeros(3)) for _ in range(10)]
    est = estimate_focal(clip_pairs(rng, f, motions), W)
    assert not est.observable and "turn enough" in est.reason


def test_no_pairs_and_too_few_pairs_are_said():
    assert estimate_focal([], W).reason == "no frame pair moves"
    rng = np.random.default_rng(7)
    f = focal_of(60)
    est = estimate_focal(clip_pairs(rng, f, turning_motions(rng, n=3)), W)
    assert not est.observable and "fewer than the 5 needed" in est.reason


def test_the_convergence_ends_at_the_estimate():
    rng = np.random.default_rng(8)
    f = focal_of(60)
    est = estimate_focal(clip_pairs(rng, f, turning_motions(rng, n=8)), W)
    assert est.running_px[-1] == pytest.approx(est.focal_px)
    assert np.all(np.isnan(est.running_px[:2]))
    assert np.all(np.isfinite(est.pair_focal_px))


def test_calibration_pair_refuses_too_few_points_and_checks_shapes():
    assert calibration_pair(0, 1, np.zeros((5, 2), np.float32), np.zeros((5, 2), np.float32), CENTRE) is None
    with pytest.raises(ValueError, match="both be"):
        CalibrationPair(0, 1, np.zeros((5, 2)), np.zeros((4, 2)), np.eye(3), None, 0.1)
    with pytest.raises(ValueError, match="noise_px"):
        CalibrationPair(0, 1, np.zeros((5, 2)), np.zeros((5, 2)), np.eye(3), None, 0.0)


def test_pairs_that_disagree_are_not_observable_and_never_a_small_sigma():
    """Half the windows of another focal length (a moving object, a zoom): refused, not pooled."""
    rng = np.random.default_rng(9)
    f = focal_of(60)
    pairs = clip_pairs(rng, f, turning_motions(rng, n=4)) + clip_pairs(rng, 1.6 * f, turning_motions(rng, n=4))
    est = estimate_focal(pairs, W)
    assert not est.observable and "disagree" in est.reason
    assert np.isnan(est.focal_px)


def test_sigma_covers_the_spread_of_the_pairs_own_minima():
    rng = np.random.default_rng(11)
    f = focal_of(60)
    # each window at its own focal length, spread by 6 %: the pooled sigma must say it
    pairs = []
    for k in range(8):
        pairs += clip_pairs(rng, f * np.exp(rng.normal(0, 0.06)), turning_motions(rng, n=1))
    est = estimate_focal(pairs, W)
    assert est.observable, est.reason
    own = est.pair_focal_px[np.isfinite(est.pair_focal_px)]
    spread = 1.4826 * np.median(np.abs(np.log(own) - np.median(np.log(own)))) / np.sqrt(len(own))
    assert est.sigma_px >= 0.99 * spread * est.focal_px
    assert est.sigma_px > 0.015 * est.focal_px
    # each pair's own minimum is interpolated, not a grid node
    grid = est.profile.focal_px
    assert not np.any(np.isclose(own[:, None], grid[None, :], rtol=1e-9).any(axis=1) & (np.ptp(own) > 0))
