"""Trajectory scale: the default run's trajectory against the constant-speed one and the bound.

    python benchmarks/trajectory_scale.py [--shared ../shared/data] [--frames 60]

Runs the default ``flowmotion run`` on every sequence of ../shared/data (whole, with its
``frame_times.txt``) and every synth scene (``--frames`` frames, 320x240), and reports per
sequence with translation:

- ATE after Sim(3) alignment (Umeyama, as ``evo_ape -as``), as a share of the true path length, of
  ``trajectory.tum`` (each step's length carried by the ratios of consecutive steps), of the
  constant-speed trajectory the same rows give (what flowmotion wrote before the ratios: every
  step at unit speed) and of the bound: the run's own rotations and headings with the true step
  lengths;
- the step-length ratio's error where ``scale_source`` is ``ratio`` (to the step of the row
  ``scale_reference`` names): median of its absolute value and mean (the bias), against the
  ground truth's ratio; the share of those ratios within 1 and 2 of their sigma;
- the share of general-motion pairs (``ok``, ``uncertain``, ``ambiguous``) whose step is a ratio,
  and the ``scale_source`` counts.

Writes docs/trajectory_scale.json, the table into docs/trajectory.md (between its markers) and
docs/trajectory_scale.png (KITTI 07's and the speed-change scene's speed against the truth).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from accuracy_gate import SHARED, measure, shared_sequences, synth_sequences  # noqa: E402
from trajectory_numbers import trajectory_statistics  # noqa: E402
MARK_START, MARK_END = "<!-- trajectory_scale table start -->", "<!-- trajectory_scale table end -->"


def _pct(x, digits=2):
    return "–" if x is None else f"{100 * x:.{digits}f} %"


def table(results: dict) -> list:
    lines = ["| sequence | path | ATE / path | constant speed | true steps (bound) | goal | ratio error median | "
             "ratio bias (mean) | within 1σ / 2σ | ratio / general pairs | scale_source |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in results.items():
        if s is None:
            lines.append(f"| {name} | no translation | – | – | – | – | – | – | – | – | – |")
            continue
        goal = max(1.5 * s["ate_path_true_steps"], 0.01)
        ok = "yes" if s["ate_path"] <= goal else "**no**"
        share = "–" if s["ratio_share_of_general"] is None else \
            f"{100 * s['ratio_share_of_general']:.0f} % of {s['general_pairs']}"
        sources = ", ".join(f"{k} {v}" for k, v in s["sources"].items())
        lines.append(f"| {name} | {s['path_length']:.2f} | {_pct(s['ate_path'])} | {_pct(s['ate_path_constant_speed'])} "
                     f"| {_pct(s['ate_path_true_steps'])} | ≤ {_pct(goal)}: {ok} | {_pct(s['ratio_error_median_abs'])} "
                     f"| {_pct(s['ratio_error_mean'], 3)} | {_pct(s['ratio_within_1_sigma'], 0)} / "
                     f"{_pct(s['ratio_within_2_sigma'], 0)} | {share} | {sources} |")
    return lines


def plot(results: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in ("kitti_07", "tartanair_factory", "synth:speed_change") if results.get(n)]
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.6 * len(names)), squeeze=False)
    for ax, name in zip(axes[:, 0], names):
        s = results[name]
        step = np.array(s["speed"]) * np.array(s["dt"])
        gt = np.array(s["gt_step"])
        scale = np.nansum(gt * step) / np.nansum(step * step)  # least squares: the Sim(3) scale's role
        ax.plot(gt, "k-", lw=2.5, alpha=0.35, label="true step length")
        ax.plot(scale * step, "C0.-", lw=1.2, ms=3, label="flowmotion (ratios), one global scale")
        ax.set_title(name, fontsize=10)
        ax.set_ylabel("m per frame")
        ax.legend(fontsize=8)
    axes[-1, 0].set_xlabel("pair")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shared", type=Path, default=SHARED)
    ap.add_argument("--frames", type=int, default=60, help="frames per synth scene")
    ap.add_argument("--options", default="{}", help="RunOptions fields as JSON, on top of the default")
    ap.add_argument("--only", default=None)
    ap.add_argument("--out", type=Path, default=None,
                    help="where the table, JSON and plot go (default docs/, or a new temporary folder with --only)")
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
                    / "flowmotion-gate")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    jobs = (shared_sequences(args.shared) if args.shared.is_dir() else []) + synth_sequences(args.frames, args.cache)
    if args.only:
        jobs = [j for j in jobs if j[0] in set(args.only.split(","))]
    options = json.loads(args.options)
    if args.out is None:  # a partial or modified measurement never replaces the docs' table
        args.out = ROOT / "docs" if not args.only and not options else Path(tempfile.mkdtemp(prefix="trajectory-scale-"))
    work = Path(tempfile.mkdtemp(prefix="flowmotion-scale-"))
    try:
        measure(jobs, options, work)
        results = {name: trajectory_statistics(work / name.replace(":", "_"), gt) for name, _, _, gt, _ in jobs}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    lines = table(results)
    print("\n".join(lines))
    record = {"command": "python benchmarks/trajectory_scale.py" + (f" --options '{args.options}'" if options else ""),
              "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
              "synth_frames": args.frames, "date": time.strftime("%Y-%m-%d"), "sequences": results}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "trajectory_scale.json").write_text(json.dumps(record, indent=1) + "\n")
    doc = args.out / "trajectory.md"
    if doc.is_file() and MARK_START in doc.read_text():
        text = doc.read_text()
        head, rest = text.split(MARK_START, 1)
        tail = rest.split(MARK_END, 1)[1]
        body = [f"`{record['command']}` ({record['machine']}, {record['date']}; synth scenes {args.frames} frames "
                f"at 320×240):", ""] + lines
        doc.write_text(head + MARK_START + "\n" + "\n".join(body) + "\n" + MARK_END + tail)
    plot(results, args.out / "trajectory_scale.png")
    print(f"\n{len(jobs)} sequences in {time.perf_counter() - t0:.0f} s; written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
