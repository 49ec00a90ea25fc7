"""`flowmotion batch` throughput against workers and chunk size, in one run.

    python benchmarks/batch.py [--quick]    # writes docs/batch.md (linked from docs/performance.md)

1. Four short videos (rendered, 640x480, 120 frames each) on a LocalCluster of 1 worker, of
   1 worker whose FFmpeg decodes on one thread, and of 2 workers (one thread each), default
   (guided) chunks, three repetitions interleaved: wall times, the ratio per repetition and
   its median.
2. One long video (TartanAir ping-pong, 534 frames, when ../shared/data is there; else a
   rendered one): the same three configurations in automatic chunks, three repetitions; then
   chunks of 25, 100 and 250 pairs on 1 and 2 workers once each; and whether its motion.csv
   equals that of `flowmotion run --jobs 1` on the whole video.
3. The CPU of each process kind in the first repetition, and the speed-up's ceiling.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def _own_cpu() -> tuple[int, float]:
    import os
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return os.getpid(), r.ru_utime + r.ru_stime


def cpu_seconds(client) -> tuple[float, float, float]:
    """CPU seconds used so far by the worker processes, the nanny processes that are not this
    one (a LocalCluster's nannies run in the client's process) and this (client) process,
    each process counted once."""
    me, mine = _own_cpu()
    workers = dict(client.run(_own_cpu).values())
    nannies = {pid: cpu for pid, cpu in client.run(_own_cpu, nanny=True).values() if pid != me and pid not in workers}
    return sum(workers.values()), sum(nannies.values()), mine


FINDINGS = """## Reading it

- **Tasks go to free workers only.** A task submitted while every worker was busy was placed at
  once on one of them, and Dask's queuing (for large groups of tasks only) and work stealing
  (tasks of unknown length) did not move it: in a run of the four videos with 2 workers, one
  worker ran both of the last input's chunks in a row (8 s each) while the other idled for 16 s
  (Dask's task stream: 34.5 s in all). Submitting a task only when a worker thread is free: 30.0 s
  in the next run, both workers ending within 0.3 s. A test holds the scheduler to at most one
  processing task per worker thread.
- **Guided chunks** keep the end short: the last tasks are 14-16 pairs (about 1.5 s), not 60.
- **The ceiling on 2 cores.** A 1-worker batch uses more than one core: the client tracks and
  writes on the other one, and FFmpeg decodes the next frames there while the worker measures
  (`flowmotion.batch.decode_threads`: the cores the workers leave free). TartanAir's lossless
  FFV1 frames cost about 17 ms each to decode, so its 1-worker run uses about 1.2-1.3 cores (the
  CPU table), and on a quiet machine the 2-worker run can gain little more than 2 / 1.25 = 1.6x
  over it. Against a worker that uses one core (its FFmpeg on one thread, the free core idle)
  the ratio is about 1.7-1.9. With 2 workers FFmpeg's threads would only compete with the other
  worker; they decode on one.
- **Dask's `MALLOC_TRIM_THRESHOLD_`** (set by its nanny) turned off glibc's sliding mmap
  threshold: every frame-sized array a fresh mmap, zeroed page by page. Without it (the local
  cluster's workers) a TartanAir pair costs about 12 ms less system time; this benchmark's system
  time went from 2 min 41 s to 52 s.
- **The machine is shared**: a repetition whose 1-worker or 2-worker run is slowed by other load
  moves its ratio by 0.2-0.4 (on 2026-12-15: TartanAir's 1-worker run took 56 s in one
  repetition and 72-73 s in two others; the four videos' 2 workers used 60.5 s of CPU in one
  repetition against 47 s in another run); the repetitions are interleaved so that every
  configuration meets the same drift, and the table shows each one.
"""


def _sizes(res) -> str:
    """The automatic (guided) chunks of a batch: how many, and their largest and smallest."""
    sizes = res.chunk_sizes
    return f"guided: {len(sizes)} tasks of {max(sizes)} to {min(sizes)}" if sizes else "-"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from distributed import Client

    import flowmotion as fm
    from flowmotion.batch import BatchSettings, collect_inputs, local_cluster, run_batch
    from flowmotion.io.camera import load_camera
    from flowmotion.synth import render_scene, write_scene
    from throughput import BATCH_HEADING, SHARED, batch_section, machine, make_clips

    work = Path(tempfile.mkdtemp(prefix="flowmotion-batch-"))
    n_short = 40 if args.quick else 120
    short = []
    for k, scene in enumerate(("corridor", "drone", "moving_object", "pan")):
        paths = write_scene(render_scene(scene, n_frames=n_short, size=(640, 480)), work / "short" / scene)
        short.append(paths["video"])
    n_long = 120 if args.quick else 534
    long_video, long_camera = next(iter(make_clips(work / "long", n_long, quick=True).values()))
    opts = fm.RunOptions(recording=False)
    lines = ["# `flowmotion batch` on Dask distributed", "",
             f"Command: `python benchmarks/batch.py{' --quick' if args.quick else ''}`; machine: {machine()}. "
             "LocalCluster as `flowmotion batch` starts it (`flowmotion.batch.local_cluster`: one thread per worker, "
             "no MALLOC_TRIM_THRESHOLD_); pairs per second of wall time (cluster start excluded); "
             "default settings without the recording. FFmpeg decodes on the cores the workers leave free (2 "
             "threads with 1 worker, 1 with 2); automatic chunks are guided (long tasks first, short ones at "
             "the end).", ""]

    cpu_rows = []  # (label, workers, wall, worker CPU s, nanny CPU s, client CPU s), first repetition
    reps = 1 if args.quick else 3

    def timed(items, workers, chunk, out, label="", decode_threads=None, record=True):
        with local_cluster(workers, dashboard_address=None) as cluster, Client(cluster) as client:
            before = cpu_seconds(client)
            t0 = time.perf_counter()
            res = run_batch(items, out, client, opts, BatchSettings(chunk_pairs=chunk, overwrite=True, decode_threads=decode_threads))
            wall = time.perf_counter() - t0
            after = cpu_seconds(client)
        pairs = sum(r["pairs"] for r in res.rows)
        if record:
            cpu_rows.append((label, workers, wall, *(b - a for a, b in zip(before, after))))
        return pairs, wall, res

    # (name, workers, FFmpeg threads per task: None = the cores the workers leave free)
    configs = (("1 worker", 1, None), ("1 worker, FFmpeg on one thread", 1, 1), ("2 workers", 2, None))

    def repeated(items, out, label, check=None):
        """Every configuration ``reps`` times, interleaved (1, 1 single, 2, 1, ...): the machine's
        drift hits all of them alike. Returns rows of the table and the ratios per repetition."""
        walls = {name: [] for name, _, _ in configs}
        sizes, pairs, same = {}, 0, {}
        for rep in range(reps):
            for name, workers, threads in configs:
                pairs, wall, res = timed(items, workers, None, out / f"{workers}_{threads}", label,
                                         decode_threads=threads, record=rep == 0 and threads is None)
                walls[name].append(wall)
                sizes[name] = _sizes(res)
                if check:
                    same[name] = same.get(name, True) and check(out / f"{workers}_{threads}", res)
        ratio = [a / b for a, b in zip(walls["1 worker"], walls["2 workers"])]
        ratio_single = [a / b for a, b in zip(walls["1 worker, FFmpeg on one thread"], walls["2 workers"])]
        rows = []
        for name, _, _ in configs:
            med = statistics.median(walls[name])
            rows.append((name, sizes[name], pairs, ", ".join(f"{w:.1f}" for w in walls[name]), med, pairs / med,
                         same.get(name)))
        return rows, ratio, ratio_single

    def ratios_text(ratio, ratio_single) -> list:
        return ["", f"2 workers / 1 worker, per repetition: {', '.join(f'{r:.2f}' for r in ratio)}; "
                f"**median {statistics.median(ratio):.2f}**. Against a 1-worker run whose FFmpeg decodes on one "
                f"thread (a worker that uses one core, the free core idle): "
                f"{', '.join(f'{r:.2f}' for r in ratio_single)}; median {statistics.median(ratio_single):.2f}."]

    # Warm-up (not timed): the first batch of a process imports what the client's tracking and
    # writing need (about 1 s); it would fall on whichever run came first.
    tiny = write_scene(render_scene("pan", n_frames=8, size=(160, 120)), work / "tiny")
    timed(collect_inputs([str(tiny["video"])]), 1, None, work / "warm", record=False)
    items = collect_inputs([str(v) for v in short])
    rows, ratio, ratio_single = repeated(items, work / "short", "four videos")
    lines += [f"## Four videos of {n_short} frames (640x480), default chunks, {reps} repetitions interleaved", "",
              "| run | chunks (automatic) | pairs | wall s, each repetition | median wall s | pairs/s |",
              "|---|---|---|---|---|---|"]
    lines += [f"| {n} | {c} | {p} | {w} | {m:.1f} | {r:.1f} |" for n, c, p, w, m, r, _ in rows]
    lines += ratios_text(ratio, ratio_single)

    t0 = time.perf_counter()
    fm.run(long_video, work / "long_run", load_camera(long_camera), fm.RunOptions(recording=False, jobs=1))
    run_wall = time.perf_counter() - t0
    reference = (work / "long_run" / "motion.csv").read_bytes()
    long_items = collect_inputs([str(long_video)], str(long_camera))

    def same_as_run(out, res) -> bool:
        return (out / res.rows[0]["name"] / "motion.csv").read_bytes() == reference

    source = "TartanAir ping-pong" if (SHARED / "tartanair_factory").is_dir() else "rendered corridor"
    rows, ratio, ratio_single = repeated(long_items, work / "long_auto", "one video, automatic chunks", same_as_run)
    lines += ["", f"## One video of {n_long} frames ({source}, 640x480) in automatic chunks, {reps} repetitions "
              "interleaved", "",
              "| run | chunks (automatic) | pairs | wall s, each repetition | median wall s | pairs/s | "
              "motion.csv = `flowmotion run` |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {n} | {c} | {p} | {w} | {m:.1f} | {r:.1f} | {'yes' if ok else 'NO'} |"
              for n, c, p, w, m, r, ok in rows]
    lines += ratios_text(ratio, ratio_single)
    lines += ["", f"For comparison, `flowmotion run --jobs 1` on the whole video (one process, FFmpeg decoding on "
              f"its own threads, one per core): {run_wall:.1f} s, {(n_long - 1) / run_wall:.1f} pairs/s."]
    lines += ["", f"## The same video in chunks of a given size (one run each)", "",
              "| chunk pairs | workers | wall s | pairs/s | ratio to 1 worker | motion.csv = `flowmotion run` |",
              "|---|---|---|---|---|---|"]
    for chunk in ((250,) if args.quick else (25, 100, 250)):
        one = None
        for workers in (1, 2):
            out = work / f"long_{chunk}_{workers}"
            pairs, wall, res = timed(long_items, workers, chunk, out, f"one video, chunks of {chunk}")
            rate = pairs / wall
            one = one or rate
            lines.append(f"| {chunk} | {workers} | {wall:.1f} | {rate:.1f} | {rate / one:.2f} | "
                         f"{'yes' if same_as_run(out, res) else 'NO'} |")
    # Where the CPU went: a 2-worker run can be at best (CPU it used) / cores long, so against
    # the 1-worker run's wall time its speed-up is at most 2 x wall_1 / CPU_2 (cores = 2).
    cores = os.cpu_count() or 1
    lines += ["", "## Where the CPU went (seconds of CPU during the batch, per process kind; the first "
              "repetition)", "",
              "Workers: the Dask worker processes (decode, flow, estimation). "
              "Nannies: their Dask supervisors where they are processes of their own (a LocalCluster runs them in "
              "the client's process). Client: this process, which tracks, writes every file and runs the "
              "LocalCluster's scheduler and nannies. "
              f"The ceiling of a 2-worker run against the 1-worker run of the same input on {cores} cores is "
              f"wall(1 worker) / (its own CPU / {cores}): the most it could gain were every core busy all the time.",
              "", "| run | workers | wall s | workers CPU s | nannies CPU s | client CPU s | CPU / (wall x cores) | "
              "ceiling of the speed-up |", "|---|---|---|---|---|---|---|---|"]
    walls_1 = {label: wall for label, n, wall, *_ in cpu_rows if n == 1}
    for label, n, wall, w_cpu, n_cpu, c_cpu in cpu_rows:
        total = w_cpu + n_cpu + c_cpu
        ceiling = f"{walls_1[label] / (total / cores):.2f}" if n > 1 and label in walls_1 else "–"
        lines.append(f"| {label} | {n} | {wall:.1f} | {w_cpu:.1f} | {n_cpu:.1f} | {c_cpu:.1f} | "
                     f"{100 * total / (wall * cores):.0f} % | {ceiling} |")
    lines += ["", FINDINGS]
    (ROOT / "docs" / "batch.md").write_text("\n".join(lines))
    # docs/performance.md carries it as its last section (benchmarks/throughput.py writes the rest)
    performance = ROOT / "docs" / "performance.md"
    if performance.is_file():
        text = performance.read_text()
        kept = text[:text.index(BATCH_HEADING)].rstrip("\n").split("\n") if BATCH_HEADING in text else \
            text.rstrip("\n").split("\n")
        performance.write_text("\n".join(kept + batch_section("\n".join(lines))) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
