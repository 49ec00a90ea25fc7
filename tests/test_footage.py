"""Footage as users bring it (issue 14): rotation-tagged MP4s, variable frame rates, fisheye
lenses, camera models turned by quarter turns. Every clip is rendered with known motion and
the estimates are compared with its ground truth."""

import csv
import json
import shutil

import numpy as np
import pytest

from flowmotion.io.camera import Camera, load_camera, quarter_turn_matrix
from flowmotion.io.video import SourceSpec, open_source, probe_source, snap_to_frame_grid
from flowmotion.io.writers import read_tum
from flowmotion.pipeline import RunOptions, ground_truth_rates, run
from flowmotion.synth import render_scene, tag_mp4_rotation, write_scene

N_FRAMES = 40


def _rows(out_dir):
    with open(out_dir / "motion.csv") as fh:
        return list(csv.DictReader(fh))


def _omega(rows) -> np.ndarray:
    return np.array([[float(r[k]) for k in ("wx", "wy", "wz")] for r in rows])


def _omega_errors(out_dir, gt_path, axes=np.eye(3)) -> np.ndarray:
    """|omega - omega_gt| (rad/s) of every pair with an omega; ``axes`` maps the ground truth's
    camera axes to those of the processed frames."""
    rows = _rows(out_dir)
    frames = [int(r["frame"]) for r in rows] + [int(rows[-1]["frame"]) + 1]
    # the ground truth's own times (the truth), not the run's: a run with wrong frame times must
    # not be judged against ground truth rates divided by the same wrong intervals
    gt_times = read_tum(gt_path)[:, 0]
    times = [float(gt_times[f]) if f < len(gt_times) else float("nan") for f in frames]
    gt = ground_truth_rates(gt_path, frames, times)
    err = []
    for r, w in zip(rows, _omega(rows)):  # omega_gt over the true interval; omega as the run says
        if np.all(np.isfinite(w)) and int(r["frame"]) in gt:
            err.append(np.linalg.norm(w - axes @ gt[int(r["frame"])][0]))
    return np.array(err)


def _run(video, camera, out, **options) -> dict:
    result = run(video, out, camera, RunOptions(recording=False, regions="none", jobs=1, **options))
    return result.summary


@pytest.fixture(scope="module")
def corridor(tmp_path_factory):
    return render_scene("corridor", n_frames=N_FRAMES, size=(320, 240))


# --------------------------------------------------------------------------- rotation tags
def test_rotation_tag_is_read_and_frames_stay_as_stored(corridor, tmp_path):
    plain = write_scene(corridor, tmp_path / "plain", codec="mp4v")
    tagged_dir = tmp_path / "tagged"
    shutil.copytree(tmp_path / "plain", tagged_dir)
    tagged = str(tagged_dir / "corridor.mp4")
    tag_mp4_rotation(tagged, 90)
    info = probe_source(tagged)
    assert (info.rotation_tag_deg, info.width, info.height, info.orientation) == (90, 320, 240, "sensor")
    _, a = open_source(plain["video"], SourceSpec(end=3))
    _, b = open_source(tagged, SourceSpec(end=3))
    assert all(np.array_equal(fa.gray, fb.gray) for fa, fb in zip(a, b))
    info_d, frames_d = open_source(tagged, SourceSpec(end=2, orientation="display"))
    first = next(frames_d)
    assert (info_d.width, info_d.height) == (240, 320) and first.gray.shape == (320, 240)
    _, frames_s = open_source(tagged, SourceSpec(end=2))
    assert np.array_equal(first.gray, np.rot90(next(frames_s).gray, -1))  # a clockwise quarter turn


def test_rotation_tagged_clip_gives_the_untagged_clip_motion(corridor, tmp_path):
    """A tagged copy: the same omega with the sensor's calibration and with the calibration of
    the displayed (portrait) frames, never a size mismatch; --orientation display gives omega
    in the displayed frames' axes, as accurate against the turned ground truth."""
    plain = write_scene(corridor, tmp_path / "plain", codec="mp4v")
    tagged = str(tmp_path / "tagged.mp4")
    shutil.copy(plain["video"], tagged)
    tag_mp4_rotation(tagged, 90)
    camera = load_camera(plain["camera"])
    portrait = camera.turned(1)  # the calibration a phone app gives for the displayed frames
    assert (portrait.width, portrait.height) == (240, 320)

    _run(plain["video"], camera, tmp_path / "o_plain")
    summary = _run(tagged, camera, tmp_path / "o_tagged")
    assert summary["orientation"]["rotation_tag_deg"] == 90 and summary["orientation"]["processed"] == "sensor"
    summary_p = _run(tagged, portrait, tmp_path / "o_portrait")
    assert summary_p["orientation"]["camera_turned_clockwise_deg"] == 270
    assert any("turned exactly by 270 degrees" in n for n in summary_p["notices"])
    # a portrait calibration at twice the resolution (a phone calibrated at 4K, filming HD): turned, then rescaled
    summary_2x = _run(tagged, portrait.rescaled(480, 640), tmp_path / "o_portrait2x", rescale_camera=True)
    assert summary_2x["orientation"]["camera_turned_clockwise_deg"] == 270
    np.testing.assert_allclose(summary_2x["camera"]["K"], camera.K, atol=1e-9)
    w_plain, w_tagged, w_portrait = (_omega(_rows(tmp_path / d)) for d in ("o_plain", "o_tagged", "o_portrait"))
    np.testing.assert_array_equal(w_tagged, w_plain)
    np.testing.assert_allclose(w_portrait, w_plain, atol=1e-9)
    e_plain = _omega_errors(tmp_path / "o_plain", plain["groundtruth"])
    assert len(e_plain) >= N_FRAMES - 3

    summary_d = _run(tagged, camera, tmp_path / "o_display", orientation="display", gt=plain["groundtruth"])
    assert summary_d["orientation"]["frames_turned_clockwise_deg"] == 90
    assert summary_d["camera"]["width"] == 240
    M = quarter_turn_matrix(1)
    e_display = _omega_errors(tmp_path / "o_display", plain["groundtruth"], axes=M)
    assert len(e_display) >= N_FRAMES - 3
    assert np.median(e_display) <= 1.10 * np.median(e_plain), (np.median(e_display), np.median(e_plain))
    # the ground truth (of the stored camera) is turned to the processed axes: by the run, by eval
    from flowmotion.evaluate import evaluate_run

    expected = np.degrees(np.median(e_display))  # (groundtruth.tum's times are rounded to 1 us)
    assert abs(summary_d["accuracy"]["omega_error_median_deg_per_s"] - expected) < 1e-3 * expected
    res = evaluate_run(tmp_path / "o_display", gt=plain["groundtruth"], plots=False)
    assert abs(res["ground_truth"]["omega_error_deg_per_s"]["all"]["median"] - expected) < 1e-3 * expected
    assert res["ground_truth_turned"] == M.tolist()


def test_quarter_turns_of_both_models_are_exact():
    rng = np.random.default_rng(3)
    K = np.array([[300.0, 0, 322.5], [0, 305.0, 241.25], [0, 0, 1]])
    cameras = [Camera(K, [0.1, -0.05, 0.002, -0.001, 0.01, 0.001, 0.002, 0.003, 0.001, -0.002, 5e-4, 7e-4], 640, 480),
               Camera(K, [0.05, -0.02, 0.004, -0.001], 640, 480, model="fisheye")]
    P = rng.normal(size=(300, 3)) * [1, 1, 0.3] + [0, 0, 3]
    for cam in cameras:
        pixels = cam.pixels(P[:, :2] / P[:, 2:])
        for turns in (1, 2, 3):
            turned = cam.turned(turns)
            q, (w, h) = pixels.copy(), (cam.width, cam.height)
            for _ in range(turns):  # cv2.ROTATE_90_CLOCKWISE: (u, v) -> (h - 1 - v, u)
                q, (w, h) = np.column_stack([h - 1 - q[:, 1], q[:, 0]]), (h, w)
            Pt = P @ quarter_turn_matrix(turns).T
            np.testing.assert_allclose(turned.pixels(Pt[:, :2] / Pt[:, 2:]), q, atol=1e-9)
            assert (turned.width, turned.height) == (w, h)
        np.testing.assert_allclose(cam.turned(2).K, cam.turned(1).turned(1).K, atol=1e-12)
        np.testing.assert_allclose(cam.turned(2).dist, cam.turned(1).turned(1).dist, atol=1e-15)
        back = cam.turned(1).turned(3)
        np.testing.assert_allclose(back.K, cam.K, atol=1e-12)
        np.testing.assert_allclose(back.dist, cam.dist, atol=1e-15)


# --------------------------------------------------------------------------- frame times
def test_snap_to_frame_grid():
    assert snap_to_frame_grid(0.033, 30.0) == 1 / 30  # Matroska's whole milliseconds
    assert snap_to_frame_grid(0.067, 30.0) == 2 / 30
    assert snap_to_frame_grid(0.050, 30.0) == 0.050  # between grid points: a true variable rate
    assert snap_to_frame_grid(0.0345, 30.0) == 0.0345  # 1.2 ms off: kept
    assert snap_to_frame_grid(1.25, None) == 1.25


def test_variable_frame_rate_clip_has_the_container_times(corridor, tmp_path):
    pytest.importorskip("av", reason="writing a variable-frame-rate clip needs PyAV (the footage extra)")
    cfr = write_scene(corridor, tmp_path / "cfr")
    vfr = write_scene(corridor, tmp_path / "vfr", drop_every=5)
    camera = load_camera(vfr["camera"])
    gt_times = [float(line.split()[0]) for line in open(vfr["groundtruth"]) if not line.startswith("#")]
    assert len(gt_times) == N_FRAMES - N_FRAMES // 5
    s_vfr = _run(vfr["video"], camera, tmp_path / "o_vfr")
    s_cfr = _run(cfr["video"], camera, tmp_path / "o_cfr")
    rows = _rows(tmp_path / "o_vfr")
    t = [float(r["t"]) for r in rows]
    np.testing.assert_allclose(t, gt_times[:-1], atol=1e-6)
    np.testing.assert_allclose([float(r["dt"]) for r in rows], np.diff(gt_times), atol=1e-6)
    assert s_vfr["status"] == "completed"  # Matroska's estimated count (40) is not a cut stream
    assert s_vfr["time"]["source"] == "container" and s_vfr["time"]["variable_frame_rate"]
    assert s_vfr["time"]["gaps"] == int(np.sum(np.diff(gt_times) > 1.5 / 30)) == 8  # frames 2, 7, ..., 37
    assert not s_cfr["time"]["variable_frame_rate"] and s_cfr["time"]["gaps"] == 0
    e_vfr = _omega_errors(tmp_path / "o_vfr", vfr["groundtruth"])
    e_cfr = _omega_errors(tmp_path / "o_cfr", cfr["groundtruth"])
    assert len(e_vfr) >= len(rows) - 2
    assert np.median(e_vfr) <= 1.20 * np.median(e_cfr), (np.median(e_vfr), np.median(e_cfr))
    # a seek into a variable-rate file lands on the frame, not on start / fps
    _, whole = open_source(vfr["video"])
    whole = list(whole)
    _, part = open_source(vfr["video"], SourceSpec(start=7, end=10))
    assert [(f.index, f.time) for f in part] == [(f.index, f.time) for f in whole[7:10]]


def test_decoding_on_one_thread_gives_the_same_frames(corridor, tmp_path):
    """``decode_threads=1`` (a batch worker's tasks) changes FFmpeg's threads, not the frames."""
    import cv2

    from flowmotion.io.video import _open_capture

    paths = write_scene(corridor, tmp_path / "c")
    cap = _open_capture(str(paths["video"]), threads=1)
    assert cap.isOpened() and cap.get(cv2.CAP_PROP_N_THREADS) == 1
    cap.release()
    _, default = open_source(paths["video"], SourceSpec(start=3, end=12))
    _, single = open_source(paths["video"], SourceSpec(start=3, end=12, decode_threads=1))
    default, single = list(default), list(single)
    assert len(single) == len(default) == 9
    for a, b in zip(default, single):
        assert (a.index, a.time) == (b.index, b.time) and np.array_equal(a.gray, b.gray)


def test_explicit_rates_override_the_container(corridor, tmp_path):
    paths = write_scene(corridor, tmp_path / "c")
    camera = load_camera(paths["camera"])
    s = _run(paths["video"], camera, tmp_path / "o", fps=15.0, end=4)
    assert s["time"]["source"] == "fps"
    assert [float(r["t"]) for r in _rows(tmp_path / "o")] == [0.0, 1 / 15, 2 / 15]
    other = Camera(camera.K, camera.dist, camera.width, camera.height, fps=25.0, source="other")
    s = _run(paths["video"], other, tmp_path / "o2", end=4)
    assert s["time"]["source"] == "container" and [float(r["t"]) for r in _rows(tmp_path / "o2")] == [0, 1 / 30, 2 / 30]
    assert any("fps (25) is not used" in n for n in s["notices"])
    times = [0.0, 0.04, 0.1, 0.13, 0.2]
    s = _run(paths["video"], camera, tmp_path / "o3", timestamps=times, end=5)
    assert s["time"]["source"] == "timestamps" and [float(r["t"]) for r in _rows(tmp_path / "o3")] == times[:4]


# --------------------------------------------------------------------------- fisheye
def test_fisheye_clip_is_as_accurate_as_a_pinhole_one(tmp_path):
    pinhole = render_scene("corridor", n_frames=N_FRAMES, size=(320, 240), hfov_deg=110)
    fisheye = render_scene("corridor", n_frames=N_FRAMES, size=(320, 240), hfov_deg=110, lens="fisheye")
    p = write_scene(pinhole, tmp_path / "p")
    f = write_scene(fisheye, tmp_path / "f")
    cam_f = load_camera(f["camera"])
    assert cam_f.model == "fisheye" and np.allclose(cam_f.dist, fisheye.dist)
    _run(p["video"], load_camera(p["camera"]), tmp_path / "o_p")
    _run(f["video"], cam_f, tmp_path / "o_f")
    e_p = _omega_errors(tmp_path / "o_p", p["groundtruth"])
    e_f = _omega_errors(tmp_path / "o_f", f["groundtruth"])
    assert len(e_f) >= N_FRAMES - 3
    assert np.median(e_f) <= 1.5 * np.median(e_p), (np.median(e_f), np.median(e_p))
    # the same frames taken as a pinhole (what a reader that ignored the model did) are worse
    as_pinhole = Camera(cam_f.K, np.zeros(5), cam_f.width, cam_f.height)
    _run(f["video"], as_pinhole, tmp_path / "o_wrong")
    assert np.median(_omega_errors(tmp_path / "o_wrong", f["groundtruth"])) > 2 * np.median(e_f)


def test_a_skewed_camera_turns_by_half_a_turn():
    K = np.array([[300.0, 2.5, 322.5], [0, 305.0, 241.25], [0, 0, 1]])
    cam = Camera(K, [0.1, -0.05, 0.002, -0.001, 0.01], 640, 480)
    P = np.random.default_rng(1).normal(size=(100, 3)) * [1, 1, 0.3] + [0, 0, 3]
    q = cam.pixels(P[:, :2] / P[:, 2:])
    Pt = P * [-1, -1, 1]  # half a turn about the optical axis
    np.testing.assert_allclose(cam.turned(2).pixels(Pt[:, :2] / Pt[:, 2:]), [639, 479] - q, atol=1e-9)
    from flowmotion.errors import CameraError

    with pytest.raises(CameraError, match="only by 180"):
        cam.turned(1)


def test_fisheye_normalize_inverts_the_kannala_brandt_model():
    K = np.array([[350.0, 0, 319.5], [0, 351.0, 239.5], [0, 0, 1]])
    k = np.array([0.08, -0.03, 0.01, -0.002])
    cam = Camera(K, k, 640, 480, model="fisheye")
    px = np.random.default_rng(0).uniform([0, 0], [640, 480], (500, 2))
    xn = cam.normalize(px)
    r = np.linalg.norm(xn, axis=1)
    theta = np.arctan(r)
    theta_d = theta * (1 + k[0] * theta**2 + k[1] * theta**4 + k[2] * theta**6 + k[3] * theta**8)
    u = K[0, 0] * theta_d / r * xn[:, 0] + K[0, 2]
    v = K[1, 1] * theta_d / r * xn[:, 1] + K[1, 2]
    np.testing.assert_allclose(np.column_stack([u, v]), px, atol=1e-8)
    # beyond 90 degrees off the axis a pixel has no x = X/Z: NaN, never a wrong ray
    wide = Camera(np.array([[100.0, 0, 319.5], [0, 100.0, 239.5], [0, 0, 1]]), k, 640, 480, model="fisheye")
    out = wide.normalize([[639.0, 479.0], [330.0, 250.0]])
    assert np.all(np.isnan(out[0])) and np.all(np.isfinite(out[1]))


def test_unknown_camera_model_is_refused(tmp_path):
    from flowmotion.errors import CameraError

    path = tmp_path / "camera.json"
    base = {"K": [[300, 0, 160], [0, 300, 120], [0, 0, 1]], "width": 320, "height": 240}
    path.write_text(json.dumps({**base, "model": "omni"}))
    with pytest.raises(CameraError, match="not supported"):
        load_camera(path)
    path.write_text(json.dumps({**base, "model": "fisheye", "dist": [0.1, 0, 0, 0, 0]}))
    with pytest.raises(CameraError, match="4 numbers"):
        load_camera(path)
    path.write_text(json.dumps({**base, "model": "fisheye", "dist": [0.1, 0.01, 0, 0]}))
    assert load_camera(path).model == "fisheye"


# --------------------------------------------------------------------------- duplicated frames
@pytest.mark.parametrize("codec", ["FFV1", "mp4v"])
def test_duplicated_frames_are_what_they_are(corridor, tmp_path, codec):
    """A constant-rate re-encode of variable-rate footage repeats frames (the image of frame 2
    again at frame 3's time): the repeat is a `duplicate` row with NaN motion, and the next
    pair, which sees the motion since frame 2, gives the rate over both intervals (not twice
    the rate), so the integrated orientation stays on the ground truth."""
    import cv2

    from flowmotion.core.lie import log_so3

    repeated = {3, 11, 12, 25}  # frame k shows frame k - 1's image (12: two in a row)
    images, source = [], []
    for k in range(N_FRAMES):
        j = k
        while j in repeated:
            j -= 1
        images.append(corridor.frames[j])
        source.append(j)
    video = tmp_path / ("dup.mkv" if codec == "FFV1" else "dup.mp4")  # lossless, and lossy as re-encodes are
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*codec), 30.0, (320, 240))
    for img in images:
        writer.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    writer.release()
    camera = corridor.camera
    summary = _run(str(video), camera, tmp_path / "o")
    rows = _rows(tmp_path / "o")
    status = {int(r["frame"]) + 1: r["status"] for r in rows}  # by the pair's second frame
    assert {k for k, s in status.items() if s == "duplicate"} == repeated
    assert summary["counts"]["duplicate"] == len(repeated)
    w = _omega(rows)
    assert np.all(np.isnan(w[[k - 1 for k in repeated]]))
    # after a repeat: the mean rate since the last distinct image, against the ground truth's
    poses = corridor.poses
    for r, omega in zip(rows, w):
        a, b = int(r["frame"]), int(r["frame"]) + 1
        if b in repeated or not np.all(np.isfinite(omega)):
            continue
        first = source[a]
        truth = log_so3(poses[first][:3, :3].T @ poses[b][:3, :3]) / ((b - first) / 30.0)
        assert np.linalg.norm(omega - truth) < max(0.25 * np.linalg.norm(truth), np.radians(1.0)), (a, omega, truth)
    # the integrated orientation of the last frame against the truth
    with open(tmp_path / "o" / "trajectory.tum") as fh:
        last = [float(v) for v in fh.read().split("\n")[-2].split()]
    from scipy.spatial.transform import Rotation

    R_est = Rotation.from_quat(last[4:8]).as_matrix()
    R_gt = poses[0][:3, :3].T @ poses[-1][:3, :3]
    assert np.degrees(np.linalg.norm(log_so3(R_est.T @ R_gt))) < 1.0
    # eval and the run's own accuracy compare the rows after repeats over the same time
    from flowmotion.evaluate import evaluate_run

    gt_path = tmp_path / "gt.tum"
    with open(gt_path, "w") as fh:
        for k, T in enumerate(poses):
            q = Rotation.from_matrix(T[:3, :3]).as_quat()
            fh.write(f"{k / 30.0:.6f} {T[0, 3]:.9f} {T[1, 3]:.9f} {T[2, 3]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} "
                     f"{q[3]:.9f}\n")
    res = evaluate_run(tmp_path / "o", gt=str(gt_path), plots=False)
    errors = res["ground_truth"]["omega_error_deg_per_frame"]["all"]
    assert errors["max"] < 5 * errors["median"] + 0.05, errors
    summary = _run(str(video), camera, tmp_path / "o2", gt=str(gt_path))
    assert abs(summary["accuracy"]["omega_error_median_deg_per_frame"] - errors["median"]) < 1e-6


def test_a_source_spec_is_checked_where_it_is_made():
    """Every field named in one line: before, fps=0 fell back to the container's rate, a float
    stride read every third frame and a fractional resize was truncated, all without a word."""
    from flowmotion.errors import OptionsError, TimestampsError

    for change, error, message in ((dict(fps=0), OptionsError, "fps must be a finite number > 0"),
                                   (dict(fps=float("nan")), OptionsError, "fps"),
                                   (dict(fps=True), TypeError, "fps must be a number"),
                                   (dict(start=2.5), TypeError, "start must be an integer"),
                                   (dict(start=3, end=3), OptionsError, "end must be an integer >= 4"),
                                   (dict(stride=1.5), TypeError, "stride must be an integer"),
                                   (dict(stride=0), OptionsError, "stride must be an integer >= 1"),
                                   (dict(resize=(160.5, 120)), TypeError, "resize width must be an integer"),
                                   (dict(resize="160x120"), OptionsError, "resize must be .width, height."),
                                   (dict(resize=(8, 8)), OptionsError, "resize width must be an integer >= 32"),
                                   (dict(keep_color="no"), TypeError, "keep_color must be True or False"),
                                   (dict(decode_threads=-2), OptionsError, "decode_threads"),
                                   (dict(orientation="up"), OptionsError, "orientation must be one of"),
                                   (dict(timestamps=["a", "b"]), TimestampsError, "timestamps must be numbers")):
        with pytest.raises(error, match=message):
            SourceSpec(**change)
    spec = SourceSpec(timestamps=np.arange(5) / 30.0, resize=(np.int64(160), 120), worker_threads_by_host={"h": 2})
    assert spec.timestamps == tuple(np.arange(5) / 30.0) and spec.resize == (160, 120)
    assert hash(spec) == hash(SourceSpec(timestamps=np.arange(5) / 30.0, resize=(160, 120)))
