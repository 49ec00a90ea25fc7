"""The synthetic scenes themselves (not what the estimator makes of them): every scene renders,
the scenes of issue 13 (``rotation_planes``, ``noise``) are deterministic and are what they say."""

import numpy as np
import pytest

from flowmotion.core.evaluation import pair_rates
from flowmotion.io.groundtruth import read_ground_truth
from flowmotion.synth import (EXTRA_SCENES, NOISE_MEAN, NOISE_STD, SCENES, SUPERSAMPLE, noise_frame, render_scene,
                              write_scene)


@pytest.mark.parametrize("name", SCENES)
def test_every_scene_renders(name):
    clip = render_scene(name, n_frames=3, size=(48, 32))
    assert len(clip.frames) == 3 and clip.poses.shape == (3, 4, 4) and len(clip.moving_mask) == 3
    assert all(f.dtype == np.uint8 and f.shape == (32, 48) for f in clip.frames)
    assert all(m.shape == (32, 48) for m in clip.moving_mask)
    assert clip.description and np.allclose(clip.poses[:, 3], [0, 0, 0, 1])


@pytest.mark.parametrize("name", EXTRA_SCENES)
def test_the_car_scenes_show_a_car_sized_object_moving_on_its_own(name):
    """car_crossing / car_ahead (benchmarks/moving_objects.py): the car covers a large part of the
    view (a tenth to a third of the pixels) in most frames, and moves in the image unlike the street."""
    clip = render_scene(name, n_frames=30, size=(80, 60))
    share = np.array([m.mean() for m in clip.moving_mask])
    assert np.median(share) > 0.05 and share.max() < 0.6, share
    assert "car" in clip.description and name not in SCENES


@pytest.mark.parametrize("name", [s for s in SCENES if s not in SUPERSAMPLE])
def test_scenes_without_their_own_supersampling_cast_one_ray_per_pixel(name):
    default, one = render_scene(name, n_frames=2, size=(40, 30)), \
        render_scene(name, n_frames=2, size=(40, 30), supersample=1)
    assert all(np.array_equal(a, b) for a, b in zip(default.frames, one.frames))
    assert default.description == one.description


@pytest.mark.parametrize("name", ["rotation_planes", "noise"])
def test_new_scenes_are_deterministic(name):
    a = render_scene(name, n_frames=4, size=(64, 48))
    b = render_scene(name, n_frames=6, size=(64, 48))  # frame k does not depend on the clip's length
    assert all(np.array_equal(x, y) for x, y in zip(a.frames, b.frames))
    assert np.array_equal(a.poses, b.poses[:4])


def test_rotation_planes_is_a_pure_rotation_at_half_to_two_degrees_per_frame(tmp_path):
    clip = render_scene("rotation_planes", n_frames=90, size=(40, 30), supersample=1)
    paths = write_scene(clip, tmp_path / "rp")
    gt = read_ground_truth(paths["groundtruth"])
    assert len(gt) == 90 and np.ptp(gt.t, axis=0).max() < 1e-9  # the camera centre never moves
    omega, v = pair_rates(gt.R[:-1], gt.t[:-1], gt.R[1:], gt.t[1:], 1 / 30)
    deg_per_frame = np.degrees(np.linalg.norm(omega, axis=1)) / 30
    assert deg_per_frame.min() > 0.5 and deg_per_frame.max() < 2.0
    assert np.isnan(v).all()  # no translation direction
    # pan, tilt and roll all change: the optical axis turns in azimuth and elevation, and the
    # camera's x axis leaves the horizontal
    fwd, right = gt.R[:, :, 2], gt.R[:, :, 0]
    assert np.ptp(np.arctan2(fwd[:, 1], fwd[:, 0])) > np.radians(60)
    assert np.ptp(np.degrees(np.arcsin(fwd[:, 2]))) > 10 and np.degrees(np.abs(np.arcsin(right[:, 2]))).max() > 2


def test_rotation_planes_sees_several_depths_and_textures():
    clip = render_scene("rotation_planes", n_frames=2, size=(160, 120), supersample=1)
    from flowmotion.synth import _pixel_rays, _scene_definition

    planes, _, path, _ = _scene_definition("rotation_planes")
    R, c = path(0.0)
    rays = _pixel_rays(clip.camera) @ R.T
    depth = np.full(rays.shape[:2], np.inf)
    for pl in planes:
        n = np.cross(pl.e1, pl.e2)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((pl.origin - c) @ n) / (rays @ n)
        P = c + t[..., None] * rays - pl.origin
        hit = (t > 0) & (np.abs(P @ pl.e1) <= pl.half1) & (np.abs(P @ pl.e2) <= pl.half2)
        depth = np.where(hit & (t < depth), t, depth)  # z-depth: rays are (x, y, 1) in camera axes
    assert np.isfinite(depth).all()
    near, mid, far = (depth < 2.5).mean(), ((depth > 2.5) & (depth < 8)).mean(), (depth > 8).mean()
    assert min(near, mid, far) > 0.05, (near, mid, far)
    img = clip.frames[0].astype(float)
    assert img.std() > 30  # sharp-edged, contrasty patterns
    local = np.abs(np.diff(img, axis=1))
    assert (local > 60).mean() > 0.005 and np.percentile(local, 20) < 8  # hard edges and flat patches


def test_rotation_planes_renders_at_640x480_and_supersampling_averages_subpixel_rays():
    big = render_scene("rotation_planes", n_frames=1, size=(640, 480), supersample=1)
    small = render_scene("rotation_planes", n_frames=1, size=(320, 240), supersample=2)
    assert big.frames[0].shape == (480, 640) and np.isclose(big.K[0, 0], 2 * small.K[0, 0])
    # with principal points at (W - 1) / 2, the 2x2 rays of a 320x240 pixel are the centres of
    # the four 640x480 pixels it covers: the average of those (each quantized) within a level
    block = big.frames[0].astype(float).reshape(240, 2, 320, 2).mean(axis=(1, 3))
    assert np.abs(block - small.frames[0]).max() <= 1.0
    assert "2x2 rays per pixel" in small.description
    default = render_scene("rotation_planes", n_frames=1, size=(64, 48))
    assert f"{SUPERSAMPLE['rotation_planes']}x{SUPERSAMPLE['rotation_planes']} rays" in default.description


def test_noise_is_dark_new_every_frame_and_nothing_moves(tmp_path):
    clip = render_scene("noise", n_frames=5, size=(160, 120))
    frames = np.array(clip.frames, float)
    assert 20 <= frames.mean() <= 40 and all(5 <= f.std() <= 15 for f in frames)
    assert abs(frames.mean() - NOISE_MEAN) < 1 and abs(frames.std() - NOISE_STD) < 1
    z = (frames - frames.mean(axis=(1, 2), keepdims=True)) / frames.std(axis=(1, 2), keepdims=True)
    for a, b in zip(z[:-1], z[1:]):
        # uncorrelated with the next frame at every shift up to 3 px (no motion to find)
        for dy in range(-3, 4):
            for dx in range(-3, 4):
                sa = a[max(dy, 0):120 + min(dy, 0), max(dx, 0):160 + min(dx, 0)]
                sb = b[max(-dy, 0):120 + min(-dy, 0), max(-dx, 0):160 + min(-dx, 0)]
                assert abs(np.mean(sa * sb)) < 0.05, (dx, dy)
    assert np.mean(z[0][:, 1:] * z[0][:, :-1]) > 0.1  # within a frame, neighbours are correlated (demosaicing)
    assert np.array_equal(clip.frames[2], noise_frame(2, 160, 120))
    paths = write_scene(clip, tmp_path / "noise")
    gt = read_ground_truth(paths["groundtruth"])
    assert len(gt) == 5 and np.allclose(gt.R, np.eye(3)) and np.allclose(gt.t, 0)
    import json

    camera = json.loads(open(paths["camera"]).read())
    assert camera["scene"] == "noise" and camera["width"] == 160 and camera["fps"] == 30.0


def test_supersample_is_checked():
    from flowmotion.errors import OptionsError

    with pytest.raises(OptionsError, match="supersample"):
        render_scene("rotation_planes", n_frames=2, size=(32, 32), supersample=0)


def test_a_scene_s_size_and_timing_are_checked_naming_them():
    from flowmotion.errors import OptionsError

    for change, error, message in ((dict(size=(64.5, 48)), TypeError, "size must be an integer"),
                                   (dict(size=(True, 48)), TypeError, "size"),
                                   (dict(size=(0, 48)), OptionsError, "size must be an integer >= 16"),
                                   (dict(size="64x48"), OptionsError, "size must be .width, height."),
                                   (dict(n_frames=0), OptionsError, "n_frames must be an integer >= 1"),
                                   (dict(n_frames=2.5), TypeError, "n_frames"),
                                   (dict(fps=0), OptionsError, "fps must be a finite number > 0"),
                                   (dict(fps=float("nan")), OptionsError, "fps")):
        with pytest.raises(error, match=message):
            render_scene("pan", **{"n_frames": 2, "size": (32, 24), **change})
