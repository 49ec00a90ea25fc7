"""`--camera auto` and `flowmotion calibrate` on rendered clips whose focal length is known:
the estimate, its sigma, the not-observable exit, the fallback, batch and the manifest."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

import flowmotion as fm
from flowmotion.batch import BatchSettings, collect_inputs, read_manifest, run_batch
from flowmotion.io.camera import load_camera
from flowmotion_cli.main import app

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    """A pan (pure rotation, 60 degrees) and a static clip (one frame repeated, as images)."""
    from flowmotion.synth import render_scene, write_scene

    root = tmp_path_factory.mktemp("auto")
    clip = render_scene("pan", n_frames=48, size=(320, 240), hfov_deg=60.0)
    pan = write_scene(clip, root / "pan")
    still = root / "still"
    still.mkdir()
    frame = cv2.imread(str(root / "pan" / "frames" / "000000.png")) if (root / "pan" / "frames").is_dir() else None
    if frame is None:
        cap = cv2.VideoCapture(str(pan["video"]))
        ok, frame = cap.read()
        cap.release()
        assert ok
    for k in range(12):
        cv2.imwrite(str(still / f"{k:03d}.png"), frame)
    return {"pan": pan, "still": still, "focal": float(clip.camera.K[0, 0])}


def test_calibrate_writes_the_camera_within_two_percent(clips, tmp_path):
    res = invoke("calibrate", clips["pan"]["video"])
    assert res.exit_code == 0, res.stderr
    cam = json.loads(res.stdout)
    assert cam["K"][0][0] == pytest.approx(clips["focal"], rel=0.02)
    assert cam["K"][0][0] == cam["K"][1][1] and cam["K"][0][2] == 159.5 and cam["K"][1][2] == 119.5
    assert 0 < cam["f_sigma_px"] < 0.05 * cam["K"][0][0]
    assert "f = " in res.stderr and "frame pairs" in res.stderr
    # another format, to a file, read back as --camera reads it (f_sigma_px ignored by readers)
    out = tmp_path / "camera.yaml"
    res = invoke("calibrate", clips["pan"]["video"], "-o", out, "--to", "opencv", "-q")
    assert res.exit_code == 0 and res.stderr == "" and out.is_file()
    assert load_camera(out).fx == pytest.approx(cam["K"][0][0])
    # refused: an existing file, an unknown format, --end before --start
    assert invoke("calibrate", clips["pan"]["video"], "-o", out).exit_code == 4
    assert invoke("calibrate", clips["pan"]["video"], "--to", "yaml").exit_code == 2
    res = invoke("calibrate", clips["pan"]["video"], "--start", 5, "--end", 5)
    assert res.exit_code == 2 and "--end (5) must be after --start (5)" in res.stderr


def test_a_static_clip_is_not_observable_exit_6_and_no_file(clips, tmp_path):
    out = tmp_path / "camera.json"
    res = invoke("calibrate", clips["still"], "--fps", 10, "-o", out)
    assert res.exit_code == 6 and "f not observable from this clip" in res.stderr and "no frame pair moves" in res.stderr
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not out.exists()
    res = invoke("run", clips["still"], "--fps", 10, "--camera", "auto", "-o", tmp_path / "run", "--no-recording")
    assert res.exit_code == 6 and "--camera auto --hfov" in res.stderr
    assert not (tmp_path / "run").exists()  # refused before any output


def test_the_fallback_field_of_view_is_used_only_when_asked(clips, tmp_path):
    res = invoke("run", clips["still"], "--fps", 10, "--camera", "auto", "--hfov", 60, "-o", tmp_path / "run",
                 "--no-recording")
    assert res.exit_code == 0, res.stderr
    assert "f is not observable from this clip" in res.stderr and "60 deg horizontal field of view instead" in res.stderr
    assert "no camera given" not in res.stderr and res.stderr.count("not observable") == 1
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["camera"]["assumed"] and "calibration" not in summary["camera"]
    assert "no frame pair moves" in summary["camera"]["source"] and "not observable" in summary["notices"][0]
    res = invoke("run", clips["pan"]["video"], "--camera", "auto", "--fx", 300, "-o", tmp_path / "x")
    assert res.exit_code == 2 and "not both" in res.stderr


def test_run_camera_auto_writes_the_estimate_into_the_summary(clips, tmp_path):
    out = tmp_path / "run"
    res = invoke("run", clips["pan"]["video"], "--camera", "auto", "-o", out, "--no-recording", "--samples", 800)
    assert res.exit_code == 0, res.stderr
    assert "camera: f = " in res.stdout and "(--camera auto)" in res.stdout
    camera = json.loads((out / "summary.json").read_text())["camera"]
    assert camera["source"] == "auto" and not camera["assumed"]
    cal = camera["calibration"]
    assert cal["focal_px"] == pytest.approx(clips["focal"], rel=0.02)
    assert camera["K"][0][0] == pytest.approx(cal["focal_px"], abs=1e-3) and camera["f_sigma_px"] == pytest.approx(cal["focal_sigma_px"], rel=1e-3)
    assert cal["observable"] and cal["pairs_used"] >= 5 and len(cal["frame_pairs"]) == cal["pairs"]
    # the Python API takes the same word
    result = fm.run(clips["pan"]["video"], tmp_path / "api", "auto", fm.RunOptions(recording=False, max_samples=500))
    assert result.summary["camera"]["source"] == "auto"
    with pytest.raises(TypeError, match="'auto'"):
        fm.run(clips["pan"]["video"], tmp_path / "api2", "automatic")


def test_the_recording_shows_the_convergence(clips, tmp_path):
    out = tmp_path / "rec"
    res = invoke("run", clips["pan"]["video"], "--camera", "auto", "-o", out, "--samples", 500)
    assert res.exit_code == 0, res.stderr
    from rerun.chunk import RrdReader

    entities = {}
    for chunk in RrdReader(str(out / "recording.rrd")).stream().to_chunks():
        entities.setdefault(str(chunk.entity_path), []).append(chunk.to_record_batch())
    estimate = [v for b in entities["/series/calibration/estimate"] for name in b.schema.names
                if name.endswith("Scalars:scalars") for v in b.column(name).to_pylist() if v is not None]
    summary = json.loads((out / "summary.json").read_text())
    assert estimate and estimate[-1][0] == pytest.approx(summary["camera"]["calibration"]["focal_px"], abs=1e-3)
    assert "/series/calibration/pair" in entities and "/series/calibration/plus_sigma" in entities


def test_a_manifest_says_auto_and_batch_estimates_each_input(clips, tmp_path):
    from distributed import Client, LocalCluster

    manifest = tmp_path / "inputs.csv"
    with open(manifest, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["input", "camera", "fps"])
        w.writerow([clips["pan"]["video"], "auto", ""])
        w.writerow([clips["still"], "auto", "10"])
    rows = read_manifest(manifest)
    assert rows[0]["camera"] == "auto"  # a word, not a path beside the manifest
    items = collect_inputs([str(manifest)])
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        res = run_batch(items, tmp_path / "out", client, fm.RunOptions(recording=False, max_samples=500))
        assert [r["status"] for r in res.rows] == ["completed", "failed"]
        assert "f not observable" in res.rows[1]["message"]
        summary = json.loads((tmp_path / "out" / res.rows[0]["name"] / "summary.json").read_text())
        assert summary["camera"]["calibration"]["focal_px"] == pytest.approx(clips["focal"], rel=0.02)
        fallback = run_batch(items, tmp_path / "out2", client, fm.RunOptions(recording=False, max_samples=500),
                             BatchSettings(auto_fallback_hfov=60.0))
        assert [r["status"] for r in fallback.rows] == ["completed", "completed"]


def test_the_estimated_camera_rescales_its_sigma_with_resize(clips, tmp_path):
    out = tmp_path / "small"
    res = invoke("run", clips["pan"]["video"], "--camera", "auto", "--resize", "160x120", "-o", out, "--no-recording",
                 "--samples", 300)
    assert res.exit_code == 0, res.stderr
    camera = json.loads((out / "summary.json").read_text())["camera"]
    cal = camera["calibration"]
    assert camera["K"][0][0] == pytest.approx(cal["focal_px"] / 2, rel=1e-6)
    assert camera["f_sigma_px"] == pytest.approx(cal["focal_sigma_px"] / 2, rel=1e-3)
    assert np.isfinite(camera["f_sigma_px"])


def test_the_word_auto_only(clips, tmp_path, monkeypatch):
    """./auto is a file named auto (its camera used); --fy, --cy, --dist with --camera refused."""
    monkeypatch.chdir(tmp_path)
    from pathlib import Path

    (tmp_path / "auto").write_text((Path(clips["pan"]["video"]).parent / "camera.json").read_text())
    res = invoke("run", clips["pan"]["video"], "--camera", "./auto", "-o", tmp_path / "file", "--no-recording",
                 "--end", 4)
    assert res.exit_code == 0, res.stderr
    camera = json.loads((tmp_path / "file" / "summary.json").read_text())["camera"]
    assert "calibration" not in camera and camera["K"][0][0] == pytest.approx(clips["focal"])
    assert camera["source"] == "./auto"  # never the word of an estimated camera
    for extra in (["--fy", 100], ["--cy", 10], ["--dist", "0.1,0,0,0"]):
        res = invoke("run", clips["pan"]["video"], "--camera", "auto", *extra, "-o", tmp_path / "x")
        assert res.exit_code == 2 and "not both" in res.stderr and extra[0] in res.stderr
    res = invoke("batch", clips["pan"]["video"], "--camera", "auto", "--hfov", 500, "-o", tmp_path / "b")
    assert res.exit_code == 2


def test_a_cut_stream_is_estimated_from_the_frames_before_the_cut(clips, tmp_path):
    from pathlib import Path

    video = Path(clips["pan"]["video"])
    cut = tmp_path / f"cut{video.suffix}"
    data = video.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.75)])
    res = invoke("run", cut, "--camera", "auto", "-o", tmp_path / "run", "--no-recording", "--samples", 300)
    assert res.exit_code == 5, res.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["status"] == "truncated" and summary["frames_processed"] > 10
    assert "camera: f = " in res.stdout  # said though the run ended early
    assert summary["camera"]["calibration"]["focal_px"] == pytest.approx(clips["focal"], rel=0.03)


def test_calibrate_called_in_process_gives_the_callers_signal_handlers_back(clips, tmp_path):
    """The command line's calibrate ignores a signal once its file is written (the process is
    ending); called in-process it left SIGINT and SIGTERM ignored in the caller for good: every
    flowmotion started from that caller afterwards (tests/test_safety.py after this file) then
    kept them ignored and could not be stopped."""
    import signal

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    res = invoke("calibrate", clips["pan"]["video"], "-o", tmp_path / "c.json", "-q")
    assert res.exit_code == 0 and (tmp_path / "c.json").is_file()
    assert {s: signal.getsignal(s) for s in before} == before


def test_calibrate_output_errors_and_a_one_frame_clip(clips, tmp_path):
    res = invoke("calibrate", clips["pan"]["video"], "-o", tmp_path / "no" / "such" / "c.json")
    assert res.exit_code == 4 and "is not a folder" in res.stderr
    one = tmp_path / "one"
    one.mkdir()
    cv2.imwrite(str(one / "0.png"), np.full((64, 64), 128, np.uint8))
    res = invoke("calibrate", one, "--fps", 10)
    assert res.exit_code != 0 and "Traceback" not in res.stderr


def test_calibrate_takes_ctrl_c_and_leaves_no_file(clips, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "c.json"
    command = [sys.executable, "-m", "flowmotion", "calibrate", str(clips["pan"]["video"]), "-o", str(out)]
    began = time.perf_counter()
    subprocess.run(command[:-2], capture_output=True, check=True)  # how long a whole estimate takes here
    whole = time.perf_counter() - began
    proc = subprocess.Popen(command, stderr=subprocess.PIPE, text=True)
    time.sleep(0.8 * whole)  # past the imports, inside the estimate
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    if proc.returncode == 0:  # the estimate had ended before the signal: the file is complete
        assert out.is_file() and json.loads(out.read_text())["K"]
    else:
        assert proc.returncode == 130 and "interrupted" in err and "Traceback" not in err
        assert not out.exists()


def test_an_empty_camera_is_bad_usage_and_a_video_keeps_its_frame_rate(clips, tmp_path):
    res = invoke("run", clips["pan"]["video"], "--camera", "", "-o", tmp_path / "x")
    assert res.exit_code == 2 and "empty" in res.stderr
    res = invoke("calibrate", clips["pan"]["video"], "-q")
    assert res.exit_code == 0 and json.loads(res.stdout)["fps"] == pytest.approx(30.0)
