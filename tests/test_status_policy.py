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
        fm.estimate_egomotion(x, 0.01 * x, dt=1 / 30, policy=None)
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

    clip = write_scene(render_scene("fast_turn", n_frames=10, width=320, height=240), tmp_path / "clip")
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
    recorded = json.loads((tmp_path / "policy" / "summary.json").read_text())["status_policy"]
    assert recorded == asdict(strict) and set(recorded) == {f.name for f in fields(StatusPolicy)}


def test_the_smallest_run_median_does_not_crash_the_tracker():
    """relative_sigma_pairs = 1: the run's median from its first general-motion pair on."""
    tracker = fm.Tracker(500.0, policy=replace(DEFAULT_POLICY, relative_sigma_pairs=1))
    assert np.isnan(tracker._typical_sigma_px())
    est = Egomotion(np.zeros(3), np.array([0, 0, 1.0]), "ok", np.ones(200, bool), np.eye(6) * 1e-8)
    assert grade_by_uncertainty(est, 1 / 30, 500.0, tracker.policy, tracker._typical_sigma_px()).status == "ok"
