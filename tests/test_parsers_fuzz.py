"""Every parser on random and mutated input: a correct result or its clear error, never a
traceback (property-based, hypothesis), and the video layer on cut and corrupted clips.

Bounded for CI: each property runs a fixed number of examples (about a minute in all).
"""

import json
import random
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flowmotion.errors import CameraError, FlowmotionError, GroundTruthError, RunFileError, TimestampsError
from flowmotion.io.camera import Camera, load_camera
from flowmotion.io.groundtruth import read_ground_truth, read_gyro
from flowmotion.io.video import read_timestamps
from flowmotion.io.writers import read_tum

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data" / "corridor"
FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

# JSON values of every kind, including the troublesome ones (huge, non-finite, nested, wrong type)
scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**30, 10**30),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
json_values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                            st.dictionaries(st.text(max_size=4), inner, max_size=3)),
                           max_leaves=12)


def mutate(data: bytes, rng: random.Random, max_flips: int = 6) -> bytes:
    """A cut, some flipped bytes, a dropped or repeated slice: what disks and editors do."""
    b = bytearray(data)
    kind = rng.randrange(4)
    if kind == 0 and b:
        b = b[: rng.randrange(len(b))]
    elif kind == 1:
        for _ in range(rng.randint(1, max_flips)):
            if b:
                b[rng.randrange(len(b))] = rng.randrange(256)
    elif kind == 2 and len(b) > 2:
        i = rng.randrange(len(b) - 1)
        j = rng.randrange(i + 1, len(b))
        del b[i:j]
    elif b:
        i = rng.randrange(len(b))
        b[i:i] = b[i: i + rng.randint(1, 40)]
    return bytes(b)


def accepts_or_refuses(fn, path, error):
    try:
        return fn(path)
    except error:
        return None


# ---------------------------------------------------------------- camera


@FUZZ
@given(st.dictionaries(st.sampled_from(["K", "dist", "width", "height", "fps", "model"]), json_values, max_size=6))
def test_camera_json_random_fields(tmp_path_factory, fields):
    path = tmp_path_factory.mktemp("cam") / "camera.json"
    path.write_text(json.dumps(fields))
    cam = accepts_or_refuses(load_camera, path, CameraError)
    if cam is not None:
        assert isinstance(cam, Camera) and cam.fx > 0 and cam.fy > 0 and cam.width > 0 and cam.height > 0


@FUZZ
@given(st.randoms(use_true_random=False))
def test_camera_files_mutated(tmp_path_factory, rng):
    d = tmp_path_factory.mktemp("cam")
    valid_json = (SAMPLE / "camera.json").read_bytes()
    valid_yaml = textwrap.dedent("""\
        %YAML:1.0
        ---
        image_width: 320
        image_height: 240
        camera_matrix: !!opencv-matrix
           rows: 3
           cols: 3
           dt: d
           data: [ 300., 0., 159.5, 0., 300., 119.5, 0., 0., 1. ]
        distortion_coefficients: !!opencv-matrix
           rows: 1
           cols: 5
           dt: d
           data: [ -0.1, 0.01, 0., 0., 0. ]
        """).encode()
    for name, data in (("camera.json", valid_json), ("camera.yaml", valid_yaml)):
        path = d / name
        path.write_bytes(mutate(data, rng))
        cam = accepts_or_refuses(load_camera, path, CameraError)
        assert cam is None or (cam.fx > 0 and cam.width > 0)


# ---------------------------------------------------------------- Kalibr, COLMAP, ROS camera files


def _calibration_files() -> dict:
    """Valid files of the three tools (flowmotion's writers, and a ros2 topic echo dump)."""
    from flowmotion.io.calibration_formats import to_colmap, to_kalibr, to_ros

    K = np.array([[461.629, 0.0, 362.68], [0.0, 460.152, 246.049], [0.0, 0.0, 1.0]])
    pinhole = Camera(K, [-0.27695497, 0.06712482, 0.00087538, 0.00011556, 0.0021], 752, 480)
    fisheye = Camera(K, [0.0034824, 0.0007150, -0.0020532, 0.0002029], 752, 480, model="fisheye")
    echo = textwrap.dedent("""\
        header:
          stamp:
            sec: 1712345678
            nanosec: 123456789
          frame_id: camera_optical_frame
        height: 480
        width: 752
        distortion_model: plumb_bob
        d:
        - -0.27695497
        - 0.06712482
        - 0.00087538
        - 0.00011556
        - 0.0
        k: [461.629, 0.0, 362.68, 0.0, 460.152, 246.049, 0.0, 0.0, 1.0]
        binning_x: 0
        binning_y: 0
        roi: {x_offset: 0, y_offset: 0, height: 0, width: 0, do_rectify: false}
        ---
        """)
    radtan = Camera(K, pinhole.dist[:4], 752, 480)  # Kalibr's radtan has no k3
    return {"camchain.yaml": to_kalibr([radtan, fisheye]).encode(),
            "cameras.txt": to_colmap([pinhole, fisheye]).encode(), "ost.yaml": to_ros(pinhole).encode(),
            "fisheye.yaml": to_ros(fisheye).encode(), "camera_info.yaml": echo.encode()}


@FUZZ
@given(st.randoms(use_true_random=False), st.sampled_from(["", "#cam1", "#2", "#cam0", "#x"]))
def test_calibration_files_mutated(tmp_path_factory, rng, select):
    d = tmp_path_factory.mktemp("cal")
    for name, data in _calibration_files().items():
        path = d / name
        path.write_bytes(mutate(data, rng))
        cam = accepts_or_refuses(load_camera, f"{path}{select}", CameraError)
        assert cam is None or (cam.fx > 0 and cam.width > 0 and cam.model in ("pinhole", "fisheye"))


_CAMERA_FIELDS = ["camera_model", "intrinsics", "distortion_model", "distortion_coeffs", "resolution", "T_cn_cnm1",
                  "image_width", "image_height", "camera_name", "camera_matrix", "distortion_coefficients",
                  "width", "height", "k", "K", "d", "D", "binning_x", "roi"]
_field_values = st.one_of(
    json_values,
    st.sampled_from(["pinhole", "omni", "radtan", "equidistant", "none", "fov", "plumb_bob", "rational_polynomial",
                     "1e-05", ".nan", ""]),
    st.lists(st.one_of(st.floats(-1e3, 1e3), st.integers(0, 2000), st.text(max_size=3)), max_size=15),
    st.fixed_dictionaries({"rows": scalars, "cols": scalars, "data": st.lists(scalars, max_size=12)}),
    st.fixed_dictionaries({"x_offset": scalars, "width": scalars}))


@FUZZ
@given(st.dictionaries(st.sampled_from(_CAMERA_FIELDS), _field_values, max_size=8), st.booleans())
def test_calibration_yaml_random_fields(tmp_path_factory, fields, chain):
    """Kalibr and ROS fields of every kind, at the top level or as a camchain's cam0."""
    import yaml

    path = tmp_path_factory.mktemp("cal") / "camera.yaml"
    path.write_text(yaml.safe_dump({"cam0": fields} if chain else fields))
    cam = accepts_or_refuses(load_camera, path, CameraError)
    if cam is not None:
        assert cam.fx > 0 and cam.fy > 0 and cam.width > 0 and cam.height > 0 and np.all(np.isfinite(cam.dist))


_colmap_token = st.one_of(st.sampled_from(["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV",
                                           "FULL_OPENCV", "OPENCV_FISHEYE", "FOV", "1", "2", "640", "480", "0",
                                           "500.5", "-0.1", "nan", "1e999", "#", "x"]),
                          st.floats(-1e4, 1e4).map(repr), st.integers(-5, 3000).map(str))


@FUZZ
@given(st.lists(st.lists(_colmap_token, max_size=14).map(" ".join), max_size=6).map("\n".join),
       st.sampled_from(["", "#1", "#2", "#x"]))
def test_colmap_random_lines(tmp_path_factory, text, select):
    path = tmp_path_factory.mktemp("cal") / "cameras.txt"
    path.write_text(text)
    cam = accepts_or_refuses(load_camera, f"{path}{select}", CameraError)
    assert cam is None or (cam.fx > 0 and cam.width > 0)


# ---------------------------------------------------------------- ground truth, gyro, timestamps


def _lines(width):
    number = st.one_of(st.floats(-1e6, 1e6), st.floats(allow_nan=True, allow_infinity=True), st.integers(-5, 5))
    token = st.one_of(number.map(repr), st.sampled_from(["", "#", "x", "1e400", "nan", ",", "--"]))
    return st.lists(st.lists(token, min_size=0, max_size=width + 2).map(" ".join), max_size=12).map("\n".join)


@FUZZ
@given(_lines(12), st.sampled_from(["tum", "kitti", "euroc"]))
def test_ground_truth_random_text(tmp_path_factory, text, fmt):
    path = tmp_path_factory.mktemp("gt") / "gt.txt"
    path.write_text(text)
    traj = accepts_or_refuses(lambda p: read_ground_truth(p, fmt), path, GroundTruthError)
    if traj is not None:
        assert np.all(np.isfinite(traj.R)) and np.all(np.isfinite(traj.t))
        assert np.allclose(traj.R @ np.swapaxes(traj.R, 1, 2), np.eye(3), atol=1e-2)
    rows = accepts_or_refuses(read_tum, path, GroundTruthError)
    assert rows is None or (rows.shape[1] == 8 and np.all(np.isfinite(rows)))


@FUZZ
@given(st.randoms(use_true_random=False))
def test_ground_truth_files_mutated(tmp_path_factory, rng):
    d = tmp_path_factory.mktemp("gt")
    path = d / "groundtruth.tum"
    path.write_bytes(mutate((SAMPLE / "groundtruth.tum").read_bytes(), rng))
    for fn in (read_tum, lambda p: read_ground_truth(p, "tum"), lambda p: read_ground_truth(p, "kitti"),
               lambda p: read_ground_truth(p, "euroc")):
        accepts_or_refuses(fn, path, GroundTruthError)


@FUZZ
@given(_lines(4))
def test_gyro_and_timestamps_random_text(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("g") / "log.csv"
    path.write_text(text)
    got = accepts_or_refuses(read_gyro, path, GroundTruthError)
    if got is not None:
        t, w = got
        assert len(t) == len(w) and np.all(np.diff(t) > 0) and np.all(np.isfinite(w))
    times = accepts_or_refuses(read_timestamps, path, TimestampsError)
    assert times is None or (len(times) > 0 and all(isinstance(v, float) for v in times))


@FUZZ
@given(st.binary(max_size=300))
def test_parsers_on_random_bytes(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("b") / "file.txt"
    path.write_bytes(data)
    accepts_or_refuses(load_camera, path, CameraError)
    accepts_or_refuses(read_tum, path, GroundTruthError)
    accepts_or_refuses(read_gyro, path, GroundTruthError)
    accepts_or_refuses(read_timestamps, path, TimestampsError)


@FUZZ
@given(st.lists(st.lists(st.one_of(st.text(max_size=6), st.sampled_from(["input", "camera", "fps", "speed", "gt",
                                                                       "a.mp4", "nan", "1e400", "30", ""])),
                         max_size=7).map(",".join), max_size=6).map("\n".join))
def test_batch_manifest_random_text(tmp_path_factory, text):
    from flowmotion.batch import read_manifest
    from flowmotion.errors import SourceError

    path = tmp_path_factory.mktemp("m") / "manifest.csv"
    path.write_text(text)
    rows = accepts_or_refuses(read_manifest, path, SourceError)
    assert rows is None or all("input" in r for r in rows)


# ---------------------------------------------------------------- motion.csv for eval


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    import flowmotion as fm

    out = tmp_path_factory.mktemp("run") / "r"
    fm.run(SAMPLE / "corridor.mp4", out, load_camera(SAMPLE / "camera.json"),
           fm.RunOptions(end=8, recording=False, max_samples=300, jobs=1))
    return out


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.randoms(use_true_random=False))
def test_eval_on_mutated_motion_csv(run_dir, tmp_path_factory, rng):
    from flowmotion.evaluate import evaluate_run

    d = tmp_path_factory.mktemp("ev")
    (d / "motion.csv").write_bytes(mutate((run_dir / "motion.csv").read_bytes(), rng, max_flips=3))
    try:
        res = evaluate_run(d, gt=str(SAMPLE / "groundtruth.tum"), plots=False)
    except (RunFileError, GroundTruthError):
        return
    assert res["pairs"] >= 1 and (d / "eval.json").is_file()


# ---------------------------------------------------------------- the video layer


FUZZ_VIDEO = r"""
import json, sys
from flowmotion.errors import SourceError
from flowmotion.io.video import SourceSpec, open_source
for path in json.loads(sys.argv[1]):
    print("TRY", path, flush=True)
    try:
        info, frames = open_source(path, SourceSpec(fps=30.0))
        n = sum(1 for _ in frames)
        print("OK", path, n, flush=True)
    except SourceError as exc:
        print("REFUSED", path, type(exc).__name__, flush=True)
"""


@pytest.mark.parametrize("source", ["sample_vp9_mp4", "synth_ffv1_mkv", "synth_mjpg_avi"])
def test_video_layer_on_cut_and_corrupted_clips(tmp_path, source):
    """Random cuts and byte flips of a real clip: frames, or a SourceError (a cut stream's
    TruncatedInputError among them) - never a crash, another exception or a hang. Decoding
    runs in a child process so that a crash inside the decoder is caught and named."""
    if source == "sample_vp9_mp4":
        clip = SAMPLE / "corridor.mp4"
    else:
        from flowmotion.synth import render_scene, write_scene

        codec = source.split("_")[1]
        paths = write_scene(render_scene("corridor", n_frames=20, size=(96, 64)), tmp_path / "sc", codec=codec)
        clip = Path(paths["video"])
    data = clip.read_bytes()
    rng = random.Random(1234)
    files = []
    for k in range(30):
        path = tmp_path / f"m{k:02d}{clip.suffix}"
        path.write_bytes(mutate(data, rng, max_flips=12))
        files.append(str(path))
    res = subprocess.run([sys.executable, "-c", FUZZ_VIDEO, json.dumps(files)], capture_output=True, text=True,
                         timeout=300, env={"OPENCV_FFMPEG_LOGLEVEL": "-8", **__import__("os").environ})
    tried = [line.split()[1] for line in res.stdout.splitlines() if line.startswith("TRY")]
    assert res.returncode == 0, f"crashed on {tried[-1] if tried else '?'}: rc {res.returncode}\n{res.stderr[-1500:]}"
    outcomes = [line.split()[0] for line in res.stdout.splitlines() if line.startswith(("OK", "REFUSED"))]
    assert len(outcomes) == len(files)


@pytest.mark.parametrize("ext", ["yaml", "xml"])
def test_opencv_filestorage_written_by_opencv(tmp_path, ext):
    """Files written by OpenCV's own FileStorage (what its calibration samples write) read
    back exactly by flowmotion's reader."""
    import cv2

    K = np.array([[612.25, 0.0, 319.5], [0.0, 611.75, 239.25], [0.0, 0.0, 1.0]])
    D = np.array([[-0.21, 0.043, 0.0012, -0.0007, 0.0]])
    path = tmp_path / f"calib.{ext}"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("calibration_time", "today")
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", D)
    fs.write("avg_reprojection_error", 0.31)
    fs.release()
    cam = load_camera(path)
    assert np.array_equal(cam.K, K) and np.array_equal(cam.dist, D.ravel()) and (cam.width, cam.height) == (640, 480)
    # A wrong size of matrix is named, not guessed.
    text = path.read_text().replace("3</rows>", "2</rows>").replace("rows: 3", "rows: 2")
    path.write_text(text)
    with pytest.raises(CameraError, match="camera_matrix"):
        load_camera(path)


def test_a_huge_quaternion_is_a_rotation(tmp_path):
    """Found by the fuzzing above: the norm of (0, 0, 0, 1.34e154) overflows to inf, and the
    rotation came back all zeros."""
    path = tmp_path / "gt.txt"
    path.write_text("0.0 0.0 0.0 0.0 0.0 0.0 0.0 1.3407807929942597e+154\n")
    traj = read_ground_truth(path, "tum")
    assert np.allclose(traj.R, np.eye(3))
