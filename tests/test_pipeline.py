"""End-to-end: synthetic clips through flowmotion.run, every output checked against ground truth."""

import csv
import json

import numpy as np
import pytest

import flowmotion as fm
from flowmotion.io.camera import CameraError, load_camera
from flowmotion.io.writers import MOTION_COLUMNS, read_tum
from flowmotion.pipeline import OutputExistsError, RunOptions, ground_truth_rates
from flowmotion.regions import REGION_COLUMNS


def read_csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def errors_against_gt(rows, paths, clip):
    gt = ground_truth_rates(paths["groundtruth"], list(range(len(clip.times))), list(clip.times))
    ew, ev = [], []
    for r in rows:
        k = int(r["frame"])
        w = np.array([float(r[c]) for c in ("wx", "wy", "wz")])
        v = np.array([float(r[c]) for c in ("vx", "vy", "vz")])
        wg, vg = gt[k]
        ew.append(np.degrees(np.linalg.norm(w - wg)) * float(r["dt"]))
        if np.all(np.isfinite(v)) and np.all(np.isfinite(vg)):
            ev.append(np.degrees(np.arccos(np.clip(v @ vg, -1, 1))))
    return np.array(ew), np.array(ev)


def test_corridor_end_to_end_all_outputs(synth_clips, tmp_path):
    paths, clip = synth_clips["corridor"], synth_clips["corridor"]["clip"]
    out = tmp_path / "run"
    result = fm.run(paths["video"], out, load_camera(paths["camera"]), RunOptions(gt=paths["groundtruth"]))
    n_pairs = len(clip.frames) - 1
    # motion.csv: required columns first, in order; one row per frame pair.
    with open(out / "motion.csv") as fh:
        header = fh.readline().strip().split(",")
    assert header[:20] == MOTION_COLUMNS[:20] == ["frame", "t", "dt", "wx", "wy", "wz", "vx", "vy", "vz", "px", "py",
                                                  "pz", "qx", "qy", "qz", "qw", "status", "inlier_ratio",
                                                  "residual_px", "n_samples"]
    rows = read_csv(out / "motion.csv")
    assert len(rows) == n_pairs and [int(r["frame"]) for r in rows] == list(range(n_pairs))
    assert all(r["status"] == "ok" for r in rows)
    ew, ev = errors_against_gt(rows, paths, clip)
    assert np.median(ew) < 0.03 and ew.max() < 0.1  # degrees per frame
    assert np.median(ev) < 3.0
    for r in rows:
        assert abs(float(r["dt"]) - 1 / 30) < 1e-9
        q = np.array([float(r[c]) for c in ("qx", "qy", "qz", "qw")])
        assert abs(np.linalg.norm(q) - 1) < 1e-9
        assert 0.5 < float(r["inlier_ratio"]) <= 1.0 and float(r["residual_px"]) < 0.5
    # trajectory.tum: first pose identity, one line per frame, matches motion.csv poses.
    tum = read_tum(out / "trajectory.tum")
    assert tum.shape == (len(clip.frames), 8)
    np.testing.assert_allclose(tum[0, 1:], [0, 0, 0, 0, 0, 0, 1])
    np.testing.assert_allclose(tum[1:, 1:4], [[float(r[c]) for c in ("px", "py", "pz")] for r in rows], atol=1e-9)
    # The integrated orientation follows the ground truth's relative orientation.
    gt = read_tum(paths["groundtruth"])
    R0 = fm.core.trajectory.rotation_from_quaternion(gt[0, 4:])
    Rn = fm.core.trajectory.rotation_from_quaternion(gt[-1, 4:])
    Rest = fm.core.trajectory.rotation_from_quaternion(tum[-1, 4:])
    drift = np.degrees(np.linalg.norm(fm.log_so3((R0.T @ Rn).T @ Rest)))
    assert drift < 0.5
    # regions.csv: 16 regions per frame pair, documented columns.
    reg = read_csv(out / "regions.csv")
    assert list(reg[0].keys()) == REGION_COLUMNS and len(reg) == 16 * n_pairs
    ok = [r for r in reg if r["status"] == "ok"]
    assert len(ok) > 0.8 * len(reg)
    # Region vector parts contain the camera rotation (a = -omega + plane terms); tensor part is traceless.
    for r in ok[:20]:
        assert abs(float(r["b11"]) + float(r["b22"]) + float(r["b33"])) < 1e-9
    # summary.json
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["counts"] == {"ok": n_pairs}
    assert summary["frames_processed"] == n_pairs and summary["camera"]["assumed"] is False
    assert set(summary["timings_s"]) >= {"flow", "egomotion", "regions", "write", "recording"}
    assert result.summary["scale"]["policy"] == "unit"
    # recording.rrd: read back, blueprint stored, series equal to motion.csv.
    from rerun.chunk import RrdReader

    reader = RrdReader(str(out / "recording.rrd"))
    assert reader.recordings() and reader.blueprints()
    entities = {}
    for chunk in reader.stream().to_chunks():
        entities.setdefault(str(chunk.entity_path), []).append(chunk)
    for path in ("/world/camera/image/frame", "/world/camera/image/flow", "/world/camera/image/regions",
                 "/world/camera", "/series/omega/wx", "/series/omega/wx_gt", "/series/v/vz", "/states/status"):
        assert path in entities, path
    # The trajectory comes in blocks (one growing strip each), never the whole path per frame.
    blocks = sorted(p for p in entities if p.startswith("/world/estimate/block"))
    assert 1 <= len(blocks) <= len(clip.frames) // 32 + 2, blocks
    # The camera pose logged at frame k is frame k's pose (trajectory.tum line k).
    poses = {}
    for chunk in entities["/world/camera"]:
        batch = chunk.to_record_batch()
        names = batch.schema.names
        col = next((n for n in names if n.endswith(":translation")), None)
        if col:
            for f_, tr in zip(batch.column("frame").to_pylist(), batch.column(col).to_pylist()):
                if tr:
                    poses[f_] = tr[0]
    assert sorted(poses) == list(range(len(clip.frames)))
    for k in (0, 5, len(clip.frames) - 1):
        np.testing.assert_allclose(poses[k], tum[k, 1:4], atol=1e-6)
    logged = []
    for chunk in entities["/series/omega/wx"]:
        batch = chunk.to_record_batch()
        if "Scalars:scalars" in batch.schema.names:
            frames = batch.column("frame").to_pylist()
            values = batch.column("Scalars:scalars").to_pylist()
            logged += [(f, v[0]) for f, v in zip(frames, values) if v]
    logged = dict(logged)
    for r in rows:
        assert abs(logged[int(r["frame"])] - float(r["wx"])) < 1e-6


def test_pure_rotation_clip(synth_clips, tmp_path):
    paths, clip = synth_clips["pan"], synth_clips["pan"]["clip"]
    fm.run(paths["video"], tmp_path / "pan", load_camera(paths["camera"]), RunOptions(recording=False))
    rows = read_csv(tmp_path / "pan" / "motion.csv")
    ew, _ = errors_against_gt(rows, paths, clip)
    assert np.median(ew) < 0.02 and ew.max() < 0.05
    # No translation: the trajectory stays (nearly) put only if v is unobservable or tiny.
    assert all(r["status"] in ("ok", "pure_rotation") for r in rows)


def test_drone_planar_scene_and_metric_scale(synth_clips, tmp_path):
    paths, clip = synth_clips["drone"], synth_clips["drone"]["clip"]
    fm.run(paths["video"], tmp_path / "drone", load_camera(paths["camera"]),
           RunOptions(recording=False, plane_distance=20.0))
    rows = read_csv(tmp_path / "drone" / "motion.csv")
    assert sum(r["status"] == "planar" for r in rows) >= 0.8 * len(rows)
    ew, ev = errors_against_gt(rows, paths, clip)
    assert np.median(ew) < 0.05 and np.median(ev) < 3.0
    # Height 20 m over the ground, 6 m/s: metric speed from Kanatani's translation over depth.
    speeds = np.array([float(r["speed"]) for r in rows if r["status"] == "planar"])
    assert abs(np.median(speeds) - 6.0) < 0.6
    # Every planar pair's step from its plane; a pair without one is carried by the ratios (or held).
    assert all(r["scale_source"] == "plane" for r in rows if r["status"] == "planar")
    assert all(r["scale_source"] in ("ratio", "held") for r in rows if r["status"] != "planar")


def test_output_rules_and_interruption(synth_clips, tmp_path):
    paths = synth_clips["corridor"]
    cam = load_camera(paths["camera"])
    out = tmp_path / "o"
    out.mkdir()
    (out / "something").write_text("x")
    with pytest.raises(OutputExistsError):
        fm.run(paths["video"], out, cam, RunOptions(recording=False))

    def interrupt(done, total):
        if done == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fm.run(paths["video"], tmp_path / "int", cam, RunOptions(recording=True), progress=interrupt)
    summary = json.loads((tmp_path / "int" / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["frames_processed"] == 4
    rows = read_csv(tmp_path / "int" / "motion.csv")
    assert len(rows) == 4 and all(np.isfinite(float(r["wx"])) for r in rows)
    assert read_tum(tmp_path / "int" / "trajectory.tum").shape == (5, 8)
    from rerun.chunk import RrdReader

    assert RrdReader(str(tmp_path / "int" / "recording.rrd")).recordings()


def test_camera_size_mismatch_is_refused_unless_rescaled(synth_clips, tmp_path):
    paths = synth_clips["pan"]
    cam = load_camera(paths["camera"]).rescaled(640, 480)
    with pytest.raises(CameraError, match="rescale"):
        fm.run(paths["video"], tmp_path / "a", cam, RunOptions(recording=False))
    res = fm.run(paths["video"], tmp_path / "b", cam, RunOptions(recording=False, rescale_camera=True))
    assert res.summary["status"] == "completed" and any("rescaled" in n for n in res.summary["notices"])


@pytest.mark.parametrize("method", ["lk", "dis-fast", "farneback"])
def test_flow_methods(synth_clips, tmp_path, method):
    paths, clip = synth_clips["corridor"], synth_clips["corridor"]["clip"]
    fm.run(paths["video"], tmp_path / method, load_camera(paths["camera"]),
           RunOptions(recording=False, flow=method, end=8))
    rows = read_csv(tmp_path / method / "motion.csv")
    ew, _ = errors_against_gt(rows, paths, clip)
    assert len(rows) == 7 and np.median(ew) < 0.06


@pytest.mark.parametrize("estimator", ["linear", "heeger_jepson", "opencv"])
def test_baseline_estimators_in_the_pipeline(synth_clips, tmp_path, estimator):
    paths, clip = synth_clips["corridor"], synth_clips["corridor"]["clip"]
    fm.run(paths["video"], tmp_path / estimator, load_camera(paths["camera"]),
           RunOptions(recording=False, estimator=estimator, regions="none", end=8))
    rows = read_csv(tmp_path / estimator / "motion.csv")
    assert len(rows) == 7 and read_csv(tmp_path / estimator / "regions.csv") == []
    ew, _ = errors_against_gt(rows, paths, clip)
    assert np.median(ew) < 0.3  # first-order baselines: coarser, but the same frames and signs
    with pytest.raises(ValueError, match="estimator"):
        fm.run(paths["video"], tmp_path / "bad", load_camera(paths["camera"]), RunOptions(estimator="magic"))


def test_dis_fine_is_the_accuracy_option(synth_clips, tmp_path):
    """Full-resolution DIS against the default half-resolution preset on the same clip
    (docs/flow_methods.md, 20 frames: 0.0045 vs 0.0106 deg/frame)."""
    paths, clip = synth_clips["corridor"], synth_clips["corridor"]["clip"]
    medians = {}
    for method in ("dis-medium", "dis-fine"):
        fm.run(paths["video"], tmp_path / method, load_camera(paths["camera"]),
               RunOptions(recording=False, regions="none", flow=method))
        ew, _ = errors_against_gt(read_csv(tmp_path / method / "motion.csv"), paths, clip)
        medians[method] = float(np.median(ew))
    assert medians["dis-fine"] < 0.7 * medians["dis-medium"], medians


def test_continuity_weighs_rotation_and_heading():
    """Among solutions that fit about as well, the tracker keeps the one that continues the
    previous pair's motion: a rotation 2 px of image motion away counts as a 30 deg heading change."""
    from flowmotion.core.egomotion import Egomotion
    from flowmotion.track import MotionHistory, choose_by_continuity

    f, dt = 500.0, 0.1
    px = 1.0 / (f * dt)  # rad/s that move the image by one pixel
    history = MotionHistory().after(Egomotion(np.array([0.0, 0.1, 0.0]), np.array([1.0, 0.0, 0.0]), "ok"))

    def candidate(d_omega_px, heading_deg, cost):
        h = np.radians(heading_deg)
        return Egomotion(np.array([0.0, 0.1 + d_omega_px * px, 0.0]), np.array([np.cos(h), 0.0, np.sin(h)]), "ok",
                         robust_cost=cost)

    twin = candidate(0.5, 60.0, 100.0)  # nearly the same rotation, heading 60 deg off, lowest cost
    for gap_px, expected in ((1.0, "consistent"), (10.0, "twin")):
        consistent = candidate(gap_px, 2.0, 120.0)
        est = Egomotion(twin.omega, twin.v, "ambiguous", alternatives=(consistent,), robust_cost=100.0)
        chosen = choose_by_continuity(est, history, dt, f)
        assert chosen.status == "ambiguous"  # the pair stays flagged whichever solution is kept
        assert np.allclose(chosen.omega, (consistent if expected == "consistent" else twin).omega), gap_px
        assert len(chosen.alternatives) == 1  # the other one is kept as the alternative
    # A minimum that fits much worse (cost beyond 1.5x the best) never competes.
    far = candidate(0.0, 0.0, 200.0)
    est = Egomotion(twin.omega, twin.v, "ambiguous", alternatives=(far,), robust_cost=100.0)
    assert np.allclose(choose_by_continuity(est, history, dt, f).omega, twin.omega)
    # Without a history there is nothing to choose by: the estimator's order stands.
    assert choose_by_continuity(est, MotionHistory(), dt, f) is est


def _measurement(est, k, dt=0.1):
    from flowmotion.measure import PairMeasurement
    from flowmotion.regions import RegionAnalysis
    from flowmotion.samples import FlowSamples

    return PairMeasurement(k - 1, k, (k - 1) * dt, dt, FlowSamples.empty(), est, RegionAnalysis.empty())


def test_start_lookahead_chooses_the_first_pairs_by_a_later_one():
    """The first pairs of a run have no previous motion to choose among their solutions by:
    they are held until a pair with a single solution arrives, whose motion chooses for them
    (backwards); without such a pair within the limit they are chosen forwards."""
    from flowmotion.core.egomotion import Egomotion
    from flowmotion.track import LOOKAHEAD_PAIRS, Tracker

    f = 500.0
    truth = Egomotion(np.array([0.0, 0.2, 0.0]), np.array([1.0, 0.0, 0.0]), "ok", robust_cost=1.0)
    wrong = Egomotion(np.array([0.1, -0.2, 0.0]), np.array([0.0, 0.0, 1.0]), "ok", robust_cost=0.9)
    # The estimator's first choice is the wrong minimum (it fits a little better).
    two_minima = Egomotion(wrong.omega, wrong.v, "ambiguous", alternatives=(truth,), robust_cost=0.9)

    tracker = Tracker(f)
    assert tracker.push(_measurement(two_minima, 1)) == [] and tracker.push(_measurement(two_minima, 2)) == []
    ready = tracker.push(_measurement(truth, 3))  # a single solution: it decides for the held pairs
    assert [p.measurement.next_index for p in ready] == [1, 2, 3]
    for p in ready:
        assert np.allclose(p.motion.omega, truth.omega) and p.status in ("ok", "ambiguous")
    assert ready[0].status == "ambiguous"  # still flagged: the flow alone did not decide
    # The trajectory integrates the chosen motions: three steps of 0.2 rad/s x 0.1 s about y.
    np.testing.assert_allclose(fm.log_so3(ready[-1].R_wc), [0.0, 0.06, 0.0], atol=1e-12)
    # After the start everything goes straight through (continuity takes over).
    out = tracker.push(_measurement(two_minima, 4))
    assert [p.measurement.next_index for p in out] == [4] and np.allclose(out[0].motion.omega, truth.omega)

    # No single-solution pair within the limit: released in order, the first keeps the
    # estimator's choice and the rest continue it.
    tracker = Tracker(f)
    out = [tracker.push(_measurement(two_minima, k)) for k in range(1, LOOKAHEAD_PAIRS + 2)]
    assert all(o == [] for o in out[:-1]) and [p.measurement.next_index for p in out[-1]] == list(range(1, LOOKAHEAD_PAIRS + 2))
    assert all(np.allclose(p.motion.omega, wrong.omega) for p in out[-1])
    # The end of the input releases what is held.
    tracker = Tracker(f)
    tracker.push(_measurement(two_minima, 1))
    assert [p.measurement.next_index for p in tracker.finish()] == [1] and tracker.finish() == []


def test_pairs_held_at_the_start_are_written_when_interrupted(synth_clips, tmp_path, monkeypatch):
    """The drone's first pairs are planar (two solutions) and wait for a later pair to choose:
    an interruption while they wait still writes them, chosen as without look-ahead."""
    import flowmotion.pipeline as pipeline

    paths = synth_clips["drone"]
    out = tmp_path / "held"
    real = pipeline.measure_pair
    calls = []

    def measure_then_interrupt(*args, **kwargs):
        calls.append(len(read_csv(out / "motion.csv")))  # rows written so far
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(pipeline, "measure_pair", measure_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        fm.run(paths["video"], out, load_camera(paths["camera"]), RunOptions(recording=False, prewarp="off", jobs=1))
    assert calls == [0, 0, 0]  # two pairs were held, none written yet, when the interruption came
    rows = read_csv(out / "motion.csv")
    assert [r["status"] for r in rows] == ["planar", "planar"]
    assert json.loads((out / "summary.json").read_text())["frames_processed"] == 2
    assert read_tum(out / "trajectory.tum").shape == (3, 8)


def test_rows_do_not_depend_on_jobs(synth_clips, tmp_path):
    """Pair measurements are pure: motion.csv and regions.csv are byte-identical whether pairs
    are measured one at a time or two at once (and the recording holds the same frames)."""
    paths = synth_clips["corridor"]
    files = {}
    for jobs in (1, 2):
        out = tmp_path / f"jobs{jobs}"
        res = fm.run(paths["video"], out, load_camera(paths["camera"]), RunOptions(jobs=jobs, end=10))
        assert res.summary["jobs"] == jobs and res.summary["status"] == "completed"
        files[jobs] = {name: (out / name).read_bytes() for name in ("motion.csv", "regions.csv", "trajectory.tum")}
    assert files[1] == files[2]


def test_recording_layout_does_not_depend_on_timing(synth_clips, tmp_path):
    """The recording is sent in fixed blocks of pairs as columns, so two identical runs - one
    of them with the other core kept busy - write the same chunks (entity and rows of each)
    and files of the same size to within the random row and chunk ids' compressibility."""
    import threading

    from rerun.chunk import RrdReader

    paths = synth_clips["corridor"]
    layouts, sizes = [], []
    for k, busy in enumerate((False, True)):
        stop = threading.Event()

        def spin():
            x = 0
            while not stop.is_set():
                x += 1

        spinner = threading.Thread(target=spin)
        if busy:
            spinner.start()
        try:
            fm.run(paths["video"], tmp_path / f"rec{k}", load_camera(paths["camera"]), RunOptions(jobs=2))
        finally:
            stop.set()
            if busy:
                spinner.join()
        rrd = tmp_path / f"rec{k}" / "recording.rrd"
        chunks = RrdReader(str(rrd)).stream().to_chunks()
        layouts.append(sorted((str(c.entity_path), c.num_rows) for c in chunks))
        sizes.append(rrd.stat().st_size)
    assert layouts[0] == layouts[1]
    assert abs(sizes[0] - sizes[1]) < 1e-3 * sizes[0], sizes


def test_pilot_that_does_not_warp_changes_nothing(tmp_path):
    """A pilot that finds nothing to derotate (the sample's rotation moves the image by a few
    pixels) leaves every row as --prewarp off writes it: the pilot draws its own samples."""
    from pathlib import Path

    sample = Path(__file__).resolve().parents[1] / "sample_data" / "corridor"
    cam = load_camera(sample / "camera.json")
    rows = {}
    for mode in ("off", "pilot"):
        fm.run(sample / "corridor.mp4", tmp_path / mode, cam,
               fm.RunOptions(prewarp=mode, end=12, recording=False, max_samples=500, jobs=1))
        rows[mode] = (tmp_path / mode / "motion.csv").read_text()
    header = rows["off"].splitlines()[0].split(",")
    col = header.index("flow_pass")
    assert all(line.split(",")[col] == "1" for line in rows["pilot"].splitlines()[1:])
    assert rows["pilot"] == rows["off"]


def test_speed_changes_are_carried_by_step_ratios(tmp_path):
    """The speed-change render (0.3 -> 1.5 -> 0.3 m/s): the trajectory's steps follow the true
    speed, pair by pair, from the ratio of consecutive steps (docs/trajectory.md)."""
    from flowmotion.core.evaluation import absolute_trajectory_error, scale_drift, step_lengths
    from flowmotion.synth import render_scene, write_scene

    clip = render_scene("speed_change", n_frames=30, size=(320, 240))
    paths = write_scene(clip, tmp_path / "scene")
    out = tmp_path / "run"
    fm.run(paths["video"], out, load_camera(paths["camera"]), RunOptions(recording=False, regions="none", speed=0.3))
    rows = read_csv(out / "motion.csv")
    sources = [r["scale_source"] for r in rows]
    assert sources[0] == "speed" and sources.count("ratio") >= 0.9 * len(rows), sources
    est = read_tum(out / "trajectory.tum")[:, 1:4]
    gt = clip.poses[:, :3, 3]
    path = step_lengths(gt).sum()
    assert absolute_trajectory_error(est, gt)["rmse"] < 0.01 * path
    # --speed fixes the first moving pair's speed (m/s), the ratios the others': metres.
    assert float(rows[0]["speed"]) == 0.3
    # The steps after the global scale: within 5 % of the true ones (median), while the true
    # steps grow 2.7x over the clip.
    drift = scale_drift(est, gt, absolute_trajectory_error(est, gt)["scale"])
    assert np.median(np.abs(drift)) < 0.05, drift
    assert step_lengths(gt)[-1] / step_lengths(gt)[0] > 2.5
    assert np.isnan(float(rows[0]["scale_ratio"])) and all(float(r["scale_ratio_sigma"]) > 0 for r in rows[1:])


def test_pure_rotation_has_no_scale_to_carry(synth_clips, tmp_path):
    paths = synth_clips["pan"]
    fm.run(paths["video"], tmp_path / "pan", load_camera(paths["camera"]), RunOptions(recording=False))
    rows = read_csv(tmp_path / "pan" / "motion.csv")
    assert all(r["scale_source"] in ("speed", "held") for r in rows), [r["scale_source"] for r in rows]
    assert all(r["status"] != "pure_rotation" or np.isnan(float(r["scale_ratio"])) for r in rows)


def test_a_still_start_does_not_multiply_the_given_speed(tmp_path):
    """Five copies of the first frame (a camera that waits, or a duplicated start), then motion:
    the first moving pair spans the duplicates' time, so the chain's unit is set by the next pair,
    over its own interval, and --speed keeps its meaning (the review: 6x the speed before)."""
    from dataclasses import replace as dc_replace

    from flowmotion.synth import render_scene, write_scene

    clip = render_scene("speed_change", n_frames=16, size=(320, 240))
    still = 5
    clip = dc_replace(clip, frames=[clip.frames[0]] * still + clip.frames,
                      poses=np.concatenate([clip.poses[:1].repeat(still, axis=0), clip.poses]),
                      times=np.arange(len(clip.frames) + still) / clip.fps,
                      moving_mask=[clip.moving_mask[0]] * still + clip.moving_mask)
    paths = write_scene(clip, tmp_path / "scene")
    out = tmp_path / "run"
    result = fm.run(paths["video"], out, load_camera(paths["camera"]),
                    RunOptions(recording=False, regions="none", speed=2.0, gt=paths["groundtruth"]))
    rows = read_csv(out / "motion.csv")
    assert [r["status"] for r in rows[:still - 1]] == ["duplicate"] * (still - 1)
    # The ground truth covers every pair: the duplicates' rows (no omega to compare) are not
    # counted as pairs it misses (review: "covers 9 of the run's 12 pairs"), by run or by eval.
    assert not [n for n in result.summary["notices"] if "covers" in n], result.summary["notices"]
    from flowmotion.evaluate import evaluate_run

    assert not [w for w in evaluate_run(out, gt=paths["groundtruth"], plots=False)["warnings"] if "covers" in w]
    moving = [r for r in rows if r["status"] != "duplicate"]
    assert moving[0]["scale_source"] == "speed" and moving[1]["scale_source"] == "speed"
    assert float(moving[1]["speed"]) == 2.0
    # the chain follows the true speed from that unit on, to its own precision at this slow start
    # (the second ratio 7 % off: 13 % at most, measured); before the fix it ran at 6x the speed
    speeds = np.array([float(r["speed"]) for r in moving[1:]])
    true = np.array([np.linalg.norm(clip.poses[int(r["frame"]) + 1, :3, 3] - clip.poses[int(r["frame"]), :3, 3])
                     for r in moving[1:]])
    np.testing.assert_allclose(speeds, 2.0 * true / true[0], rtol=0.2)
    assert all(r["scale_source"] == "ratio" for r in moving[2:]), [r["scale_source"] for r in moving]
    assert int(moving[2]["scale_reference"]) == int(moving[1]["frame"])


def test_csv_cells_are_shortest_round_trip_floats():
    """Every kind of value a row holds is written as before the fast path for floats: Python and
    numpy floats as their shortest repr (read back exactly), NaN and infinities as "nan",
    integers and strings as they print."""
    import math

    from flowmotion.io.writers import _fmt

    cases = [(0.1, "0.1"), (-0.0, "-0.0"), (1e300, "1e+300"), (5e-324, "5e-324"), (float("nan"), "nan"),
             (float("inf"), "nan"), (-float("inf"), "nan"), (np.float64(2.5), "2.5"), (np.float64("nan"), "nan"),
             (np.float32(0.1), repr(float(np.float32(0.1)))), (np.float16(np.inf), "nan"), (3, "3"),
             (np.int64(-4), "-4"), (np.int32(7), "7"), ("ok", "ok"), (True, "True"), (None, "None"),
             (np.bool_(False), "False")]  # a list: -0.0, False and np.bool_(False) are one dict key
    for value, text in cases:
        assert _fmt(value) == text, value
    rng = np.random.default_rng(3)
    for x in np.concatenate([rng.normal(0, 1, 500), rng.lognormal(0, 30, 500)]):
        assert float(_fmt(x)) == x and float(_fmt(float(x))) == x and _fmt(x) == repr(float(x))
    assert math.isnan(float(_fmt(np.float64("nan"))))


def test_a_refused_atomic_write_names_the_file_not_its_temporary(tmp_path, monkeypatch):
    """A folder the OS will not write into (a read-only mount) refuses the temporary file an
    atomic write makes first: the message names the file meant (eval.json), as every other
    refusal does, not ``eval.json.tmp`` (found by review: `eval` on a read-only bind mount)."""
    import errno
    import os

    from flowmotion.errors import OutputError
    from flowmotion.io.writers import write_json_atomic

    real_open = os.open

    def read_only(path, flags, *args):
        if str(path).endswith(".tmp") and flags & os.O_CREAT:
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
        return real_open(path, flags, *args)

    monkeypatch.setattr(os, "open", read_only)
    with pytest.raises(OutputError) as info:
        write_json_atomic(tmp_path / "eval.json", {"a": 1})
    assert str(info.value) == f"cannot write {tmp_path / 'eval.json'}: Read-only file system"
    assert not list(tmp_path.iterdir())
