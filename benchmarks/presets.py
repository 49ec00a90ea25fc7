"""The named presets (``--preset fast|default|accurate``, flowmotion.config.PRESETS), each a
measured point: accuracy and wall time on every sequence of ../shared/data and every synth scene.

    python benchmarks/presets.py [--repeat 2] [--frames 40]

Runs the accuracy gate's measurement (``benchmarks/accuracy_gate.py``: the default ``flowmotion
run`` of each sequence in a process of its own, two at a time, region analysis and recording
off) once per preset and repetition, the presets interleaved within each repetition, and writes
docs/presets.md and docs/presets.json: per sequence the omega error (median and RMS, deg/frame),
the pairs with a usable answer (``ok`` or ``pure_rotation``) and the wall time, and per preset the
ratio of its total wall time to the default's, per repetition (ratios measured in one run: the
machine is shared and noisy).
"""

from __future__ import annotations

import argparse
import json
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
from flowmotion.config import PRESETS  # noqa: E402


def _fmt(x, digits=4) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--frames", type=int, default=40, help="frames per synth scene")
    ap.add_argument("--shared", type=Path, default=SHARED)
    ap.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "flowmotion-gate")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "presets.md")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    jobs = (shared_sequences(args.shared) if args.shared.is_dir() else []) + synth_sequences(args.frames, args.cache)
    results: dict = {name: [] for name in PRESETS}
    work = Path(tempfile.mkdtemp(prefix="flowmotion-presets-"))
    try:
        for rep in range(args.repeat):
            for name, settings in PRESETS.items():
                results[name].append(measure(jobs, dict(settings), work / f"{name}-{rep}"))
                print(f"repetition {rep + 1}: {name} done ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    sequences = [j[0] for j in jobs]
    totals = {name: [sum(r[s]["wall_s"] for s in sequences) for r in runs] for name, runs in results.items()}
    lines = ["# Presets: `--preset fast|default|accurate`", "",
             f"`python benchmarks/presets.py --repeat {args.repeat} --frames {args.frames}` "
             f"({time.perf_counter() - t0:.0f} s; {platform.machine()}, Python {platform.python_version()}, "
             f"{time.strftime('%Y-%m-%d')}). Each preset is a set of settings (`flowmotion.config.PRESETS`; the "
             "flags given on the command line and a `--config` file win over it):", ""]
    for name, settings in PRESETS.items():
        text = ", ".join(f"`{k} = {v!r}`" for k, v in settings.items()) or "flowmotion's defaults"
        lines.append(f"- **{name}**: {text}")
    lines += ["", "Every sequence of ../shared/data (whole) and every synth scene "
              f"({args.frames} frames, 320×240), each run in a process of its own, two at a time, region analysis "
              "and recording off (the accuracy gate's measurement). Wall time: the sum over the sequences, "
              "per repetition; the ratio to `default` in the same repetition.", "",
              "| preset | " + " | ".join(f"wall s, repetition {k + 1}" for k in range(args.repeat))
              + " | wall / default, per repetition |", "|---|" + "---|" * (args.repeat + 1)]
    for name in PRESETS:
        ratios = [t / d for t, d in zip(totals[name], totals["default"])]
        lines.append(f"| {name} | " + " | ".join(f"{t:.1f}" for t in totals[name]) + " | "
                     + ", ".join(f"{r:.2f}" for r in ratios) + " |")
    lines += ["", "Per sequence: ω error median / RMS (°/frame) and the pairs with a usable answer (`ok` or "
              "`pure_rotation`), from the first repetition (the rows do not depend on the machine's load), and the "
              "wall time (s, process start to exit, the median over the repetitions) with its ratio to `default`'s "
              "in the same repetitions.", "",
              "| sequence | " + " | ".join(f"{n}: ω median / RMS, usable; wall s" for n in PRESETS) + " |",
              "|---|" + "---|" * len(PRESETS)]
    for s in sequences:
        cells = []
        base = [r[s]["wall_s"] for r in results["default"]]
        for name in PRESETS:
            r = results[name][0][s]
            walls = [run[s]["wall_s"] for run in results[name]]
            ratio = np.median([w / b for w, b in zip(walls, base)])
            cells.append(f"{_fmt(r['omega_med'])} / {_fmt(r['omega_rms'])}, {r['usable']}/{r['pairs']}; "
                         f"{np.median(walls):.1f}" + ("" if name == "default" else f" ({ratio:.2f}x)"))
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    ratio_rows = []
    for name in PRESETS:
        if name == "default":
            continue
        med = [results[name][0][s]["omega_med"] / results["default"][0][s]["omega_med"] for s in sequences
               if results[name][0][s]["omega_med"] and results["default"][0][s]["omega_med"]]
        worse = [s for s in sequences if results[name][0][s]["omega_med"] and results["default"][0][s]["omega_med"]
                 and results[name][0][s]["omega_med"] > 1.05 * results["default"][0][s]["omega_med"]]
        better = [s for s in sequences if results[name][0][s]["omega_med"] and results["default"][0][s]["omega_med"]
                  and results[name][0][s]["omega_med"] < 0.95 * results["default"][0][s]["omega_med"]]
        ratio_rows.append(f"- **{name}** against default: ω median ratio {np.min(med):.2f}–{np.max(med):.2f} "
                          f"(median {np.median(med):.2f}) over the sequences; more than 5 % worse on "
                          f"{', '.join(worse) or 'none'}; more than 5 % better on {', '.join(better) or 'none'}.")
    lines += ["", *ratio_rows, ""]
    args.out.write_text("\n".join(lines))
    args.out.with_suffix(".json").write_text(json.dumps(
        {"command": f"python benchmarks/presets.py --repeat {args.repeat} --frames {args.frames}",
         "presets": PRESETS, "totals_wall_s": totals, "results": results}, indent=1, default=str) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
