"""The command line: exit codes, messages, outputs (typer's CliRunner, no subprocess)."""

import json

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
    assert res.exit_code == 0 and "WARNING" in res.stderr
    summary = json.loads((tmp_path / "nocam" / "summary.json").read_text())
    assert summary["camera"]["assumed"] and summary["notices"]
    # Flags instead of a camera file.
    res = invoke("run", tmp_path / "sc" / "corridor.mkv", "--fx", 114.3, "--out", tmp_path / "flags", "--no-recording")
    assert res.exit_code == 0, res.stderr


@pytest.mark.parametrize("args,code,text", [
    (["run", "missing.mp4"], 3, "not found"),
    (["info", "missing.mp4"], 3, "not found"),
    (["synth", "castle", "--out", "x"], 2, "unknown scene"),
])
def test_bad_input_exit_codes(tmp_path, args, code, text):
    res = invoke(*args)
    assert res.exit_code == code and text in res.stderr and "Traceback" not in res.stderr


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
    assert "omega error median" in res.stdout and (tmp_path / "r" / "eval.json").is_file()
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
