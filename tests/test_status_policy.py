"""The status policy (flowmotion.core.status_policy): every threshold checked where the policy is
made, given in one place, and the same policy applied by every stage of a run."""

import csv
import json
from dataclasses import asdict, fields, replace

import numpy as np
import pytest

import flowmotion as fm
from flowmotion.core.egomotion import Egomotion
from flowmotion.io.camera import assumed_camera
from flowmotion.measure import MeasureSettings
from flowmotion.pipeline import validate_options
from flowmotion.track import ScalePolicy, grade_by_uncertainty
from flowmotion.core.status_policy import DEFAULT_POLICY, ModelEvidence, StatusPolicy, choose_model
from flowmotion.errors import OptionsError


@pytest.mark.parametrize("name, value, message", [
    ("relative_sigma_pairs", 0, r"relative_sigma_pairs must be in \[1, "),  # crashed the tracker (review)
    ("min_ok_inliers", 1.5, "min_ok_inliers must be a whole number"),
    ("min_hidden_cells", 0.5, "must be a whole number"),
    ("ambiguity_px", 0, r"ambiguity_px must be in \(0, "),
    ("max_sigma_px", float("inf"), "must be finite"),
    ("max_sigma_ratio", float("nan"), "must be finite"),
    ("max_saturated_share", 5.0, r"max_saturated_share must be in \[0, 1\]"),
    ("min_photometric_agreement", 2.0, r"must be in \[0, 1\]"),
    ("model_confidence", 1.0, r"model_confidence must be in \(0, 1\)"),
    ("min_grey_levels", 300, r"must be in \[0, 255\]"),
    ("hidden_carry_s", -1, r"must be in \[0, "),
    ("min_ok_patches", True, "must be a number"),
    ("duplicate_flow_px", "0.05", "must be a number"),
])
def test_a_threshold_out_of_its_range_is_refused_by_name(name, value, message):
    with pytest.raises(ValueError, match=message):
        replace(DEFAULT_POLICY, **{name: value})


def test_numpy_numbers_are_taken_as_plain_ones():
    """RunOptions(ambiguity_px=np.int64(2)) ran before the policy existed (review: refused)."""
    policy = replace(DEFAULT_POLICY, ambiguity_px=np.int64(2), max_sigma_px=np.float32(0.25),
                     min_ok_inliers=np.int64(200))
    assert (policy.ambiguity_px, policy.max_sigma_px, policy.min_ok_inliers) == (2.0, 0.25, 200)
    assert all(type(getattr(policy, f.name)) is (int if f.type == "int" else float) for f in fields(policy))
    json.dumps(asdict(policy))  # summary.json holds it
    validate_options(fm.RunOptions(ambiguity_px=np.int64(2), max_sigma_px=np.float32(0.3)))


def test_from_settings_takes_a_mapping_or_an_object_and_a_setting_in_one_place():
    assert StatusPolicy.from_settings({"max_sigma_px": 0.1, "samples": 5}).max_sigma_px == 0.1
    assert StatusPolicy.from_settings(fm.RunOptions(max_sigma_ratio=4.0)).max_sigma_ratio == 4.0
    for bad in (5, "x"):
        with pytest.raises(TypeError, match="settings must be a mapping or an object"):
            StatusPolicy.from_settings(bad)
    with pytest.raises(TypeError, match="the base policy must be a StatusPolicy"):
        StatusPolicy.from_settings({}, base={})
    loose = replace(DEFAULT_POLICY, max_sigma_px=1.0)
    assert StatusPolicy.from_settings(fm.RunOptions(), base=loose).max_sigma_px == 1.0  # a default leaves it
    assert StatusPolicy.from_settings(fm.RunOptions(max_sigma_px=1.0), base=loose) is loose
    with pytest.raises(ValueError, match="max_sigma_px is 0.3 in the settings and 1.0 in the policy"):
        StatusPolicy.from_settings(fm.RunOptions(max_sigma_px=0.3), base=loose)
    with pytest.raises(OptionsError, match="give it in one place"):
        validate_options(fm.RunOptions(policy=loose, max_sigma_px=0.3))
    with pytest.raises(OptionsError, match="policy must be a flowmotion.StatusPolicy or None, got dict"):
        validate_options(fm.RunOptions(policy={"max_sigma_px": 0.3}))


def test_every_stage_refuses_a_policy_of_another_kind():
    x = np.random.default_rng(0).uniform(-0.5, 0.5, (50, 2))
    with pytest.raises(TypeError, match="policy must be a flowmotion.StatusPolicy, got dict"):
        fm.Tracker(500.0, policy={"max_sigma_px": 0.1})
    with pytest.raises(TypeError, match="got float"):
        fm.Tracker(500.0, ScalePolicy(), 3, 0.5)  # the old positional max_sigma_px
    with pytest.raises(TypeError, match="policy must be a flowmotion.core.status_policy.StatusPolicy, got NoneType"):
        fm.EstimatorConfig(policy=None)
    with pytest.raises(TypeError, match="config must be a flowmotion.EstimatorConfig, got dict"):
        fm.estimate_egomotion(x, 0.01 * x, dt=1 / 30, config={"threshold_px": 1.0})
    evidence = ModelEvidence(100, 1.0, 2.0, None, 0.0, 0.5, 0.05)
    with pytest.raises(TypeError, match="policy must be a StatusPolicy"):
        choose_model(evidence, None)
    with pytest.raises(OptionsError, match="policy must be a StatusPolicy"):
        MeasureSettings(camera=assumed_camera(64, 48), policy="strict")
    with pytest.raises(ValueError, match="flow_precision_px must be a finite number"):
        fm.Tracker(500.0, flow_precision_px=float("nan"))


def test_a_library_policy_is_the_one_every_stage_applies(tmp_path):
    """RunOptions(policy=P) and the same thresholds as settings give the same rows: the pair
    stage (which pairs --fb-check escalate measures again) and the tracker read one policy
    (review: a policy given to the tracker alone left the pair stage on the defaults, 6 of the
    ECD slider's pairs differed). summary.json records every field."""
    from flowmotion.io.camera import load_camera
    from flowmotion.synth import render_scene, write_scene

    clip = write_scene(render_scene("fast_turn", n_frames=10, size=(320, 240)), tmp_path / "clip")
    camera = load_camera(clip["camera"])
    common = dict(regions="none", recording=False, fb_check="escalate", jobs=1)
    strict = replace(DEFAULT_POLICY, max_sigma_px=0.02, ambiguity_px=0.5)
    fm.run(clip["video"], tmp_path / "policy", camera, fm.RunOptions(policy=strict, **common))
    fm.run(clip["video"], tmp_path / "settings", camera, fm.RunOptions(max_sigma_px=0.02, ambiguity_px=0.5, **common))
    fm.run(clip["video"], tmp_path / "default", camera, fm.RunOptions(**common))
    rows = {name: (tmp_path / name / "motion.csv").read_bytes() for name in ("policy", "settings", "default")}
    assert rows["policy"] == rows["settings"] != rows["default"]
    with open(tmp_path / "policy" / "motion.csv") as fh:
        assert "uncertain" in [row["status"] for row in csv.DictReader(fh)]
    summary = json.loads((tmp_path / "policy" / "summary.json").read_text())
    recorded = summary["status_policy"]
    assert recorded == asdict(strict) and set(recorded) == {f.name for f in fields(StatusPolicy)}
    # the settings say what ran (review: settings.max_sigma_px 0.5 beside the policy's 0.02)
    assert (summary["settings"]["max_sigma_px"], summary["settings"]["ambiguity_px"]) == (0.02, 0.5)


def test_the_smallest_run_median_does_not_crash_the_tracker():
    """relative_sigma_pairs = 1: the run's median from its first general-motion pair on."""
    tracker = fm.Tracker(500.0, policy=replace(DEFAULT_POLICY, relative_sigma_pairs=1))
    assert np.isnan(tracker._typical_sigma_px())
    est = Egomotion(np.zeros(3), np.array([0, 0, 1.0]), "ok", np.ones(200, bool), np.eye(6) * 1e-8)
    assert grade_by_uncertainty(est, 1 / 30, 500.0, tracker.policy, tracker._typical_sigma_px()).status == "ok"


def test_summary_json_counts_each_pair_once_whatever_the_sinks(tmp_path):
    """Review: a sink subclassing MotionSink (counts_rows inherited) doubled frames_processed and
    the counts; a replaced "motion" sink without the attribute counted nothing (the run failed
    as "fewer than two frames")."""
    from flowmotion.sinks import SINKS, STANDARD_SINKS, MotionSink, register_sink
    from flowmotion.synth import render_scene, write_scene

    clip = write_scene(render_scene("corridor", n_frames=6, size=(160, 120)), tmp_path / "clip")
    from flowmotion.io.camera import load_camera

    camera = load_camera(clip["camera"])

    class MotionCopy(MotionSink):
        filename = "motion_copy.csv"
        content = "a copy of motion.csv"

    class Plain:  # no Sink base, no counts_rows
        filename, content = "motion.csv", "rows"

        def __init__(self, ctx):
            self.fh = open(ctx.out_dir / "motion.csv", "w")

        def start(self, first, image):
            self.fh.write("frame\n")

        def write(self, pair):
            self.fh.write(f"{pair.measurement.index}\n")

        def close(self):
            self.fh.close()

    saved = (dict(SINKS), list(STANDARD_SINKS))
    try:
        register_sink("motion_copy", MotionCopy)
        copied = fm.run(clip["video"], tmp_path / "copy", camera,
                        fm.RunOptions(recording=False, regions="none", extra_sinks=("motion_copy",)))
        assert copied.summary["frames_processed"] == sum(copied.summary["counts"].values()) == 5
        register_sink("motion", Plain, standard=True)
        plain = fm.run(clip["video"], tmp_path / "plain", camera, fm.RunOptions(recording=False, regions="none"))
        assert plain.summary["status"] == "completed" and plain.summary["frames_processed"] == 5
    finally:
        SINKS.clear(), SINKS.update(saved[0])
        STANDARD_SINKS[:] = saved[1]


def test_batch_compares_the_policy_and_the_smoothing_a_run_used():
    """Review: a completed run whose summary.json predates status_policy was skipped under another
    policy (it is the default's); smoothing settings refused a re-run of a row that never smoothed."""
    from flowmotion.batch import BatchItem, _other_run
    from flowmotion.pipeline import summary_settings

    item = BatchItem(name="a", input=__file__)
    opts = fm.RunOptions()
    previous = {"input": {"path": __file__}, "settings": json.loads(json.dumps(
        summary_settings(opts, DEFAULT_POLICY), default=str))}
    assert _other_run(previous, item, opts) == ""  # an old summary: the default policy
    strict = fm.RunOptions(policy=replace(DEFAULT_POLICY, min_ok_inliers=100_000))
    assert "status_policy.min_ok_inliers 100 -> 100000" in _other_run(previous, item, strict)
    assert _other_run(previous, item, fm.RunOptions(smooth_model="random_walk")) == ""  # it does not smooth
    assert "smooth" in _other_run(previous, item, fm.RunOptions(smooth=True))


def test_the_origin_of_the_settings_is_checked_before_a_run():
    validate_options(fm.RunOptions(origin={"preset": "fast", "config": None}))
    for bad in ("fast", ["a"], {"junk": 1}, {"preset": 3}):
        with pytest.raises(OptionsError, match="origin must be None or a dict"):
            validate_options(fm.RunOptions(origin=bad))
