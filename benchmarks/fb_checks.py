"""The forward-backward checks compared on every sequence, over seeds: what chose the default.

    python benchmarks/fb_checks.py [--seeds 3] [--checks dis-ultrafast,same,escalate]   # writes docs/fb_checks.md

For each check and seed, the accuracy gate's run (benchmarks/accuracy_gate.py: the default
settings but for ``--fb-check`` and ``--seed``, every sequence of ../shared/data and every synth
scene) gives the omega error's median and RMS and the pairs with a usable answer (``ok`` or
``pure_rotation``). The table gives each check's mean over the seeds and the worst seed's ratio
to the better of ``dis-ultrafast`` and ``same`` in that seed: the issue's target is 1.05.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from accuracy_gate import SHARED, measure, shared_sequences, synth_sequences  # noqa: E402

SINGLE = ("dis-ultrafast", "same")


FINDINGS = """## Reading it

- **No check is the better on every sequence.** `same` (a second DIS-medium pass as the backward
  field, twice the flow cost) has the better median on TartanAir and RMS on TUM, but its samples
  lock some pairs into a wrong basin of the cost: TartanAir pair 72 `ok` at 3.15 deg/frame (0.036
  with DIS ultrafast; the first pass's RANSAC start already in the wrong basin, its residual 3x
  that of the right one), TUM's last pair the planar twin (1.2 deg/frame), the slider's RMS
  doubled in two seeds of three.
- **`escalate`** measures again, with the full check, only the pairs the cheap one leaves
  uncertain (omega known to less than 0.5 px of image motion) or without a motion, reusing their
  forward flows, and keeps the result where it leaves less doubt, with the larger of the two
  covariances. About as accurate as DIS ultrafast alone (the table), at about a fifth more time
  on TartanAir (`farm-bench`, 89 pairs, jobs 1: 1.24x the wall time of an earlier version that
  also measured ambiguous pairs again).
- **Measuring ambiguous pairs again too** (tried): over the same three seeds the slider's median
  0.1469 -> 0.1436 deg/frame and 55 -> 60 usable pairs, TartanAir's RMS 0.234 -> 0.233 and 55 -> 60
  usable, TUM's RMS unchanged; but pairs it relabelled `ok` (the full check found one minimum where
  the cheap one found two) had the truth outside their 95 % ellipsoid: TartanAir 47 of 57 `ok` pairs
  inside against 47 of 55, 78 % of all such pairs inside against 94 % of the others. An `ok` that is
  not right: not kept. Keeping the full check's estimate on ties of doubt as well: the slider's RMS
  0.37 -> 0.68 deg/frame (its planar twin's basin chosen more often).
- **Cheaper full checks** (one seed, the gate's sequences): DIS fast as the backward field at weight
  scales 0.5 and 1.0 px, and DIS medium on a coarser finest scale (2): each worse than both checks
  on several sequences (TartanAir RMS 0.27-0.31 deg/frame, the corridor's median +4-14 %).
- **The issue's target, 1.05x the better of the two on every sequence**, compares with the minimum
  of two noisy numbers: the RMS of 9 to 148 pairs moves with one basin flip. No check measured
  meets it in every seed.
"""


def table(results: dict, checks: list, seeds: int) -> list:
    names = list(results[checks[0]][0])
    lines = ["| sequence | " + " | ".join(f"`{c}` ω median / RMS (usable)" for c in checks) + " | "
             + " | ".join(f"`{c}` worst seed / better of the two" for c in checks if c not in SINGLE) + " |",
             "|---|" + "---|" * (len(checks) + len([c for c in checks if c not in SINGLE]))]
    for name in names:
        cells = []
        for c in checks:
            rows = [results[c][k][name] for k in range(seeds)]
            if rows[0]["omega_med"] is None:
                cells.append("–")
                continue
            cells.append(f"{np.mean([r['omega_med'] for r in rows]):.4f} / {np.mean([r['omega_rms'] for r in rows]):.4f} "
                         f"({np.mean([r['usable'] for r in rows]):.1f})")
        for c in checks:
            if c in SINGLE:
                continue
            if results[c][0][name]["omega_med"] is None:
                cells.append("–")
                continue
            med, rms = [], []
            for k in range(seeds):
                better_med = min(results[s][k][name]["omega_med"] for s in SINGLE)
                better_rms = min(results[s][k][name]["omega_rms"] for s in SINGLE)
                med.append(results[c][k][name]["omega_med"] / better_med)
                rms.append(results[c][k][name]["omega_rms"] / better_rms)
            cells.append(f"{max(med):.2f} / {max(rms):.2f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--checks", default="dis-ultrafast,same,escalate")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "fb_checks.md")
    args = ap.parse_args(argv)
    checks = args.checks.split(",")
    cache = Path.home() / ".cache" / "flowmotion-gate"
    jobs = shared_sequences(SHARED) + synth_sequences(args.frames, cache)
    results: dict = {c: {} for c in checks}
    for seed in range(args.seeds):
        for c in checks:
            work = Path(tempfile.mkdtemp(prefix=f"flowmotion-fb-{c}-{seed}-"))
            results[c][seed] = measure(jobs, {"fb_check": c, "seed": seed}, work)
            print(f"{c} seed {seed}: done", flush=True)
    lines = ["# The forward-backward checks, over seeds", "",
             f"Command: `python benchmarks/fb_checks.py --seeds {args.seeds} --checks {args.checks}`; machine: "
             f"{platform.machine()}, Python {platform.python_version()}. Each cell: the mean over {args.seeds} seeds "
             "(the seed draws the samples and the RANSAC hypotheses) of the ω error's median and RMS (°/frame) and "
             "of the pairs `ok` or `pure_rotation`; then, for the escalating check, the worst seed's ratio to the "
             "better of `dis-ultrafast` and `same` in the same seed (the issue's target: 1.05). Default settings but "
             f"for the check; synth scenes {args.frames} frames at 320x240.", ""]
    lines += table(results, checks, args.seeds)
    lines += ["", "Per seed (ω median / RMS):", ""]
    names = list(results[checks[0]][0])
    lines += ["| sequence | seed | " + " | ".join(f"`{c}`" for c in checks) + " |", "|---|---|" + "---|" * len(checks)]
    for name in names:
        if results[checks[0]][0][name]["omega_med"] is None:
            continue
        for k in range(args.seeds):
            lines.append(f"| {name} | {k} | " + " | ".join(
                f"{results[c][k][name]['omega_med']:.4f} / {results[c][k][name]['omega_rms']:.4f}" for c in checks)
                + " |")
    lines += ["", FINDINGS]
    args.out.write_text("\n".join(lines) + "\n")
    (args.out.with_suffix(".json")).write_text(json.dumps(results, indent=1))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
