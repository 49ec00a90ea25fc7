"""The derotation pre-warp of the flow stage: correspondences against a known image warp,
and the derotated flow pass of the pipeline on a fast turn against ground truth."""

import csv

import numpy as np

import flowmotion as fm
from flowmotion.core.lie import exp_so3
from flowmotion.flow import create_flow
from flowmotion.io.camera import Camera, load_camera
from flowmotion.measure import rotation_prewarp
from flowmotion.pipeline import RunOptions, ground_truth_rates
from flowmotion.samples import Sampler, warp_second_frame
from flowmotion.synth import render_scene, texture, write_scene

W, H = 320, 240
K = np.array([[280.0, 0.0, 159.5], [0.0, 280.0, 119.5], [0.0, 0.0, 1.0]])


def rotated_pair(rotvec):
    """A textured frame and the frame a camera rotated by ``rotvec`` (camera axes) sees of an
    infinitely distant scene: pixel x of the first is pixel G x of the second, G = K R^T K^-1."""
    import cv2

    s1, s2 = np.meshgrid(np.linspace(0, 6, 3 * W), np.linspace(0, 4.5, 3 * H))
    big = (255 * texture(s1, s2, seed=3, scale=0.8)).astype(np.uint8)
    # Render both frames from the 3x texture (a large image plane) so no border is synthetic.
    S = np.array([[3.0, 0, W], [0, 3.0, H], [0, 0, 1]])  # frame pixel -> big-texture pixel
    G = K @ exp_so3(np.asarray(rotvec, float)).T @ np.linalg.inv(K)
    first = cv2.warpPerspective(big, S, (W, H), flags=cv2.INTER_AREA | cv2.WARP_INVERSE_MAP)
    second = cv2.warpPerspective(big, S @ np.linalg.inv(G), (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    return first, second, G


def endpoint_errors(samples, G):
    p = np.column_stack([samples.points, np.ones(len(samples))]) @ G.T
    truth = p[:, :2] / p[:, 2:3]
    return np.linalg.norm(samples.points + samples.displacement - truth, axis=1)


def samples_of(first, second, prewarp=None):
    """DIS-medium samples of a pair, checked against DIS-ultrafast's backward field."""
    flow, back = create_flow("dis-medium"), create_flow("dis-ultrafast")
    sampler = Sampler(W, H)
    if prewarp is None:
        return sampler.dense(first, flow(first, second), back(second, first), np.random.default_rng(0))
    warped, valid = warp_second_frame(second, prewarp)
    return sampler.dense(first, flow(first, warped), back(warped, first), np.random.default_rng(0),
                         prewarp=prewarp, valid=valid)


def test_prewarped_correspondences_follow_the_true_warp():
    rotvec = np.radians([2.0, 8.0, 3.0])  # a fast turn: about 40 px at the centre
    first, second, G = rotated_pair(rotvec)
    plain = samples_of(first, second)
    # The prediction is off by 0.5 deg about y (2.4 px): the flow measures the rest.
    H_pred = rotation_prewarp(Camera(K=K, dist=np.zeros(5), width=W, height=H), rotvec - np.radians([0, 0.5, 0]), 1.0)
    assert H_pred is not None
    warped = samples_of(first, second, H_pred)
    e_plain, e_warped = endpoint_errors(plain, G), endpoint_errors(warped, G)
    assert len(warped) > 0.5 * len(plain)
    # Measured (DIS-ultrafast forward-backward check): median 0.041 vs 0.071 px, 95th percentile
    # 0.138 vs 0.204 px, 99th 0.22 vs 0.33 px (with the older DIS-medium check: 0.041 / 0.155 px
    # warped, 0.081 / 0.334 px plain).
    assert np.median(e_warped) < 0.05, np.median(e_warped)
    assert np.percentile(e_warped, 95) < 0.15, np.percentile(e_warped, 95)
    assert np.median(e_warped) < 0.6 * np.median(e_plain), (np.median(e_warped), np.median(e_plain))
    assert np.percentile(e_warped, 99) < 0.7 * np.percentile(e_plain, 99)


def test_no_prewarp_for_small_or_missing_rotations():
    cam = Camera(K=K, dist=np.zeros(5), width=W, height=H)
    assert rotation_prewarp(cam, None, 0.1) is None
    assert rotation_prewarp(cam, np.full(3, np.nan), 0.1) is None
    assert rotation_prewarp(cam, np.radians([0, 1.0, 0]), 1.0, min_px=10.0) is None  # ~4.9 px
    H_ = rotation_prewarp(cam, np.radians([0, 3.0, 0]), 1.0, min_px=10.0)  # ~14.7 px
    assert H_ is not None
    # Sign: a camera turning right (+y, OpenCV axes) sees the scene move left.
    c = H_ @ np.array([K[0, 2], K[1, 2], 1.0])
    assert c[0] / c[2] < K[0, 2] - 10


def test_fast_turn_derotated_flow_pass(tmp_path):
    clip = render_scene("fast_turn", n_frames=16, size=(320, 240))
    paths = write_scene(clip, tmp_path / "clip")
    gt = ground_truth_rates(paths["groundtruth"], list(range(len(clip.times))), list(clip.times))
    results = {}
    for mode in ("auto", "off"):
        fm.run(paths["video"], tmp_path / mode, load_camera(paths["camera"]),
               RunOptions(recording=False, regions="none", prewarp=mode))
        rows = list(csv.DictReader(open(tmp_path / mode / "motion.csv")))
        ew, ev = [], []
        for r in rows:
            wg, vg = gt[int(r["frame"])]
            w = np.array([float(r[c]) for c in ("wx", "wy", "wz")])
            v = np.array([float(r[c]) for c in ("vx", "vy", "vz")])
            ew.append(np.degrees(np.linalg.norm(w - wg)) * float(r["dt"]))
            ev.append(np.degrees(np.arccos(np.clip(v @ vg, -1, 1))))
        results[mode] = (np.median(ew), np.nanmedian(ev), [int(r["flow_pass"]) for r in rows])
    omega_auto, heading_auto, passes = results["auto"]
    # 6 deg/frame of rotation against about 1 px of translational flow (the accuracy issue's
    # fast-turn targets: omega <= 0.1 deg/frame, heading <= 5 deg). The pilot estimate (from the
    # forward-backward check's backward field) decides the warp, and the one flow pass runs on
    # the derotated pair.
    assert sum(p == 2 for p in passes) >= 0.8 * len(passes)
    assert set(results["off"][2]) == {1}
    assert omega_auto < 0.02 and heading_auto < 5.0, results
    assert omega_auto < results["off"][0], results
