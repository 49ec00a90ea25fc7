"""Nothing lost, nothing invented: bad input, --overwrite, signals and cut streams.

Each case of docs/pipeline.md's failure table: the exit code, a one-line message without a
traceback, and what is left on disk. Signals are sent to a real ``flowmotion`` process.
"""

import errno
import json
import re
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from flowmotion_cli.main import app

runner = CliRunner()
FLOWMOTION = Path(sys.executable).with_name("flowmotion")


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def one_line_error(res, code):
    assert res.exit_code == code, (res.exit_code, res.stderr)
    if code == 2 and res.stderr.startswith("Usage:"):  # the command line's own range checks (click)
        assert "Traceback" not in res.stderr and "Invalid value" in res.stderr, res.stderr
        return res.stderr
    assert "Traceback" not in res.stderr and res.stderr.strip().startswith("flowmotion: "), res.stderr
    lines = [line for line in res.stderr.splitlines() if line.strip() and not line.startswith(("flowmotion: note", "flowmotion: WARNING"))]
    assert len(lines) == 1, res.stderr
    return res.stderr


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    d = tmp_path_factory.mktemp("clip")
    res = invoke("synth", "corridor", "--out", d, "--frames", 12, "--size", "160x120", "-q", "--overwrite")
    assert res.exit_code == 0, res.stderr
    return {"video": d / "corridor.mkv", "camera": d / "camera.json", "gt": d / "groundtruth.tum", "dir": d}


def run_clip(clip, out, *extra):
    return invoke("run", clip["video"], "--camera", clip["camera"], "--out", out, "--no-recording", "-q",
                  "--samples", 400, *extra)


def rows(path):
    return path.read_text().splitlines()[1:]


# ---------------------------------------------------------------- --overwrite


def test_overwrite_never_writes_through_links(clip, tmp_path):
    out = tmp_path / "out"
    assert run_clip(clip, out).exit_code == 0
    target = tmp_path / "precious.csv"
    target.write_text("do not touch\n")
    (out / "regions.csv").unlink()
    (out / "regions.csv").symlink_to(target)
    (out / "summary.json.tmp").symlink_to(target)
    res = run_clip(clip, out, "--overwrite")
    assert res.exit_code == 0, res.stderr
    assert target.read_text() == "do not touch\n"
    assert not (out / "regions.csv").is_symlink() and rows(out / "regions.csv")
    assert not (out / ".flowmotion-previous").exists()


def test_failing_overwrite_keeps_previous_results(clip, tmp_path):
    out = tmp_path / "out"
    assert run_clip(clip, out).exit_code == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    # Found before any output is touched: a start beyond the clip, a bad --gt, a bad --fps.
    gt = tmp_path / "garbage.tum"
    gt.write_text("1 2 3\n")
    for extra, code in ((("--start", 500), 3), (("--gt", gt), 3), (("--fps", 0), 2), (("--flow", "nope"), 2)):
        res = run_clip(clip, out, "--overwrite", *extra)
        one_line_error(res, code)
        assert {p.name: p.read_bytes() for p in out.iterdir()} == before, extra
    # Found only once the run has started (fewer than two frames in the range): the old files come back.
    res = run_clip(clip, out, "--overwrite", "--start", 11)
    one_line_error(res, 3)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_an_overwrite_interrupted_before_its_first_pair_says_its_own_pairs(clip, tmp_path, monkeypatch):
    """Review: `run --overwrite` stopped by Ctrl-C before its first pair said "interrupted; 11
    frame pairs written to DIR": the previous run's count, read from its summary.json put back.
    This run wrote none, and the previous outputs are there as they were."""
    from flowmotion.errors import Interrupted

    out = tmp_path / "out"
    assert run_clip(clip, out).exit_code == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def ctrl_c(*args, **kwargs):  # a Ctrl-C while the first pair is measured (--jobs 1: in this process)
        raise Interrupted()

    monkeypatch.setattr("flowmotion.pipeline.measure_pair", ctrl_c)
    res = run_clip(clip, out, "--overwrite", "--jobs", 1)
    line = one_line_error(res, 130)
    assert "interrupted; 0 frame pairs written, the previous outputs in" in line and "11 frame" not in line, line
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_an_overwrite_stopped_while_its_first_pair_is_measured_keeps_the_previous_outputs(clip, tmp_path, monkeypatch):
    """Review: a Ctrl-C that came while the first pair was measured was only taken after that
    pair was written, and the previous outputs were gone ("1 frame pair written"); on a first
    run after install the first pair waits a minute or two for the kernels to compile."""
    import os
    import signal

    from flowmotion import pipeline

    out = tmp_path / "out"
    assert run_clip(clip, out).exit_code == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    measure = pipeline.measure_pair

    def measured_then_ctrl_c(prev, frame, settings):
        m = measure(prev, frame, settings)
        os.kill(os.getpid(), signal.SIGINT)  # taken by the run's handler: a stop request, not an exception
        return m

    monkeypatch.setattr("flowmotion.pipeline.measure_pair", measured_then_ctrl_c)
    line = one_line_error(run_clip(clip, out, "--overwrite", "--jobs", 1), 130)
    assert "0 frame pairs written, the previous outputs in" in line, line
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


KILLED_BEFORE_FIRST_PAIR = """
import os, signal, sys
import flowmotion as fm
from flowmotion import pipeline
from flowmotion.io.camera import load_camera

write = pipeline._RunWriter.write

def killed(self, pairs):  # SIGKILL as the first pair is about to be written
    if pairs:
        os.kill(os.getpid(), signal.SIGKILL)
    write(self, pairs)

pipeline._RunWriter.write = killed
video, camera, out = sys.argv[1:4]
fm.run(video, out, load_camera(camera), fm.RunOptions(overwrite=True, recording=False, jobs=1, max_samples=400,
                                                     smooth=True))  # a file the run before had not: smoothed
"""


def test_outputs_an_overwrite_killed_before_its_first_pair_left_aside_are_said_where_they_are(clip, tmp_path):
    """Review: `run --overwrite` killed (SIGKILL) after it had moved the previous outputs into
    .flowmotion-previous/ and before its first pair: nothing told the user where they were. The
    next run, refused, says where they are and how to put them back; eval says it too; the next
    --overwrite run says it deletes them once it has its first pair."""
    out = tmp_path / "out"
    assert run_clip(clip, out).exit_code == 0
    before = (out / "motion.csv").read_bytes()
    names_before = sorted(p.name for p in out.iterdir())
    killed = subprocess.run([sys.executable, "-c", KILLED_BEFORE_FIRST_PAIR, str(clip["video"]), str(clip["camera"]),
                             str(out)], capture_output=True, text=True, timeout=300)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    stash = out / ".flowmotion-previous"
    assert (stash / "motion.csv").read_bytes() == before and not rows(out / "motion.csv")

    line = one_line_error(run_clip(clip, out), 4)
    assert f"the previous outputs are in {stash}" in line, line
    assert f"rm -f {out / 'trajectory_smoothed.tum'} && mv {stash}/* {out}/ && rm -r {stash} && rm -f " \
        f"{out / '.flowmotion-lock'}" in line, line  # the killed run's own file too (third review: it was left)
    assert "--overwrite deletes them" in line, line
    # the command it gives, run on a copy, puts the folder back as it was: nothing of the killed run left
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    restore = line.split("`")[1].replace(str(out), str(copy))
    subprocess.run(["sh", "-c", restore], check=True, timeout=60)
    assert sorted(p.name for p in copy.iterdir()) == names_before, sorted(p.name for p in copy.iterdir())
    assert (copy / "motion.csv").read_bytes() == before
    assert invoke("eval", copy, "--gt", clip["gt"], "-q").exit_code == 0
    res = invoke("eval", out, "--gt", clip["gt"])
    line = one_line_error(res, 3)
    assert f"the previous outputs are in {stash}" in line and "mv " in line, line
    res = invoke("run", clip["video"], "--camera", clip["camera"], "--out", out, "--no-recording", "--samples", 400,
                 "--overwrite")
    assert res.exit_code == 0, res.stderr
    assert f"{stash} holds the previous outputs" in res.stderr and "deletes them once it has its first pair" \
        in res.stderr, res.stderr
    assert not stash.exists() and rows(out / "motion.csv")


def test_a_stash_removed_under_the_run_is_not_restored_over_the_folders_files(tmp_path):
    """Fifth review: the previous outputs put back by hand while an --overwrite run was stopped
    before its first pair (the restore command batch gave for a live run's folder): the run, ending
    without a pair, deleted the folder's outputs (those put back) and failed with a FileNotFoundError
    on the missing .flowmotion-previous. With the stash gone there is nothing to put back: the
    folder's files stay as they are."""
    from flowmotion.pipeline import PREVIOUS_DIR, _OutputDir

    out = tmp_path / "out"
    out.mkdir()
    (out / "motion.csv").write_text("previous\n")
    outdir = _OutputDir(out, overwrite=True)
    try:
        assert (out / PREVIOUS_DIR / "motion.csv").read_text() == "previous\n"
        (out / "motion.csv").write_text("the new run's header\n")
        os.replace(out / PREVIOUS_DIR / "motion.csv", out / "motion.csv")  # put back by hand
        shutil.rmtree(out / PREVIOUS_DIR)
        assert outdir.restore() is False
    finally:
        outdir.release()
    assert (out / "motion.csv").read_text() == "previous\n"


def test_the_restore_command_works_for_a_folder_named_like_an_option(tmp_path, monkeypatch):
    """Third review: for `--out=-reldash` the printed restore command was `mv -reldash/...`, which
    mv took for options (nothing restored). Paths starting with '-' are given as ./-reldash."""
    from flowmotion.pipeline import PREVIOUS_DIR, STASH_MARKER, previous_outputs_note

    monkeypatch.chdir(tmp_path)
    folder = Path("-reldash")
    (folder / PREVIOUS_DIR).mkdir(parents=True)
    (folder / PREVIOUS_DIR / STASH_MARKER).write_text("")
    (folder / PREVIOUS_DIR / "motion.csv").write_text("the previous run's\n")
    (folder / "motion.csv").write_text("the killed run's header\n")
    (folder / "trajectory_smoothed.tum").write_text("# the killed run's\n")
    (folder / "notes.txt").write_text("mine")
    note = previous_outputs_note(folder)
    restore = note.split("`")[1]
    assert "./-reldash/" in restore, restore
    subprocess.run(["sh", "-c", restore], check=True, timeout=60)
    assert sorted(p.name for p in folder.iterdir()) == ["motion.csv", "notes.txt"]
    assert (folder / "motion.csv").read_text() == "the previous run's\n"


def test_overwrite_removes_stale_outputs_only(clip, tmp_path):
    out = tmp_path / "out"
    res = invoke("run", clip["video"], "--camera", clip["camera"], "--out", out, "-q", "--samples", 400)
    assert res.exit_code == 0 and (out / "recording.rrd").is_file()
    assert invoke("eval", out, "--gt", clip["gt"], "-q").exit_code == 0
    (out / "notes.txt").write_text("mine")
    assert run_clip(clip, out, "--overwrite").exit_code == 0
    names = {p.name for p in out.iterdir()}
    assert "recording.rrd" not in names and "eval.json" not in names and "eval_omega.png" not in names
    assert {"motion.csv", "trajectory.tum", "regions.csv", "summary.json", "notes.txt"} <= names
    assert (out / "notes.txt").read_text() == "mine"


# ---------------------------------------------------------------- bad input, one line each


@pytest.mark.parametrize("field,value", [
    ("width", [320]), ("width", 1e400), ("width", "wide"), ("width", 12.5), ("height", -1), ("dist", {"k1": 0}),
    ("dist", [0.1, "x", 0, 0]), ("K", [[500, 0, 80], [0, 500, 60], [0, 0, 2]]), ("K", [[500, 0, 80], [0, 500, 60]]),
    ("K", [[-5, 0, 80], [0, 500, 60], [0, 0, 1]]), ("fps", -30), ("fps", "fast"), ("model", "fisheye"),
])
def test_bad_camera_fields(clip, tmp_path, field, value):
    data = json.loads(clip["camera"].read_text())
    data[field] = value
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps(data))
    res = invoke("run", clip["video"], "--camera", cam, "--out", tmp_path / "out", "--no-recording", "-q")
    err = one_line_error(res, 3)
    assert str(cam) in err and (field in err or field == "K" or field == "model")
    assert not (tmp_path / "out").exists()


def test_bad_inputs_one_line_each(clip, tmp_path):
    (tmp_path / "text.mp4").write_text("not a video")
    (tmp_path / "empty").mkdir()
    cut = tmp_path / "cut.csv"
    cut.write_text("frame,t\n0,0.0\n")
    cases = [
        (("run", tmp_path / "missing.mp4"), 3),
        (("run", tmp_path / "text.mp4"), 3),
        (("run", tmp_path / "empty"), 3),
        (("run", clip["video"], "--camera", clip["camera"], "--timestamps", tmp_path / "none.txt"), 3),
        (("run", clip["video"], "--camera", clip["camera"], "--resize", "80x60", "--fps", "-1"), 2),
        (("run", clip["video"], "--camera", clip["camera"], "--hfov", 0), 2),
        (("run", clip["video"], "--camera", clip["camera"], "--estimator", "foo"), 2),
        (("run", clip["video"], "--camera", clip["camera"], "--fb-check", "foo"), 2),
        (("run", clip["video"], "--camera", clip["camera"], "--prewarp", "sometimes"), 2),
        (("run", clip["video"], "--camera", clip["camera"], "--jobs", 0), 2),
        (("synth", "corridor", "--out", clip["video"]), 4),
        (("synth", "corridor", "--out", clip["video"] / "sub"), 4),
        (("run", clip["video"], "--camera", clip["camera"], "--out", clip["video"] / "sub"), 4),
        (("info", tmp_path / "text.mp4"), 3),
        (("eval", tmp_path / "nowhere", "--gt", clip["gt"]), 3),
    ]
    for args, code in cases:
        res = invoke(*args, *(("--out", tmp_path / "o") if args[0] == "run" and "--out" not in args else ()))
        one_line_error(res, code)
    assert not (tmp_path / "o").exists()


def test_camera_size_checked_with_resize(clip, tmp_path):
    data = json.loads(clip["camera"].read_text())
    data["width"], data["height"] = 320, 180  # another camera (another aspect ratio)
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps(data))
    res = invoke("run", clip["video"], "--camera", cam, "--resize", "80x60", "--out", tmp_path / "o", "-q")
    assert "--rescale-camera" in one_line_error(res, 3)
    res = invoke("run", clip["video"], "--camera", cam, "--resize", "80x60", "--rescale-camera",
                 "--out", tmp_path / "o", "--no-recording", "--samples", 300)
    assert res.exit_code == 0, res.stderr
    assert "aspect ratio" in json.dumps(json.loads((tmp_path / "o" / "summary.json").read_text())["notices"])


def test_non_utf8_file_name_is_refused_not_crashed(clip, tmp_path):
    name = os.fsdecode(b"clip-\xff\xfe.mkv")
    shutil.copy(clip["video"], tmp_path / name)
    res = invoke("run", tmp_path / name, "--camera", clip["camera"], "--out", tmp_path / "o")
    assert "UTF-8" in one_line_error(res, 3)
    res = invoke("info", tmp_path / name)
    one_line_error(res, 3)


def test_mixed_image_sizes_and_tiny_frames(tmp_path):
    import cv2

    seq = tmp_path / "seq"
    seq.mkdir()
    rng = np.random.default_rng(0)
    for k in range(4):
        size = (120, 160) if k != 2 else (100, 160)
        cv2.imwrite(str(seq / f"{k:03d}.png"), rng.integers(0, 255, size, dtype=np.uint8))
    res = invoke("run", seq, "--fps", 30, "--out", tmp_path / "o", "--no-recording", "-q")
    assert "002.png" in one_line_error(res, 3)
    tiny = tmp_path / "tiny"
    tiny.mkdir()
    for k in range(3):
        cv2.imwrite(str(tiny / f"{k}.png"), rng.integers(0, 255, (16, 16), dtype=np.uint8))
    res = invoke("run", tiny, "--fps", 30, "--out", tmp_path / "t", "-q")
    assert "too small" in one_line_error(res, 3)
    res = invoke("info", tiny / "0.png", "--json")
    assert res.exit_code == 3  # one 16x16 image: too small, said as such


def test_single_image_info(tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "one.png"), np.full((64, 64), 128, np.uint8))
    res = invoke("info", tmp_path / "one.png", "--json")
    assert res.exit_code == 0 and json.loads(res.stdout)["n_frames"] == 1


def test_eval_refuses_what_it_cannot_compare(clip, tmp_path):
    out = tmp_path / "out"
    assert run_clip(clip, out).exit_code == 0
    motion = out / "motion.csv"
    text = motion.read_text()
    motion.write_text(text[: len(text) - 25])  # the last line cut
    assert "line" in one_line_error(invoke("eval", out, "--gt", clip["gt"]), 3)
    header, *body = text.splitlines()
    cols = header.split(",")
    k = cols.index("wz")
    motion.write_text("\n".join(",".join(v for i, v in enumerate(line.split(",")) if i != k)
                                for line in [header] + body) + "\n")
    assert "wz" in one_line_error(invoke("eval", out, "--gt", clip["gt"]), 3)
    motion.write_text(text)
    shifted = tmp_path / "shifted.tum"
    gt = np.loadtxt(clip["gt"])
    gt[:, 0] += 1000.0
    np.savetxt(shifted, gt)
    assert "no frame pair" in one_line_error(invoke("eval", out, "--gt", shifted, "--match", "timestamp"), 3)
    # A run where no pair has an estimate: said, not a table of NaN.
    lines = text.splitlines()
    cols = lines[0].split(",")
    nan_rows = []
    for line in lines[1:]:
        v = line.split(",")
        for c in ("wx", "wy", "wz"):
            v[cols.index(c)] = "nan"
        v[cols.index("status")] = "degenerate"
        nan_rows.append(",".join(v))
    motion.write_text("\n".join([lines[0]] + nan_rows) + "\n")
    assert "no pair has an estimate" in one_line_error(invoke("eval", out, "--gt", clip["gt"]), 3)


# ---------------------------------------------------------------- cut streams


@pytest.mark.parametrize("codec,suffix", [("ffv1", "mkv"), ("mjpg", "avi")])
def test_truncated_stream_is_said_and_kept(tmp_path, codec, suffix):
    res = invoke("synth", "corridor", "--out", tmp_path / "sc", "--frames", 40, "--size", "160x120",
                 "--codec", codec, "-q")
    assert res.exit_code == 0, res.stderr
    video = tmp_path / "sc" / f"corridor.{suffix}"
    data = video.read_bytes()
    cut = tmp_path / f"cut.{suffix}"
    cut.write_bytes(data[: len(data) // 2])
    res = invoke("run", cut, "--camera", tmp_path / "sc" / "camera.json", "--out", tmp_path / "o",
                 "--samples", 300, "-q")
    err = one_line_error(res, 5)
    assert "40" in err and "cut or corrupt" in err
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    n = len(rows(tmp_path / "o" / "motion.csv"))
    assert summary["status"] == "truncated" and 10 <= n < 38 and summary["frames_processed"] == n
    assert len(rows(tmp_path / "o" / "trajectory.tum")) == n + 1  # a comment line, then a pose per frame
    res = invoke("run", video, "--camera", tmp_path / "sc" / "camera.json", "--out", tmp_path / "whole",
                 "--samples", 300, "-q", "--no-recording")
    assert res.exit_code == 0
    whole = rows(tmp_path / "whole" / "motion.csv")
    assert rows(tmp_path / "o" / "motion.csv") == whole[:n]


# ---------------------------------------------------------------- signals, on a real process


def _start(args, tmp_path):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([str(FLOWMOTION), *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, cwd=tmp_path)


def _wait_for_handlers(proc, timeout=30.0):
    """Wait until the process catches SIGTERM (Linux: bit 15 of SigCgt in /proc/PID/status), i.e.
    flowmotion's launcher has installed its handlers; Python catches SIGTERM only when told to."""
    status = Path(f"/proc/{proc.pid}/status")
    if not status.exists():
        time.sleep(0.3)  # no /proc: a generous guess at the interpreter's start-up
        return
    t0 = time.time()
    while time.time() - t0 < timeout:
        try:
            caught = next(line for line in status.read_text().splitlines() if line.startswith("SigCgt:"))
        except (OSError, StopIteration):
            caught = "SigCgt:\t0"
        if int(caught.split()[1], 16) >> (signal.SIGTERM - 1) & 1:
            return
        if proc.poll() is not None:
            raise AssertionError(f"the process ended while starting: {proc.communicate()}")
        time.sleep(0.002)
    raise AssertionError("the launcher never installed its signal handlers")


def _wait_for_rows(motion: Path, n: int, proc, timeout=120.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if motion.is_file() and len(motion.read_text().splitlines()) > n:
            return
        if proc.poll() is not None:
            raise AssertionError(f"the run ended early: {proc.communicate()}")
        time.sleep(0.1)
    raise AssertionError("no rows appeared")


@pytest.fixture(scope="module")
def long_clip(tmp_path_factory):
    d = tmp_path_factory.mktemp("long")
    res = invoke("synth", "corridor", "--out", d, "--frames", 150, "--size", "320x240", "-q")
    assert res.exit_code == 0, res.stderr
    return {"video": d / "corridor.mkv", "camera": d / "camera.json", "dir": d}


@pytest.mark.parametrize("sig,code,status", [(signal.SIGTERM, 143, "terminated"), (signal.SIGINT, 130, "interrupted")])
@pytest.mark.parametrize("jobs", [1, 2])
def test_signal_leaves_whole_valid_files(long_clip, tmp_path, sig, code, status, jobs):
    out = tmp_path / "out"
    proc = _start(["run", long_clip["video"], "--camera", long_clip["camera"], "--out", out, "--jobs", jobs,
                   "--samples", 500], tmp_path)
    _wait_for_rows(out / "motion.csv", 8, proc)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == code, stderr
    assert "Traceback" not in stderr and status.split("ed")[0][:6] in stderr.lower()
    summary = json.loads((out / "summary.json").read_text())
    motion = rows(out / "motion.csv")
    assert summary["status"] == status
    assert summary["frames_processed"] == len(motion) == sum(summary["counts"].values())
    assert all(len(r.split(",")) == len(motion[0].split(",")) for r in motion)
    tum = [line for line in (out / "trajectory.tum").read_text().splitlines() if not line.startswith("#")]
    assert len(tum) == len(motion) + 1
    rerun = Path(sys.executable).with_name("rerun")
    if rerun.is_file():
        check = subprocess.run([str(rerun), "rrd", "verify", str(out / "recording.rrd")], capture_output=True,
                               text=True, timeout=120)
        assert check.returncode == 0, check.stderr[-2000:]
    time.sleep(0.5)
    left = subprocess.run(["pgrep", "-f", "multiprocessing.forkserver|multiprocessing-fork"], capture_output=True,
                          text=True).stdout.split()
    mine = [p for p in left if _parent_chain_contains(int(p), proc.pid)]
    assert not mine, "worker processes left behind"


def _parent_chain_contains(pid: int, ancestor: int) -> bool:
    for _ in range(10):
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return False
        pid = int(fields[1])
        if pid == ancestor:
            return True
        if pid <= 1:
            return False
    return False


def test_sigkill_leaves_valid_rows_and_no_workers(long_clip, tmp_path):
    out = tmp_path / "out"
    proc = _start(["run", long_clip["video"], "--camera", long_clip["camera"], "--out", out, "--jobs", 2,
                   "--samples", 500, "--no-recording"], tmp_path)
    _wait_for_rows(out / "motion.csv", 8, proc)

    def descendants():
        children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
        return children + [g for c in children
                           for g in subprocess.run(["pgrep", "-P", c], capture_output=True, text=True).stdout.split()]

    # The run measures its first pairs itself while the workers start: wait for them.
    deadline = time.time() + 60
    while len(children := descendants()) < 4 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    assert len(children) >= 4  # the fork server, its two workers and a resource tracker
    proc.kill()
    proc.communicate(timeout=30)
    motion = rows(out / "motion.csv")
    assert motion and all(len(r.split(",")) == len(motion[0].split(",")) for r in motion)
    assert json.loads((out / "summary.json").read_text())["status"] == "running"  # what a killed run can say
    deadline = time.time() + 10
    while time.time() < deadline and any(Path(f"/proc/{c}").exists() for c in children):
        time.sleep(0.2)
    alive = [c for c in children if Path(f"/proc/{c}").exists()
             and "zombie" not in Path(f"/proc/{c}/status").read_text().lower()]
    assert not alive, f"children outlived a killed run: {alive}"


@pytest.mark.parametrize("delay", [0.15, 0.6, 1.2, 2.0])
def test_early_signal_ends_cleanly(long_clip, tmp_path, delay):
    """A signal while the command starts (imports, checks, worker start-up): one line, its
    exit code, no traceback, no hang, no process left, and never a summary that lies."""
    out = tmp_path / "out"
    proc = _start(["run", long_clip["video"], "--camera", long_clip["camera"], "--out", out, "--jobs", 2,
                   "--samples", 500], tmp_path)
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode in (130, 0), stderr  # 0: it had finished
    assert "Traceback" not in stderr and "Error" not in stderr, stderr
    if (out / "summary.json").is_file():
        summary = json.loads((out / "summary.json").read_text())
        assert summary["status"] in ("interrupted", "completed")
        assert summary["frames_processed"] == len(rows(out / "motion.csv"))
    if "outputs so far are in" in stderr:
        assert (out / "summary.json").is_file()


def test_a_stop_at_startup_removes_the_output_folders_the_run_created_and_left_empty(clip, tmp_path, monkeypatch):
    """Review: a SIGTERM as `run --jobs 2` started left the --out folder it had created, empty
    (the signal taken after the folder was made, before its first file). A folder the run (or
    batch) created and wrote nothing into is removed, with the parents it created; one the user
    made is kept."""
    import signal as signals

    from flowmotion import pipeline

    start = pipeline._RunWriter.__init__

    def terminated_as_it_starts(self, *args, **kwargs):  # two SIGTERMs once the folder is made, before
        os.kill(os.getpid(), signals.SIGTERM)  # its first file: the second raises Terminated at once
        os.kill(os.getpid(), signals.SIGTERM)
        time.sleep(1)  # the handler runs here
        start(self, *args, **kwargs)

    monkeypatch.setattr(pipeline._RunWriter, "__init__", terminated_as_it_starts)
    out = tmp_path / "new" / "runs" / "out"
    res = run_clip(clip, out, "--jobs", 2)
    line = one_line_error(res, 143)
    assert line.strip() == "flowmotion: terminated (SIGTERM)", line
    assert not (tmp_path / "new").exists(), sorted(str(p) for p in tmp_path.rglob("*"))
    mine = tmp_path / "mine"
    mine.mkdir()
    one_line_error(run_clip(clip, mine, "--jobs", 2), 143)
    assert mine.is_dir() and not list(mine.iterdir())

    from flowmotion import batch
    from flowmotion.errors import Terminated

    def terminated(self, *args, **kwargs):
        raise Terminated()

    monkeypatch.setattr(batch._Batch, "plan", terminated)
    monkeypatch.setattr(batch, "local_cluster", lambda n: distributed_local_cluster())
    out = tmp_path / "batch" / "out"
    res = invoke("batch", clip["video"], "--out", out, "-q")
    line = one_line_error(res, 143)
    assert "nothing written" in line and not (tmp_path / "batch").exists(), line


def distributed_local_cluster():
    from distributed import LocalCluster

    return LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None)


def test_every_expected_failure_maps_to_its_code(clip, tmp_path):
    """Errors raised deep in the library (regions, masks, ground truth) reach the user as
    their own exit code, not as 'a bug' (exit 1)."""
    bad_gt = tmp_path / "gt.tum"
    bad_gt.write_bytes(b"\xff\xfe\x00 not text")
    empty_mask = tmp_path / "mask.png"
    import cv2

    cv2.imwrite(str(empty_mask), np.zeros((120, 160), np.uint8))
    for extra, code in ((("--regions", "0x0"), 2), (("--regions", "banana"), 2), (("--gt", bad_gt), 3),
                        (("--mask", empty_mask), 3), (("--mask", tmp_path / "none.png"), 3),
                        (("--fx", -100), 2), (("--start", 10, "--end", 5), 2), (("--resize", "10x10"), 2)):
        args = ["run", clip["video"], "--out", tmp_path / "o", "-q", *extra]
        if "--fx" not in extra:
            args[2:2] = ["--camera", clip["camera"]]
        one_line_error(invoke(*args), code)
        assert not (tmp_path / "o").exists(), extra


def test_second_review_cases(clip, tmp_path):
    """Found by the second hostile review: pipes and devices as files, absurd cameras, a
    user's file where the stash goes, a huge --resize."""
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    for extra in (("--gt", "/dev/zero"), ("--timestamps", "/dev/zero"), ("--gt", fifo), ("--timestamps", fifo)):
        assert "not a regular file" in one_line_error(run_clip(clip, tmp_path / "o", *extra), 3)
    data = json.loads(clip["camera"].read_text())
    for key, value in (("K", [[1e308, 0, 80], [0, 1e308, 60], [0, 0, 1]]), ("K", [[250, 0, 1e9], [0, 250, -1e9], [0, 0, 1]]),
                       ("dist", [1e308, 0, 0, 0, 0]), ("dist", [[0, 0], [0, 0]])):
        cam = tmp_path / "cam.json"
        cam.write_text(json.dumps({**data, key: value}))
        res = invoke("run", clip["video"], "--camera", cam, "--out", tmp_path / "o", "-q")
        one_line_error(res, 3)
    assert "not a regular file" in one_line_error(
        invoke("run", clip["video"], "--camera", tmp_path, "--out", tmp_path / "o"), 3)
    one_line_error(run_clip(clip, tmp_path / "o", "--resize", "20000x20000"), 2)
    assert not (tmp_path / "o").exists()
    out = tmp_path / "good"
    assert run_clip(clip, out).exit_code == 0
    (out / ".flowmotion-previous").write_text("the user's own notes")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert ".flowmotion-previous" in one_line_error(run_clip(clip, out, "--overwrite"), 4)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_two_frames_short_is_truncated(clip, tmp_path):
    """A stream two frames short of its container's count (a corrupt tail) is not 'completed'."""
    import cv2

    data = clip["video"].read_bytes()
    cut = tmp_path / "cut.mkv"

    def decoded(n_bytes):
        cut.write_bytes(data[:n_bytes])
        cap = cv2.VideoCapture(str(cut))
        k = 0
        while cap.grab():
            k += 1
        return int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), k

    n = len(data)
    for step in range(1, 400):  # shorten from the end until exactly two frames are lost
        declared, k = decoded(n - 40 * step)
        if k <= declared - 2:
            break
    assert declared == 12 and k == 10, (declared, k)
    res = invoke("run", cut, "--camera", clip["camera"], "--out", tmp_path / "o", "-q", "--samples", 300,
                 "--no-recording")
    one_line_error(res, 5)
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["status"] == "truncated"


@pytest.mark.parametrize("sig,code,word", [(signal.SIGTERM, 143, "terminated"), (signal.SIGINT, 130, "interrupted")])
@pytest.mark.parametrize("delay", [0.05, 0.15, 0.3])
def test_signal_while_starting_says_so(long_clip, tmp_path, sig, code, word, delay):
    """A signal from the first line of flowmotion's own code on (its handlers are installed before
    anything heavy is imported) ends the start with one line and the exit code. Before that line
    runs, the interpreter is still starting (20-50 ms, longer under load) and Python's defaults
    apply: no program can answer then, so the delays count from the handlers' installation."""
    proc = _start(["run", long_clip["video"], "--camera", long_clip["camera"], "--out", tmp_path / "o", "--jobs", 2],
                  tmp_path)
    _wait_for_handlers(proc)
    time.sleep(delay)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == code, (proc.returncode, stderr)
    assert "Traceback" not in stderr and word in stderr, stderr


def _signal_mask(pid: int, field: str) -> int:
    line = next(line for line in Path(f"/proc/{pid}/status").read_text().splitlines() if line.startswith(field + ":"))
    return int(line.split()[1], 16)


def test_sigint_ignored_by_the_parent_stays_ignored(long_clip, tmp_path):
    """Review: started with SIGINT ignored (a background job of a non-interactive shell, nohup
    and the like hand it on so), flowmotion installed its own handler over it, and a Ctrl-C meant
    for the foreground stopped it. A signal ignored at start stays ignored (SIGTERM still stops
    the run), from the launcher's first line to the run's end."""
    if not Path("/proc/self/status").exists():
        pytest.skip("no /proc here to read a process's signal dispositions")
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([str(FLOWMOTION), "run", str(long_clip["video"]), "--camera", str(long_clip["camera"]),
                             "--out", str(out), "--jobs", "1", "--samples", "300", "--no-recording", "--end", "40",
                             "-q"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        _wait_for_handlers(proc)  # the launcher's SIGTERM handler is in place
        bit = 1 << (signal.SIGINT - 1)
        assert _signal_mask(proc.pid, "SigIgn") & bit and not _signal_mask(proc.pid, "SigCgt") & bit
        _wait_for_rows(out / "motion.csv", 3, proc)  # the run's own handlers are in place
        assert _signal_mask(proc.pid, "SigIgn") & bit and not _signal_mask(proc.pid, "SigCgt") & bit
        assert _signal_mask(proc.pid, "SigCgt") & (1 << (signal.SIGTERM - 1))
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert json.loads((out / "summary.json").read_text())["status"] == "completed"


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_terminal_ctrl_c_stops_a_batch_once_and_cleanly(long_clip, tmp_path, sig, code):
    """A terminal sends Ctrl-C to the whole process group, so the local cluster's workers get it
    too: they must leave it to the client (they used to die with tracebacks while the client
    waited for ever). One signal: exit 130 (143), one line, valid files."""
    pytest.importorskip("distributed", reason="batch needs the 'batch' extra")
    out = tmp_path / "b"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([str(FLOWMOTION), "batch", str(long_clip["video"]), "--camera", str(long_clip["camera"]),
                             "--out", str(out), "--workers", "2", "--chunk-pairs", "10", "--no-recording", "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path,
                            start_new_session=True)  # its own process group, as a terminal's job
    try:
        _wait_for_rows(out / "corridor" / "motion.csv", 15, proc, timeout=180)
        os.killpg(proc.pid, sig)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == code, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    summary = json.loads((out / "corridor" / "summary.json").read_text())
    assert summary["status"] in ("interrupted", "terminated")
    rows = (out / "corridor" / "motion.csv").read_text().splitlines()
    assert summary["frames_processed"] == len(rows) - 1
    row = json.loads((out / "batch_summary.json").read_text())["inputs"][0]
    assert row["status"] in ("interrupted", "terminated")
    assert row["pairs"] == summary["frames_processed"] and row["pairs_per_s"] > 0  # the chunks' own rate
    # the one line says how far it got (counted also while --quiet prints no progress)
    assert re.search(r"after \d+/\d+ pairs", lines[0]), lines[0]


# ---------------------------------------------------------------- one writer per folder
def test_a_second_run_into_a_folder_being_written_is_refused(long_clip, tmp_path):
    """Two runs into one folder at once: the second (with or without --overwrite) exits 4 and
    names the first; the first completes with its own files only, and leaves no lock record."""
    out = tmp_path / "out"
    first = _start(["run", long_clip["video"], "--camera", long_clip["camera"], "--out", out, "--jobs", 1,
                    "--samples", 500, "--no-recording"], tmp_path)
    _wait_for_rows(out / "motion.csv", 2, first)
    first.send_signal(signal.SIGSTOP)  # still running (holding the folder) however fast the machine
    record = json.loads((out / ".flowmotion-lock").read_text())
    assert record["pid"] == first.pid and "--out" in record["command"]
    for extra in (["--overwrite"], []):
        second = subprocess.run([str(FLOWMOTION), "run", str(long_clip["video"]), "--camera", str(long_clip["camera"]),
                                 "--out", str(out), "--start", "20", "--end", "24", "-q", *extra],
                                capture_output=True, text=True, timeout=120, cwd=tmp_path)
        assert second.returncode == 4, second.stderr
        assert "Traceback" not in second.stderr and len(second.stderr.strip().splitlines()) == 1, second.stderr
        assert f"being written by another run (flowmotion pid {first.pid}" in second.stderr, second.stderr
    # Refused before anything is planned: a plan takes seconds (--camera auto: minutes), and the
    # first run ending meanwhile let an --overwrite started while it ran replace its results.
    import flowmotion as fm
    from flowmotion.errors import OutputExistsError
    from flowmotion.io.camera import load_camera
    with pytest.raises(OutputExistsError, match=f"being written by another run \\(flowmotion pid {first.pid}"):
        fm.run(tmp_path / "no such input.mp4", out, load_camera(long_clip["camera"]), fm.RunOptions(overwrite=True))
    first.send_signal(signal.SIGCONT)
    _, stderr = first.communicate(timeout=300)
    assert first.returncode == 0, stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["frames_processed"] == len(rows(out / "motion.csv")) == 149
    assert not (out / ".flowmotion-lock").exists()


def test_eval_of_a_run_still_being_written_is_refused_and_leaves_no_eval_files(long_clip, tmp_path):
    """Review: `flowmotion eval` on a folder a live run was writing wrote eval.json, eval.md and
    the plots of the pairs so far, which stayed beside the finished run, stale. The folder is
    the run's while it holds its lock: eval refuses (exit 4), naming the run, and writes nothing.
    A copy of the folder (no lock held there) is evaluated, and said to be a copy of the folder the
    live run writes (second review: it said 'the run was killed')."""
    out = tmp_path / "out"
    gt = long_clip["dir"] / "groundtruth.tum"
    proc = _start(["run", long_clip["video"], "--camera", long_clip["camera"], "--out", "out", "--jobs", 1,
                   "--samples", 500, "--no-recording", "-q"], tmp_path)  # relative: found through the run's cwd
    try:
        _wait_for_rows(out / "motion.csv", 3, proc)
        proc.send_signal(signal.SIGSTOP)  # held mid-run (its lock with it) while its folder is looked at
        res = invoke("eval", out, "--gt", gt)
        line = one_line_error(res, 4)
        assert f"{out} is being written by a live run (flowmotion pid {proc.pid}" in line, line
        assert not [p.name for p in out.iterdir() if p.name.startswith("eval")], sorted(p.name for p in out.iterdir())
        copy = tmp_path / "copy"
        shutil.copytree(out, copy)
        res = invoke("eval", copy, "--gt", gt, "-q")
        assert res.exit_code == 0, res.stderr
        said = f"this folder is a copy of {out}, which the run that wrote it (pid {proc.pid}) is still writing"
        assert said in res.stderr and "the run was killed" not in res.stderr, res.stderr
        evaluated = json.loads((copy / "eval.json").read_text())
        assert evaluated["run_process"] == "copy" and any(said in w for w in evaluated["warnings"]), evaluated
    finally:
        proc.kill()
        proc.communicate(timeout=30)
    # its pid reused by another program that names a .flowmotion folder is not taken for the run
    # (third review: `tail -f x.flowmotion.txt` made a killed run's folder "a copy"), nor a pid too
    # large for the OS (a traceback): the run's folder and its copy say killed
    other = subprocess.Popen(["sh", "-c", "exec sleep 60 # flowmotion"])
    try:
        for pid in (other.pid, 2 ** 31):
            for folder in (out, copy):
                summary = json.loads((folder / "summary.json").read_text())
                (folder / "summary.json").write_text(json.dumps({**summary, "pid": pid}))
            for folder in (copy, out):
                res = invoke("eval", folder, "--gt", gt, "-q")
                assert res.exit_code == 0 and "the run was killed" in res.stderr, (pid, folder, res.stderr)
        for folder in (out, copy):
            summary = json.loads((folder / "summary.json").read_text())
            (folder / "summary.json").write_text(json.dumps({**summary, "pid": proc.pid}))
    finally:
        other.kill()
        other.wait(timeout=30)
    res = invoke("eval", out, "--gt", gt, "-q")  # killed now: evaluated, and said so
    assert res.exit_code == 0 and "the run was killed" in res.stderr, res.stderr
    assert (out / "eval.json").is_file()


def test_a_copy_taken_while_its_run_wrote_says_the_original_has_ended_since(clip, tmp_path, monkeypatch):
    """Third review: a copy taken mid-run, evaluated after its run completed, was called killed;
    while a batch went on to its next input it was 'still being written'. The copy names the
    original, which its summary (the same pid and start) says has ended, and what to evaluate,
    from any current folder (fourth review: with a relative --out only from the run's own), and
    a copy whose original is gone says its run's end is unknown (it said 'killed')."""
    out = tmp_path / "out"
    monkeypatch.chdir(tmp_path)
    assert run_clip(clip, Path("out")).exit_code == 0  # relative: summary.json's files are too
    monkeypatch.chdir("/")
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    summary = json.loads((out / "summary.json").read_text())
    (copy / "summary.json").write_text(json.dumps({**summary, "status": "running"}))  # as it was mid-run
    res = invoke("eval", copy, "--gt", clip["gt"], "-q")
    assert res.exit_code == 0, res.stderr
    said = (f"this folder is a copy of {out} taken while its run (pid {summary['pid']}) wrote there; that run has "
            f"ended since ('completed')")
    assert said in res.stderr and f"evaluate {out}" in res.stderr and "killed" not in res.stderr, res.stderr
    evaluated = json.loads((copy / "eval.json").read_text())
    assert evaluated["run_process"] == "copy" and evaluated["run_original_status"] == "completed", evaluated
    # another run's folder at that path (another start), or none: the copy's run ended unknown
    (out / "summary.json").write_text(json.dumps({**summary, "started": "2000-01-01T00:00:00+0000"}))
    for moved in (False, True):
        if moved:
            out.rename(tmp_path / "moved")
        res = invoke("eval", copy, "--gt", clip["gt"], "-q")
        assert res.exit_code == 0 and f"this folder is a copy (or a move) of {out}" in res.stderr, res.stderr
        assert "how the run ended is unknown" in res.stderr and "killed" not in res.stderr, res.stderr
    (copy / "summary.json").write_text(json.dumps({**summary, "status": "running",
                                                   "out_dir": {"path": str(copy), "resolved": str(copy)}}))
    res = invoke("eval", copy, "--gt", clip["gt"], "-q")  # the run's own folder, no lock held: killed
    assert res.exit_code == 0 and "the run was killed" in res.stderr, res.stderr


def test_a_killed_runs_folder_is_taken_over_with_a_notice(long_clip, tmp_path):
    """SIGKILL leaves the lock record but not the lock (the kernel releases it): the next run
    with --overwrite takes the folder over and says whose it was; without, the folder is not empty."""
    out = tmp_path / "out"
    killed = _start(["run", long_clip["video"], "--camera", long_clip["camera"], "--out", out, "--jobs", 1,
                     "--samples", 500, "--no-recording"], tmp_path)
    _wait_for_rows(out / "motion.csv", 2, killed)
    killed.kill()
    killed.communicate(timeout=30)
    assert json.loads((out / ".flowmotion-lock").read_text())["pid"] == killed.pid
    evaluated = invoke("eval", out, "--gt", long_clip["dir"] / "groundtruth.tum")
    assert evaluated.exit_code == 0, evaluated.stderr
    assert "the run was killed (its summary.json says 'running' but its process is gone" in evaluated.stderr
    one_line_error(invoke("run", long_clip["video"], "--camera", long_clip["camera"], "--out", out, "--end", 4,
                          "--no-recording", "-q"), 4)
    res = invoke("run", long_clip["video"], "--camera", long_clip["camera"], "--out", out, "--end", 4,
                 "--no-recording", "--overwrite")
    assert res.exit_code == 0, res.stderr
    assert f"pid {killed.pid}" in res.stderr and "takes it over" in res.stderr, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and any(f"pid {killed.pid}" in n for n in summary["notices"])
    assert not (out / ".flowmotion-lock").exists()


def test_the_folder_lock_is_released_by_every_ending(clip, tmp_path, monkeypatch):
    """In one process (the Python API, batch's client): a failed, a completed and an
    unlockable (no flock on the file system) run each leave the folder free for the next."""
    import fcntl

    import flowmotion as fm
    from flowmotion.errors import FlowmotionError
    from flowmotion.io.camera import load_camera

    out = tmp_path / "o"
    camera = load_camera(clip["camera"])
    with pytest.raises(FlowmotionError):  # fewer than two frames: fails after the folder was prepared
        fm.run(clip["video"], out, camera, fm.RunOptions(max_samples=300, recording=False, jobs=1, start=11))
    assert not (out / ".flowmotion-lock").exists()
    fm.run(clip["video"], out, camera, fm.RunOptions(max_samples=300, recording=False, jobs=1, overwrite=True))
    assert not (out / ".flowmotion-lock").exists()
    fm.run(clip["video"], out, camera, fm.RunOptions(max_samples=300, recording=False, jobs=1, overwrite=True))

    def no_flock(fd, op):
        raise OSError(37, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_flock)
    result = fm.run(clip["video"], out, camera, fm.RunOptions(max_samples=300, recording=False, jobs=1,
                                                              overwrite=True))
    assert result.summary["status"] == "completed" and not (out / ".flowmotion-lock").exists()


# ---------------------------------------------------------------- paths the OS refuses
LONG_NAME = "x" * 300  # longer than any file system's NAME_MAX (255): ENAMETOOLONG


@pytest.mark.parametrize("args,code", [
    (["run", "{video}", "--camera", "{camera}", "--out", LONG_NAME, "--end", "3"], 4),
    (["run", "{video}", "--camera", "{camera}", "--out", f"o/{LONG_NAME}/run", "--end", "3"], 4),
    (["run", "{video}", "--camera", LONG_NAME, "--end", "3", "--out", "o1"], 3),
    (["run", "{video}", "--camera", "{camera}", "--mask", LONG_NAME, "--end", "3", "--out", "o2"], 3),
    (["run", "{video}", "--camera", "{camera}", "--timestamps", LONG_NAME, "--end", "3", "--out", "o3"], 3),
    (["run", "{video}", "--camera", "{camera}", "--gt", LONG_NAME, "--end", "3", "--out", "o4"], 3),
    (["run", LONG_NAME, "--camera", "{camera}"], 3),
    (["info", LONG_NAME], 3),
    (["eval", LONG_NAME], 3),
    (["camera", LONG_NAME], 3),
    (["synth", "corridor", "--out", LONG_NAME], 4),
    (["batch", LONG_NAME, "--camera", "{camera}", "--out", "b1"], 3),
    (["batch", "{video}", "--camera", "{camera}", "--out", LONG_NAME], 4),
])
def test_a_path_the_os_refuses_is_one_line_and_its_areas_code(clip, tmp_path, args, code):
    """A name too long for the file system, for every command and path option: one line, no
    traceback, exit 4 for what the command writes and 3 for what it reads."""
    argv = [a.format(video=clip["video"], camera=clip["camera"]) for a in args]
    res = subprocess.run([str(FLOWMOTION), *argv], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert res.returncode == code, (res.returncode, res.stderr[-2000:])
    lines = [line for line in res.stderr.splitlines() if line.strip() and "warning" not in line]
    assert len(lines) == 1 and "Traceback" not in res.stderr and lines[0].startswith("flowmotion: "), res.stderr
    assert "too long" in lines[0], lines[0]


def test_permission_denied_on_the_way_is_said_by_area():
    """EACCES (a folder on the way not searchable; not reproducible as root, so as the error
    object the OS raises): what the command reads is exit 3, what it writes exit 4."""
    import errno

    from flowmotion_cli.main import path_refused

    argv = ["run", "v.mkv", "--camera", "/secret/cam.json", "--out", "/data/runs/a"]
    denied = PermissionError(errno.EACCES, "Permission denied", "/secret/cam.json")
    assert path_refused(denied, argv) == (3, "cannot read /secret/cam.json: Permission denied")
    denied = PermissionError(errno.EACCES, "Permission denied", "/data/runs/a/motion.csv")
    assert path_refused(denied, argv) == (4, "cannot write /data/runs/a/motion.csv: Permission denied")
    assert path_refused(PermissionError(errno.EACCES, "Permission denied", "/data/runs/a"), ["synth", "x", "--out=/data/runs/a"])[0] == 4
    assert path_refused(ValueError("not a path"), argv) is None
    assert path_refused(FileNotFoundError(errno.ENOENT, "No such file", "x"), argv) is None  # the commands say it


class _FullDisk:
    """flowmotion's output files on a disk with ``free`` bytes left: a write beyond them writes
    what fits and then fails with ENOSPC, as the system's write does on a full disk."""

    def __init__(self, create_new, free: int):
        self.create_new, self.free = create_new, free

    def __call__(self, *args, **kwargs):
        return _OnFullDisk(self.create_new(*args, **kwargs), self)


class _OnFullDisk:
    def __init__(self, fh, disk: _FullDisk):
        self._fh, self._disk = fh, disk

    def write(self, data):
        fits = min(len(data), self._disk.free)
        if not fits and len(data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._disk.free -= fits
        return self._fh.write(data[:fits])

    def __getattr__(self, name):
        return getattr(self._fh, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._fh.close()


def _whole_rows(out: Path) -> None:
    """Every file with whole rows, and all ending at the same pair (review: after a write the
    disk refused, motion.csv, covariance.csv and trajectory.tum kept the pair whose regions.csv
    rows failed: one pair more than regions.csv)."""
    last = {}
    for name in ("motion.csv", "covariance.csv", "regions.csv"):
        lines = (out / name).read_bytes().split(b"\n")
        assert lines[-1] == b"", f"{name} ends inside a row"
        assert {len(line.split(b",")) for line in lines[:-1]} == {len(lines[0].split(b","))}, name
        last[name] = [int(line.split(b",")[0]) for line in lines[1:-1]]
    poses = (out / "trajectory.tum").read_text().splitlines()[1:]
    for line in poses:
        assert len(line.split()) == 8 and line.endswith(tuple("0123456789")), line
    pairs = last["motion.csv"]
    assert last["covariance.csv"] == pairs and sorted(set(last["regions.csv"])) == pairs, last
    assert len(poses) == len(pairs) + 1 or (not pairs and len(poses) <= 1), (len(poses), len(pairs))


def test_a_full_disk_is_one_line_and_leaves_whole_rows(clip, tmp_path, monkeypatch):
    """Review: a full disk (ENOSPC) mid-run left a summary.json saying "running", a 0-byte
    summary.json.tmp and a row cut in half in regions.csv. Now: one line naming the file the
    disk refused (exit 4), every file with whole rows, the summary.json as it was last written
    (the disk had no room for the new one: the line says so), no temporary file."""
    import flowmotion.io.writers

    disk = _FullDisk(flowmotion.io.writers.create_new, free=20_000)  # the first summary and a few pairs
    monkeypatch.setattr(flowmotion.io.writers, "create_new", disk)
    out = tmp_path / "out"
    res = run_clip(clip, out, "--jobs", 1)
    line = one_line_error(res, 4)
    assert re.search(r"cannot write \S+/(motion|covariance|regions)\.csv: No space left on device", line), line
    assert "summary.json could not be updated either: it still says the run is 'running'" in line, line
    assert not list(out.glob("*.tmp")), sorted(p.name for p in out.iterdir())
    assert json.loads((out / "summary.json").read_text())["status"] == "running"
    _whole_rows(out)
    assert 0 < len(rows(out / "motion.csv")) < 11
    # Room for the summary but not for the rows: it says how the run ended.
    disk.free = 10 ** 9
    res = run_clip(clip, out, "--jobs", 1, "--overwrite")
    assert res.exit_code == 0, res.stderr
    disk.free = len((out / "summary.json").read_bytes()) + len((out / "motion.csv").read_bytes()) + 60_000
    res = run_clip(clip, out, "--jobs", 1, "--overwrite")
    line = one_line_error(res, 4)
    summary = json.loads((out / "summary.json").read_text())
    if "could not be updated" not in line:
        assert summary["status"] == "error" and "No space left on device" in summary["error"], summary
    assert not list(out.glob("*.tmp"))
    _whole_rows(out)


def test_a_recording_whose_writer_stops_is_one_line_not_a_wait_for_ever(clip, tmp_path, monkeypatch):
    """Rerun's file writer on a full disk logs its error on its own thread, stops, and Rerun's
    flush then waits for ever (measured with rerun-sdk 0.47: a run stuck after the disk filled).
    The recording's flush is waited for in steps: a writer behind on a disk without space is
    an OutputError naming recording.rrd, exit 4, the other files with whole rows."""
    import rerun

    import flowmotion.io.recording as recording

    real = rerun.RecordingStream.flush
    calls = []

    def flush(self, *, timeout_sec=1e38):
        calls.append(timeout_sec)
        if len(calls) > 1:  # the writer stopped after the recording's start
            raise RuntimeError("Flush timed out - not all log messages were sent")
        return real(self, timeout_sec=timeout_sec)

    monkeypatch.setattr(rerun.RecordingStream, "flush", flush)
    monkeypatch.setattr(recording, "free_bytes", lambda path: 0, raising=False)
    out = tmp_path / "out"
    t0 = time.monotonic()
    res = invoke("run", clip["video"], "--camera", clip["camera"], "--out", out, "-q", "--samples", 400,
                 "--jobs", 1)
    line = one_line_error(res, 4)
    assert f"cannot write {out / 'recording.rrd'}: No space left on device" in line, line
    assert time.monotonic() - t0 < 60 and all(t <= recording.FLUSH_STEP_S for t in calls), calls
    summary = json.loads((out / "summary.json").read_text())  # the disk had room for it here
    assert summary["status"] == "error" and "recording.rrd: No space left on device" in summary["error"]
    assert summary["frames_processed"] == len(rows(out / "motion.csv"))
    _whole_rows(out)


def test_a_disk_full_at_the_end_names_the_recording_it_cut_and_eval_says_a_write_failed(clip, tmp_path, monkeypatch):
    """Review: the disk filled as the run ended. Rerun's file writer could not write the
    recording's last blocks and its footer (it says so only in its own log, and its flush
    returned), then summary.json could not be written: the line named summary.json, and
    `flowmotion eval` on the folder said the run was killed. Now the line names recording.rrd
    (cut first), and eval says the run failed on a write, with that message."""
    import rerun

    import flowmotion.io.recording as recording
    import flowmotion.io.writers

    disk = _FullDisk(flowmotion.io.writers.create_new, free=10 ** 9)
    monkeypatch.setattr(flowmotion.io.writers, "create_new", disk)
    real_disconnect = rerun.RecordingStream.disconnect

    def disconnect(self):  # the disk fills while the writer ends the file: its end is missing
        real_disconnect(self)
        path = out / "recording.rrd"
        with open(path, "r+b") as fh:
            fh.truncate(max(path.stat().st_size - 4096, 0))
        disk.free = 0
        monkeypatch.setattr(recording, "free_bytes", lambda path: 0, raising=False)

    monkeypatch.setattr(rerun.RecordingStream, "disconnect", disconnect)
    out = tmp_path / "out"
    res = invoke("run", clip["video"], "--camera", clip["camera"], "--out", out, "-q", "--samples", 400, "--jobs", 1)
    line = one_line_error(res, 4)
    assert line.startswith(f"flowmotion: cannot write {out / 'recording.rrd'}: No space left on device"), line
    assert "summary.json could not be updated either" in line, line
    monkeypatch.undo()
    res = invoke("eval", out, "--gt", clip["gt"], "-q")
    assert res.exit_code == 0, res.stderr
    assert "killed" not in res.stderr, res.stderr
    assert "failed on a write" in res.stderr and "recording.rrd: No space left on device" in res.stderr, res.stderr
    said = json.loads((out / "eval.json").read_text())
    assert said["run_ended"]["status"] == "error" and "recording.rrd" in said["run_ended"]["error"], said


def test_a_real_full_disk_is_one_line_without_rerun_s_own_messages(clip, tmp_path):
    """The same on a real full file system (a 300 KB tmpfs, mounted in a user namespace where
    the system allows one): one line from the `flowmotion` command, no multi-line ERROR/WARN
    output of the Rerun SDK's file writer, no temporary file, whole rows."""
    if not shutil.which("unshare") or subprocess.run(["unshare", "-rm", "true"], capture_output=True).returncode:
        pytest.skip("no user namespaces here (unshare -rm): the monkeypatched tests cover it")
    disk = tmp_path / "disk"
    disk.mkdir()
    script = (f'mount -t tmpfs -o size=300k tmpfs "{disk}" || exit 99; "{FLOWMOTION}" run "{clip["video"]}" '
              f'--camera "{clip["camera"]}" --out "{disk}/out" --jobs 1 --samples 400; echo "exit $?"; '
              f'ls -a "{disk}/out"; cat "{disk}/out/motion.csv" > "{tmp_path}/motion.csv"; '
              f'cat "{disk}/out/regions.csv" > "{tmp_path}/regions.csv"; '
              f'cat "{disk}/out/summary.json" > "{tmp_path}/summary.json"')
    done = subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True, text=True, timeout=300)
    if done.returncode == 99:
        pytest.skip("tmpfs cannot be mounted here")
    assert "exit 4" in done.stdout, (done.stdout, done.stderr)
    lines = [line for line in done.stderr.splitlines() if line.strip() and "frame pairs" not in line.split(":")[1]]
    assert len(lines) == 1 and "No space left on device" in lines[0], done.stderr
    assert "ERROR" not in done.stderr and "WARN" not in done.stderr and "Traceback" not in done.stderr
    assert ".tmp" not in done.stdout, done.stdout
    summary = json.loads((tmp_path / "summary.json").read_text())  # as written last: said so if not updated
    assert summary["status"] == "error" or f"it still says the run is {summary['status']!r}" in lines[0], lines
    for name in ("motion.csv", "regions.csv"):
        text = (tmp_path / name).read_bytes()
        assert text.endswith(b"\n") and len({len(r.split(b",")) for r in text.splitlines()}) == 1, name


def test_a_worker_forked_for_a_stopped_run_says_nothing(capsys, monkeypatch):
    """A signal while the workers start: the fork server may still fork a worker for the pool
    of a run that has just ended, which finds the pool's semaphores removed and printed a
    FileNotFoundError traceback after flowmotion's one line (seen in CI). The fork server's
    children keep quiet about exactly that; any other error is printed."""
    import multiprocessing.synchronize as synchronize

    monkeypatch.setattr(sys, "excepthook", sys.excepthook)  # importing the warm-up sets the server's hook
    from flowmotion._worker_warmup import _quiet_orphaned_worker

    def raised(source: str, filename: str):
        try:
            exec(compile(source, filename, "exec"), {})
        except Exception:  # noqa: BLE001
            return sys.exc_info()

    # what the child raises: SemLock.__setstate__ in synchronize.py, whose C _rebuild finds no semaphore
    orphan = raised("def __setstate__():\n    raise FileNotFoundError(2, 'No such file or directory')\n"
                    "__setstate__()", synchronize.__file__)
    _quiet_orphaned_worker(*orphan)
    assert capsys.readouterr().err == ""
    for other in (raised("raise FileNotFoundError(2, 'a file of the worker')", "worker.py"),
                  raised("raise ValueError('a bug')", "worker.py")):
        _quiet_orphaned_worker(*other)
        assert "Traceback" in capsys.readouterr().err


def test_an_output_folder_removed_mid_run_is_noticed_at_the_next_write(long_clip, tmp_path):
    """The folder deleted under a run: said at the next pair (exit 4), not at the end."""
    out = tmp_path / "out"
    proc = _start(["run", long_clip["video"], "--camera", long_clip["camera"], "--out", out, "--jobs", 1,
                   "--samples", 500, "--no-recording", "-q"], tmp_path)
    _wait_for_rows(out / "motion.csv", 3, proc)
    shutil.rmtree(out)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 4, stderr
    assert "Traceback" not in stderr and "was removed while the run wrote to it (after " in stderr, stderr
    assert not out.exists()


def test_a_video_named_like_an_image_is_read_as_a_video(clip, tmp_path):
    """clip.png that FFmpeg decodes: read as the video it is (it was 'cannot read image');
    a text file named .png is still refused as an image."""
    misnamed = tmp_path / "clip.png"
    shutil.copy(clip["video"], misnamed)
    info = invoke("info", misnamed, "--json")
    assert info.exit_code == 0 and json.loads(info.stdout)["kind"] == "video", info.stderr
    res = run_clip({**clip, "video": misnamed}, tmp_path / "o")
    assert res.exit_code == 0, res.stderr
    assert rows(tmp_path / "o" / "motion.csv") == rows_of_the_clip(clip, tmp_path / "ref")
    (tmp_path / "text.png").write_text("not an image")
    assert "cannot read image" in one_line_error(invoke("info", tmp_path / "text.png"), 3)


def rows_of_the_clip(clip, out):
    assert run_clip(clip, out).exit_code == 0
    return rows(out / "motion.csv")


STUCK = """
import sys
from numba import njit
from flowmotion.interrupts import stop_on_signals, raise_if_stopped

@njit(nogil=True)
def busy(n):
    s = 0.0
    for i in range(n):
        s += (i % 7) * 1e-9
    return s

busy(10)
print("ready", flush=True)
with stop_on_signals(force_exit_after=1.0):
    busy(10 ** 12)  # minutes in C, where Python runs no signal handler
    raise_if_stopped()
"""


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_second_signal_ends_a_run_stuck_in_c(tmp_path, sig, code):
    """The main thread in a long C call (numba compiling on the first run: 30 s and more)
    took neither signal; the second now ends the process after the command line's grace."""
    proc = subprocess.Popen([sys.executable, "-c", STUCK], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=tmp_path)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.3)
        proc.send_signal(sig)
        time.sleep(0.3)
        assert proc.poll() is None  # the first one waits for a pair boundary
        t0 = time.time()
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code and time.time() - t0 < 10, (proc.returncode, stderr)
    assert "at once (a second signal" in stderr and "Traceback" not in stderr, stderr


def test_a_worker_killed_mid_run_ends_the_run_in_one_line(tmp_path):
    """Review: a measuring worker of --jobs 2 killed (SIGKILL, as the out-of-memory killer does)
    hung the run for ever in 3 of 6 tries: the other worker ignores SIGTERM, which is all that
    CPython's broken-pool handling sends it. Now: exit 1, one line, summary.json says error."""
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "flowmotion", "run", str(root / "sample_data/corridor/corridor.mp4"),
                             "--camera", str(root / "sample_data/corridor/camera.json"), "--out", str(out), "--jobs", "2",
                             # pairs slow enough (the full check, many samples) that the workers are up long
                             # before the last pair
                             "--fb-check", "same", "--samples", "8000", "--no-recording", "-q"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)

    def workers() -> list:
        rows = [line.split(None, 2) for line in subprocess.run(["ps", "-eww", "-o", "pid,ppid,args"], capture_output=True,
                                                                text=True).stdout.splitlines()[1:]]
        children = {}
        for pid, ppid, cmd in (r for r in rows if len(r) == 3):
            children.setdefault(int(ppid), []).append((int(pid), cmd))
        servers = [pid for pid, cmd in children.get(proc.pid, []) if "forkserver" in cmd]
        return [pid for pid, _ in children.get(servers[0], [])] if servers else []

    deadline = time.time() + 120
    while proc.poll() is None and len(workers()) < 2 and time.time() < deadline:
        time.sleep(0.02)
    killed = workers()[:1]
    for pid in killed:
        os.kill(pid, signal.SIGKILL)
    try:
        _, err = proc.communicate(timeout=90)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail("the run hung after one of its workers was killed")
    assert killed, "the run ended before its workers were up"
    assert proc.returncode == 1 and err.strip().count("\n") == 0, err
    assert "a measuring worker process died" in err
    assert json.loads((out / "summary.json").read_text())["status"] == "error"


def test_a_recording_without_its_footer_on_a_disk_with_room_is_waited_for_then_named(clip, tmp_path, monkeypatch):
    """Rerun's writer may write the footer a moment after disconnect (a starved thread): a
    recording without it is waited for (FOOTER_WAIT_S), and one that never gets it is an
    OutputError naming recording.rrd and why, exit 4, not a completed run with a cut file. A
    whole recording ends with the footer (no wait)."""
    import flowmotion.io.recording as recording

    out = tmp_path / "whole"
    res = invoke("run", clip["video"], "--camera", clip["camera"], "--out", out, "-q", "--samples", 400, "--jobs", 1)
    assert res.exit_code == 0 and recording.has_footer(out / "recording.rrd")
    looked = []
    monkeypatch.setattr(recording, "has_footer", lambda path: looked.append(time.monotonic()) and False)
    monkeypatch.setattr(recording, "FOOTER_WAIT_S", 0.5)
    out = tmp_path / "cut"
    res = invoke("run", clip["video"], "--camera", clip["camera"], "--out", out, "-q", "--samples", 400, "--jobs", 1)
    line = one_line_error(res, 4)
    assert f"cannot write {out / 'recording.rrd'}: Rerun's file writer did not end it (the file has no footer)" in line
    assert looked[-1] - looked[0] >= 0.45  # it waited, then gave up
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "error" and "no footer" in summary["error"]
    _whole_rows(out)


@pytest.mark.parametrize("sig,code,word", [(signal.SIGINT, 130, "interrupted (SIGINT)"),
                                           (signal.SIGTERM, 143, "terminated (SIGTERM)")])
def test_a_batch_stopped_while_its_workers_start_stops_and_leaves_nothing(long_clip, tmp_path, sig, code, word):
    """Review: a Ctrl-C in the first 0.2-0.5 s after batch made its --out folder was lost (SIGINT
    was ignored while the local cluster's workers started, so that they inherit it) and the
    batch ran to its end with exit 0; a SIGTERM then ended it at once and left the empty
    folders it made. Now either is held while the workers start and taken once they are up:
    one line, the signal's exit code, the folders it made removed."""
    pytest.importorskip("distributed", reason="batch needs the 'batch' extra")
    out = tmp_path / "made" / "deep"
    proc = subprocess.Popen([str(FLOWMOTION), "batch", str(long_clip["video"]), "--camera", str(long_clip["camera"]),
                             "--out", str(out), "--workers", "1", "--end", "30", "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        t0 = time.time()
        while not out.exists() and proc.poll() is None and time.time() - t0 < 120:
            time.sleep(0.0005)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert proc.returncode == code and len(lines) == 1, stderr
    assert word in lines[0] and "Traceback" not in stderr, stderr
    assert not (tmp_path / "made").exists(), list((tmp_path / "made").rglob("*"))
