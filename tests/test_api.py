"""The pieces of the pipeline as a notebook uses them: measure, track, write - and the registries."""

import csv
import re

import numpy as np
import pytest

import flowmotion as fm
from flowmotion.io.camera import load_camera
from flowmotion.sinks import motion_row


def test_measure_then_track_is_what_run_writes(synth_clips, tmp_path):
    paths = synth_clips["corridor"]
    cam = load_camera(paths["camera"])
    opts = fm.RunOptions(end=8, recording=False, jobs=2)
    fm.run(paths["video"], tmp_path / "run", cam, opts)
    written = list(csv.DictReader(open(tmp_path / "run" / "motion.csv")))
    tracker = fm.Tracker(cam.focal_px)
    rows = []
    for m in fm.measure_video(paths["video"], cam, opts):
        assert isinstance(m, fm.PairMeasurement)
        rows += [motion_row(p, cam) for p in tracker.push(m)]
    rows += [motion_row(p, cam) for p in tracker.finish()]
    assert len(rows) == len(written) == 7
    for mine, theirs in zip(rows, written):
        assert mine["frame"] == int(theirs["frame"]) and mine["status"] == theirs["status"]
        for c in ("wx", "wy", "wz", "vx", "vy", "vz", "px", "py", "pz", "qw"):
            assert repr(float(mine[c])) == theirs[c]


def test_registries_take_a_new_flow_method_and_sink(synth_clips, tmp_path):
    from flowmotion.flow import FLOW_METHODS, create_flow, register_flow_method
    from flowmotion.sinks import SINKS, Sink, register_sink

    calls = []

    def factory():
        inner = create_flow("dis-fast")

        def flow(a, b):
            calls.append(a.shape)
            return inner(a, b)
        return flow

    seen = []

    class Collect(Sink):
        def write(self, pair):
            seen.append((pair.measurement.index, str(pair.status)))

    register_flow_method("test-dis-fast", "dense", factory, "dis-fast, counted")
    register_sink("collect", Collect)
    try:
        paths = synth_clips["corridor"]
        res = fm.run(paths["video"], tmp_path / "reg", load_camera(paths["camera"]),
                     fm.RunOptions(flow="test-dis-fast", end=6, recording=False, jobs=1, extra_sinks=("collect",)))
        assert res.summary["status"] == "completed" and len(calls) == 5  # one forward pass per pair
    finally:
        FLOW_METHODS.pop("test-dis-fast")
        SINKS.pop("collect")
    # A registered sink named in extra_sinks sees every tracked pair, in order.
    assert [k for k, _ in seen] == [0, 1, 2, 3, 4] and all(s == "ok" for _, s in seen)


def test_estimator_config_is_the_phases_constants():
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.uniform(-1, 1, (200, 2)), np.ones(200)]) * rng.uniform(2, 8, (200, 1))
    omega, v = np.array([0.02, -0.01, 0.03]), np.array([0.2, 0.1, 1.0])
    Xdot = -np.cross(omega, X) - v
    x = X[:, :2] / X[:, 2:]
    u = (Xdot[:, :2] - x * Xdot[:, 2:]) / X[:, 2:]
    for cfg in (fm.EstimatorConfig(), fm.EstimatorConfig(max_hypotheses=2000, final_iterations=3)):
        est = fm.estimate_egomotion(x, u, config=cfg)
        assert est.status == "ok" and np.allclose(est.omega, omega, atol=1e-9)
        assert est.model == "general" and np.isfinite(est.sigma) and isinstance(est.status, fm.Status)


def test_the_api_names_a_wrong_type_and_a_wrong_name():
    """A dict for options failed with AttributeError deep inside, an array as the input with
    "File name too long" and the array printed, a misspelt flow method got the uncalibrated
    error model without a word: each is refused by name."""
    import numpy as np

    from flowmotion.errors import OptionsError
    from flowmotion.flow import flow_error_model
    from flowmotion.io.camera import assumed_camera

    camera = assumed_camera(64, 48)
    with pytest.raises(TypeError, match=r"options must be a RunOptions or None \(RunOptions\(\*\*that_dict\)\), got dict"):
        fm.run("v.mkv", "out", camera, {"jobs": 1})
    with pytest.raises(TypeError, match="input_path must be a path .*, got ndarray"):
        fm.run(np.zeros((4, 4)), "out", camera)
    with pytest.raises(TypeError, match="camera must be a flowmotion Camera"):
        fm.run("v.mkv", "out", "camera.json")
    with pytest.raises(OptionsError, match="unknown flow method 'dis-mediun'; choose from"):
        flow_error_model("dis-mediun")
    assert flow_error_model("dis-medium").calibrated_on


def test_a_keyword_that_moved_into_an_options_object_says_where_it_went():
    """The API change of issue 26 (no function over 8 parameters): an old call gets a TypeError
    naming the options object its keyword is now a field of."""
    from flowmotion.batch import run_batch
    from flowmotion.core.scale import pair_structure
    from flowmotion.evaluate import evaluate_run
    from flowmotion.io.video import open_source
    from flowmotion.synth import render_scene

    x = np.zeros((20, 2))
    for call, said in ((lambda: fm.estimate_egomotion(x, x, threshold_px=1.0), "config=EstimatorConfig(threshold_px=...)"),
                       (lambda: fm.fit_planar_flow(x[:, 0], x[:, 1], x[:, 0], x[:, 1], tol=1e-3),
                        "options=PlanarFitOptions(tol=...)"),
                       (lambda: pair_structure(x, x, x, x, cells=10), "options=StructureOptions(cells=...)"),
                       (lambda: open_source("clip.mp4", start=3), "spec=SourceSpec(start=...)"),
                       (lambda: render_scene("pan", width=64, height=48), "size=(width, height)"),
                       (lambda: run_batch([], "out", None, chunk_pairs=4), "settings=BatchSettings(chunk_pairs=...)"),
                       (lambda: evaluate_run("run", gt="gt.tum", gt_format="kitti"),
                        "gt=GroundTruthReference(path, format=...)")):
        with pytest.raises(TypeError, match=re.escape(said)):
            call()
