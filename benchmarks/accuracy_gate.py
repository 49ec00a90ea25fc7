"""The accuracy gate: the default `flowmotion run` on every sequence, against a committed baseline.

    python benchmarks/accuracy_gate.py                 # compare with benchmarks/accuracy_baseline.json
    python benchmarks/accuracy_gate.py --update        # re-measure and write the baseline
    python benchmarks/accuracy_gate.py --options '{"fb_check": "same"}' --json same.json --no-compare
    python benchmarks/accuracy_gate.py --json before.json   # then, after a refactoring:
    python benchmarks/accuracy_gate.py --same-rows before.json   # every motion.csv byte-identical

Runs flowmotion's default settings on every sequence of ../shared/data (each whole, with its
``frame_times.txt`` where it has one) and on every synth scene (``--frames`` frames at 320x240,
rendered once into a cache), measures per sequence the omega error (|omega - omega_gt| dt,
deg/frame) and the heading error (deg) - median and RMS over the pairs that have one -, the
trajectory's ATE after Sim(3) as a share of the path (sequences with translation:
benchmarks/trajectory_numbers.py) and the status counts, prints the table and compares it with the baseline. It fails (exit 1)
when any median, RMS or ATE share grows by more than ``--tolerance`` (5 %), when the pairs with a usable
answer (``ok`` or ``pure_rotation``) fall by more than that share, or when a sequence of the
baseline is missing (exit 2 when ../shared/data is absent: nothing to gate). A change that
moves the numbers updates the baseline in the same commit, with the reason in its message.

Region analysis and the recording are off (they do not change a row of motion.csv); the runs
are two single-threaded processes at a time (rows do not depend on ``--jobs``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

BASELINE = ROOT / "benchmarks" / "accuracy_baseline.json"
SHARED = ROOT.parent / "shared" / "data"
STATS = ("omega_med", "omega_rms", "heading_med", "heading_rms", "ate_path")
USABLE = ("ok", "pure_rotation")

RUNNER = r"""
import json, os, runpy, sys, time
args = json.loads(sys.argv[1])
sys.path.insert(0, args["repo"])
t0 = time.perf_counter()
if os.environ.get("FLOWMOTION_GATE_SETUP"):  # registrations of methods under study (not the default's)
    runpy.run_path(os.environ["FLOWMOTION_GATE_SETUP"])
import flowmotion as fm
from flowmotion.io.camera import load_camera
from flowmotion.pipeline import RunOptions
fm.run(args["input"], args["out"], load_camera(args["camera"]), RunOptions(**args["options"]))
print(json.dumps({"wall": time.perf_counter() - t0}))
"""


def shared_sequences(shared: Path) -> list:
    """(name, input, camera.json, groundtruth.tum, frame times or None) of every folder."""
    jobs = []
    for folder in sorted(p for p in shared.iterdir() if p.is_dir()):
        inp = next((p for pattern in ("*.mkv", "*.mp4", "*.avi") for p in sorted(folder.glob(pattern))), None)
        if inp is None:
            inp = next((folder / sub for sub in ("images", "rgb") if (folder / sub).is_dir()), None)
        if inp is None or not (folder / "groundtruth.tum").is_file():
            continue
        times = None
        if (folder / "frame_times.txt").is_file():
            times = [float(line.split()[-1]) for line in (folder / "frame_times.txt").read_text().splitlines()
                     if line.strip() and not line.startswith("#")]
        jobs.append((folder.name, inp, folder / "camera.json", folder / "groundtruth.tum", times))
    return jobs


def synth_sequences(frames: int, cache: Path) -> list:
    """Every synth scene at 320x240, rendered once per version of the renderer (cached)."""
    from flowmotion import synth

    digest = hashlib.sha256(Path(synth.__file__).read_bytes()).hexdigest()[:12]
    folder = cache / f"synth-{digest}-{frames}"
    missing = [s for s in synth.SCENES if not (folder / s / "groundtruth.tum").is_file()]
    if missing:
        with ThreadPoolExecutor(2) as pool:  # rendering is numpy-bound: two processes
            list(pool.map(lambda s: subprocess.run(
                [sys.executable, "-c", "import sys; from flowmotion.synth import render_scene, write_scene; "
                 "write_scene(render_scene(sys.argv[1], n_frames=int(sys.argv[2]), size=(320, 240)), sys.argv[3])",
                 s, str(frames), str(folder / s)], check=True, cwd=ROOT), missing))
    jobs = []
    for scene in synth.SCENES:
        d = folder / scene
        video = next(p for p in sorted(d.iterdir()) if p.suffix in (".mp4", ".mkv", ".avi"))
        jobs.append((f"synth:{scene}", video, d / "camera.json", d / "groundtruth.tum", None))
    return jobs


def statistics(run_dir: Path, gt: Path, times) -> dict:
    from sequences import evaluate

    ew, ev, _, statuses = evaluate(run_dir, gt, times)
    fin = ew[np.isfinite(ew)]
    ev = ev[np.isfinite(ev)]

    def med(a):
        return float(np.median(a)) if len(a) else None

    def rms(a):
        return float(np.sqrt(np.mean(a * a))) if len(a) else None

    from trajectory_numbers import trajectory_statistics

    counts = {s: statuses.count(s) for s in sorted(set(statuses))}
    trajectory = trajectory_statistics(run_dir, gt)  # None without translation
    return {"pairs": len(statuses), "omega_med": med(fin), "omega_rms": rms(fin), "heading_med": med(ev),
            "heading_rms": rms(ev), "ate_path": trajectory["ate_path"] if trajectory else None,
            "statuses": counts, "usable": sum(counts.get(s, 0) for s in USABLE)}


def measure(jobs: list, options: dict, work: Path, repo: Path = ROOT) -> dict:
    """name -> statistics (and wall time) of the default run with ``options`` on every job."""
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")

    def one(job):
        name, inp, cam, gt, times = job
        out = work / name.replace(":", "_")
        opts = {"timestamps": times, "recording": False, "regions": "none", "rescale_camera": True, "jobs": 1,
                **options}
        args = {"repo": str(repo), "input": str(inp), "camera": str(cam), "out": str(out), "options": opts}
        res = subprocess.run([sys.executable, "-c", RUNNER, json.dumps(args)], env=env, capture_output=True,
                             text=True)
        if res.returncode != 0:
            raise RuntimeError(f"{name}: flowmotion run failed:\n{res.stderr[-2000:]}")
        stats = statistics(out, gt, times)
        stats["wall_s"] = json.loads(res.stdout.strip().splitlines()[-1])["wall"]
        stats["rows_sha256"] = hashlib.sha256((out / "motion.csv").read_bytes()).hexdigest()
        return name, stats

    # Longest first, two at a time.
    order = sorted(jobs, key=lambda j: -_cost(j))
    with ThreadPoolExecutor(2) as pool:
        results = dict(pool.map(one, order))
    return {j[0]: results[j[0]] for j in jobs}


def _cost(job) -> float:
    name = job[0]
    return {"tartanair_factory": 5, "kitti_07": 5, "ecd_slider_hdr_close": 3}.get(name, 1)


def _fmt(x, digits=4) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def compare(current: dict, baseline: dict, tolerance: float) -> tuple[list, list]:
    """Table lines and the failures (one line each)."""
    lines = ["| sequence | pairs | ω median °/frame | ω RMS | heading median ° | heading RMS | ATE / path | usable | "
             "statuses |", "|---|---|---|---|---|---|---|---|---|"]
    failures = []
    base = baseline.get("sequences", {})
    for name, s in current.items():
        b = base.get(name)
        cells = []
        for key in STATS:
            now, was = s.get(key), (b or {}).get(key)
            cell = _fmt(now, 4 if key.startswith(("omega", "ate")) else 2)
            if was is not None and now is not None:
                change = now / was - 1 if was > 0 else (0.0 if now == was else np.inf)
                cell += f" ({100 * change:+.1f} %)"
                if change > tolerance:
                    failures.append(f"{name}: {key} {now:.6g} > baseline {was:.6g} (+{100 * change:.1f} %)")
                    cell = f"**{cell}**"
            elif was is not None and now is None:
                failures.append(f"{name}: {key} is not measured any more (baseline {was:.6g})")
            cells.append(cell)
        usable = f"{s['usable']}/{s['pairs']}"
        if b is not None:
            if s["usable"] < (1 - tolerance) * b["usable"]:
                failures.append(f"{name}: {s['usable']} usable pairs ({', '.join(USABLE)}) < baseline {b['usable']}")
                usable = f"**{usable}**"
            usable += f" (was {b['usable']})"
        statuses = ", ".join(f"{k} {v}" for k, v in s["statuses"].items())
        lines.append(f"| {name} | {s['pairs']} | " + " | ".join(cells) + f" | {usable} | {statuses} |")
    for name in base:
        if name not in current:
            failures.append(f"{name}: in the baseline but not measured")
    return lines, failures


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", type=Path, default=BASELINE)
    ap.add_argument("--update", action="store_true", help="write the measured numbers as the baseline")
    ap.add_argument("--no-compare", action="store_true", help="measure and print only")
    ap.add_argument("--tolerance", type=float, default=0.05)
    ap.add_argument("--frames", type=int, default=40, help="frames per synth scene")
    ap.add_argument("--shared", type=Path, default=SHARED)
    ap.add_argument("--options", default="{}", help="RunOptions fields as JSON, on top of the default")
    ap.add_argument("--only", default=None, help="comma-separated sequence names")
    ap.add_argument("--json", type=Path, default=None,
                    help="also write the measured numbers here (with each motion.csv's sha256: a refactoring "
                         "that must keep the rows byte-identical compares two of these with --same-rows)")
    ap.add_argument("--same-rows", type=Path, default=None,
                    help="fail unless every motion.csv is byte-identical to the one recorded in this --json file")
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
                    / "flowmotion-gate")
    args = ap.parse_args(argv)
    if not args.shared.is_dir():
        print(f"accuracy gate: {args.shared} is absent: no real sequences to gate", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    jobs = shared_sequences(args.shared) + synth_sequences(args.frames, args.cache)
    if args.only:
        wanted = set(args.only.split(","))
        jobs = [j for j in jobs if j[0] in wanted]
    try:
        options = json.loads(args.options)
        if not isinstance(options, dict):
            raise ValueError("not a JSON object")
        from flowmotion.pipeline import RunOptions, validate_options

        validate_options(RunOptions(**options))
    except (ValueError, TypeError) as exc:  # bad JSON, an unknown field, a value out of range
        ap.error(f"--options {args.options!r}: {exc}")
    work = Path(tempfile.mkdtemp(prefix="flowmotion-gate-"))
    try:
        current = measure(jobs, options, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    record = {"command": "python benchmarks/accuracy_gate.py" + (f" --options '{args.options}'" if options else ""),
              "options": options, "synth_frames": args.frames,
              "machine": f"{platform.machine()}, Python {platform.python_version()}", "sequences": current}
    if args.json:
        args.json.write_text(json.dumps(record, indent=1) + "\n")
    baseline = json.loads(args.baseline.read_text()) if args.baseline.is_file() and not args.no_compare else {}
    lines, failures = compare(current, baseline if not args.update else {}, args.tolerance)
    print("\n".join(lines))
    print(f"\n{len(jobs)} sequences in {time.perf_counter() - t0:.0f} s")
    if args.update:
        record["sequences"] = {k: {kk: vv for kk, vv in v.items() if kk not in ("wall_s", "rows_sha256")}
                               for k, v in current.items()}
        args.baseline.write_text(json.dumps(record, indent=1) + "\n")
        print(f"baseline written: {args.baseline}")
        return 0
    if args.same_rows:
        recorded = json.loads(args.same_rows.read_text())["sequences"]
        changed = [k for k in current if recorded.get(k, {}).get("rows_sha256") != current[k]["rows_sha256"]]
        if changed:
            print(f"rows differ from {args.same_rows} on: {', '.join(changed)}", file=sys.stderr)
            return 1
        print(f"rows byte-identical to {args.same_rows} on all {len(current)} sequences")
    if args.no_compare:
        return 0
    if not baseline:
        print(f"accuracy gate: no baseline at {args.baseline} (run with --update)", file=sys.stderr)
        return 1
    if failures:
        print(f"\naccuracy gate FAILED ({len(failures)}; tolerance {100 * args.tolerance:.0f} %):", file=sys.stderr)
        for f in failures:
            print(f"  {f}", file=sys.stderr)
        return 1
    print(f"accuracy gate passed (tolerance {100 * args.tolerance:.0f} % against {args.baseline.name})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
