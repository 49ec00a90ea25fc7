"""`flowmotion batch` on Dask distributed: a LocalCluster, chunks of pairs, and real
`dask scheduler` / `dask worker` processes with one worker killed mid-batch."""

import fcntl
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

distributed = pytest.importorskip("distributed", reason="batch needs the 'batch' extra (dask, distributed)")

import flowmotion as fm  # noqa: E402
from flowmotion.batch import BatchSettings, collect_inputs, run_batch  # noqa: E402
from flowmotion.errors import SourceError  # noqa: E402
from flowmotion.io.camera import load_camera  # noqa: E402

OUTPUTS = ("motion.csv", "regions.csv", "trajectory.tum")


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    """Three short rendered clips in the synth layout (video + camera.json + groundtruth.tum)."""
    from flowmotion.synth import render_scene, write_scene

    root = tmp_path_factory.mktemp("batch-clips")
    out = {}
    for name, scene, n in (("walk", "corridor", 14), ("pan", "pan", 10), ("turn", "fast_turn", 12)):
        paths = write_scene(render_scene(scene, n_frames=n, size=(160, 120)), root / name)
        out[name] = paths
    return out


@pytest.fixture(scope="module")
def runs(clips, tmp_path_factory):
    """`flowmotion run` on each clip: what the batch must reproduce."""
    root = tmp_path_factory.mktemp("batch-runs")
    for name, paths in clips.items():
        fm.run(paths["video"], root / name, load_camera(paths["camera"]), fm.RunOptions(recording=False, jobs=1))
    return root


def same_outputs(a: Path, b: Path):
    for f in OUTPUTS:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f"{a.name}/{f} differs"


def test_local_cluster_batch_equals_run_and_chunks_change_nothing(clips, runs, tmp_path):
    from distributed import Client, LocalCluster

    items = collect_inputs([str(p["video"]) for p in clips.values()])
    assert [i.name for i in items] == ["corridor", "pan", "fast_turn"]
    assert all(i.camera and i.camera.endswith("camera.json") for i in items)  # found beside the video
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        opts = fm.RunOptions(recording=False)
        whole = run_batch(items, tmp_path / "whole", client, opts)
        chunked = run_batch(items, tmp_path / "chunked", client, opts, BatchSettings(chunk_pairs=4))
        # A re-run skips what is complete.
        again = run_batch(items, tmp_path / "chunked", client, opts, BatchSettings(chunk_pairs=4))
    for res in (whole, chunked):
        assert [r["status"] for r in res.rows] == ["completed"] * 3
        for item, (name, _) in zip(items, clips.items()):
            same_outputs(res.out_dir / item.name, runs / name)
    assert [r["status"] for r in again.rows] == ["skipped"] * 3
    summary = json.loads((tmp_path / "whole" / "batch_summary.json").read_text())
    assert summary["counters"]["inputs_done"] == 3 and summary["counters"]["pairs_done"] == 13 + 9 + 11
    assert all(r["omega_error_median_deg_per_frame"] < 0.2 for r in summary["inputs"])  # ground truth beside
    assert (tmp_path / "whole" / "batch_summary.csv").read_text().count("\n") == 4


def test_a_bad_input_is_reported_and_the_batch_goes_on(clips, tmp_path):
    from distributed import Client, LocalCluster

    bad = tmp_path / "broken.mkv"
    bad.write_bytes(b"not a video")
    items = collect_inputs([str(clips["pan"]["video"]), str(bad)])
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        res = run_batch(items, tmp_path / "out", client, fm.RunOptions(recording=False))
    assert [r["status"] for r in res.rows] == ["completed", "failed"]
    assert "broken.mkv" in res.rows[1]["message"]


def test_a_cut_input_is_truncated_in_chunks_as_in_run(tmp_path):
    """A stream cut in half: the batch writes the same pairs as `flowmotion run` (in chunks
    too), says `truncated`, and the other inputs are done."""
    from distributed import Client, LocalCluster
    from flowmotion.errors import TruncatedInputError
    from flowmotion.synth import render_scene, write_scene

    paths = write_scene(render_scene("corridor", n_frames=30, size=(160, 120)), tmp_path / "sc")
    data = Path(paths["video"]).read_bytes()
    cut = tmp_path / "cut" / "cut.mkv"
    cut.parent.mkdir()
    cut.write_bytes(data[: len(data) // 2])
    shutil.copy(paths["camera"], cut.parent / "camera.json")
    shutil.copy(paths["groundtruth"], cut.parent / "groundtruth.tum")
    with pytest.raises(TruncatedInputError):
        fm.run(cut, tmp_path / "run", load_camera(paths["camera"]), fm.RunOptions(recording=False, jobs=1,
                                                                                  gt=paths["groundtruth"]))
    run_summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    items = collect_inputs([str(cut), str(paths["video"])])
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        # Chunk boundaries at, before and after the break: the same pairs every time.
        for chunk in (2, 3, 4, 5):
            out, said = tmp_path / f"out{chunk}", []
            res = run_batch(items, out, client, fm.RunOptions(recording=False), BatchSettings(chunk_pairs=chunk),
                            notice=said.append)
            assert [r["status"] for r in res.rows] == ["truncated", "completed"], [r["message"] for r in res.rows]
            assert res.rows[0]["pairs"] == len((tmp_path / "run" / "motion.csv").read_text().splitlines()) - 1 > 5
            assert json.loads((out / "cut" / "summary.json").read_text())["status"] == "truncated"
            same_outputs(out / "cut", tmp_path / "run")
            # Review: said "cut: failed: ..." and counted as failed, its accuracy left out. As run: it
            # ended early with its pairs written, its row is its summary's.
            assert [m for m in said if m.startswith("cut: truncated: ") and "the stream ended" in m], said
            assert not [m for m in said if "failed" in m], said
            counters = json.loads((out / "batch_summary.json").read_text())["counters"]
            assert counters["failed"] == 0 and counters["inputs_done"] == 2, counters
            assert res.rows[0]["counts"] == run_summary["counts"]
            assert res.rows[0]["omega_error_median_deg_per_frame"] == pytest.approx(
                run_summary["accuracy"]["omega_error_median_deg_per_frame"])


def test_footage_in_chunks_equals_run_and_the_manifest_says_the_orientation(tmp_path):
    """A variable-frame-rate clip (Matroska's estimated count is too high) and a rotation-tagged
    MP4 processed in display orientation (a manifest column): in chunks, the rows of `run`. A
    manifest column the batch does not know is refused (a typo must not fall back silently)."""
    pytest.importorskip("av", reason="a variable-frame-rate clip needs PyAV (the footage extra)")
    from distributed import Client, LocalCluster
    from flowmotion.batch import read_manifest
    from flowmotion.errors import SourceError
    from flowmotion.synth import render_scene, tag_mp4_rotation, write_scene

    clip = render_scene("corridor", n_frames=16, size=(160, 120))
    vfr = write_scene(clip, tmp_path / "vfr", drop_every=5)
    tagged = write_scene(clip, tmp_path / "tagged", codec="mp4v")
    tag_mp4_rotation(tagged["video"], 90)
    cam = load_camera(vfr["camera"])
    fm.run(vfr["video"], tmp_path / "run_vfr", cam, fm.RunOptions(recording=False, jobs=1))
    fm.run(tagged["video"], tmp_path / "run_tagged", cam, fm.RunOptions(recording=False, jobs=1, orientation="display"))
    manifest = tmp_path / "inputs.csv"
    manifest.write_text(f"input,camera,orientation\n{vfr['video']},{vfr['camera']},\n"
                        f"{tagged['video']},{tagged['camera']},display\n")
    items = collect_inputs([str(manifest)])
    assert [i.settings.get("orientation") for i in items] == [None, "display"]
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        res = run_batch(items, tmp_path / "out", client, fm.RunOptions(recording=False), BatchSettings(chunk_pairs=4))
    assert [r["status"] for r in res.rows] == ["completed", "completed"], [r["message"] for r in res.rows]
    same_outputs(tmp_path / "out" / items[0].name, tmp_path / "run_vfr")
    same_outputs(tmp_path / "out" / items[1].name, tmp_path / "run_tagged")
    assert json.loads((tmp_path / "out" / items[1].name / "summary.json").read_text())["orientation"]["processed"] \
        == "display"
    manifest.write_text(f"input,camra\n{vfr['video']},{vfr['camera']}\n")
    with pytest.raises(SourceError, match="unknown column 'camra'"):
        read_manifest(manifest)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_real_scheduler_and_workers_survive_a_killed_worker(clips, runs, tmp_path):
    """`dask scheduler` and two `dask worker` processes on localhost; one worker is killed
    (SIGKILL) while it holds chunks: its tasks run again elsewhere, and every run directory
    holds exactly what `flowmotion run` writes - no row lost or written twice."""
    from distributed import Client

    dask = shutil.which("dask", path=str(Path(sys.executable).parent)) or shutil.which("dask")
    if dask is None:
        pytest.skip("the dask command is not installed")
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
    try:
        for k in range(2):
            procs.append(subprocess.Popen([dask, "worker", address, "--nthreads", "1", "--no-nanny",
                                           "--no-dashboard", "--name", f"w{k}"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=60)
            victim = procs[1]
            killed = []

            def kill_once(counters):
                if not killed and counters["pairs_done"] >= 3:
                    victim.send_signal(signal.SIGKILL)
                    killed.append(time.time())

            # Small chunks, so that the killed worker holds work when it dies.
            items = collect_inputs([str(p["video"]) for p in clips.values()])
            res = run_batch(items, tmp_path / "out", client, fm.RunOptions(recording=False),
                            BatchSettings(chunk_pairs=2), progress=kill_once)
        assert killed, "the worker was never killed"
        assert [r["status"] for r in res.rows] == ["completed"] * 3
        for item, (name, _) in zip(items, clips.items()):
            same_outputs(res.out_dir / item.name, runs / name)
    finally:
        for p in procs[::-1]:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_batch_passes_smoothing_through(clips, tmp_path):
    """RunOptions.smooth reaches every input's run: the same motion.csv (with its smoothed
    columns) and trajectory_smoothed.tum as `flowmotion run --smooth`, in chunks of pairs."""
    from distributed import Client, LocalCluster

    paths = clips["walk"]
    opts = fm.RunOptions(recording=False, smooth=True, smooth_lag=3)
    fm.run(paths["video"], tmp_path / "run", load_camera(paths["camera"]), fm.RunOptions(**{**opts.__dict__, "jobs": 1}))
    items = collect_inputs([str(paths["video"])])
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        res = run_batch(items, tmp_path / "batch", client, opts, BatchSettings(chunk_pairs=4))
    assert [r["status"] for r in res.rows] == ["completed"]
    for f in OUTPUTS + ("trajectory_smoothed.tum",):
        assert (tmp_path / "batch" / items[0].name / f).read_bytes() == (tmp_path / "run" / f).read_bytes(), f
    header = (tmp_path / "run" / "motion.csv").read_text().splitlines()[0]
    assert header.endswith("v_smooth_sigma_deg,v_smooth_measured,omega_smooth_chi2,v_smooth_chi2,smooth_disagrees")


def test_a_rerun_skips_only_the_same_input_with_the_same_settings(clips, tmp_path):
    """A completed run directory is skipped only when its summary.json is of this input with
    these settings; another input under the same name, or other settings, are refused (the
    old results are kept) instead of being reported as this input's."""
    from distributed import Client, LocalCluster

    other = tmp_path / "elsewhere" / "corridor.mkv"  # another file, the same run-directory name
    other.parent.mkdir()
    shutil.copy(clips["turn"]["video"], other)
    shutil.copy(clips["turn"]["camera"], other.parent / "camera.json")
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        opts = fm.RunOptions(recording=False)
        first = run_batch(collect_inputs([str(clips["walk"]["video"])]), tmp_path / "out", client, opts)
        kept = (tmp_path / "out" / "corridor" / "motion.csv").read_bytes()
        same = run_batch(collect_inputs([str(clips["walk"]["video"])]), tmp_path / "out", client, opts)
        moved = run_batch(collect_inputs([str(other)]), tmp_path / "out", client, opts)
        flow = run_batch(collect_inputs([str(clips["walk"]["video"])]), tmp_path / "out", client,
                         fm.RunOptions(recording=False, flow="dis-fast"))
        # the camera too: another file, or another field of view for an input without one
        walk = collect_inputs([str(clips["walk"]["video"])])[0]
        copy = tmp_path / "copy.json"
        shutil.copy(walk.camera, copy)
        recamera = run_batch([replace(walk, camera=str(copy))], tmp_path / "out", client, opts)
        copied = run_batch([replace(walk, camera=str(copy))], tmp_path / "copied", client, opts)
        edit = json.loads(copy.read_text())
        edit["K"][0][0] *= 1.01  # the same file, another focal length
        copy.write_text(json.dumps(edit))
        edited = run_batch([replace(walk, camera=str(copy))], tmp_path / "copied", client, opts)
        bare = [replace(walk, camera=None)]
        wide = run_batch(bare, tmp_path / "bare", client, opts, BatchSettings(hfov=90.0))
        wide_again = run_batch(bare, tmp_path / "bare", client, opts, BatchSettings(hfov=90.0))
        narrow = run_batch(bare, tmp_path / "bare", client, opts, BatchSettings(hfov=60.0))
    assert first.rows[0]["status"] == "completed" and same.rows[0]["status"] == "skipped"
    assert first.rows[0]["pairs_per_s"] > 0
    assert math.isnan(same.rows[0]["pairs_per_s"])  # nothing measured by that batch: null, not another run's rate
    assert moved.rows[0]["status"] == "failed" and "another input" in moved.rows[0]["message"]
    assert flow.rows[0]["status"] == "failed" and "--flow 'dis-medium' -> 'dis-fast'" in flow.rows[0]["message"]
    assert recamera.rows[0]["status"] == "failed" and "another camera" in recamera.rows[0]["message"]
    assert copied.rows[0]["status"] == "completed" and edited.rows[0]["status"] == "failed"
    assert "was edited since that run" in edited.rows[0]["message"]
    assert (tmp_path / "out" / "corridor" / "motion.csv").read_bytes() == kept
    assert [r["status"] for r in (wide.rows + wide_again.rows)] == ["completed", "skipped"]
    assert narrow.rows[0]["status"] == "failed" and "assumed 90 deg" in narrow.rows[0]["message"] \
        and "assumed 60 deg" in narrow.rows[0]["message"]


def test_a_completed_run_is_skipped_from_any_current_folder(clips, tmp_path, monkeypatch):
    """Review: a manifest with relative paths, batched again from another current folder
    (``A/inputs.csv`` instead of ``inputs.csv``), refused its own completed run as "the same
    input with other settings (gt 'scene/groundtruth.tum' -> 'A/scene/groundtruth.tum')": the
    ground truth's path was compared as a string. The files named are compared."""
    from distributed import Client, LocalCluster

    scene = tmp_path / "A" / "scene"
    shutil.copytree(Path(clips["pan"]["video"]).parent, scene)
    (tmp_path / "A" / "inputs.csv").write_text("input,camera,gt\nscene/pan.mkv,scene/camera.json,"
                                               "scene/groundtruth.tum\n")
    opts = fm.RunOptions(recording=False)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        monkeypatch.chdir(tmp_path / "A")
        first = run_batch(collect_inputs(["inputs.csv"]), "../out", client, opts)
        monkeypatch.chdir(tmp_path)
        again = run_batch(collect_inputs(["A/inputs.csv"]), "out", client, opts)
        (tmp_path / "elsewhere").mkdir()
        shutil.copy(scene / "groundtruth.tum", tmp_path / "elsewhere" / "groundtruth.tum")
        (tmp_path / "A" / "inputs.csv").write_text("input,camera,gt\nscene/pan.mkv,scene/camera.json,"
                                                   "../elsewhere/groundtruth.tum\n")
        other = run_batch(collect_inputs(["A/inputs.csv"]), "out", client, opts)
    assert first.rows[0]["status"] == "completed", first.rows[0]
    assert again.rows[0]["status"] == "skipped", again.rows[0]["message"]
    summary = json.loads((tmp_path / "out" / "pan" / "summary.json").read_text())
    assert summary["ground_truth"]["resolved"] == str((scene / "groundtruth.tum").resolve())
    # another file (the same contents) is another ground truth: refused, named by the files
    assert other.rows[0]["status"] == "failed" and "elsewhere/groundtruth.tum" in other.rows[0]["message"]


def test_an_input_interrupted_before_its_first_pair_counts_no_pairs(clips, tmp_path):
    """A batch writes each input's folder as `run --overwrite` does: one interrupted before its
    first pair puts back what an earlier batch left there, and its row counted that batch's
    pairs (read from the summary.json put back) as this one's."""
    from distributed import Client, LocalCluster
    from flowmotion.errors import Interrupted

    def stop_after(pairs):
        def progress(state):
            if state.get("current") and state["pairs_done"] >= pairs:  # while an input is written
                raise Interrupted()
        return progress

    items = collect_inputs([str(clips["walk"]["video"])])
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        for pairs in (3, 0):
            with pytest.raises(Interrupted):
                run_batch(items, tmp_path / "out", client, fm.RunOptions(recording=False), progress=stop_after(pairs))
            row = json.loads((tmp_path / "out" / "batch_summary.json").read_text())["inputs"][0]
            assert row["status"] == "interrupted" and row["pairs"] == pairs, row
    summary = json.loads((tmp_path / "out" / "corridor" / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["frames_processed"] == 3  # the first batch's, kept


def test_the_row_of_an_input_a_signal_stopped_says_what_its_folder_holds_and_what_to_do(clips, tmp_path):
    """Review: the row of the input being written when a batch was terminated said only
    'terminated', also where its folder had the earlier batch's outputs put back: nothing said
    which run the folder holds, what was written, or how to go on. The row's message says it,
    and the inputs the batch did not reach say they were not started."""
    from distributed import Client, LocalCluster
    from flowmotion.errors import Terminated

    def stop_after(pairs):
        def progress(state):
            if state.get("current") and state["pairs_done"] >= pairs:  # while an input is written
                raise Terminated()
        return progress

    items = collect_inputs([str(clips["walk"]["video"]), str(clips["pan"]["video"])])
    out = tmp_path / "out"
    run_dir = out / items[0].name
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        for pairs in (3, 0):
            with pytest.raises(Terminated):
                run_batch(items, out, client, fm.RunOptions(recording=False), progress=stop_after(pairs))
            walk, pan = json.loads((out / "batch_summary.json").read_text())["inputs"]
            assert walk["status"] == "terminated" and walk["pairs"] == pairs, walk
            message = walk["message"]
            assert message.startswith("terminated (SIGTERM)") and str(run_dir) in message, message
            assert "run the same batch again" in message and "completed inputs are skipped" in message, message
            if pairs:
                assert "after 3 of its 13 frame pairs" in message and "summary.json says 'terminated'" in message
            else:  # the earlier batch's 3 pairs put back
                assert "before its first frame pair" in message and "put back as they were" in message, message
                assert "'terminated', 3 frame pairs" in message, message
            assert pan["status"] == "pending" and "not started" in pan["message"], pan
            assert pan["pairs_per_s"] is None and pan["pairs"] == 0, pan  # nothing measured: null, not a rate of 0
            # no folder named that does not hold it (review: it named out/pan, never made)
            assert pan["run_dir"] == "" and not (out / items[1].name).exists(), pan
            assert walk["run_dir"] == str(run_dir), walk


def test_inputs_are_named_and_found_as_a_user_means_them(tmp_path):
    """An image glob is named after its folder (never after the pattern) and finds the camera
    beside that folder, as the folder itself does; an input given twice is measured once."""
    from flowmotion.batch import collect_inputs

    images = tmp_path / "seq1" / "images"
    images.mkdir(parents=True)
    for k in range(3):
        (images / f"{k:04d}.png").write_bytes(b"")
    (tmp_path / "seq1" / "camera.json").write_text("{}")
    video = tmp_path / "v" / "clip.mkv"
    video.parent.mkdir()
    video.write_bytes(b"")
    said = []
    items = collect_inputs([str(images / "*.png"), str(images / "000[0-1].png"), str(images), str(video),
                            str(tmp_path / "v" / ".." / "v" / "clip.mkv")], notice=said.append)
    # the same name again numbered in the order of the inputs' paths: .../images, .../images/*.png, .../000[0-1].png
    assert [i.name for i in items] == ["seq1-2", "seq1-3", "seq1", "clip"]
    assert all(i.camera == str(tmp_path / "seq1" / "camera.json") for i in items[:3])
    assert len(said) == 1 and "more than once" in said[0]
    with pytest.raises(SourceError, match="none a video or an image"):
        collect_inputs([str(tmp_path / "seq1" / "*.json")])


def test_run_directory_names_do_not_depend_on_the_order_of_the_inputs(tmp_path):
    """Review: inputs of the same name got -2, -3 in the order of the arguments, so the same
    inputs given in another order were written to each other's folders (and a re-run found
    another input's completed run in them). The suffixes follow the inputs' resolved paths."""
    paths = []
    for folder in ("b", "a", "c"):
        video = tmp_path / folder / "clip.mkv"
        video.parent.mkdir()
        video.write_bytes(b"")
        paths.append(str(video))
    (tmp_path / "clip-2").mkdir()  # an input whose own name is a suffixed one
    (tmp_path / "clip-2" / "clip-2.mkv").write_bytes(b"")
    paths.append(str(tmp_path / "clip-2" / "clip-2.mkv"))

    def names(args):
        return {i.input: i.name for i in collect_inputs(args)}

    first = names(paths)
    assert sorted(first.values()) == ["clip", "clip-2", "clip-2-2", "clip-3"], first
    assert first[str(tmp_path / "a" / "clip.mkv")] == "clip" and first[str(tmp_path / "c" / "clip.mkv")] == "clip-3"
    for order in (paths[::-1], paths[1:] + paths[:1], [paths[2], paths[0], paths[3], paths[1]]):
        assert names(order) == first, order


def test_adding_an_input_of_the_same_name_does_not_move_the_others(tmp_path):
    """Second review: names depended on the set of inputs: a batch of a/clip.mkv wrote out/clip;
    adding 0/clip.mkv (its path sorts first) took out/clip and moved a/clip.mkv to out/clip-2,
    so the re-run refused ('holds a completed run of another input') instead of skipping the
    completed one. A folder of the output directory that holds an input's run keeps it, and a
    folder holding another input's run is not given to a new one."""
    paths = {}
    for folder in ("a", "0", "z"):
        video = tmp_path / folder / "clip.mkv"
        video.parent.mkdir()
        video.write_bytes(b"")
        paths[folder] = str(video)
    out = tmp_path / "out"

    def ran(name, folder):  # what a run of that input leaves in out/name
        (out / name).mkdir(parents=True)
        (out / name / "summary.json").write_text(json.dumps(
            {"status": "completed", "input": {"path": paths[folder], "resolved": os.path.realpath(paths[folder])}}))

    def names(args):
        return {Path(i.input).parent.name: i.name for i in collect_inputs(args, out_dir=out)}

    assert names([paths["a"]]) == {"a": "clip"}
    ran("clip", "a")
    assert names([paths["a"], paths["0"]]) == {"a": "clip", "0": "clip-2"}  # was {"0": "clip", "a": "clip-2"}
    assert {i.input: i.name for i in collect_inputs([paths["a"], paths["0"]])}[paths["0"]] == "clip"  # no out_dir
    ran("clip-2", "z")  # another input's run (an earlier batch's) is not taken over by a new one
    assert names([paths["0"], paths["a"]]) == {"a": "clip", "0": "clip-3"}
    assert names([paths["0"], paths["a"], paths["z"]]) == {"a": "clip", "0": "clip-3", "z": "clip-2"}


def test_a_batch_never_writes_into_a_folder_that_is_not_one_of_its_inputs_runs(tmp_path):
    """Third review: a folder whose summary.json was damaged ('{', a list, null, a link) or
    missing beside a user's files was given to a new input and written into (another input's
    results replaced, a user's folder filled) or failed the input with 'AttributeError'; a
    folder that is a link was written through. Those folders are left alone, with a notice,
    and the input gets another folder. One input in two manifest rows with other settings: each
    row keeps the folder whose run has its settings (the row of 300 samples was given the
    folder of 400 and refused on every re-run)."""
    video = tmp_path / "a" / "clip.mkv"
    video.parent.mkdir()
    video.write_bytes(b"")
    out = tmp_path / "out"
    said = []

    def names(args):
        return [i.name for i in collect_inputs(args, out_dir=out, notice=said.append)]

    for damage in ("{", "[1, 2]", "null", '{"input": null}', '{"input": {"path": ["x"]}}'):
        shutil.rmtree(out, ignore_errors=True)
        (out / "clip").mkdir(parents=True)
        (out / "clip" / "summary.json").write_text(damage)
        said.clear()
        assert names([str(video)]) == ["clip-2"], damage
        assert len(said) == 1 and f"{out / 'clip'} has a summary.json that" in said[0] and "left alone" in said[0]
    shutil.rmtree(out)
    (out / "clip").mkdir(parents=True)
    (out / "clip" / "notes.txt").write_text("mine")  # a user's folder
    assert names([str(video)]) == ["clip-2"] and "holds files but no summary.json of a run" in said[-1]
    (out / "elsewhere").mkdir()
    (out / "clip").rename(out / "user")
    (out / "clip").symlink_to(out / "elsewhere")
    assert names([str(video)]) == ["clip-2"] and "is a link to another folder" in said[-1]
    (out / "clip").unlink()
    (out / "clip").mkdir()  # an empty folder is for the taking
    assert names([str(video)]) == ["clip"]

    shutil.rmtree(out)
    for name, samples in (("clip", 400), ("clip-2", 300)):
        (out / name).mkdir(parents=True)
        (out / name / "summary.json").write_text(json.dumps(
            {"status": "completed", "input": {"path": str(video), "resolved": os.path.realpath(video)},
             "settings": {"max_samples": samples}}))
    manifest = tmp_path / "m.csv"
    manifest.write_text(f"input,samples\n{video},300\n{video},400\n{video},500\n")
    rows = {i.settings["max_samples"]: i.name for i in collect_inputs([str(manifest)], out_dir=out)}
    assert rows == {300: "clip-2", 400: "clip", 500: "clip-3"}, rows
    # a row without a value has the batch's (fourth review: such a manifest re-measured its other rows,
    # every re-run, in new folders)
    (out / "clip-3").mkdir()
    (out / "clip-3" / "summary.json").write_text(json.dumps(
        {"status": "completed", "input": {"path": str(video), "resolved": os.path.realpath(video)},
         "settings": {"max_samples": 450}}))
    manifest.write_text(f"input,samples\n{video},400\n{video},300\n{video},\n")
    rows = {i.settings.get("max_samples"): i.name
            for i in collect_inputs([str(manifest)], out_dir=out, options=fm.RunOptions(max_samples=450))}
    assert rows == {400: "clip", 300: "clip-2", None: "clip-3"}, rows
    # a .flowmotion-previous that is not flowmotion's (no marker inside): `run` refuses such a folder
    (out / "user" / ".flowmotion-previous").mkdir(parents=True)
    said.clear()
    assert names([str(video)]) == ["clip"]  # "user" is no input's name: nothing said of it
    assert not any(".flowmotion-previous" in m for m in said), said
    (out / "clip-4" / ".flowmotion-previous").mkdir(parents=True)
    video2 = tmp_path / "b" / "clip-4.mkv"
    video2.parent.mkdir()
    video2.write_bytes(b"")
    assert names([str(video2)]) == ["clip-4-2"] and "holds a .flowmotion-previous that is not flowmotion's" \
        in said[-1], said


def test_a_batch_refuses_a_folder_holding_the_outputs_a_killed_overwrite_run_left_aside(clips, tmp_path):
    """Fourth review: a batch without --overwrite re-ran an input in a folder where a killed
    `run --overwrite` had left the previous, completed, outputs in .flowmotion-previous/, and
    deleted them without a word; `run` refuses such a folder, with the command that restores
    them. So does batch now, for that input."""
    from distributed import Client, LocalCluster

    from flowmotion.pipeline import PREVIOUS_DIR, STASH_MARKER

    items = collect_inputs([str(clips["pan"]["video"])])
    out = tmp_path / "out"
    stash = out / items[0].name / PREVIOUS_DIR
    stash.mkdir(parents=True)
    (stash / STASH_MARKER).write_text("")
    (stash / "motion.csv").write_text("kept\n")
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        result = run_batch(items, out, client, fm.RunOptions(recording=False))
    row = result.rows[0]
    assert row["status"] == "failed" and "is not empty (use --overwrite)" in row["message"], row
    assert f"the previous outputs are in {stash}" in row["message"] and "to restore them" in row["message"], row
    assert "the files beside it" not in row["message"], row  # none are: only the stash (fifth review)
    assert (stash / "motion.csv").read_text() == "kept\n"
    # a live run's folder (its lock held: it moved its previous outputs aside a moment ago) is that run's:
    # refused as such, with no restore command to run under it (fifth review: running it lost them)
    holder = os.open(out / items[0].name, os.O_RDONLY)
    try:
        fcntl.flock(holder, fcntl.LOCK_EX)
        with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
                Client(cluster) as client:
            row = run_batch(items, out, client, fm.RunOptions(recording=False)).rows[0]
    finally:
        os.close(holder)
    assert row["status"] == "failed" and "is being written by another run" in row["message"], row
    assert "to restore them" not in row["message"], row
    # --overwrite measures it and says that it deletes them, as run --overwrite does
    said = []
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        row = run_batch(items, out, client, fm.RunOptions(recording=False), BatchSettings(overwrite=True),
                        notice=said.append).rows[0]
    assert row["status"] == "completed" and not stash.exists(), row
    assert any(f"{stash} holds the previous outputs" in m and "deletes them" in m for m in said), said


def test_rows_of_one_input_that_are_the_same_with_the_batchs_settings_are_measured_once(tmp_path):
    """Fifth review: rows of 300 samples and an empty cell under --samples 300 were measured twice
    and, matching the same folders, re-measured into new ones on every re-run. They are one row.
    Folders of the input with settings no row has are said, not passed over silently."""
    video = tmp_path / "a" / "clip.mkv"
    video.parent.mkdir()
    video.write_bytes(b"")
    manifest = tmp_path / "m.csv"
    manifest.write_text(f"input,samples\n{video},300\n{video},\n{video},500\n")
    said = []
    items = collect_inputs([str(manifest)], notice=said.append, options=fm.RunOptions(max_samples=300))
    assert [i.settings.get("max_samples") for i in items] == [300, 500], items
    assert len(said) == 1 and "given more than once" in said[0] and "the batch's where a row leaves them out" in said[0]
    out = tmp_path / "out"
    for name, samples in (("clip", 300), ("clip-2", 400)):
        (out / name).mkdir(parents=True)
        (out / name / "summary.json").write_text(json.dumps(
            {"status": "completed", "input": {"path": str(video), "resolved": os.path.realpath(video)},
             "settings": {"max_samples": samples}}))
    said.clear()
    items = collect_inputs([str(manifest)], out_dir=out, notice=said.append, options=fm.RunOptions(max_samples=300))
    assert {i.settings.get("max_samples"): i.name for i in items} == {300: "clip", 500: "clip-3"}
    assert any(f"{out / 'clip-2'} holds runs of {video} with settings no row of this batch has" in m for m in said), said


@pytest.mark.parametrize("text, message", [
    ("\ufeffinput,camera\r\nclip.mkv,\r\n", None),  # a spreadsheet's UTF-8 CSV: its byte-order mark
    ("input,camera\n", "header but no inputs"),
    ("input,camera\nclip.mkv,cam.json,extra\n", "3 fields, the header has 2"),
    ("input,fps\nclip.mkv,0\n", r"line 2: fps must be a number in \(0, 100000\], got 0.0"),
    ("input,speed\nclip.mkv,-1\n", r"speed must be a number in \(0, 1e\+06\], got -1.0"),
    ("input,fps\nclip.mkv,nan\n", r"fps must be a number in \(0, 100000\], got nan"),
    ("input,orientation\nclip.mkv,up\n", "orientation must be one of sensor, display, got 'up'"),
    ("input,samples\nclip.mkv,many\n", "samples must be a whole number, got 'many'"),
    ("input,samples,samples\nclip.mkv,100,200\n", "the column 'samples' is in the header twice"),
    ("input,samples\n\nclip.mkv,abc\n", "line 3: samples must be a whole number"),
])
def test_manifest_rows_are_checked(tmp_path, text, message):
    from flowmotion.batch import read_manifest

    manifest = tmp_path / "m.csv"
    manifest.write_text(text, encoding="utf-8")
    if message is None:
        assert read_manifest(manifest) == [{"input": str(tmp_path / "clip.mkv"), "origin": f"{manifest}, line 2"}]
    else:
        with pytest.raises(SourceError, match=message):
            read_manifest(manifest)


def test_a_cluster_without_workers_stops_the_batch_and_ctrl_c_is_seen_while_waiting(clips, tmp_path, monkeypatch):
    """The client waits for a chunk in short steps: a stop request is honoured while it waits,
    and a cluster left without any worker is an error after NO_WORKERS_TIMEOUT_S (it used to
    wait for ever)."""
    from distributed import Client, LocalCluster

    import flowmotion.batch as batch
    from flowmotion.errors import EngineError
    from flowmotion.interrupts import request_stop, stop_on_signals

    monkeypatch.setattr(batch, "NO_WORKERS_TIMEOUT_S", 2.0)
    items = collect_inputs([str(clips["walk"]["video"])])
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        client.retire_workers(list(client.scheduler_info()["workers"]), close_workers=True)
        t0 = time.monotonic()
        with pytest.raises(EngineError, match="no workers"):
            run_batch(items, tmp_path / "alone", client, fm.RunOptions(recording=False))
        assert time.monotonic() - t0 < 30
        alone = json.loads((tmp_path / "alone" / "batch_summary.json").read_text(),
                           parse_constant=lambda c: pytest.fail(f"batch_summary.json is not strict JSON: {c}"))
        assert alone["inputs"][0]["status"] == "failed"
        assert alone["inputs"][0]["omega_error_median_deg_per_frame"] is None  # no omega: null, not NaN
        monkeypatch.setattr(batch, "NO_WORKERS_TIMEOUT_S", 3600.0)
        with stop_on_signals():
            import threading

            threading.Timer(1.5, request_stop).start()
            t0 = time.monotonic()
            with pytest.raises(KeyboardInterrupt):
                run_batch(items, tmp_path / "stopped", client, fm.RunOptions(recording=False))
            assert time.monotonic() - t0 < 30


@pytest.mark.parametrize("n_pairs, threads", [([119] * 4, 2), ([533], 2), ([533], 1), ([5, 3, 200, 15], 2),
                                              ([1000], 8), ([0, 12, 101], 3), ([9], 4)])
def test_guided_chunks_cover_every_pair_once_long_tasks_first_short_at_the_end(n_pairs, threads):
    from flowmotion.batch import DEFAULT_CHUNK_PAIRS, MIN_CHUNK_PAIRS, guided_chunks

    plans = guided_chunks(n_pairs, threads)
    assert len(plans) == len(n_pairs)
    sizes = []
    for n, ranges in zip(n_pairs, plans):
        # contiguous, in order, every pair of the input exactly once
        assert [a for a, _ in ranges] == ([0] + [b for _, b in ranges[:-1]] if ranges else [])
        assert (ranges[-1][1] if ranges else 0) == n
        for a, b in ranges:
            assert MIN_CHUNK_PAIRS <= b - a <= DEFAULT_CHUNK_PAIRS or (b - a == n < MIN_CHUNK_PAIRS)
        sizes += [b - a for a, b in ranges]
    # Guided self-scheduling: a task is at most 1/threads of what is left when it is given
    # out (the least and the input's own end permitting), so the last ones are short.
    left = sum(n_pairs)
    for size in sizes:
        assert size <= max(MIN_CHUNK_PAIRS, -(-left // threads)) + MIN_CHUNK_PAIRS - 1
        left -= size
    if threads > 1 and sum(n_pairs) > 4 * DEFAULT_CHUNK_PAIRS:
        assert sizes[-1] < 2 * MIN_CHUNK_PAIRS and sizes[0] == DEFAULT_CHUNK_PAIRS


def test_tasks_are_submitted_to_free_workers_only(clips, runs, tmp_path):
    """At most one chunk per worker thread is processing at a time: a task submitted ahead of a
    free thread was placed at once on a busy worker, and one worker then ran two chunks in a row
    while the other idled (seen: 34.5 s instead of 30 s for four videos on 2 workers). The
    scheduler's own record of every worker's processing set says how many it held."""
    from distributed import Client, LocalCluster
    from distributed.diagnostics.plugin import SchedulerPlugin

    class MostProcessing(SchedulerPlugin):
        def __init__(self, scheduler):
            self.scheduler = scheduler
            self.most = 0

        def transition(self, key, start, finish, *args, **kwargs):
            if finish == "processing":
                self.most = max(self.most, max(len(ws.processing) for ws in self.scheduler.workers.values()))

    items = collect_inputs([str(p["video"]) for p in clips.values()])
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster, set_as_default=False) as client:  # the batch uses the client it is given
        plugin = MostProcessing(cluster.scheduler)
        cluster.scheduler.add_plugin(plugin, name="most-processing")
        res = run_batch(items, tmp_path / "out", client, fm.RunOptions(recording=False), BatchSettings(chunk_pairs=3))
    assert len(res.chunk_sizes) >= 10 and plugin.most == 1
    for item, (name, _) in zip(items, clips.items()):
        same_outputs(res.out_dir / item.name, runs / name)


def test_a_task_decodes_on_the_cores_its_workers_leave_free():
    """FFmpeg's threads per task: the host's cores over the worker threads on it (two workers
    on two cores: one each; one worker: every core), one outside a worker or on a host the
    batch did not see."""
    from distributed import Client, LocalCluster

    from flowmotion.batch import _worker_threads_by_host, decode_threads
    from flowmotion.parallel import default_jobs

    assert decode_threads(None) == 1 and decode_threads({"127.0.0.1": 1}) == 1  # not on a worker
    for workers in (1, 2):
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                          host="127.0.0.1") as cluster, Client(cluster) as client:
            by_host = _worker_threads_by_host(client)
            assert by_host == {"127.0.0.1": workers}
            got = set(client.gather([client.submit(decode_threads, by_host, pure=False) for _ in range(4)]))
            assert got == {max(1, default_jobs() // workers)}
            assert client.submit(decode_threads, {"10.9.9.9": 1}, pure=False).result() == 1


def test_local_cluster_workers_keep_glibc_s_sliding_mmap_threshold(monkeypatch):
    """Dask's nanny sets MALLOC_TRIM_THRESHOLD_=65536 in its workers, which turns off glibc's
    sliding mmap threshold (every frame-sized array a fresh mmap, zeroed page by page: 3.8x the
    page faults on TartanAir). flowmotion's local cluster leaves it unset, unless the user set it."""
    from distributed import Client

    from flowmotion.batch import local_cluster

    def environ():
        return os.environ.get("MALLOC_TRIM_THRESHOLD_"), os.environ.get("OMP_NUM_THREADS")

    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)  # an earlier plain LocalCluster sets it here
    with local_cluster(1, dashboard_address=None) as cluster, Client(cluster) as client:
        assert list(client.run(environ).values()) == [(None, "1")]  # Dask's other settings stay
        assert sum(client.nthreads().values()) == 1
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "262144")
    with local_cluster(1, dashboard_address=None) as cluster, Client(cluster) as client:
        assert list(client.run(environ).values()) == [("262144", "1")]


class _FakeFuture:
    def __init__(self, status="pending", value=None):
        self.status, self.value, self.callbacks = status, value, []

    def done(self):
        return self.status != "pending"

    def finish(self, status="finished", value=None):
        self.status, self.value = status, value
        for cb in self.callbacks:
            cb(self)

    def result(self, timeout=None):
        if self.status == "error":
            raise RuntimeError("bad chunk")
        if self.status == "cancelled":
            err = RuntimeError("cancelled")
            err.reason = "scheduler-connection-lost"
            raise err
        return self.value

    def add_done_callback(self, cb):
        self.callbacks.append(cb)

    def release(self):
        pass

    def cancel(self):
        self.status = "cancelled"


class _FakeClient:
    status = "running"

    def __init__(self, threads=2):
        self.threads, self.submitted = threads, []

    def nthreads(self):
        return {f"tcp://127.0.0.1:{k}": 1 for k in range(self.threads)}

    def submit(self, fn, *args, **kwargs):
        self.submitted.append((args[3], args[4], _FakeFuture()))
        return self.submitted[-1][2]


def _tasks(*inputs):
    """(item, chunk, args) as run_batch makes them, for inputs given as lists of chunk sizes."""
    out = []
    for item, sizes in enumerate(inputs):
        first = 0
        for c, size in enumerate(sizes):
            out.append((item, c, ("in", None, {}, first, first + size, f"input{item}")))
            first += size
    return out


def test_the_window_counts_pairs_so_short_chunks_behind_a_long_one_keep_workers_busy():
    """A long head chunk running while short ones finished behind it: the window is in pairs,
    so the free worker is given more (it was 3 chunk futures per thread: the second worker sat
    idle 6.5 s of 28 s behind a 99-pair TartanAir chunk)."""
    from flowmotion.batch import WINDOW_PAIRS_PER_THREAD, _Window

    client = _FakeClient(threads=2)
    win = _Window(client, _tasks([99], [10] * 30), None)
    win._fill()
    assert [(a, b) for a, b, _ in client.submitted] == [(0, 99), (0, 10)]  # one per free thread
    for k in range(12):  # the short ones finish one after another, the long head keeps running
        client.submitted[-1][2].finish(value="chunk")
        win._fill()
        running = [f for _, _, f in client.submitted if not f.done()]
        assert len(running) == 2, k  # the free thread got the next chunk every time
    held = 99 + 10 * 12
    assert held <= WINDOW_PAIRS_PER_THREAD * 2
    # the bound in pairs: a window of 150 pairs stops submitting once 150 are held
    client = _FakeClient(threads=2)
    win = _Window(client, _tasks([99], [10] * 30), 150)
    win._fill()
    for _ in range(10):
        client.submitted[-1][2].finish(value="chunk")
        win._fill()
    assert sum(b - a for a, b, _ in client.submitted) <= 150 and len(client.submitted) == 6


def test_a_failed_head_chunk_is_raised_before_its_input_s_next_chunk_is_submitted():
    from flowmotion.batch import _Window
    from flowmotion.errors import EngineError

    client = _FakeClient(threads=1)
    win = _Window(client, _tasks([10, 10, 10], [10]), None)
    stream = win.results(0)
    win._fill()
    client.submitted[0][2].finish("error")
    with pytest.raises(RuntimeError, match="bad chunk"):
        next(stream)
    # the input's next chunk was not submitted after the failure (the other input's was)
    assert [(a, b) for a, b, _ in client.submitted] == [(0, 10), (0, 10)]
    # a chunk the cluster cancelled (the scheduler lost) is the engine's failure, in one line
    client = _FakeClient(threads=1)
    win = _Window(client, _tasks([10]), None)
    stream = win.results(0)
    win._fill()
    client.submitted[0][2].finish("cancelled")
    with pytest.raises(EngineError, match="cancelled a chunk .scheduler-connection-lost."):
        next(stream)
    with pytest.raises(ValueError, match="window must be an integer >= 1"):
        BatchSettings(window=0)
    with pytest.raises(ValueError, match=r"hfov \(a field of view, degrees\) must be a finite number > 0 and < 180"):
        BatchSettings(hfov=180.0)
    with pytest.raises(TypeError, match="overwrite must be True or False"):
        BatchSettings(overwrite="no")
    with pytest.raises(TypeError, match="hfov"):
        BatchSettings(hfov=True)
    assert BatchSettings(chunk_pairs=np.int64(10)).chunk_pairs == 10
    with pytest.raises(TypeError, match="client must be a dask.distributed Client"):
        run_batch([], "unused", None)
    with pytest.raises(TypeError, match="items must be a list of flowmotion.batch.BatchItem"):
        run_batch("a.mp4", "unused", client)
    with pytest.raises(TypeError, match="settings must be a flowmotion.batch.BatchSettings"):
        run_batch([], "unused", client, settings={"window": 10})


def test_a_batch_waits_for_workers_that_join_after_it_starts(clips, runs, tmp_path):
    """A scheduler without workers yet (they are starting): the batch waits for them (saying
    so), then plans its chunks for the threads there are."""
    import threading

    from distributed import Client, LocalCluster

    items = collect_inputs([str(clips["walk"]["video"])])
    said = []
    with LocalCluster(n_workers=0, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        threading.Timer(1.0, lambda: cluster.scale(2)).start()
        res = run_batch(items, tmp_path / "out", client, fm.RunOptions(recording=False), notice=said.append)
    assert any("waiting up to" in m for m in said), said
    assert res.rows[0]["status"] == "completed" and len(res.chunk_sizes) >= 1
    same_outputs(tmp_path / "out" / items[0].name, runs / "walk")


def test_a_scheduler_lost_between_inputs_stops_the_batch_in_one_line(clips, tmp_path):
    """The scheduler gone while the client is between inputs (it was each later input's own
    'failure', with Dask's exception text): an EngineError, the inputs not reached say so."""
    from distributed import Client, LocalCluster

    from flowmotion.errors import EngineError

    items = collect_inputs([str(p["video"]) for p in clips.values()])
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        def lose_scheduler(counters):
            if counters["inputs_done"] == 1:
                def gone():
                    raise OSError("ConnectionPool is closed")
                client.nthreads = gone

        with pytest.raises(EngineError, match="lost the Dask scheduler"):
            run_batch(items, tmp_path / "out", client, fm.RunOptions(recording=False), progress=lose_scheduler)
    rows = json.loads((tmp_path / "out" / "batch_summary.json").read_text())["inputs"]
    assert rows[0]["status"] == "completed"
    assert [r["status"] for r in rows[1:]] == ["failed", "failed"]
    assert "lost the Dask scheduler" in rows[1]["message"] and rows[2]["message"].startswith("not run: ")


def test_a_ground_truth_found_beside_an_input_on_another_clock_does_not_fail_it(clips, tmp_path):
    """Review: batch picked up the groundtruth.tum beside an input (TUM's Unix times against the
    image folder's 0 s) and failed the input for a ground truth nobody asked for."""
    import numpy as np
    from distributed import Client, LocalCluster

    folder = tmp_path / "epoch"
    shutil.copytree(Path(clips["pan"]["video"]).parent, folder)
    rows = np.loadtxt(folder / "groundtruth.tum")
    rows[:, 0] += 1305031102.1658
    np.savetxt(folder / "groundtruth.tum", rows, fmt="%.6f")
    items = collect_inputs([str(folder / Path(clips["pan"]["video"]).name)])
    assert items[0].gt_found and items[0].gt == str(folder / "groundtruth.tum")
    named = [type(items[0])(**{**items[0].__dict__, "name": "named", "gt_found": False})]
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        res = run_batch(items + named, tmp_path / "out", client, fm.RunOptions(recording=False))
        again = run_batch(items, tmp_path / "out", client, fm.RunOptions(recording=False))
    assert again.rows[0]["status"] == "skipped", again.rows[0]["message"]  # it was refused: "gt None -> ..."
    found, refused = res.rows
    assert found["status"] == "completed" and found["pairs"] == 9, found
    summary = json.loads((tmp_path / "out" / found["name"] / "summary.json").read_text())
    assert any("(found beside the input) is not used" in n and "do not overlap" in n for n in summary["notices"])
    assert "accuracy" not in summary or summary["accuracy"] is None
    assert refused["status"] == "failed" and "do not overlap" in refused["message"]  # named: refused as run --gt


def test_batch_takes_every_setting_of_run_on_its_command_line_and_per_input_in_its_manifest(clips, tmp_path):
    """`flowmotion batch` with run's options (--start/--end/--stride, --samples, --threshold-px,
    --no-recording: the settings schema gives both commands the same) and a manifest column
    that sets one input's --fb-check and --samples: each run directory holds the rows
    `flowmotion run` writes with the same flags."""
    from typer.testing import CliRunner

    from flowmotion_cli.main import app

    runner = CliRunner()
    walk, turn = clips["walk"], clips["turn"]
    common = ["--start", "1", "--end", "11", "--stride", "2", "--threshold-px", "1.5", "--no-recording", "-q"]
    manifest = tmp_path / "inputs.csv"
    manifest.write_text(f"input,camera,samples,fb_check\n{walk['video']},{walk['camera']},800,same\n"
                        f"{turn['video']},{turn['camera']},,\n")
    res = runner.invoke(app, ["batch", str(manifest), "--out", str(tmp_path / "b"), "--workers", "1", "--samples",
                              "600", *common])
    assert res.exit_code == 0, res.output
    for paths, own in ((walk, ["--samples", "800", "--fb-check", "same"]), (turn, ["--samples", "600"])):
        name = Path(paths["video"]).stem
        out = tmp_path / f"run-{name}"
        res = runner.invoke(app, ["run", str(paths["video"]), "--camera", str(paths["camera"]), "--out", str(out),
                                  "--jobs", "1", *common, *own])
        assert res.exit_code == 0, res.output
        same_outputs(tmp_path / "b" / name, out)
        settings = json.loads((tmp_path / "b" / name / "summary.json").read_text())["settings"]
        assert (settings["start"], settings["end"], settings["stride"], settings["threshold_px"]) == (1, 11, 2, 1.5)
        assert not (tmp_path / "b" / name / "recording.rrd").exists()
    assert (tmp_path / "b" / "corridor" / "motion.csv").read_text().count("\n") == 1 + 4  # frames 1, 3, ..., 9: 4 pairs


def test_a_batch_smoothing_flag_counts_the_manifest_rows_that_smooth(clips, tmp_path):
    """--smooth-lag on the batch's command line with a manifest row that sets smooth = true
    (review: refused as "--smooth-lag needs --smooth"): the lag reaches that row's run; without
    any row or flag that smooths it is refused, naming the manifest too."""
    from typer.testing import CliRunner

    from flowmotion_cli.main import app

    walk = clips["walk"]
    manifest = tmp_path / "inputs.csv"
    manifest.write_text(f"input,camera,smooth,end\n{walk['video']},{walk['camera']},true,6\n")
    res = CliRunner().invoke(app, ["batch", str(manifest), "--out", str(tmp_path / "b"), "--workers", "1",
                                   "--smooth-lag", "2", "--no-recording", "-q"])
    assert res.exit_code == 0, res.output
    settings = json.loads((tmp_path / "b" / Path(walk["video"]).stem / "summary.json").read_text())["settings"]
    assert settings["smooth"] is True and settings["smooth_lag"] == 2
    manifest.write_text(f"input,camera,end\n{walk['video']},{walk['camera']},6\n")
    res = CliRunner().invoke(app, ["batch", str(manifest), "--out", str(tmp_path / "b2"), "--workers", "1",
                                   "--smooth-lag", "2", "-q"])
    assert res.exit_code == 2 and "--smooth-lag needs --smooth (or a manifest row with smooth true)" in res.output
    assert not (tmp_path / "b2").exists()


@pytest.mark.parametrize("columns, cells, message", [
    ("speed,plane_distance", "1,2", "line 2: give speed or plane_distance, not both"),
    ("smooth_lag", "5", "line 2: smooth_lag needs smooth"),
    ("smooth_omega_noise", "2", "line 2: smooth_omega_noise needs smooth"),
    ("gt_match", "index", "line 2: gt_match needs a ground truth"),
    ("start,end", "5,3", r"line 2: end \(3\) must be after start \(5\)"),
    ("regions", "99x99", "line 2: regions 99x99: 1 to 32 columns"),
    ("resize", "16x16", "line 2: resize 16x16 is out of range: 32 to 16384"),
])
def test_a_manifest_row_is_checked_as_a_whole_before_any_work(tmp_path, columns, cells, message):
    """What a run would refuse only in combination (two scales, end before start) or what a row
    sets that nothing would use (a smoothing setting without smoothing, a ground-truth rule
    without a ground truth) refuses the manifest, naming its row and columns, before any work."""
    from flowmotion.batch import check_items

    (tmp_path / "clip.mkv").write_bytes(b"")
    manifest = tmp_path / "m.csv"
    manifest.write_text(f"input,{columns}\nclip.mkv,{cells}\n")
    with pytest.raises(SourceError, match=message):
        check_items(collect_inputs([str(manifest)]), fm.RunOptions())
    manifest.write_text("input,smooth,smooth_lag,end\nclip.mkv,true,5,9\n")  # each with what it needs: fine
    check_items(collect_inputs([str(manifest)]), fm.RunOptions(start=2))


def test_a_flow_method_and_estimator_registered_here_measure_on_dask_workers(clips, tmp_path):
    """Dask workers are processes of their own: the flow method and estimator registered in the
    client's process travel with the settings (docs/extending.md)."""
    from distributed import Client, LocalCluster

    from flowmotion.flow import FLOW_METHODS
    from flowmotion.measure import ESTIMATORS
    from tests import extension_example

    saved = dict(FLOW_METHODS), dict(ESTIMATORS)
    extension_example.register()
    try:
        opts = fm.RunOptions(recording=False, flow=extension_example.FLOW_NAME,
                             estimator=extension_example.ESTIMATOR_NAME)
        video = clips["walk"]["video"]
        fm.run(video, tmp_path / "run", load_camera(clips["walk"]["camera"]), replace(opts, jobs=1))
        with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
                Client(cluster) as client:
            res = run_batch(collect_inputs([str(video)]), tmp_path / "batch", client, opts)
            again = run_batch(collect_inputs([str(video)]), tmp_path / "batch", client, opts)
            from flowmotion.flow import register_flow_method

            register_flow_method(extension_example.FLOW_NAME, "dense", extension_example.fine_farneback)
            other = run_batch(collect_inputs([str(video)]), tmp_path / "batch", client, opts)
    finally:
        FLOW_METHODS.clear(), FLOW_METHODS.update(saved[0])
        ESTIMATORS.clear(), ESTIMATORS.update(saved[1])
    assert [r["status"] for r in res.rows] == ["completed"], res.rows
    same_outputs(tmp_path / "run", tmp_path / "batch" / res.rows[0]["name"])
    assert again.rows[0]["status"] == "skipped"
    # the same name registered to another function: not the completed run's method
    assert other.rows[0]["status"] == "failed" and "fine_farneback" in other.rows[0]["message"], other.rows


def test_a_registered_method_the_workers_cannot_import_fails_its_input_in_one_line(clips, tmp_path):
    """Dask pickles a module's function by reference: a method from a module the workers do not
    have failed every chunk with Dask's multi-line deserialization error; now the input fails
    before any chunk, in one line naming the module, and the others run."""
    import types

    from distributed import Client, LocalCluster

    from flowmotion.flow import FLOW_METHODS, register_flow_method
    from tests import extension_example

    module = types.ModuleType("flowmotion_test_client_only")  # in this process only
    module.coarse_farneback = extension_example.coarse_farneback
    exec("def coarse_farneback():\n    from tests.extension_example import coarse_farneback as f\n    return f()\n",
         module.__dict__)
    sys.modules[module.__name__] = module
    saved = dict(FLOW_METHODS)
    register_flow_method("client-only", "dense", module.coarse_farneback)
    try:
        items = collect_inputs([str(clips["walk"]["video"]), str(clips["pan"]["video"])])
        items = [replace(items[0], settings={"flow": "client-only"}), items[1]]
        with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
                Client(cluster) as client:
            said = []
            res = run_batch(items, tmp_path / "out", client, fm.RunOptions(recording=False), notice=said.append)
    finally:
        FLOW_METHODS.clear(), FLOW_METHODS.update(saved)
        del sys.modules[module.__name__]
    assert [r["status"] for r in res.rows] == ["failed", "completed"], res.rows
    message = res.rows[0]["message"]
    assert "cannot import flowmotion_test_client_only.coarse_farneback, the flow method 'client-only'" in message
    assert "\n" not in message and any("cannot import" in s for s in said)


def test_an_input_that_fails_after_writing_pairs_counts_them(clips, tmp_path, monkeypatch):
    """Review: a full disk after 89 pairs left 89 whole rows in the folder but a row saying
    'failed, pairs 0'; the row says what the folder holds."""
    from distributed import Client, LocalCluster

    from flowmotion.errors import OutputError
    from flowmotion.sinks import RegionsSink

    write = RegionsSink.write
    calls = []

    def full_after_four(self, pair):
        calls.append(1)
        if len(calls) > 4:
            raise OutputError("cannot write regions.csv: No space left on device")
        write(self, pair)

    monkeypatch.setattr(RegionsSink, "write", full_after_four)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        res = run_batch(collect_inputs([str(clips["walk"]["video"])]), tmp_path / "out", client,
                        fm.RunOptions(recording=False))
    row = res.rows[0]
    assert row["status"] == "failed" and "No space left" in row["message"]
    rows = (tmp_path / "out" / row["name"] / "motion.csv").read_text().splitlines()[1:]
    assert row["pairs"] == len(rows) >= 4 and sum(row["counts"].values()) == row["pairs"]
