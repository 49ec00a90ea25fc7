"""The command line: exit codes, messages, outputs (typer's CliRunner, no subprocess)."""

import json
import re

import pytest
from typer.testing import CliRunner

from flowmotion_cli.main import app

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_help_and_version():
    res = invoke("--help")
    assert res.exit_code == 0 and "run" in res.stdout and "synth" in res.stdout and "info" in res.stdout
    res = invoke("version", "--json")
    assert res.exit_code == 0 and json.loads(res.stdout)["flowmotion"]


def test_synth_info_run_roundtrip(tmp_path):
    res = invoke("synth", "corridor", "--out", tmp_path / "sc", "--frames", 6, "--size", "160x120", "-q")
    assert res.exit_code == 0, res.stderr
    res = invoke("info", tmp_path / "sc" / "corridor.mkv", "--json")
    info = json.loads(res.stdout)
    assert res.exit_code == 0 and info["width"] == 160 and info["n_frames"] == 6 and info["codec"] == "ffv1"
    res = invoke("run", tmp_path / "sc" / "corridor.mkv", "--camera", tmp_path / "sc" / "camera.json",
                 "--out", tmp_path / "out", "--no-recording", "--samples", 500)
    assert res.exit_code == 0, res.stderr
    assert "5 frame pairs" in res.stdout
    assert (tmp_path / "out" / "motion.csv").is_file()
    # Non-empty output directory: exit 4 with one line, no traceback.
    res = invoke("run", tmp_path / "sc" / "corridor.mkv", "--camera", tmp_path / "sc" / "camera.json",
                 "--out", tmp_path / "out")
    assert res.exit_code == 4 and "--overwrite" in res.stderr and "Traceback" not in res.stderr
    # No camera: assumed field of view, said loudly, recorded in summary.json.
    res = invoke("run", tmp_path / "sc" / "corridor.mkv", "--out", tmp_path / "nocam", "--no-recording", "--hfov", 70)
    assert res.exit_code == 0 and res.stderr.count("no camera given") == 1
    summary = json.loads((tmp_path / "nocam" / "summary.json").read_text())
    assert summary["camera"]["assumed"] and summary["notices"]
    # Flags instead of a camera file.
    res = invoke("run", tmp_path / "sc" / "corridor.mkv", "--fx", 114.3, "--out", tmp_path / "flags", "--no-recording")
    assert res.exit_code == 0, res.stderr


@pytest.mark.parametrize("args,code,text", [
    (["run", "missing.mp4"], 3, "not found"),
    (["info", "missing.mp4"], 3, "not found"),
    (["synth", "castle", "--out", "x"], 2, "'castle' is not one of 'corridor'"),
])
def test_bad_input_exit_codes(tmp_path, args, code, text):
    res = invoke(*args)
    assert res.exit_code == code and text in res.stderr and "Traceback" not in res.stderr


def test_synth_writes_the_rotation_planes_and_noise_scenes(tmp_path):
    for scene, extra in (("rotation_planes", ["--supersample", 2]), ("noise", [])):
        res = invoke("synth", scene, "--out", tmp_path / scene, "--frames", 3, "--size", "64x48", "-q", *extra)
        assert res.exit_code == 0, res.stderr
        camera = json.loads((tmp_path / scene / "camera.json").read_text())
        assert camera["scene"] == scene and camera["width"] == 64
        assert len((tmp_path / scene / "groundtruth.tum").read_text().splitlines()) == 1 + 3
    assert "2x2 rays per pixel" in json.loads((tmp_path / "rotation_planes" / "camera.json").read_text())["description"]
    res = invoke("synth", "noise", "--out", tmp_path / "x", "--supersample", 0)
    assert res.exit_code == 2


def test_bad_camera_and_options(tmp_path):
    invoke("synth", "pan", "--out", tmp_path / "sc", "--frames", 4, "--size", "160x120", "-q")
    video = tmp_path / "sc" / "pan.mkv"
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    res = invoke("run", video, "--camera", bad, "--out", tmp_path / "o1")
    assert res.exit_code == 3 and "JSON" in res.stderr
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"K": [[100, 0, 159.5], [0, 100, 119.5], [0, 0, 1]], "width": 320, "height": 240}))
    res = invoke("run", video, "--camera", wrong, "--out", tmp_path / "o2")
    assert res.exit_code == 3 and "--rescale-camera" in res.stderr
    res = invoke("run", video, "--camera", wrong, "--rescale-camera", "--out", tmp_path / "o3", "--no-recording")
    assert res.exit_code == 0, res.stderr
    res = invoke("run", video, "--resize", "big", "--out", tmp_path / "o4")
    assert res.exit_code == 2 and "WIDTHxHEIGHT" in res.stderr
    res = invoke("run", video, "--flow", "magic", "--out", tmp_path / "o5")
    assert res.exit_code == 2 and "dis-medium" in res.stderr


def test_image_folder_needs_a_time_base(tmp_path):
    import cv2
    import numpy as np

    folder = tmp_path / "imgs"
    folder.mkdir()
    rng = np.random.default_rng(0)
    base = (rng.random((120, 160)) * 255).astype(np.uint8)
    base = cv2.GaussianBlur(base, (0, 0), 2)
    for i in (1, 2, 10):  # natural order: 1, 2, 10
        cv2.imwrite(str(folder / f"f{i}.png"), np.roll(base, i, axis=1))
    res = invoke("run", folder, "--out", tmp_path / "o")
    assert res.exit_code == 3 and "--fps" in res.stderr
    res = invoke("info", folder, "--fps", 10, "--json")
    assert json.loads(res.stdout)["n_frames"] == 3
    res = invoke("run", folder, "--fps", 10, "--out", tmp_path / "o2", "--no-recording", "-q")
    assert res.exit_code == 0, res.stderr


def test_eval_command(tmp_path):
    invoke("synth", "corridor", "--out", tmp_path / "sc", "--frames", 8, "--size", "160x120", "-q")
    res = invoke("run", tmp_path / "sc" / "corridor.mkv", "--camera", tmp_path / "sc" / "camera.json",
                 "--out", tmp_path / "r", "--no-recording", "-q")
    assert res.exit_code == 0, res.stderr
    res = invoke("eval", tmp_path / "r", "--gt", tmp_path / "sc" / "groundtruth.tum")
    assert res.exit_code == 0, res.stderr
    # evo's statistics table on stdout and in eval.md, the numbers of eval.json
    lines = res.stdout.splitlines()
    assert lines[0].split() == ["quantity", "unit", "rmse", "mean", "median", "std", "min", "max", "sse", "n"]
    omega = next(line for line in lines if line.startswith("ω error") and "°/frame" in line).split()
    stats = json.loads((tmp_path / "r" / "eval.json").read_text())["ground_truth"]["omega_error_deg_per_frame"]["all"]
    assert abs(float(omega[5]) - stats["median"]) <= 1e-3 * stats["median"] and int(omega[-1]) == stats["n"] == 7
    assert abs(stats["sse"] - stats["rmse"] ** 2 * stats["n"]) < 1e-9 * max(stats["sse"], 1)
    assert any(line.startswith("heading error") for line in lines) and any("APE" in line for line in lines)
    assert "| quantity | unit | rmse | mean | median | std | min | max | sse | n |" in (tmp_path / "r" / "eval.md").read_text()
    res = invoke("eval", tmp_path / "r")
    assert res.exit_code == 2 and "--gt" in res.stderr
    res = invoke("eval", tmp_path / "r", "--gt", tmp_path / "missing.tum")
    assert res.exit_code == 3 and "not found" in res.stderr
    res = invoke("eval", tmp_path / "r", "--gt", tmp_path / "sc" / "groundtruth.tum", "--gt-format", "csv")
    assert res.exit_code == 2


def test_camera_command_converts_between_formats(tmp_path):
    """`flowmotion camera FILE --to FORMAT` writes what load_camera reads back, exactly."""
    from flowmotion.io.camera import Camera, load_camera

    cam = Camera([[400.5, 0, 321.25], [0, 401.75, 239.5], [0, 0, 1]], [0.05, -0.02, 0.004, -0.001], 640, 480,
                 model="fisheye")
    (tmp_path / "camera.json").write_text(json.dumps({"model": "fisheye", "K": cam.K.tolist(),
                                                      "dist": cam.dist.tolist(), "width": 640, "height": 480}))
    for fmt, name in (("kalibr", "camchain.yaml"), ("colmap", "cameras.txt"), ("ros", "ost.yaml"),
                      ("json", "back.json")):
        res = invoke("camera", tmp_path / "camera.json", "--to", fmt, "--out", tmp_path / name)
        assert res.exit_code == 0, res.stderr
        back = load_camera(tmp_path / name)
        assert back.model == "fisheye"
        assert abs(back.K - cam.K).max() < 1e-9 and abs(back.dist - cam.dist).max() < 1e-12
    res = invoke("camera", tmp_path / "camera.json", "--to", "kalibr", "--out", tmp_path / "camchain.yaml")
    assert res.exit_code == 4 and "exists" in res.stderr
    res = invoke("camera", tmp_path / "camera.json", "--to", "opencv")  # no model field: refused
    assert res.exit_code == 3 and "fisheye" in res.stderr and "Traceback" not in res.stderr
    res = invoke("camera", tmp_path / "camera.json", "--to", "yaml")
    assert res.exit_code == 2 and "--to" in res.stderr
    res = invoke("camera", tmp_path / "cameras.txt")
    assert res.exit_code == 0 and json.loads(res.stdout)["model"] == "fisheye"


def test_choices_are_the_library_registries_and_help_fits_100_columns():
    """The CLI spells out the choices (so --help imports no numerics); they must be the
    library's. Every command's help fits 100 columns without cutting text, flags show no type."""
    import os
    import re
    import subprocess
    import sys

    from flowmotion.synth import CODECS, LENSES, SCENES
    from flowmotion_cli import main as cli

    # the run's settings' choices: tests/test_config.py::test_choices_are_the_registries
    assert cli.SCENE_NAMES == SCENES and cli.LENS_NAMES == LENSES and cli.CODEC_NAMES == tuple(CODECS)
    for command in ("", "run", "batch", "synth", "info", "eval", "camera", "version"):
        env = dict(os.environ, COLUMNS="100", TERM="dumb")
        args = [sys.executable, "-m", "flowmotion"] + ([command] if command else []) + ["--help"]
        text = subprocess.run(args, capture_output=True, text=True, env=env, check=True).stdout
        lines = text.splitlines()
        assert max(len(line) for line in lines) <= 100, command
        assert not any("…" in line for line in lines), command
        assert "<bool>" not in text, command
        # no type names as metavars (<int range>, <str>), no braces, every choice whole in the help
        assert not re.search(r"<[a-z\[\]]+( range)?>|\{\w+\}", text), (command, text)
        assert "|" not in text.replace("CxR|none", ""), command


def test_bad_choice_is_refused_before_any_work(tmp_path):
    res = invoke("run", tmp_path / "missing.mp4", "--estimator", "foo")
    assert res.exit_code == 2 and "foo" in res.stderr and "camera" not in res.stderr.lower()
    res = invoke("--version")
    assert res.exit_code == 0 and res.stdout.startswith("flowmotion ")


def test_progress_in_a_log_and_the_end_of_run_summary(tmp_path, monkeypatch):
    """Not on a terminal (a log, CI): progress lines on stderr; at the end the wall time, the
    statuses, the accuracy against --gt and the next commands on stdout."""
    from flowmotion_cli import main as cli

    monkeypatch.setattr(cli, "PROGRESS_EVERY_S", 0.0)
    res = invoke("synth", "corridor", "--out", tmp_path / "sc", "--frames", 8, "--size", "160x120", "-q")
    assert res.exit_code == 0
    res = invoke("run", tmp_path / "sc" / "corridor.mkv", "--camera", tmp_path / "sc" / "camera.json",
                 "--gt", tmp_path / "sc" / "groundtruth.tum", "--out", tmp_path / "out", "--samples", 500)
    assert res.exit_code == 0, res.stderr
    progress = [line for line in res.stderr.splitlines() if " frame pairs" in line]
    assert progress and progress[0].startswith("flowmotion: 1/7 frame pairs") and progress[-1].startswith("flowmotion: 7/7")
    out = res.stdout
    # 160x120 spans ~4 independent patches of the flow's error: uncertain, not ok (docs/degraded.md)
    assert re.search(r"7 frame pairs in [0-9.]+ s \([0-9.]+ pairs/s\): uncertain 7", out), out
    assert "against the ground truth: omega error median" in out and "heading error median" in out
    assert f"rerun {tmp_path / 'out' / 'recording.rrd'}" in out
    assert f"flowmotion eval {tmp_path / 'out'} --gt {tmp_path / 'sc' / 'groundtruth.tum'}" in out
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["pairs_per_s"] > 0 and summary["wall_s"] > 0 and "fps" not in summary
    assert summary["accuracy"]["pairs_compared"] == 7
    res = invoke("run", tmp_path / "sc" / "corridor.mkv", "--camera", tmp_path / "sc" / "camera.json",
                 "--out", tmp_path / "out2", "-q")
    assert res.exit_code == 0 and res.stdout == "" and res.stderr == ""


def test_messages_name_the_flags(tmp_path):
    """Out-of-range options are named by their flags (--samples, not max_samples), a size
    out of range is not a format error, and --hfov beside a calibration is refused as --fx is."""
    invoke("synth", "pan", "--out", tmp_path / "sc", "--frames", 4, "--size", "160x120", "-q")
    video, camera = tmp_path / "sc" / "pan.mkv", tmp_path / "sc" / "camera.json"
    cases = [(["--resize", "99999999999x2"], "--resize 99999999999x2 is out of range: 32 to 16384 pixels a side"),
             (["--resize", "12000x12000"], "--resize 12000x12000 is too large: 16384 pixels a side and 64 MP at most"),
             (["--start", 5, "--end", 5], "--end (5) must be after --start (5)"),
             (["--jobs", 300], "--jobs must be a whole number in (0, 256], got 300"),
             (["--hfov", 70], "give --camera or --hfov (a field of view assumed without a calibration), not both")]
    for extra, said in cases:
        res = invoke("run", video, "--camera", camera, "--out", tmp_path / "o", *extra)
        assert res.exit_code == 2 and said in res.stderr, (extra, res.stderr)
        assert not (tmp_path / "o").exists()
    # third review: --fx 0.001 ran (every pair nonsense): a pinhole's view is at most 179 deg, as --hfov's
    for extra, said in ((["--fx", "0.001"], "--fx 0.001 px on a frame 160 px wide is a 179.999 deg field of view"),
                        (["--fx", "100", "--fy", "0.01"], "--fy 0.01 px on a frame 120 px high is a 179.981 deg field")):
        res = invoke("run", video, "--out", tmp_path / "o", *extra)
        assert res.exit_code == 2 and said in res.stderr and "flags:" not in res.stderr, (extra, res.stderr)
        assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "o").exists()


def test_camera_conversion_says_what_it_drops(tmp_path):
    """Only camera.json carries a frame rate: a conversion to another format says it drops it."""
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps({"K": [[100, 0, 79.5], [0, 100, 59.5], [0, 0, 1]], "width": 160, "height": 120,
                               "fps": 30}))
    for to in ("ros", "colmap", "opencv", "kalibr"):
        res = invoke("camera", cam, "--to", to)
        assert res.exit_code == 0 and "fps (30 Hz) is dropped: " + to in res.stderr, (to, res.stderr)
    assert "dropped" not in invoke("camera", cam, "--to", "json").stderr


def test_eval_refuses_gyroscope_options_without_a_gyroscope_and_values_that_are_not_finite(tmp_path):
    """Found by a review: --gyro-offset nan ran (exit 3, 'covers none of the pairs'),
    --tolerance inf ran, and --gyro-offset/--gyro-axes without --gyro were silently ignored."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    for args, message in ((["--gyro", "g.csv", "--gyro-offset", "nan"], "--gyro-offset must be 'auto' or seconds"),
                          (["--gyro", "g.csv", "--gyro-offset", "inf"], "--gyro-offset must be 'auto' or seconds"),
                          (["--gyro-offset", "0.01"], "--gyro-offset needs --gyro"),
                          (["--gyro-axes", "x,y,z"], "--gyro-axes needs --gyro"),
                          (["--gt", "gt.tum", "--tolerance", "inf"], "--tolerance must be a finite number")):
        res = invoke("eval", run_dir, *args)
        assert res.exit_code == 2 and message in res.stderr, (args, res.exit_code, res.stderr)


@pytest.mark.parametrize("args, said", [
    (["run", "in.mp4", "--hfov", "nan"], "--hfov must be a number in [1, 179], got nan"),
    (["run", "in.mp4", "--hfov", "1e400"], "--hfov must be a number in [1, 179], got inf"),
    (["run", "in.mp4", "--fx", "nan"], "--fx must be a number in (0, 1e+06], got nan"),
    (["run", "in.mp4", "--fx", "1e9"], "--fx must be a number in (0, 1e+06], got 1000000000.0"),
    (["run", "in.mp4", "--fx", "100", "--dist", ""],
     "--dist needs its coefficients (k1,k2,p1,p2[,k3,...]), got an empty value; leave the flag out for none"),
    (["run", "in.mp4", "--fx", "100", "--dist", "1_0,0,0,0"],
     "--dist must be comma-separated numbers (k1,k2,p1,p2[,k3,...]), got '1_0,0,0,0'"),
    (["run", "in.mp4", "--fx", "100", "--cy", "nan"], "--cy must be a finite number, got nan"),
    (["run", "in.mp4", "--fx", "100", "--dist", "nan,0,0,0"],
     "--dist coefficients must be finite numbers of at most 10000 in size, got 'nan,0,0,0'"),
    (["run", "in.mp4", "--fx", "100", "--dist", "0.1"],
     "--dist takes 4, 5, 8, 12 or 14 OpenCV coefficients (k1,k2,p1,p2[,k3,...]), got 1: '0.1'"),
    (["run", "in.mp4", "--fx", "100", "--dist", "0.1,x,0,0"],
     "--dist must be comma-separated numbers (k1,k2,p1,p2[,k3,...]), got '0.1,x,0,0'"),
    (["batch", "in.mp4", "--out", "o", "--hfov", "nan"], "--hfov must be a number in [1, 179], got nan"),
    (["synth", "pan", "--out", "o", "--fps", "nan"], "--fps must be a finite number >= 1, got nan"),
    (["synth", "pan", "--out", "o", "--hfov", "nan"], "--hfov must be a number in [10, 170], got nan"),
    (["calibrate", "in.mp4", "--fps", "nan"], "--fps must be a number in [0.001, 100000], got nan"),
    (["info", "in.mp4", "--fps", "nan"], "--fps must be a number in (0, 100000], got nan"),
    (["eval", "run", "--gt", "gt.tum", "--tolerance", "nan"], "--tolerance must be a finite number >= 0, got nan"),
])
def test_nan_in_a_float_option_is_one_line_naming_the_flag(tmp_path, monkeypatch, args, said):
    """Review: a NaN in the commands' own float options was taken (info --fps nan printed fps nan),
    reached the library (--fx nan: 'flags: camera matrix K must be ...'; --dist nan,0,0,0: 'flags:
    distortion must have ...', after the input was read), or met typer's range
    check, which let it through (click) or said 'Input should be less than or equal to 179' of
    it (pydantic). Now one line naming the flag and its range, exit 2, before anything is read."""
    monkeypatch.chdir(tmp_path)  # nothing is read or written: the values are refused first
    res = invoke(*args)
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.exit_code == 2 and lines == [f"flowmotion: {said}"], (res.exit_code, res.stderr)
    assert not list(tmp_path.iterdir())
