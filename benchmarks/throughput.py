"""Throughput of `flowmotion run` against a plain decode + optical-flow loop, in one run.

    python benchmarks/throughput.py [--quick] [--no-methods]      # writes docs/performance.md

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
own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
cpu = own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime  # every thread; reaped workers
print(json.dumps({"wall": wall, "cpu_s": cpu, "rss_mib": rss, "summary": res.summary}))
"""


def plain_loop(video: Path, method: str) -> tuple[int, float]:
    out = subprocess.run([sys.executable, "-c", PLAIN_LOOP, str(video), method], capture_output=True, text=True,
                         check=True)
    n, t = out.stdout.split()
    return int(n), float(t)


CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def busy(r: dict) -> float:
    """Cores a run kept busy on average: its CPU time (all threads, reaped children) over its wall time."""
    return r["cpu_s"] / r["wall"]


def ceiling(r1: dict) -> float:
    """The most a run on every core could gain over the jobs-1 run ``r1``."""
    return CORES / busy(r1)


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


PRESETS_HEADING = "## Presets ("  # written by hand from docs/presets.md (benchmarks/presets.py): carried over


def kept_section(path: Path, heading: str) -> list:
    """The section of the existing ``path`` that starts with ``heading`` (up to the next "## "
    heading), as lines: what another benchmark measured, kept when this one rewrites the file."""
    if not path.is_file():
        return []
    old = path.read_text().splitlines()
    start = next((i for i, line in enumerate(old) if line.startswith(heading)), None)
    if start is None:
        return []
    end = next((i for i in range(start + 1, len(old)) if old[i].startswith("## ")), len(old))
    section = old[start:end]
    while section and not section[-1].strip():
        section.pop()
    return [""] + section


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
    clip = render_scene("corridor", n_frames=n if not quick else min(n, 120), size=(640, 480))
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



FINDINGS = """### Reading it

- **The compiled hot path** (`flowmotion.core.kernels`, numba): the estimator's phases, the batched
  region fits, Kanatani's closed form, the photometric check and the region bookkeeping are fused
  loops over the samples; what stays in Python is the orchestration of the phases and the
  assembly of the results. `tests/test_kernels.py` holds each kernel to the numpy code it
  replaced. Two findings on the way: sums vectorised by reassociation depended on the arrays'
  alignment (the same call differed in the last digits from run to run: rows would depend on
  `--jobs`), and numba's small matrix products call BLAS, whose results differed between the main
  thread and a worker thread; the kernels use neither.
- **The forward-backward check** stays DIS ultrafast (docs/fb_checks.md: no check measured is the
  better on every sequence; `same` doubles the flow cost, `escalate` adds about a fifth on
  TartanAir for about the same accuracy).
- **What is left** of "all but decode and flow": the estimator's orchestration in Python (the
  phases, the derotation passes, the result objects: about half of its time; a derotated pair
  runs the estimator twice, on 283 of TartanAir's 533 pairs), the region fits' IRLS (eleven
  robust iterations, each with a median per region: its arithmetic, about 0.7 ms of the regions'
  time), and in the main process the recording's columns (the Rerun SDK's own conversions) and
  the CSV formatting. The sampler's texture test and candidate nodes are compiled
  (`kernels.node_gradients`, `kernels.dense_candidates`).
- **Between runs.** The same code's CPU per pair moved by up to 1.5x between this run and the one
  before it on this shared machine (samples 1.95 -> 2.90 ms, a stage no change touched; the
  corridor's wall ratio 1.31 -> 1.64; `--jobs 2`'s speed-up 1.36 / 1.44 -> 1.68 / 1.60): a target
  met in one run and missed in another is not met. Read the ratios within a run, the stage table
  as shares.
- **The estimation's floor.** On 99 TartanAir pairs (154 estimates: a derotated pair is estimated
  twice) the compiled kernels alone take 4.1 of the estimator's 6.5 ms per pair (their own times
  in a profile: `general_pass` 0.87, `ransac_batch` 0.72, `general_sandwich` 0.65, `refine` 0.61,
  `spatial_meat` 0.43, `linear_motion` 0.34 ms, the rest below 0.15), the Python orchestration the
  other 2.4 ms. Without any Python the estimation would still take about 4 ms, above its 3 ms
  target: that needs fewer or cheaper kernel passes (the second estimate of a derotated pair, the
  sandwich of each alternative), each a change of the estimates the accuracy gate must show free.
- **Workers** start from a fork server that is started when the run starts and loads the compiled
  kernels once (`flowmotion._worker_warmup`); until they are up, the main process measures the first
  pairs itself, so a short clip does not wait for them.
- **The ceiling of `--jobs 2`.** A jobs-1 run already keeps more than one core busy (FFmpeg decodes
  on its own threads, the Rerun SDK encodes on its own): 1.16-1.25 cores here, so on 2 cores no
  number of workers can make it more than 2 / 1.25 = 1.60x faster on TartanAir (1.73x on the
  corridor), and only if both cores were busy from process start to exit. Start-up runs on one
  core: the imports (numpy, OpenCV, numba, scipy, typer: about 0.5 s), the Rerun SDK (0.7 s when the
  recording opens), the kernels' loading (0.5 s in the fork server, numba importing its registries
  and scipy.linalg). A thread backend instead of worker processes (tried: the kernels release the
  GIL, OpenCV too) gave the same wall time on the 90-frame clip (`farm-bench`, 5 pairs of runs:
  0.97x of the processes' median) with less CPU; not switched.
"""


def startup_times(repeats: int = 3) -> dict:
    """Best wall time of ``flowmotion --help`` and ``flowmotion version`` (process start to exit)."""
    exe = Path(sys.executable).parent / "flowmotion"
    out = {}
    for name, args in (("--help", ["--help"]), ("version", ["version"])):
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            subprocess.run([str(exe), *args], capture_output=True, check=True)
            best = min(best, time.perf_counter() - t0)
        out[name] = best
    return out


def per_pair_cpu(r: dict, pairs: int) -> dict:
    """CPU ms per pair of a run: the workers' stages (medians over pairs) and the main process's
    (totals over pairs)."""
    pt = r["summary"].get("pair_timings_ms", {})
    t = r["summary"]["timings_s"]
    main_ms = {k: 1000 * t.get(k, 0.0) / max(pairs, 1) for k in ("track", "write", "recording")}
    out = {k: pt[k]["median"] for k in ("flow", "samples", "egomotion", "structure", "regions", "encode", "all_but_flow")
           if k in pt}
    out.update({f"{k} (main)": v for k, v in main_ms.items()})
    out["all but decode and flow"] = out.get("all_but_flow", float("nan")) + sum(main_ms.values())
    return out


def escalated(out_dir: Path) -> int:
    rows = (out_dir / "motion.csv").read_text().splitlines()
    col = rows[0].split(",").index("fb_check")
    return sum(1 for line in rows[1:] if line.split(",")[col] == "same")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=534)
    ap.add_argument("--quick", action="store_true", help="fewer frames (a smoke test)")
    ap.add_argument("--no-methods", action="store_true", help="skip the flow methods x sizes table")
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    args = ap.parse_args()
    n = 120 if args.quick else args.frames
    work = Path(tempfile.mkdtemp(prefix="flowmotion-throughput-"))
    clips = make_clips(work, n, args.quick)
    lines = ["# Performance", "",
             f"Command: `python benchmarks/throughput.py{' --quick' if args.quick else ''}"
             f"{' --no-methods' if args.no_methods else ''}`; machine: {machine()}. "
             "One run; every ratio below compares numbers measured in that run (the machine is shared: "
             "absolute times move with its load).", ""]
    lines += ["## `flowmotion run` against a plain decode + DIS-medium loop (640x480)", "",
              "Plain loop: decode every frame (OpenCV, FFV1), convert to gray, one DIS-medium flow per pair, "
              "OpenCV's default threads. flowmotion: default settings, all outputs (motion.csv, covariance.csv, "
              "trajectory.tum, regions.csv with 4x4 regions, recording.rrd, summary.json).", "",
              "| clip | pairs | plain loop s | flowmotion s (jobs 2) | ratio | flowmotion s (jobs 1) | jobs 2 speed-up |"
              " jobs 1: cores busy | ceiling of the speed-up | pairs derotated | pairs escalated (`same`) |"
              " motion.csv jobs 1 = jobs 2 |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    main_rows = []
    for name, (video, camera) in clips.items():
        pairs, t_plain = plain_loop(video, "dis-medium")
        r2 = flowmotion_run(video, camera, work / f"run2_{video.stem}", jobs=2)
        r1 = flowmotion_run(video, camera, work / f"run1_{video.stem}", jobs=1)
        rows2 = (work / f"run2_{video.stem}" / "motion.csv").read_bytes()
        rows1 = (work / f"run1_{video.stem}" / "motion.csv").read_bytes()
        header = rows2.decode().splitlines()[0].split(",")
        col = header.index("flow_pass")
        passes = sum(1 for line in rows2.decode().splitlines()[1:] if line.split(",")[col] == "2")
        esc = escalated(work / f"run2_{video.stem}")
        lines.append(f"| {name} | {pairs} | {t_plain:.1f} | {r2['wall']:.1f} | {r2['wall'] / t_plain:.2f} | "
                     f"{r1['wall']:.1f} | {r1['wall'] / r2['wall']:.2f} | {busy(r1):.2f} | {ceiling(r1):.2f} | "
                     f"{passes} | {esc} | {'yes' if rows1 == rows2 else 'NO'} |")
        main_rows.append((name, pairs, t_plain, r1, r2, rows1 == rows2))
    lines += ["", "Ratio: flowmotion's wall time (process start to exit: imports included) over the plain loop's. "
              f"Cores busy: the jobs-1 run's CPU time (every thread: FFmpeg decodes on its own) over its wall time; "
              f"the ceiling of the jobs-2 speed-up on {CORES} cores is {CORES} / that (every core busy from start "
              "to exit, no more CPU than the jobs-1 run): start-up (imports, the kernels' loading) runs on one "
              "core and bounds it further on short clips.", ""]

    # A short clip: worker start-up against the work.
    name, (video, camera) = next(iter(clips.items()))
    frames = read_frames(video)
    short = work / "short_90.mkv"
    write_video(frames[:90], short, 10.0)
    s2 = flowmotion_run(short, camera, work / "short2", jobs=2)
    s1 = flowmotion_run(short, camera, work / "short1", jobs=1)
    same_short = (work / "short2" / "motion.csv").read_bytes() == (work / "short1" / "motion.csv").read_bytes()
    lines += [f"## A 90-frame clip ({name}, its first 90 frames): `--jobs 2` against `--jobs 1`", "",
              "| jobs 1 s | jobs 2 s | speed-up | jobs 1: cores busy | ceiling of the speed-up | motion.csv identical |",
              "|---|---|---|---|---|---|",
              f"| {s1['wall']:.1f} | {s2['wall']:.1f} | {s1['wall'] / s2['wall']:.2f} | {busy(s1):.2f} | "
              f"{ceiling(s1):.2f} | {'yes' if same_short else 'NO'} |", ""]

    # CPU per pair, from the jobs-1 runs (every stage in turn, nothing competing within the run).
    lines += ["## CPU per pair (ms), `--jobs 1`", "",
              "Workers' stages: the median over pairs of each stage's CPU time (the measuring thread's); "
              "`egomotion`: the estimate and its photometric check; `structure`: the depths each solution "
              "implies (the trajectory's scale; counted in both `egomotion` and `regions` before 2026-12-25); "
              "`all_but_flow`: a pair's measurement but its flow calls. Main process: its stages' CPU time "
              "over the pairs (the Rerun SDK's own thread not counted). Flow includes the derotated pass's "
              "resampling and, on escalated pairs, the full check's passes.", ""]
    keys = ["flow", "samples", "egomotion", "structure", "regions", "encode", "all_but_flow", "track (main)",
            "write (main)", "recording (main)", "all but decode and flow"]
    lines += ["| clip | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    cpu = {}
    for name, pairs, t_plain, r1, r2, same in main_rows:
        cpu[name] = per_pair_cpu(r1, pairs)
        lines.append(f"| {name} | " + " | ".join(f"{cpu[name].get(k, float('nan')):.2f}" for k in keys) + " |")
    lines.append("")

    if not args.no_methods:
        real = next(iter(clips.values()))
        sizes = [(320, 240), (640, 480)] + ([] if args.quick else [(1280, 720)])
        methods = ["dis-ultrafast", "dis-fast", "dis-medium"] + ([] if args.quick else ["farneback"])
        n_small = 60 if args.quick else 150
        lines += [f"## Flow methods and sizes ({n_small} frames of {next(iter(clips))}, resized; jobs 2, all outputs)",
                  "", "| size | method | plain loop fps | flowmotion fps | ratio |", "|---|---|---|---|---|"]
        for size in sizes:
            v, c = resized_clip(real[0], real[1], size, n_small, work)
            for method in methods:
                pairs, t_plain = plain_loop(v, method)
                r = flowmotion_run(v, c, work / f"m_{size[0]}_{method}", flow=method, jobs=2)
                lines.append(f"| {size[0]}x{size[1]} | {method} | {pairs / t_plain:.1f} | {pairs / r['wall']:.1f} | "
                             f"{r['wall'] / t_plain:.2f} |")
        lines.append("")

    lines += ["## Peak memory against length (jobs 2, all outputs, 640x480)", "",
              "| clip | frames | peak RSS MiB |", "|---|---|---|"]
    name, (video, camera) = next(iter(clips.items()))
    rss = []
    for count in ([60, 120] if args.quick else [89, 534]):
        clip_path = work / f"len_{count}.mkv"
        write_video((frames * (count // len(frames) + 1))[:count], clip_path, 10.0)
        r = flowmotion_run(clip_path, camera, work / f"len_{count}_run", jobs=2)
        rss.append(r["rss_mib"])
        lines.append(f"| {name} | {count} | {r['rss_mib']:.0f} |")
    starts = startup_times()
    lines += ["", "## Start-up (best of 3, process start to exit)", "", "| command | s |", "|---|---|"]
    lines += [f"| `flowmotion {k}` | {v:.2f} |" for k, v in starts.items()]

    # The fast-and-right issue's targets against this run.
    t_name, t_pairs, t_plain, t_r1, t_r2, t_same = main_rows[0]
    c_row = main_rows[1] if len(main_rows) > 1 else None
    c_cpu = cpu[t_name]
    ratio = t_r2["wall"] / t_plain
    rows = [("all but decode and flow, CPU ms per pair (median)", "<= 8", f"{c_cpu['all but decode and flow']:.1f}",
             c_cpu["all but decode and flow"] <= 8),
            ("estimation, CPU ms per pair (median)", "<= 3", f"{c_cpu['egomotion']:.1f}", c_cpu["egomotion"] <= 3),
            ("regions 4x4, CPU ms per pair (median)", "<= 1", f"{c_cpu['regions']:.1f}", c_cpu["regions"] <= 1),
            (f"{t_name}: wall / plain DIS-medium loop", "<= 1.8 (goal 1.6)", f"{ratio:.2f}", ratio <= 1.8)]
    if c_row is not None:
        c_ratio = c_row[4]["wall"] / c_row[2]
        rows.append((f"{c_row[0]}: wall / plain loop", "<= 1.3", f"{c_ratio:.2f}", c_ratio <= 1.3))
    rows += [("jobs 2 / jobs 1, 90-frame clip", ">= 1.6", f"{s1['wall'] / s2['wall']:.2f}",
              s1["wall"] / s2["wall"] >= 1.6),
             (f"jobs 2 / jobs 1, {t_pairs + 1}-frame clip", ">= 1.6", f"{t_r1['wall'] / t_r2['wall']:.2f}",
              t_r1["wall"] / t_r2["wall"] >= 1.6),
             ("motion.csv identical for jobs 1 and 2", "yes", "yes" if (t_same and same_short) else "NO",
              t_same and same_short),
             ("peak RSS, 6x longer input / short one", "<= 1.1", f"{rss[-1] / rss[0]:.2f}", rss[-1] / rss[0] <= 1.1),
             ("`flowmotion --help` (best of 3)", "<= 0.3 s", f"{starts['--help']:.2f} s", starts["--help"] <= 0.3),
             ("`flowmotion version` (best of 3)", "<= 0.3 s", f"{starts['version']:.2f} s", starts["version"] <= 0.3)]
    lines += ["", f"## Targets of the fast-and-right issue (this run)", "", "| target | wanted | measured | met |",
              "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {'yes' if d else '**no**'} |" for a, b, c, d in rows]
    lines += ["", FINDINGS]
    lines += kept_section(args.out / "performance.md", PRESETS_HEADING)
    batch = args.out / "batch.md"
    if batch.is_file():
        lines += batch_section(batch.read_text())
    (args.out / "performance.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
