"""docs/extending.md's examples, run as written: each change a newcomer makes is one place."""

import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_the_examples_of_docs_extending_run(tmp_path, monkeypatch):
    from flowmotion.flow import FLOW_METHODS
    from flowmotion.measure import ESTIMATORS
    from flowmotion.sinks import SINKS, STANDARD_SINKS
    from flowmotion.synth import render_scene, write_scene

    paths = write_scene(render_scene("corridor", n_frames=5, size=(160, 120)), tmp_path / "sc")
    os.link(paths["video"], tmp_path / "clip.mkv")
    os.link(paths["camera"], tmp_path / "camera.json")
    monkeypatch.chdir(tmp_path)
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "docs" / "extending.md").read_text(), re.S)
    assert len(blocks) >= 4
    saved = (dict(FLOW_METHODS), dict(ESTIMATORS), dict(SINKS), list(STANDARD_SINKS))
    try:
        scope: dict = {}
        for block in blocks:
            exec(compile(block, "docs/extending.md", "exec"), scope)
        # the new file counts as the run's own while it is a standard sink (--overwrite replaces it)
        from flowmotion.pipeline import own_outputs
        from flowmotion.sinks import register_sink

        register_sink("angular_speed", scope["SpeedSink"], standard=True)
        assert "angular_speed.csv" in own_outputs()
    finally:
        FLOW_METHODS.clear(), FLOW_METHODS.update(saved[0])
        ESTIMATORS.clear(), ESTIMATORS.update(saved[1])
        SINKS.clear(), SINKS.update(saved[2])
        STANDARD_SINKS[:] = saved[3]
    assert (tmp_path / "out-flow" / "motion.csv").is_file() and (tmp_path / "out-estimator" / "motion.csv").is_file()


def test_the_readme_lists_every_file_a_run_writes():
    """The README's outputs table names every standard sink's file and summary.json (the
    sinks describe themselves: flowmotion.sinks)."""
    from flowmotion.pipeline import SUMMARY_FILE
    from flowmotion.sinks import STANDARD_SINKS, sink_filename

    text = (ROOT / "README.md").read_text()
    table = text.split("## Outputs", 1)[1].split("\n\n", 2)[1]
    for name in STANDARD_SINKS:
        assert f"`{sink_filename(name)}`" in table, name
    assert f"`{SUMMARY_FILE}`" in table


def test_a_sink_that_cannot_close_leaves_a_summary_that_says_so(tmp_path):
    """A sink whose close() raises: the other files are closed, summary.json says 'error' with
    the pairs written (not 'running' with none, which eval reads as a killed run), and the
    exception reaches the caller."""
    import json

    import pytest

    import flowmotion as fm
    from flowmotion.io.camera import load_camera
    from flowmotion.sinks import SINKS, STANDARD_SINKS, Sink, register_sink
    from flowmotion.synth import render_scene, write_scene

    class Failing(Sink):
        filename = "failing.txt"

        def close(self):
            raise RuntimeError("disk gone")

    paths = write_scene(render_scene("corridor", n_frames=5, size=(160, 120)), tmp_path / "sc")
    saved = (dict(SINKS), list(STANDARD_SINKS))
    try:
        register_sink("failing", Failing, standard=True)
        with pytest.raises(RuntimeError, match="disk gone"):
            fm.run(paths["video"], tmp_path / "out", load_camera(paths["camera"]), fm.RunOptions(recording=False, jobs=1))
    finally:
        SINKS.clear(), SINKS.update(saved[0])
        STANDARD_SINKS[:] = saved[1]
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["status"] == "error" and "disk gone" in summary["error"] and summary["frames_processed"] == 4
    assert (tmp_path / "out" / "motion.csv").read_text().count("\n") == 5
    with pytest.raises(ValueError, match="plain file name"):
        register_sink("bad", type("Bad", (Sink,), {"filename": "../outside.csv"}))
    with pytest.raises(ValueError, match="already written by 'motion'"):
        register_sink("bad", type("Bad", (Sink,), {"filename": "motion.csv"}))


@pytest.fixture
def registered():
    """tests/extension_example's flow method and estimator in the registries, for one test."""
    from flowmotion.flow import FLOW_METHODS
    from flowmotion.measure import ESTIMATORS
    from tests import extension_example

    saved = dict(FLOW_METHODS), dict(ESTIMATORS)
    extension_example.register()
    yield extension_example
    FLOW_METHODS.clear(), FLOW_METHODS.update(saved[0])
    ESTIMATORS.clear(), ESTIMATORS.update(saved[1])


def test_a_registered_flow_method_and_estimator_travel_with_the_settings(registered, tmp_path):
    """A worker process (--jobs N, a Dask worker) imports flowmotion afresh and unpickles the
    settings: the flow method and estimator registered here must come with them (before, such a
    worker said 'unknown flow method')."""
    import pickle
    import subprocess
    import sys

    from flowmotion.io.camera import load_camera
    from flowmotion.io.video import open_source
    from flowmotion.measure import MeasureSettings
    from flowmotion.synth import render_scene, write_scene

    paths = write_scene(render_scene("corridor", n_frames=2, size=(160, 120)), tmp_path / "sc")
    _, frames = open_source(paths["video"])
    settings = MeasureSettings(camera=load_camera(paths["camera"]), flow=registered.FLOW_NAME,
                               estimator=registered.ESTIMATOR_NAME)
    (tmp_path / "task.pickle").write_bytes(pickle.dumps((settings, *frames)))
    worker = ("import pickle, sys; from flowmotion.measure import measure_pair; "
              "settings, prev, frame = pickle.load(open(sys.argv[1], 'rb')); "
              "print(measure_pair(prev, frame, settings).estimate.method)")
    done = subprocess.run([sys.executable, "-c", worker, str(tmp_path / "task.pickle")], capture_output=True,
                          text=True, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "linear"  # egomotion_linear's method name: the registered estimator ran


def test_a_method_worker_processes_cannot_load_is_refused_before_any_output(registered, tmp_path):
    """--jobs N workers load a function by module and name: one defined inside a function (or
    in the script run as __main__) is refused in one line, not a 'worker died' after the start."""
    import flowmotion as fm
    from flowmotion.errors import OptionsError
    from flowmotion.flow import FLOW_METHODS, register_flow_method
    from flowmotion.io.camera import load_camera
    from flowmotion.synth import render_scene, write_scene

    paths = write_scene(render_scene("corridor", n_frames=4, size=(160, 120)), tmp_path / "sc")
    register_flow_method("local-farneback", "dense", lambda: FLOW_METHODS["farneback"].factory())
    with pytest.raises(OptionsError, match="flow method 'local-farneback' is defined in .*--jobs 1"):
        fm.run(paths["video"], tmp_path / "out", load_camera(paths["camera"]),
               fm.RunOptions(flow="local-farneback", recording=False, jobs=2))
    assert not (tmp_path / "out").exists()
    result = fm.run(paths["video"], tmp_path / "one", load_camera(paths["camera"]),
                    fm.RunOptions(flow="local-farneback", recording=False, jobs=1))
    assert result.summary["status"] == "completed"


def test_a_registration_is_checked_and_named_in_the_summary(registered, tmp_path):
    """A method registered under a built-in's name is named in summary.json (its numbers are
    not the built-in's); a bad registration or a method returning the wrong shape is refused in
    one line."""
    import numpy as np

    import flowmotion as fm
    from flowmotion.errors import OptionsError
    from flowmotion.flow import register_flow_method
    from flowmotion.io.camera import load_camera
    from flowmotion.measure import register_estimator
    from flowmotion.synth import render_scene, write_scene

    with pytest.raises(TypeError, match="name must be a non-empty string"):
        register_flow_method(None, "dense", registered.coarse_farneback)
    with pytest.raises(TypeError, match="factory must be a callable"):
        register_flow_method("x", "dense", None)
    with pytest.raises(TypeError, match="error_model must be a flowmotion.FlowErrorModel"):
        register_flow_method("x", "dense", registered.coarse_farneback, error_model={})
    with pytest.raises(TypeError, match="estimator must be a callable"):
        register_estimator("x", "linear")
    paths = write_scene(render_scene("corridor", n_frames=4, size=(160, 120)), tmp_path / "sc")
    camera = load_camera(paths["camera"])
    fm.run(paths["video"], tmp_path / "built-in", camera, fm.RunOptions(recording=False, jobs=1))
    register_flow_method("dis-medium", "dense", registered.coarse_farneback)
    result = fm.run(paths["video"], tmp_path / "replaced", camera, fm.RunOptions(recording=False, jobs=1))
    assert result.summary["registered"] == {"flow": "tests.extension_example.coarse_farneback"}
    # measured with the method registered now, not with instances of the one before (cached per thread by name)
    assert (tmp_path / "replaced" / "motion.csv").read_bytes() != (tmp_path / "built-in" / "motion.csv").read_bytes()
    register_flow_method("tiny", "dense", lambda: (lambda a, b: np.zeros((3, 3), np.float32)))
    with pytest.raises(OptionsError, match=r"flow method 'tiny' returned shape \(3, 3\); a dense method returns"):
        fm.run(paths["video"], tmp_path / "tiny", camera, fm.RunOptions(flow="tiny", recording=False, jobs=1))
