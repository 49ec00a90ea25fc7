"""A run's trajectory numbers against its ground truth (docs/trajectory.md explains each): the
ATE after Sim(3) alignment as a share of the path, of trajectory.tum, of the constant-speed
trajectory the same rows give and of the bound with the true step lengths; the step ratios'
errors and their sigmas. Used by benchmarks/trajectory_scale.py and benchmarks/accuracy_gate.py
(a module of its own, so that neither imports the other)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

GENERAL = ("ok", "uncertain", "ambiguous")


def integrate_positions(omega, v, dt, steps):
    """Positions (N + 1, 3) from per-pair omega (rad/s), unit headings and step lengths."""
    from flowmotion.core.trajectory import integrate_step

    R, t = np.eye(3), np.zeros(3)
    out = [t]
    for w, h, d, s in zip(omega, v, dt, steps):
        R, t = integrate_step(R, t, w, h, d, s / d)
        out.append(t)
    return np.array(out)


def trajectory_statistics(run_dir: Path, gt_path: Path) -> dict | None:
    """The numbers above for one run (ground-truth line k = frame k); None without translation."""
    from flowmotion.core.evaluation import absolute_trajectory_error, reference_rows, step_lengths, step_ratio_errors
    from flowmotion.io.writers import read_tum

    rows = list(csv.DictReader(open(run_dir / "motion.csv")))
    est = read_tum(run_dir / "trajectory.tum")[:, 1:4]
    gt_all = read_tum(gt_path)[:, 1:4]
    frames = np.array([int(r["frame"]) for r in rows] + [int(rows[-1]["frame"]) + 1])
    if frames[-1] >= len(gt_all) or len(est) != len(frames):
        return None
    gt = gt_all[frames]
    gt_steps = step_lengths(gt)
    path = float(gt_steps.sum())
    if path < 1e-6 or np.median(gt_steps) < 1e-6:
        return None
    omega = np.array([[float(r[c]) for c in ("wx", "wy", "wz")] for r in rows])
    v = np.array([[float(r[c]) for c in ("vx", "vy", "vz")] for r in rows])
    dt = np.array([float(r["dt"]) for r in rows])
    status = np.array([r["status"] for r in rows])
    source = np.array([r["scale_source"] for r in rows])

    def ate(positions):
        return absolute_trajectory_error(positions, gt, with_scale=True)["rmse"] / path

    constant = integrate_positions(np.where(np.isfinite(omega), omega, np.nan), v, dt, dt)  # unit speed
    bound = integrate_positions(omega, v, dt, gt_steps)
    reference = reference_rows([int(r["frame"]) for r in rows], [int(r["scale_reference"]) for r in rows])
    errors = step_ratio_errors(step_lengths(est), gt_steps, reference)
    measured = errors[(source[1:] == "ratio")]
    measured = measured[np.isfinite(measured)]
    # sigma's honesty: the measured ratio (also where not used) against the truth, in its sigmas
    ratio = np.array([float(r["scale_ratio"]) for r in rows])[1:]
    sigma = np.array([float(r["scale_ratio_sigma"]) for r in rows])[1:]
    ref_steps = gt_steps[np.where(reference[1:] >= 0, reference[1:], np.arange(len(rows) - 1))]
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.log(ratio / (gt_steps[1:] / ref_steps)) / sigma
    used_z = z[(source[1:] == "ratio") & np.isfinite(z)]
    general = np.isin(status, GENERAL)
    gt_ratio = gt_steps[1:] / gt_steps[:-1]
    return {"pairs": len(rows), "path_length": path, "ate_path": ate(est), "ate_path_constant_speed": ate(constant),
            "ate_path_true_steps": ate(bound),
            "ratio_error_median_abs": float(np.median(np.abs(measured))) if len(measured) else None,
            "ratio_error_mean": float(np.mean(measured)) if len(measured) else None, "ratios": int(len(measured)),
            "ratio_share_of_general": float(np.mean(source[general] == "ratio")) if general.any() else None,
            "general_pairs": int(general.sum()),
            "ratio_within_1_sigma": float(np.mean(np.abs(used_z) <= 1)) if len(used_z) else None,
            "ratio_within_2_sigma": float(np.mean(np.abs(used_z) <= 2)) if len(used_z) else None,
            "sources": {k: int(np.sum(source == k)) for k in sorted(set(source.tolist()))},
            "gt_ratio_range": [float(np.min(gt_ratio)), float(np.max(gt_ratio))],
            "speed": [float(r["speed"]) for r in rows], "gt_step": gt_steps.tolist(), "dt": dt.tolist()}
