"""The pure per-pair stage and the ordered parallel map around it."""

import dataclasses
import threading
import time

import numpy as np
import pytest

from flowmotion.io.camera import load_camera
from flowmotion.io.video import SourceSpec, open_source
from flowmotion.measure import MeasureSettings, measure_pair
from flowmotion.parallel import ordered_map
from flowmotion.regions import grid_regions


@pytest.fixture(scope="module")
def corridor_pairs(synth_clips):
    paths = synth_clips["corridor"]
    cam = load_camera(paths["camera"])
    _, frames = open_source(paths["video"], SourceSpec(fps=30))
    frames = list(frames)[:6]
    settings = MeasureSettings(camera=cam, regions=tuple(grid_regions("4x4", cam.width, cam.height)))
    return frames, settings


def same_measurement(a, b):
    np.testing.assert_array_equal(a.samples.points, b.samples.points)
    np.testing.assert_array_equal(a.samples.displacement, b.samples.displacement)
    np.testing.assert_array_equal(a.estimate.omega, b.estimate.omega)
    np.testing.assert_array_equal(a.estimate.v, b.estimate.v)
    assert a.estimate.status == b.estimate.status and len(a.estimate.alternatives) == len(b.estimate.alternatives)
    np.testing.assert_array_equal(a.regions.params, b.regions.params)
    assert a.flow_pass == b.flow_pass


def test_a_pair_measurement_depends_only_on_its_frames(corridor_pairs):
    """Measured alone, after other pairs, in another order or on another thread: the same."""
    frames, settings = corridor_pairs
    pairs = list(zip(frames[:-1], frames[1:]))
    forward = [measure_pair(a, b, settings) for a, b in pairs]
    backward = [measure_pair(a, b, settings) for a, b in reversed(pairs)][::-1]
    for f, b in zip(forward, backward):
        same_measurement(f, b)
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("m", measure_pair(*pairs[2], settings)))
    t.start()
    t.join()
    same_measurement(out["m"], forward[2])
    # Another seed draws other samples.
    other = measure_pair(*pairs[2], dataclasses.replace(settings, seed=7))
    assert not np.array_equal(other.samples.points, forward[2].samples.points)


def test_measurement_fields(corridor_pairs):
    frames, settings = corridor_pairs
    m = measure_pair(frames[0], frames[1], settings)
    assert (m.index, m.next_index) == (frames[0].index, frames[1].index)
    assert m.dt == pytest.approx(1 / 30) and m.t == frames[0].time
    assert 1000 < len(m.samples) <= settings.max_samples
    assert np.all((m.samples.weights > 0) & (m.samples.weights <= 1))
    assert m.estimate.ok and m.estimate.inliers.shape == (len(m.samples),)
    assert len(m.regions) == 16 and m.regions.status.tolist().count("ok") >= 12
    assert set(m.timings) == {"flow", "samples", "egomotion", "structure", "regions", "encode"}
    # A gentle walk: no flow beyond prewarp_min_px, so no pilot estimate and no pre-warp.
    assert np.all(np.isnan(m.pilot_omega)) and m.flow_pass == 1


def test_each_stage_is_counted_once(corridor_pairs, monkeypatch):
    """The stages' CPU times add up to no more than the measurement's: the structure (the
    depths each solution implies) was counted in both ``egomotion`` and ``regions``, which
    inflated ``all_but_flow`` and the regions' cost in docs/performance.md."""
    import flowmotion.measure as measure_module

    frames, settings = corridor_pairs
    real = measure_module.with_structure

    def slow_structure(*args, **kwargs):
        t0 = time.thread_time()
        while time.thread_time() - t0 < 0.2:  # 0.2 s of this thread's CPU
            pass
        return real(*args, **kwargs)

    monkeypatch.setattr(measure_module, "with_structure", slow_structure)
    t0 = time.thread_time()
    m = measure_pair(frames[0], frames[1], settings)
    elapsed = time.thread_time() - t0
    assert m.timings["structure"] >= 0.2 and m.timings["regions"] < 0.2 and m.timings["egomotion"] < 0.2
    assert sum(m.timings.values()) <= elapsed + 1e-3


def test_fast_turn_pilot_and_prewarp(tmp_path):
    """At 6 deg/frame the pair is measured again derotated (auto); with prewarp="pilot" the
    pilot estimate (from the coarse backward field alone) predicts the rotation to within a
    pixel or two - all a pre-warp needs - and the one pass runs on the derotated pair."""
    from flowmotion.synth import render_scene, write_scene

    paths = write_scene(render_scene("fast_turn", n_frames=3, size=(320, 240)), tmp_path / "ft")
    cam = load_camera(paths["camera"])
    _, frames = open_source(paths["video"], SourceSpec(fps=30))
    a, b = list(frames)[:2]
    auto = measure_pair(a, b, MeasureSettings(camera=cam))
    assert auto.flow_pass == 2 and np.all(np.isnan(auto.pilot_omega))
    m = measure_pair(a, b, MeasureSettings(camera=cam, prewarp="pilot"))
    assert m.flow_pass == 2 and np.all(np.isfinite(m.pilot_omega))
    gap_px = np.linalg.norm(m.pilot_omega - m.estimate.omega) * m.dt * cam.focal_px
    assert gap_px < 2.0, gap_px
    off = measure_pair(a, b, MeasureSettings(camera=cam, prewarp="off"))
    assert off.flow_pass == 1 and np.all(np.isnan(off.pilot_omega))


def test_bad_pairs_are_refused(corridor_pairs):
    frames, settings = corridor_pairs
    with pytest.raises(ValueError, match="time does not increase"):
        measure_pair(frames[1], frames[0], settings)
    with pytest.raises(ValueError, match="unknown flow method"):
        MeasureSettings(camera=settings.camera, flow="magic")
    with pytest.raises(ValueError, match="forward-backward"):
        MeasureSettings(camera=settings.camera, fb_check="magic")


def test_ordered_map_keeps_order_and_a_bounded_window():
    inflight, peak = [0], [0]
    lock = threading.Lock()

    def work(i, delay):
        with lock:
            inflight[0] += 1
            peak[0] = max(peak[0], inflight[0])
        time.sleep(delay)
        with lock:
            inflight[0] -= 1
        return i

    consumed = []

    def items():
        for i in range(20):
            consumed.append(i)
            yield i, 0.02 * ((i * 7) % 3)  # later items often finish first

    out = []
    for r in ordered_map(work, items(), jobs=3, window=4):
        out.append(r)
        assert len(consumed) <= len(out) + 4  # never more than the window ahead
    assert out == list(range(20)) and peak[0] <= 3


def test_ordered_map_raises_in_order_and_stops_early():
    done = []

    def work(i):
        time.sleep(0.01)
        if i == 3:
            raise RuntimeError("pair 3")
        done.append(i)
        return i

    got = []
    with pytest.raises(RuntimeError, match="pair 3"):
        for r in ordered_map(work, ((i,) for i in range(100)), jobs=2, window=4):
            got.append(r)
    assert got == [0, 1, 2]  # every result before the failing one, none after
    assert max(done) < 10  # the rest of the input was never started
    # Closing the generator early cancels what has not started.
    gen = ordered_map(work, ((i,) for i in range(4, 100)), jobs=2, window=4)
    assert next(gen) == 4
    gen.close()
    assert max(done) < 20


def test_frames_of_noise_are_degenerate_never_a_motion(corridor_pairs):
    """Dark frames of new noise every frame: DIS still returns a smooth field that passes the
    forward-backward check; the flow must not be taken for motion."""
    frames, settings = corridor_pairs
    from flowmotion.io.video import Frame
    from flowmotion.samples import photometric_agreement

    rng = np.random.default_rng(3)
    h, w = frames[0].gray.shape
    statuses = []
    for k in range(6):
        a = Frame(2 * k, 2 * k / 30, np.clip(rng.normal(30, 10, (h, w)), 0, 255).astype(np.uint8))
        b = Frame(2 * k + 1, (2 * k + 1) / 30, np.clip(rng.normal(30, 10, (h, w)), 0, 255).astype(np.uint8))
        m = measure_pair(a, b, settings)
        statuses.append(str(m.estimate.status))
        assert np.all(np.isnan(m.estimate.omega))
    assert set(statuses) <= {"degenerate", "failed"}, statuses
    # The corridor's own pairs: the flow explains them (and they keep their motion).
    for a, b in zip(frames[:3], frames[1:4]):
        m = measure_pair(a, b, settings)
        assert m.estimate.status == "ok"
        assert photometric_agreement(a.gray, b.gray, m.samples.points, m.samples.displacement) > 0.9


def test_many_samples_are_sampled_from_the_backward_field_in_rows():
    """cv2.remap refuses maps of 32767 points or more a side: --samples 4000 drew over 32767
    candidates on a 640x480 TartanAir pair and ended the run with an OpenCV assertion. The
    points go in rows now, each value as a single row gave it."""
    from flowmotion.samples import REMAP_ROW, _bilinear

    rng = np.random.default_rng(0)
    field = rng.normal(size=(48, 64, 2)).astype(np.float32)
    xy = rng.uniform([0, 0], [63, 47], size=(40000, 2))
    many = _bilinear(field, xy)
    assert many.shape == (40000, 2)
    for part in (slice(0, REMAP_ROW), slice(REMAP_ROW, 2 * REMAP_ROW), slice(39000, 40000)):
        np.testing.assert_array_equal(many[part], _bilinear(field, xy[part]))
    x0, y0 = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)
    fx, fy = xy[:, 0] - x0, xy[:, 1] - y0
    x1, y1 = np.minimum(x0 + 1, 63), np.minimum(y0 + 1, 47)
    expect = (field[y0, x0] * ((1 - fx) * (1 - fy))[:, None] + field[y0, x1] * (fx * (1 - fy))[:, None]
              + field[y1, x0] * ((1 - fx) * fy)[:, None] + field[y1, x1] * (fx * fy)[:, None])
    # OpenCV's bilinear weights are fixed-point (steps of 1/32): within a 32nd of the corners' spread
    spread = np.abs(field).max() * 2
    np.testing.assert_allclose(many, expect, atol=spread / 32)
