"""`flowmotion batch` throughput against workers and chunk size, in one run.

    python benchmarks/batch.py [--quick]    # writes docs/batch.md (linked from docs/performance.md)

1. Four short videos (rendered, 640x480, 120 frames each) on a LocalCluster of 1 and of 2
   workers (one thread each), default (automatic) chunks: pairs per second and the ratio.
2. One long video (TartanAir ping-pong, 534 frames, when ../shared/data is there; else a
   rendered one) split into automatic chunks and chunks of 25, 50, 100 and 250 pairs on 1
   and 2 workers, and whether its motion.csv equals that of `flowmotion run --jobs 1` on
   the whole video.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from distributed import Client, LocalCluster

    import flowmotion as fm
    from flowmotion.batch import collect_inputs, run_batch
    from flowmotion.io.camera import load_camera
    from flowmotion.synth import render_scene, write_scene
    from throughput import SHARED, machine, make_clips

    work = Path(tempfile.mkdtemp(prefix="flowmotion-batch-"))
    n_short = 40 if args.quick else 120
    short = []
    for k, scene in enumerate(("corridor", "drone", "moving_object", "pan")):
        paths = write_scene(render_scene(scene, n_frames=n_short, width=640, height=480), work / "short" / scene)
        short.append(paths["video"])
    n_long = 120 if args.quick else 534
    long_video, long_camera = next(iter(make_clips(work / "long", n_long, quick=True).values()))
    opts = fm.RunOptions(recording=False)
    lines = ["# `flowmotion batch` on Dask distributed", "",
             f"Command: `python benchmarks/batch.py{' --quick' if args.quick else ''}`; machine: {machine()}. "
             "LocalCluster, one thread per worker; pairs per second of wall time (cluster start excluded); "
             "default settings without the recording.", ""]

    def timed(items, workers, chunk, out):
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
                Client(cluster) as client:
            t0 = time.perf_counter()
            res = run_batch(items, out, client, opts, chunk_pairs=chunk, overwrite=True)
            wall = time.perf_counter() - t0
        pairs = sum(r["pairs"] for r in res.rows)
        return pairs, wall, res

    items = collect_inputs([str(v) for v in short])
    lines += [f"## Four videos of {n_short} frames (640x480), default chunks", "",
              "| workers | chunk pairs (automatic) | pairs | wall s | pairs/s | ratio |", "|---|---|---|---|---|---|"]
    base = None
    for workers in (1, 2):
        pairs, wall, res = timed(items, workers, None, work / f"short_{workers}")
        rate = pairs / wall
        base = base or rate
        lines.append(f"| {workers} | {res.chunk_pairs} | {pairs} | {wall:.1f} | {rate:.1f} | {rate / base:.2f} |")

    fm.run(long_video, work / "long_run", load_camera(long_camera), fm.RunOptions(recording=False, jobs=1))
    reference = (work / "long_run" / "motion.csv").read_bytes()
    source = "TartanAir ping-pong" if (SHARED / "tartanair_factory").is_dir() else "rendered corridor"
    lines += ["", f"## One video of {n_long} frames ({source}, 640x480) in chunks", "",
              "| chunk pairs | workers | wall s | pairs/s | ratio to 1 worker | motion.csv = `flowmotion run` |",
              "|---|---|---|---|---|---|"]
    for chunk in ((None, 250) if args.quick else (None, 25, 50, 100, 250)):
        one = None
        for workers in (1, 2):
            out = work / f"long_{chunk}_{workers}"
            pairs, wall, res = timed(collect_inputs([str(long_video)], str(long_camera)), workers, chunk, out)
            rate = pairs / wall
            one = one or rate
            same = (out / res.rows[0]["name"] / "motion.csv").read_bytes() == reference
            label = f"{res.chunk_pairs} (automatic)" if chunk is None else str(chunk)
            lines.append(f"| {label} | {workers} | {wall:.1f} | {rate:.1f} | {rate / one:.2f} | {'yes' if same else 'NO'} |")
    lines.append("")
    (ROOT / "docs" / "batch.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
