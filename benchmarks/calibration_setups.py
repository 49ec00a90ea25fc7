"""Does the covariance's calibration carry over to other cameras? The synth scenes under frame
rates and fields of view that the fit (benchmarks/calibration.py: 320x240, 30 fps, 70 deg) did
not see: per scene and setup, the share of pairs with a covariance whose 95 % ellipsoid holds the
truth, and their median normalized squared error (chi-squared, 3 dof: 95 %, 2.37).

    python benchmarks/calibration_setups.py [--frames 25]

Writes docs/calibration_setups.md.
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from calibration import CHI2_95_3DOF, pairs_of  # noqa: E402
from flowmotion.core.lie import log_so3  # noqa: E402
from flowmotion.core.trajectory import rotation_from_quaternion  # noqa: E402
from flowmotion.flow import flow_error_model  # noqa: E402
from flowmotion.io.camera import load_camera  # noqa: E402
from flowmotion.io.writers import read_tum  # noqa: E402
from flowmotion.pipeline import RunOptions  # noqa: E402
from flowmotion.synth import render_scene, write_scene  # noqa: E402

SETUPS = ((30.0, 70.0), (120.0, 70.0), (30.0, 40.0), (15.0, 100.0))  # (fps, horizontal field of view deg)
SCENES = ("corridor", "pan", "moving_object", "drone", "fast_turn", "rotation_planes")


def nees_of(paths) -> tuple[np.ndarray, dict]:
    camera = load_camera(paths["camera"])
    gt = read_tum(paths["groundtruth"])
    nees, statuses = [], {}
    for m, est in pairs_of(paths["video"], camera, None, RunOptions(recording=False, jobs=1)):
        statuses[str(est.status)] = statuses.get(str(est.status), 0) + 1
        b = m.next_index
        if b >= len(gt) or not est.ok or est.covariance is None:
            continue
        a = m.first_image_index
        truth = log_so3(rotation_from_quaternion(gt[a, 4:8]).T @ rotation_from_quaternion(gt[b, 4:8])) / m.interval
        e = est.omega - truth
        S = est.covariance[:3, :3]
        if np.all(np.isfinite(S)):
            nees.append(float(e @ np.linalg.solve(S, e)))
    return np.array(nees), statuses


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=25)
    ap.add_argument("--out", default=str(ROOT / "docs" / "calibration_setups.md"))
    args = ap.parse_args()
    t0 = time.time()
    table = {}
    with tempfile.TemporaryDirectory() as tmp:
        for fps, hfov in SETUPS:
            for scene in SCENES:
                clip = render_scene(scene, n_frames=args.frames, size=(320, 240), fps=fps, hfov_deg=hfov)
                nees, statuses = nees_of(write_scene(clip, Path(tmp) / f"{scene}_{fps:g}_{hfov:g}"))
                cell = (f"{100 * np.mean(nees <= CHI2_95_3DOF):.0f} %, {np.median(nees):.1f}" if len(nees) else "–")
                table[(fps, hfov, scene)] = cell + " (" + ", ".join(f"{k} {v}" for k, v in sorted(statuses.items())) + ")"
                print(f"{fps:g} fps {hfov:g} deg {scene}: {table[(fps, hfov, scene)]}", flush=True)
    model = flow_error_model("dis-medium")
    lines = ["# Calibration on setups the fit did not see", "",
             f"`python benchmarks/calibration_setups.py --frames {args.frames}` ({time.time() - t0:.0f} s; "
             f"{platform.processor() or platform.machine()}, Python {platform.python_version()}, "
             f"{time.strftime('%Y-%m-%d')}). DIS medium's error model as shipped (kernel {model.correlation_px:g} px, "
             f"κ² {model.inflation:g}, fitted at 30 fps and 70°: [calibration.md](calibration.md)); synth scenes at "
             f"320×240, {args.frames} frames. Per cell: share of the pairs with a covariance inside their 95 % "
             "ellipsoid, median NEES (honest: 95 %, 2.37), and the statuses.", "",
             "| fps, field of view | " + " | ".join(SCENES) + " |", "|---" * (len(SCENES) + 1) + "|"]
    for fps, hfov in SETUPS:
        lines.append(f"| {fps:g} fps, {hfov:g}° | " + " | ".join(table[(fps, hfov, s)] for s in SCENES) + " |")
    lines += ["", READING]
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


READING = """## Reading

The calibration carries over to a wider lens and a lower rate (100°, 15 fps), not to a high rate
or a narrow lens. At 120 fps the motion per frame is a quarter of the fit's while the flow's own
error is not (a floor of DIS's precision, smooth over the image): the translating scenes hold
their truth in 40–55 % of their ellipsoids. Through a 40° lens a smooth flow error looks far more
like motion (rotation and translation are confounded in a narrow field of view) and the fast turn
moves the image by 48 px per frame, beyond what DIS follows (some pairs are `degenerate`: the
flow does not explain the images). An added precision-floor term (a smooth error field of fixed
size in pixels, its covariance through the fit) was measured and not kept: no single size and
correlation length brought the setups together. A calibration per camera, from a clip with
ground truth (benchmarks/calibration.py on it), is what these setups need.
"""


if __name__ == "__main__":
    main()
