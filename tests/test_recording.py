"""recording.rrd read back (issue 12): the stored blueprint, frames every viewer decodes, pose
k at frame k, per-frame states, omega +- sigma, the ground truth aligned as eval aligns it."""

import csv
from pathlib import Path

import numpy as np
import pytest

from flowmotion.core.evaluation import umeyama
from flowmotion.io.camera import load_camera
from flowmotion.io.writers import read_tum
from flowmotion.pipeline import RunOptions, run

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "corridor"


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "run"
    run(SAMPLE / "corridor.mp4", out, load_camera(SAMPLE / "camera.json"),
        RunOptions(gt=str(SAMPLE / "groundtruth.tum"), end=40, jobs=1))
    return out


def _entities(path, store=None):
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    out = {}
    for chunk in reader.stream(store=store).to_chunks():
        out.setdefault(str(chunk.entity_path), []).append(chunk.to_record_batch())
    return out


def _column(batches, suffix):
    """(frame, value) of every row of a component column ending in ``suffix`` (a one-element
    row unwrapped); static rows have frame None."""
    rows = []
    for b in batches:
        names = b.schema.names
        col = next((n for n in names if n.endswith(suffix)), None)
        if col is None:
            continue
        frames = b.column("frame").to_pylist() if "frame" in names else [None] * b.num_rows
        rows += [(f, v[0] if isinstance(v, list) and len(v) == 1 else v)
                 for f, v in zip(frames, b.column(col).to_pylist()) if v is not None]
    return rows


def _rows(out):
    with open(out / "motion.csv") as fh:
        return list(csv.DictReader(fh))


def test_blueprint_opens_on_the_frame_timeline_with_every_view(sample_run):
    from rerun.chunk import RrdReader

    reader = RrdReader(str(sample_run / "recording.rrd"))
    blueprints = reader.blueprints()
    assert len(blueprints) == 1  # one default layout, sent with the first pair
    bp = _entities(sample_run / "recording.rrd", blueprints[0])
    assert _column(bp["/time_panel"], "TimePanelBlueprint:state")[0][1] == 3  # expanded
    assert _column(bp["/time_panel"], "TimePanelBlueprint:timeline")[0][1] == "frame"
    # looping over the run from frame 0, not stopping on the last frame
    assert _column(bp["/time_panel"], "TimePanelBlueprint:loop_mode")[0][1] == 3
    views = {}
    for path, batches in bp.items():
        kind = _column(batches, "ViewBlueprint:class_identifier")
        if kind:
            views[_column(batches, "ViewBlueprint:space_origin")[0][1]] = (
                kind[0][1], _column(batches, "ViewBlueprint:display_name")[0][1])
    assert views["/world/camera/image"][0] == "2D" and "flow ×" in views["/world/camera/image"][1]
    assert views["/world"][0] == "3D" and "ground truth" in views["/world"][1]
    assert views["/states"][0] == "StateTimeline"
    for origin in ("/series/omega", "/series/heading_error", "/series/speed", "/series/inlier_ratio", "/series/residual",
                   "/series/invariants/trB2", "/series/invariants/aB2a"):
        assert views[origin][0] == "TimeSeries", origin


def test_frames_are_jpeg_and_pose_k_is_frame_k(sample_run):
    """The sample is VP9 (which the native viewer cannot decode without FFmpeg): frames are
    JPEG images, one per frame, and the camera at frame k has frame k's pose."""
    ents = _entities(sample_run / "recording.rrd")
    assert "/world/camera/image/video" not in ents
    media = _column(ents["/world/camera/image/frame"], "EncodedImage:media_type")
    assert sorted(f for f, _ in media) == list(range(40)) and {m for _, m in media} == {"image/jpeg"}
    tum = read_tum(sample_run / "trajectory.tum")
    poses = dict(_column(ents["/world/camera"], "Transform3D:translation"))
    assert sorted(poses) == list(range(40))
    for k in range(40):
        np.testing.assert_allclose(poses[k], tum[k, 1:4], atol=1e-6)
    # the image sits in the camera's frustum: the pinhole is the camera's child
    assert _column(ents["/world/camera/image"], "Pinhole:image_from_camera")


def test_states_sigma_lines_and_arrows_follow_motion_csv(sample_run):
    ents = _entities(sample_run / "recording.rrd")
    rows = _rows(sample_run)
    states = dict(_column(ents["/states/status"], "StateChange:state"))
    assert {int(r["frame"]): r["status"] for r in rows} == {k: v for k, v in states.items() if k is not None}
    plus = dict(_column(ents["/series/omega/wx_plus_sigma"], "Scalars:scalars"))
    minus = dict(_column(ents["/series/omega/wx_minus_sigma"], "Scalars:scalars"))
    for r in rows:
        k, w, s = int(r["frame"]), float(r["wx"]), float(r["wx_sigma"])
        assert abs(plus[k] - (w + s)) < 1e-9 and abs(minus[k] - (w - s)) < 1e-9
    heading = _column(ents["/series/heading_error"], "Scalars:scalars")
    assert len(heading) == len(rows) and all(0 <= v < 10 for _, v in heading)
    # arrows: the run-wide factor of the view's name, classes from the annotation context
    classes = _column(ents["/world/camera/image/flow"], "Arrows2D:class_ids")
    assert {c for _, ids in classes for c in np.atleast_1d(ids)} <= {1, 2}
    context = _column(ents["/world/camera/image"], "AnnotationContext:context")
    assert context


def test_speed_with_its_sigma_and_the_ground_truth_speed(sample_run):
    """The speed tab: motion.csv's speed, ± the step ratio's σ where the step is a ratio, and the
    ground truth's speed scaled to the run's at the first moving pair."""
    ents = _entities(sample_run / "recording.rrd")
    rows = _rows(sample_run)
    speed = dict(_column(ents["/series/speed/speed"], "Scalars:scalars"))
    plus = dict(_column(ents["/series/speed/plus_sigma"], "Scalars:scalars"))
    truth = dict(_column(ents["/series/speed/ground_truth"], "Scalars:scalars"))
    gt = read_tum(SAMPLE / "groundtruth.tum")
    for r in rows:
        k = int(r["frame"])
        assert speed[k] == pytest.approx(float(r["speed"]), rel=1e-12)
        if r["scale_source"] == "ratio":
            assert plus[k] == pytest.approx(float(r["speed"]) * np.exp(float(r["scale_ratio_sigma"])), rel=1e-9)
        else:
            assert k not in plus
    first = int(rows[0]["frame"])
    gt_speed = [np.linalg.norm(gt[int(r["frame"]) + 1, 1:4] - gt[int(r["frame"]), 1:4]) / float(r["dt"]) for r in rows]
    scale = float(rows[0]["speed"]) / gt_speed[0]
    assert truth[first] == pytest.approx(float(rows[0]["speed"]))
    for r, g in zip(rows, gt_speed):
        assert truth[int(r["frame"])] == pytest.approx(g * scale, rel=1e-9)
    # the chain holds the sample's speed to within a few percent of the truth over 40 frames
    assert abs(speed[int(rows[-1]["frame"])] / truth[int(rows[-1]["frame"])] - 1) < 0.1


def test_ground_truth_is_aligned_as_eval_aligns_it(sample_run):
    ents = _entities(sample_run / "recording.rrd")
    tum = read_tum(sample_run / "trajectory.tum")
    gt = read_tum(SAMPLE / "groundtruth.tum")[:40]
    gt_cam = dict(_column(ents["/world/ground_truth/camera"], "Transform3D:translation"))
    assert sorted(gt_cam) == list(range(40))
    s, R, t = umeyama(tum[:, 1:4], gt[:, 1:4])  # what eval does: gt ~ s R est + t
    expected = ((gt[:, 1:4] - t) @ R) / s
    np.testing.assert_allclose([gt_cam[k] for k in range(40)], expected, atol=1e-6)
    # and it lies on the estimate (the sample's trajectory is accurate to a few per cent)
    extent = np.ptp(tum[:, 1:4], axis=0).max()
    assert np.max(np.linalg.norm(expected - tum[:, 1:4], axis=1)) < 0.05 * extent
    assert _column(ents["/world/ground_truth/path"], "LineStrips3D:strips")
    assert _column(ents["/world/estimate/path"], "LineStrips3D:strips")
