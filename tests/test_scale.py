"""Relative scale between consecutive pairs (flowmotion.core.scale, the tracker's chain):
against projected geometry, then through the pipeline on the speed-change render."""

from __future__ import annotations

import numpy as np
import pytest

from flowmotion.core.lie import exp_so3
from flowmotion.core.scale import (MIN_SHARED_CELLS, PairStructure, StructureOptions, StructureSolution, cell_log_medians,
                                   pair_structure, step_ratio,
                                   triangulate_depths, weighted_median)

F, W, H = 300.0, 640, 480
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])


def _project(X):
    return X[:, :2] / X[:, 2:]


def _pixels(x):
    return x * F + [W / 2, H / 2]


def _scene(rng, n=3000):
    """Points of a room-like scene seen from the origin, 2-12 m away, inside the view."""
    x = rng.uniform(-0.95, 0.95, n) * (W / 2) / F
    y = rng.uniform(-0.95, 0.95, n) * (H / 2) / F
    z = rng.uniform(2.0, 12.0, n)
    return np.column_stack([x * z, y * z, z])


def _motion(omega, t):
    """(R, t) of the second camera in the first one's axes; points map as X2 = R^T (X1 - t)."""
    return exp_so3(np.asarray(omega, float)), np.asarray(t, float)


def test_triangulation_is_exact_on_projected_points():
    rng = np.random.default_rng(1)
    X1 = _scene(rng)
    R, t = _motion([0.02, -0.05, 0.01], [0.3, -0.05, 0.9])
    X2 = (X1 - t) @ R  # R^T (X - t), row-wise
    L = np.linalg.norm(t)
    z1, z2, parallax = triangulate_depths(_project(X1), _project(X2), R, t / L)
    np.testing.assert_allclose(z1 * L, X1[:, 2], rtol=1e-9)
    np.testing.assert_allclose(z2 * L, X2[:, 2], rtol=1e-9)
    assert np.all(parallax > 0)


def test_triangulation_refuses_what_has_no_depth():
    x = np.array([[0.1, 0.2], [0.0, 0.0]])
    # A pure rotation: the derotated rays coincide, nothing to triangulate.
    R = exp_so3([0.0, 0.1, 0.0])
    x2 = _project(np.column_stack([x, np.ones(2)]) @ R)
    z1, z2, parallax = triangulate_depths(x, x2, R, [1.0, 0.0, 0.0])
    assert np.all(np.isnan(z1)) and np.all(np.isnan(z2)) and np.allclose(parallax, 0, atol=1e-7)
    # A point behind the second camera (it moved past it) has no positive depth there.
    X = np.array([[0.0, 0.1, 0.5]])
    z1, z2, _ = triangulate_depths(_project(X), _project(X - [0.0, 0.0, 1.0]), np.eye(3), [0.0, 0.0, 1.0])
    assert np.isnan(z1[0]) and np.isnan(z2[0])
    with pytest.raises(ValueError, match="shape"):
        triangulate_depths(np.zeros((3, 2)), np.zeros((4, 2)), np.eye(3), [0, 0, 1.0])


def test_cell_medians_and_weighted_median():
    pts = np.array([[1.0, 1.0], [2.0, 2.0], [3.0, 1.0], [25.0, 1.0], [-1.0, 0.0]])
    vals = np.array([1.0, np.e, np.e ** 2, 5.0, 7.0])
    cells, logs, counts, parallax = cell_log_medians(pts, vals, 10, 4, parallax_px=np.array([1, 2, 3, 4, 5.0]))
    assert cells.tolist() == [0, 2] and counts.tolist() == [3, 1]  # the negative position is left out
    np.testing.assert_allclose(logs, [1.0, np.log(5.0)], rtol=1e-6)
    np.testing.assert_allclose(parallax, [2.0, 4.0])
    assert weighted_median([1.0, 2.0, 10.0], [1, 1, 1]) == 2.0
    assert weighted_median([1.0, 2.0, 10.0], [1, 1, 5]) == 10.0
    assert weighted_median([1.0, 3.0], [1, 1]) == 2.0


def _structures(speed_ratio, rng, omega=(0.01, 0.03, -0.005), noise_px=0.0):
    """Structures of pairs 0 -> 1 and 1 -> 2 of a camera stepping forward and sideways, the
    second step ``speed_ratio`` times the first, flow samples on each first frame's grid."""
    R_a, t_a = _motion(omega, [0.2, 0.0, 0.6])
    R_b, t_b = _motion(omega, np.array([0.25, 0.02, 0.55]) * speed_ratio / np.linalg.norm([0.25, 0.02, 0.55])
                       * np.linalg.norm([0.2, 0.0, 0.6]))
    world = _scene(rng, 20000) * 2.0  # camera 0's axes
    out = []
    for k, (R, t, X) in enumerate(((R_a, t_a, world), (R_b, t_b, None))):
        if X is None:  # the points in camera 1's axes
            X = (world - t_a) @ R_a
        X = X[X[:, 2] > 0.5]
        X2 = (X - t) @ R
        x1, x2 = _project(X), _project(X2)
        p1, p2 = _pixels(x1), _pixels(x2)
        inside = (p1 >= 0).all(1) & (p1 < [W, H]).all(1) & (p2 >= 0).all(1) & (p2 < [W, H]).all(1) & (X2[:, 2] > 0)
        p1, p2, x1, x2 = p1[inside][:2000], p2[inside][:2000], x1[inside][:2000], x2[inside][:2000]
        if noise_px:
            p2 = p2 + rng.normal(0, noise_px, p2.shape)
            x2 = (p2 - [W / 2, H / 2]) / F
        out.append((pair_structure(p1, p2 - p1, x1, x2, StructureSolution(R, t / np.linalg.norm(t)), F, (W, H)), np.linalg.norm(t)))
    return out


@pytest.mark.parametrize("speed_ratio", [0.5, 1.0, 1.7])
def test_step_ratio_is_the_ratio_of_the_step_lengths(speed_ratio):
    rng = np.random.default_rng(2)
    (a, La), (b, Lb) = _structures(speed_ratio, rng)
    r = step_ratio(a, b)
    assert r.n_cells >= MIN_SHARED_CELLS
    assert r.ratio == pytest.approx(Lb / La, rel=0.01)
    (a, La), (b, Lb) = _structures(speed_ratio, rng, noise_px=0.2)
    r = step_ratio(a, b)
    assert abs(np.log(r.ratio / (Lb / La))) < 3 * r.log_sigma + 0.01  # its sigma means what it says


def _empty(cell_px=10, columns=64):
    cells, values = np.zeros(0, np.int32), np.zeros(0, np.float32)
    return PairStructure(cell_px, columns, cells, values, cells, values, values, values, 0)


def test_step_ratio_refuses_without_shared_cells():
    r = step_ratio(_empty(), _empty())
    assert np.isnan(r.ratio) and "fewer than" in r.message
    with pytest.raises(ValueError, match="cell grids"):
        step_ratio(_empty(), _empty(12, 54))


def test_depths_carried_through_a_rotation_give_the_ratio_across_it():
    """A pause to turn between two steps: the first step's depths, carried through the turn's
    rotation (transported), against the third pair's give the ratio of the two steps."""
    from flowmotion.core.scale import cell_centres_px, rotation_transport, transported

    rng = np.random.default_rng(4)
    world = _scene(rng, 40000) * 2.0
    t_a = np.array([0.2, 0.0, 0.6])
    R_turn = exp_so3([0.0, 0.04, 0.01])
    t_c = np.array([0.1, 0.02, 0.45])

    def structure(X, R, t):
        X = X[X[:, 2] > 0.5]
        X2 = (X - t) @ R
        p1, p2 = _pixels(_project(X)), _pixels(_project(X2))
        inside = (p1 >= 0).all(1) & (p1 < [W, H]).all(1) & (p2 >= 0).all(1) & (p2 < [W, H]).all(1) & (X2[:, 2] > 0)
        p1, p2 = p1[inside][:2000], p2[inside][:2000]
        return pair_structure(p1, p2 - p1, _project(X[inside][:2000]), _project(X2[inside][:2000]),
                              StructureSolution(R, t / np.linalg.norm(t)), F, (W, H))

    a = structure(world, np.eye(3), t_a)
    X1 = world - t_a  # camera 1's axes (no rotation in pair a)
    X2 = X1 @ R_turn  # camera 2's, after the turn
    c = structure(X2, np.eye(3), t_c)
    centres = (cell_centres_px(W, H) - [W / 2, H / 2]) / F
    carried = transported(a, rotation_transport(centres, R_turn, _pixels, (W, H)))
    r = step_ratio(carried, c)
    assert r.n_cells >= MIN_SHARED_CELLS
    assert r.ratio == pytest.approx(np.linalg.norm(t_c) / np.linalg.norm(t_a), rel=0.02)


def test_bad_input_is_refused_with_a_reason():
    pts = np.full((5, 2), 10.0)
    x = np.zeros((5, 2))
    ok = dict(points_px=pts, displacement_px=pts * 0, x1=x, x2=x - [0.01, 0.0], solution=StructureSolution(np.eye(3), [1.0, 0, 0]),
              focal_px=F, image_size=(W, H))
    for change, message in (({"image_size": (0, 0)}, "image_size"), ({"x2": np.zeros((4, 2))}, "x2"),
                            ({"solution": StructureSolution(np.eye(3), [1.0, 0, 0], np.ones(3, bool))}, "solution.inliers must have shape"),
                            ({"focal_px": 0.0}, "focal_px")):
        with pytest.raises(ValueError, match=message):
            pair_structure(**{**ok, **change})
    with pytest.raises(ValueError, match="cells"):
        StructureOptions(cells=0)
    with pytest.raises(ValueError, match="rotation_sigma_px"):
        StructureSolution(np.eye(3), [1.0, 0, 0], rotation_sigma_px=-1.0)
    for rotation, heading, inliers, error, message in (
            (np.full((3, 3), np.nan), [1.0, 0, 0], None, ValueError, "rotation must be a finite 3x3"),
            (np.eye(3), [0.0, 0, 0], None, ValueError, "heading must be a unit 3-vector"),
            (np.eye(3), [1.0, 0, 0], np.ones(5), TypeError, "inliers must be a 1-D boolean")):
        with pytest.raises(error, match=message):
            StructureSolution(rotation, heading, inliers)
    with pytest.raises(TypeError, match="cells must be an integer"):
        StructureOptions(cells=2.9)
    with pytest.raises(TypeError, match="image_size must be"):
        pair_structure(**{**ok, "image_size": 320})
    with pytest.raises(TypeError, match="StructureSolution"):
        pair_structure(**{**ok, "solution": (np.eye(3), [1.0, 0, 0])})
    # samples outside the image give no depth, and are not counted as if they did
    assert pair_structure(**{**ok, "points_px": pts - 100}).n_samples == 0
    # nor do samples below the parallax the options ask for
    assert pair_structure(**ok).n_samples == 5
    assert pair_structure(**{**ok, "options": StructureOptions(min_parallax_px=1e6)}).n_samples == 0
    with pytest.raises(TypeError, match="PairStructure"):
        step_ratio(None, _empty())
    with pytest.raises(ValueError, match="min_cells"):
        step_ratio(_empty(), _empty(), min_cells=0)
    with pytest.raises(ValueError, match="non-zero length"):
        weighted_median([], [])
    with pytest.raises(ValueError, match="weights"):
        weighted_median([1.0, 2.0], [0.0, 0.0])
