"""Throughput of `flowmotion run` against a plain decode + optical-flow loop, in one run.

    python benchmarks/throughput.py [--quick]      # writes docs/performance.md and docs/performance_*.png

Measured, all on this machine in one run (ratios are what to compare; absolute numbers move
with the machine's load):

1. The main target: default `flowmotion run` (all outputs, default jobs) on a 640x480 FFV1
   clip of 534 frames against a plain loop that decodes it and computes one DIS-medium flow
   per pair with OpenCV's default threads. The clip is real footage: TartanAir's factory
   sequence (../shared/data) played forwards and backwards (ping-pong) to 534 frames; a
   rendered 640x480 corridor walk of the same length is measured too (no ../shared needed).
2. The share of each stage in the run (summary.json's timings: seconds summed over worker
   threads, so the per-pair columns are comparable with the plain loop's).
3. `--jobs 1` against `--jobs 2`.
4. Frames per second at 320x240, 640x480 and 1280x720 for each fast flow method, beside the
   plain loop for the same method.
5. Peak memory (RSS) of a run against the length of the input.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(ROOT))

PLAIN_LOOP = r"""
import sys, time, cv2
path, method = sys.argv[1], sys.argv[2]
presets = {"dis-ultrafast": 0, "dis-fast": 1, "dis-medium": 2}
if method in presets:
    dis = cv2.DISOpticalFlow_create(presets[method])
    flow = lambda a, b: dis.calc(a, b, None)
elif method == "farneback":
    flow = lambda a, b: cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 5, 21, 5, 7, 1.5, 0)
else:
    raise SystemExit("plain loop: unknown method " + method)
t0 = time.perf_counter()
cap = cv2.VideoCapture(path)
prev, n = None, 0
while True:
    ok, im = cap.read()
    if not ok:
        break
    g = cv2.cvtColor(im, cv2.COLOR_BGR2GRAY)
    if prev is not None:
        flow(prev, g)
        n += 1
    prev = g
print(n, time.perf_counter() - t0)
"""

RUN = r"""
import sys, json, time, resource
t0 = time.perf_counter()
import flowmotion as fm
from flowmotion.io.camera import load_camera
args = json.loads(sys.argv[1])
opts = fm.RunOptions(**args["options"])
res = fm.run(args["input"], args["out"], load_camera(args["camera"]), opts)
wall = time.perf_counter() - t0
rss = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:")) / 1024.0  # per process image (ru_maxrss would include the parent's at fork)
print(json.dumps({"wall": wall, "rss_mib": rss, "summary": res.summary}))
"""


def plain_loop(video: Path, method: str) -> tuple[int, float]:
    out = subprocess.run([sys.executable, "-c", PLAIN_LOOP, str(video), method], capture_output=True, text=True,
                         check=True)
    n, t = out.stdout.split()
    return int(n), float(t)


def flowmotion_run(video: Path, camera: Path, out: Path, **options) -> dict:
    args = {"input": str(video), "camera": str(camera), "out": str(out), "options": options}
    res = subprocess.run([sys.executable, "-c", RUN, json.dumps(args)], capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(res.stderr[-3000:])
    return json.loads(res.stdout.strip().splitlines()[-1])


def write_video(frames, path: Path, fps: float) -> None:
    import cv2

    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), fps, (w, h))
    if not vw.isOpened():
        raise RuntimeError(f"cannot write {path} (FFV1)")
    for f in frames:
        vw.write(f if f.ndim == 3 else cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    vw.release()


def read_frames(path: Path) -> list:
    import cv2

    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, im = cap.read()
        if not ok:
            return out
        out.append(im)


def ping_pong(frames: list, n: int) -> list:
    """frames 0..N-1, N-2..0, 1..N-1, ... until n frames (no frame repeated back to back)."""
    order, k, step = [], 0, 1
    while len(order) < n:
        order.append(k)
        if not 0 <= k + step < len(frames):
            step = -step
        k += step
    return [frames[i] for i in order]


BATCH_HEADING = "## Many inputs: `flowmotion batch` (from [batch.md](batch.md), `python benchmarks/batch.py`)"


def batch_section(batch_md: str) -> list:
    """docs/batch.md as the last section of docs/performance.md (its headings one level down)."""
    return ["", BATCH_HEADING, ""] + [line.replace("# ", "### ", 1) if line.startswith("## ") else line
                                      for line in batch_md.splitlines()[2:]]


def make_clips(work: Path, n: int, quick: bool) -> dict:
    """name -> (video, camera.json) at 640x480: real (TartanAir ping-pong) and rendered."""
    from flowmotion.synth import render_scene, write_scene

    clips = {}
    work.mkdir(parents=True, exist_ok=True)
    if (SHARED / "tartanair_factory").is_dir():
        src = SHARED / "tartanair_factory"
        frames = read_frames(src / "frames_000-099.mkv")
        video = work / f"tartanair_pingpong_{n}.mkv"
        write_video(ping_pong(frames, n), video, 10.0)
        clips["tartanair ping-pong"] = (video, src / "camera.json")
    clip = render_scene("corridor", n_frames=n if not quick else min(n, 120), width=640, height=480)
    paths = write_scene(clip, work / "corridor640")
    clips["synth corridor"] = (Path(paths["video"]), Path(paths["camera"]))
    return clips


def resized_clip(video: Path, camera: Path, size: tuple, n: int, work: Path) -> tuple[Path, Path]:
    import cv2

    frames = [cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in read_frames(video)[:n]]
    out = work / f"{video.stem}_{size[0]}x{size[1]}.mkv"
    write_video(frames, out, 10.0)
    cam = json.loads(Path(camera).read_text())
    sx, sy = size[0] / cam["width"], size[1] / cam["height"]
    K = np.array(cam["K"], float)
    K[0] *= sx
    K[1] *= sy
    K[0, 2] = (cam["K"][0][2] + 0.5) * sx - 0.5
    K[1, 2] = (cam["K"][1][2] + 0.5) * sy - 0.5
    cam.update(K=K.tolist(), width=size[0], height=size[1])
    cam_path = work / f"camera_{size[0]}x{size[1]}.json"
    cam_path.write_text(json.dumps(cam))
    return out, cam_path


def machine() -> str:
    try:
        model = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        model = platform.processor() or platform.machine()
    return f"{model}, {os.cpu_count()} cores, Python {platform.python_version()}"


FINDINGS = """### Why the wall-time target is out of reach on two cores, and what is left

flowmotion's flow is the plain loop's flow: one DIS-medium pass per pair, plus the forward-backward
check (DIS ultrafast, about a tenth of it) and, on pairs that turn by more than 10 px, a second
derotated pass (the accuracy of fast turns rests on it; `--prewarp pilot` avoids it at a measured
cost in accuracy). The plain loop lets OpenCV run DIS on both cores; flowmotion runs one
single-threaded measurement per core. The table "The CPU the 1.25x target leaves per pair" is the
arithmetic: on the TartanAir clip, whose pairs turn fast (about half are derotated), decode and
flow alone take most of the CPU the target allows (the table), before
sampling, estimation, regions and the writers; on the corridor (no pair derotated) the target
leaves less for all of those together than they take (the table). Both at a
perfect use of the two cores, which the measured runs do not reach: two single-threaded DIS
passes at once slow each other by about 8 % (memory bandwidth; 44 -> 48 ms per pair measured with
two processes against one), and the main process (decode, tracking, writers, recording) shares
the cores with the workers, so `--jobs 2` spends about 20 % more CPU per pair than `--jobs 1`
(measured on the corridor, 2026-12-15: 69 ms per pair at jobs 1, 83 at jobs 2). The estimator's floor is numpy call
overhead: about 23 Levenberg-Marquardt iterations per pair at about 0.2 ms each, plus the basin
and model tests, all on 2000 samples; fewer samples or iterations measured as less accurate
(docs/estimators.md).

### Tried, measured, and not kept (accuracy on the sequences of docs/accuracy.md, 60 synth frames)

- **Derotating up front by the pilot, verified.** The pilot estimate (the backward field, 400
  samples) derotates the pair before its only DIS-medium pass; a second pass only where that
  pass's rotation differs from the pilot's by more than 2 px. omega RMS on TartanAir 0.218 ->
  0.275 deg/frame, TUM 0.247 -> 0.464, the fast turn's median 0.0074 -> 0.0098: without a pass on
  the frames as they are there is nothing to fall back on when the warp was wrong.
- **A DIS-fast scout first pass** where the pilot predicts a turn above 10 px (DIS medium only on
  the pair derotated by the scout's estimate). Better on TartanAir (median 0.057 -> 0.046) and TUM
  (RMS 0.247 -> 0.191), but the slider's RMS doubled (0.357 -> 0.68): on one pair the scout and
  the pilot agreed on a basin that the DIS-medium pass calls ambiguous, and continuity followed it
  for the next 16 pairs (1.6-1.7 deg/frame). It was also slower: the pilot's and the scout's
  estimates cost more than the DIS-medium pass they saved (99 TartanAir pairs, one process: 14.9
  s against 11.8 s).
- **A cheaper DIS for the derotated pass** (its displacements are small): stride 4 and 16
  iterations (-31 % of that pass's DIS time) made TartanAir's RMS +9 % and the fast turn's +19 %;
  no variational refinement (-38 %) the fast turn's heading 2.5 -> 3.8 deg; 12 iterations (-15 %)
  stayed within the seeds' spread but saves about 2 % of the wall time.
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=534)
    ap.add_argument("--quick", action="store_true", help="fewer frames and methods (a smoke test)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    args = ap.parse_args()
    n = 120 if args.quick else args.frames
    work = Path(tempfile.mkdtemp(prefix="flowmotion-throughput-"))
    clips = make_clips(work, n, args.quick)
    lines = ["# Performance", "",
             f"Command: `python benchmarks/throughput.py{' --quick' if args.quick else ''}`; machine: {machine()}. "
             "One run; every ratio below compares numbers measured in that run.", ""]

    # 1-3: the main target, stage shares, jobs.
    lines += ["## `flowmotion run` against a plain decode + DIS-medium loop (640x480)", "",
              "Plain loop: decode every frame (OpenCV, FFV1), convert to gray, one DIS-medium flow per pair, "
              "OpenCV's default threads. flowmotion: default settings, all outputs (motion.csv, trajectory.tum, "
              "regions.csv with 4x4 regions, recording.rrd, summary.json).", "",
              "| clip | pairs | plain loop s | flowmotion s (jobs 2) | ratio | flowmotion s (jobs 1) | jobs 2 speed-up |"
              " pairs derotated | `--prewarp pilot` s (jobs 2) | ratio |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    stage_rows = []
    budget_rows = []  # (clip, pairs, plain loop s, jobs-1 run)
    for name, (video, camera) in clips.items():
        pairs, t_plain = plain_loop(video, "dis-medium")
        r2 = flowmotion_run(video, camera, work / f"run2_{video.stem}", jobs=2)
        r1 = flowmotion_run(video, camera, work / f"run1_{video.stem}", jobs=1)
        rp = flowmotion_run(video, camera, work / f"runp_{video.stem}", jobs=2, prewarp="pilot")
        rows2 = (work / f"run2_{video.stem}" / "motion.csv").read_bytes()
        rows1 = (work / f"run1_{video.stem}" / "motion.csv").read_bytes()
        header = rows2.decode().splitlines()[0].split(",")
        col = header.index("flow_pass")
        passes = sum(1 for line in rows2.decode().splitlines()[1:] if line.split(",")[col] == "2")
        lines.append(f"| {name} | {pairs} | {t_plain:.1f} | {r2['wall']:.1f} | {r2['wall'] / t_plain:.2f} | "
                     f"{r1['wall']:.1f} | {r1['wall'] / r2['wall']:.2f} | {passes} | {rp['wall']:.1f} | "
                     f"{rp['wall'] / t_plain:.2f} |")
        stage_rows.append((name, pairs, r2, rows1 == rows2))
        budget_rows.append((name, pairs, t_plain, r1))
    lines += ["", "Ratio: flowmotion's wall time (process start to exit: imports included) over the plain loop's. "
              "motion.csv is byte-identical for jobs 1 and 2: "
              + ", ".join(f"{name}: {'yes' if same else 'NO'}" for name, _, _, same in stage_rows) + ".", ""]
    lines += ["## Where the time goes (jobs 2)", "",
              "Seconds summed over the run (worker threads add up, so the sum exceeds the wall time); per pair in ms.",
              "", "| clip | stage | s | ms per pair | share of (wall x jobs) |", "|---|---|---|---|---|"]
    for name, pairs, r, _ in stage_rows:
        timings = r["summary"]["timings_s"]
        budget = r["wall"] * r["summary"]["jobs"]
        for stage, secs in timings.items():
            lines.append(f"| {name} | {stage} | {secs:.2f} | {1000 * secs / max(pairs, 1):.2f} | "
                         f"{100 * secs / budget:.1f} % |")
        other = sum(v for k, v in timings.items() if k not in ("decode", "flow"))
        lines.append(f"| {name} | **all but decode and flow** | {other:.2f} | {1000 * other / max(pairs, 1):.2f} | "
                     f"**{100 * other / budget:.1f} %** |")
    # The CPU the wall-time target leaves per pair, against what the jobs-1 run spent (one
    # process, every stage in turn: its stage times are CPU times, without contention).
    cores = os.cpu_count() or 1
    lines += ["", f"## The CPU the 1.25x target leaves per pair ({cores} cores), against `--jobs 1`", "",
              "At the target, flowmotion may take 1.25x the plain loop's wall time on all cores: "
              f"1.25 x (plain loop s per pair) x {cores} ms of CPU per pair. The jobs-1 run measures each stage "
              "in turn in one process (no contention between stages), so its stage times are what each costs.", "",
              "| clip | plain loop ms/pair | CPU budget ms/pair | jobs-1 total ms/pair | decode + flow ms/pair | "
              "decode + flow / budget | the rest ms/pair |", "|---|---|---|---|---|---|---|"]
    for name, pairs, t_plain, r1 in budget_rows:
        t1 = r1["summary"]["timings_s"]
        per = lambda secs: 1000 * secs / max(pairs, 1)  # noqa: E731
        budget = 1.25 * per(t_plain) * cores
        heavy = per(t1.get("decode", 0) + t1.get("flow", 0))
        rest = per(sum(v for k, v in t1.items() if k not in ("decode", "flow")))
        lines.append(f"| {name} | {per(t_plain):.1f} | {budget:.1f} | {per(r1['wall']):.1f} | {heavy:.1f} | "
                     f"{100 * heavy / budget:.0f} % | {rest:.1f} |")
    # Per-pair medians of the worker stages (summary.json pair_timings_ms).
    lines += ["", "## Per pair, inside the pipeline (jobs 2; median / 95th percentile, ms)", "",
              "| clip | flow | samples | egomotion | regions | encode |", "|---|---|---|---|---|---|"]
    for name, pairs, r, _ in stage_rows:
        pt = r["summary"].get("pair_timings_ms", {})
        cell = lambda k: f"{pt[k]['median']:.1f} / {pt[k]['p95']:.1f}" if k in pt else "–"  # noqa: E731
        lines.append(f"| {name} | {cell('flow')} | {cell('samples')} | {cell('egomotion')} | {cell('regions')} | "
                     f"{cell('encode')} |")

    # 4: methods x resolutions against the plain loop for the same method.
    real = next(iter(clips.values()))
    sizes = [(320, 240), (640, 480)] + ([] if args.quick else [(1280, 720)])
    methods = ["dis-ultrafast", "dis-fast", "dis-medium"] + ([] if args.quick else ["farneback"])
    n_small = 60 if args.quick else 150
    lines += ["", f"## Flow methods and sizes ({n_small} frames of {next(iter(clips))}, resized; jobs 2, all outputs)",
              "", "| size | method | plain loop fps | flowmotion fps | ratio |", "|---|---|---|---|---|"]
    for size in sizes:
        video, camera = resized_clip(real[0], real[1], size, n_small, work)
        for method in methods:
            pairs, t_plain = plain_loop(video, method)
            r = flowmotion_run(video, camera, work / f"m_{size[0]}_{method}", flow=method, jobs=2)
            lines.append(f"| {size[0]}x{size[1]} | {method} | {pairs / t_plain:.1f} | {pairs / r['wall']:.1f} | "
                         f"{r['wall'] / t_plain:.2f} |")

    # 5: peak memory against length.
    lines += ["", "## Peak memory against length (jobs 2, all outputs, 640x480)", "",
              "| clip | frames | peak RSS MiB |", "|---|---|---|"]
    name, (video, camera) = next(iter(clips.items()))
    frames = read_frames(video)
    rss = []
    for count in ([60, 120] if args.quick else [89, 534]):
        clip_path = work / f"len_{count}.mkv"
        write_video((frames * (count // len(frames) + 1))[:count], clip_path, 10.0)
        r = flowmotion_run(clip_path, camera, work / f"len_{count}_run", jobs=2)
        rss.append(r["rss_mib"])
        lines.append(f"| {name} | {count} | {r['rss_mib']:.0f} |")

    # The throughput issue's targets against what this run measured.
    name, pairs, r2, same = stage_rows[0]
    first = lines.index(next(line for line in lines if line.startswith(f"| {name} | {pairs} |")))
    cells = [c.strip() for c in lines[first].split("|")[1:-1]]
    ratio, speedup = float(cells[4]), float(cells[6])
    timings = r2["summary"]["timings_s"]
    other_share = sum(v for k, v in timings.items() if k not in ("decode", "flow")) / (r2["wall"] * r2["summary"]["jobs"])
    pt = r2["summary"].get("pair_timings_ms", {})
    rows = [("wall time / plain DIS-medium loop", "<= 1.25", f"{ratio:.2f}", ratio <= 1.25),
            ("all but decode and flow, share of wall x jobs", "<= 15 %", f"{100 * other_share:.1f} %",
             other_share <= 0.15),
            ("estimation per pair (median, in the pipeline)", "<= 10 ms", f"{pt['egomotion']['median']:.1f} ms",
             pt["egomotion"]["median"] <= 10),
            ("region analysis 4x4 per pair (median)", "<= 3 ms", f"{pt['regions']['median']:.1f} ms",
             pt["regions"]["median"] <= 3),
            ("jobs 2 / jobs 1 (frames per second)", ">= 1.6", f"{speedup:.2f}", speedup >= 1.6),
            ("peak RSS, 6x longer input / short one", "<= 1.1", f"{rss[-1] / rss[0]:.2f}", rss[-1] / rss[0] <= 1.1),
            ("motion.csv identical for jobs 1 and 2", "yes", "yes" if same else "NO", same)]
    lines += ["", f"## Targets of the throughput issue ({name}, this run)", "", "| target | wanted | measured | met |",
              "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {'yes' if d else '**no**'} |" for a, b, c, d in rows]
    lines += ["", FINDINGS]
    batch = args.out / "batch.md"
    if batch.is_file():
        lines += batch_section(batch.read_text())
    (args.out / "performance.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
