"""Step-ratio rules replayed: what other ways of chaining the step lengths would give.

    python benchmarks/trajectory_rules.py [--shared ../shared/data] [--frames 60]

Runs the default ``flowmotion run`` on every sequence of ../shared/data and every synth scene
(as benchmarks/accuracy_gate.py does), then replays the trajectory's step lengths from each
run's motion.csv (``scale_source``, ``scale_ratio``, ``scale_ratio_sigma``, ``scale_reference``)
under other rules - a looser sigma threshold, shrinking each log ratio toward constant speed, a
Kalman filter on the log ratio - and reports the ATE after Sim(3) (as ``evo_ape -as``) over the
true path length of each. The replay of today's rule reproduces the recorded trajectory (its
column equals trajectory.tum's ATE). Writes docs/trajectory_rules.md. A probe for the
trajectory-scale issue (docs/trajectory.md), not a setting.
"""

from __future__ import annotations

import argparse
import csv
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
from trajectory_numbers import integrate_positions  # noqa: E402


def load(run_dir: Path, gt_path) -> dict | None:
    from flowmotion.io.writers import read_tum

    rows = list(csv.DictReader(open(run_dir / "motion.csv")))
    gt_all = read_tum(gt_path)[:, 1:4]
    frames = np.array([int(r["frame"]) for r in rows] + [int(rows[-1]["frame"]) + 1])
    if frames[-1] >= len(gt_all):
        return None

    def column(c):
        return np.array([float(r[c]) if r[c] != "" else np.nan for r in rows])

    return dict(gt=gt_all[frames], omega=np.column_stack([column("wx"), column("wy"), column("wz")]),
                v=np.column_stack([column("vx"), column("vy"), column("vz")]), dt=column("dt"), speed=column("speed"),
                ratio=column("scale_ratio"), sigma=column("scale_ratio_sigma"),
                ref=np.array([int(r["scale_reference"]) if r["scale_reference"] != "" else -1 for r in rows]),
                source=np.array([r["scale_source"] for r in rows]), frame=frames[:-1])


def chain(run: dict, rule) -> np.ndarray:
    """Speeds from the rows' ratios under ``rule(ratio, sigma, state) -> ratio used or None``."""
    n = len(run["frame"])
    speed, step = np.full(n, np.nan), np.full(n, np.nan)
    index = {f: k for k, f in enumerate(run["frame"])}
    state: dict = {}
    s = np.nan
    for k in range(n):
        source = run["source"][k]
        if source in ("speed", "plane") and (np.isnan(s) or source == "plane"):
            s = run["speed"][k]
        elif source in ("ratio", "held"):
            used = rule(run["ratio"][k], run["sigma"][k], state)
            ref = run["ref"][k]
            if used is not None and ref in index and np.isfinite(step[index[ref]]) and step[index[ref]] > 0:
                s = used * step[index[ref]] / run["dt"][k]
        speed[k] = s
        step[k] = s * run["dt"][k] if np.all(np.isfinite(run["v"][k])) else 0.0
    return speed


def ate(run: dict, speed: np.ndarray):
    from flowmotion.core.evaluation import absolute_trajectory_error, step_lengths

    steps = step_lengths(run["gt"])
    path = steps.sum()
    if path < 1e-6 or np.median(steps) < 1e-6:
        return None
    positions = integrate_positions(run["omega"], run["v"], run["dt"], speed * run["dt"])
    return absolute_trajectory_error(positions, run["gt"], with_scale=True)["rmse"] / path


def threshold(limit):
    return lambda r, sg, st: r if np.isfinite(r) and sg <= limit else None


def shrink(tau, low=0.0):
    """The posterior mean of the log ratio under a N(0, tau^2) prior (constant speed), for
    ratios with sigma above ``low`` (those below used as they are)."""
    def rule(r, sg, st):
        if not (np.isfinite(r) and np.isfinite(sg)):
            return None
        return r if sg <= low else float(np.exp(tau ** 2 / (tau ** 2 + sg ** 2) * np.log(r)))
    return rule


def kalman(q):
    """A Kalman filter on the log ratio as a random walk (process noise ``q`` per step); a step
    without a ratio is held and restarts it."""
    def rule(r, sg, st):
        a, P = st.get("a", 0.0), st.get("P", 1.0) + q * q
        if not (np.isfinite(r) and np.isfinite(sg)):
            st["a"], st["P"] = 0.0, 1.0
            return None
        K = P / (P + sg * sg)
        st["a"], st["P"] = a + K * (np.log(r) - a), (1 - K) * P
        return float(np.exp(st["a"]))
    return rule


RULES = {"today (σ ≤ 0.1, else held)": threshold(0.1), "σ ≤ 0.2": threshold(0.2), "σ ≤ 0.3": threshold(0.3),
         "every ratio": threshold(np.inf), "shrink all, τ 0.1": shrink(0.1), "shrink σ > 0.1, τ 0.1": shrink(0.1, 0.1),
         "shrink σ > 0.1, τ 0.05": shrink(0.05, 0.1), "Kalman q 0.02": kalman(0.02), "Kalman q 0.05": kalman(0.05)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shared", type=Path, default=SHARED)
    ap.add_argument("--frames", type=int, default=60, help="frames per synth scene")
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
                    / "flowmotion-gate")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "trajectory_rules.md")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    jobs = (shared_sequences(args.shared) if args.shared.is_dir() else []) + synth_sequences(args.frames, args.cache)
    work = Path(tempfile.mkdtemp(prefix="flowmotion-rules-"))
    lines = ["| sequence | recorded | " + " | ".join(RULES) + " |", "|---" * (len(RULES) + 2) + "|"]
    try:
        measure(jobs, {}, work)
        for name, _, _, gt, _ in jobs:
            run = load(work / name.replace(":", "_"), gt)
            recorded = None if run is None else ate(run, run["speed"])
            if recorded is None:
                continue
            values = [ate(run, chain(run, rule)) for rule in RULES.values()]
            lines.append(f"| {name} | {100 * recorded:.2f} % | " + " | ".join(f"{100 * v:.2f}" for v in values) + " |")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    text = ["# Step-ratio rules replayed", "", f"`python benchmarks/trajectory_rules.py` ({machine}, "
            f"{time.strftime('%Y-%m-%d')}; synth scenes {args.frames} frames at 320×240). ATE after Sim(3) over the "
            "true path length (%), of trajectory.tum as recorded and of the same rows' steps chained under each "
            "rule (sequences with translation). What it says and why no rule replaced today's: "
            "[trajectory.md](trajectory.md#the-step-ratio-rule-replayed).", ""] + lines
    args.out.write_text("\n".join(text) + "\n")
    print("\n".join(lines))
    print(f"\n{len(jobs)} sequences in {time.perf_counter() - t0:.0f} s; written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
