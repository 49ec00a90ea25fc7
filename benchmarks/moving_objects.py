"""Is σ honest with a large independently moving object in view? The `ok` pairs' NEES on renders
of a street with a car-sized box (flowmotion.synth.EXTRA_SCENES) and on the moving_object scene.

    python benchmarks/moving_objects.py [--frames 60]

Each scene at 320×240 and 640×480, default settings, through the same per-pair NEES as
benchmarks/calibration.py (``sequence_row``). Writes docs/moving_objects.md.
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

from calibration import sequence_row  # noqa: E402
from flowmotion.pipeline import RunOptions  # noqa: E402
from flowmotion.synth import EXTRA_SCENES, render_scene, write_scene  # noqa: E402

SCENES = ("moving_object",) + EXTRA_SCENES
READING = """## Reading

The robust fit (MSAC, then the mixture model's weights) takes the car's flow out as outliers:
the inlier ratio falls to 0.65 while the car covers 35-38 % of the view, and the pairs' σ holds
(85-97 % inside, NEES 1.2-3.3) crossing or driving away. One pair does not: car_crossing at
640×480, the pair at frame 30 (the car over 36 % of the view, moving across it): `ok` at 7.2× the
median ω error, NEES 231. Its error is the moving object's pull on the fit through the samples
near its outline (DIS smooths the car's motion into the background there), which the residuals
do not show. A guard band tried by hand (the inliers within 24 px of the car's rejected samples
given no weight, re-estimated) made it worse over the clip (ω RMS 0.0050 → 0.0106 °/frame, 4
pairs above 5× instead of 1) and was not kept. At 640×480 the NEES medians (1.2-2.0) are below
χ²'s 2.37: σ is somewhat conservative there, as the calibration's κ² was fitted at 320×240.

The filer's own render with a car (57 % inside, NEES 4.8) and the phone clip are not in
../shared/data; these scenes are what can be re-run here."""
SIZES = ((320, 240), (640, 480))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--out", default=str(ROOT / "docs" / "moving_objects.md"))
    args = ap.parse_args()
    opts = RunOptions(recording=False, jobs=1)
    t0 = time.time()
    lines = ["# A large moving object in view (`benchmarks/moving_objects.py`)", "",
             f"`python benchmarks/moving_objects.py --frames {args.frames}` (TIME s; "
             f"{platform.processor() or platform.machine()}, Python {platform.python_version()}, "
             f"{time.strftime('%Y-%m-%d')}); default settings.", "",
             "Targets (issue 25, item 9): `ok` pairs 80–99.5 % inside their 95 % ellipsoid, median NEES 1.5–5 "
             "(χ², 3 dof: 2.37 when honest), none above 5 × the median ω error.", "",
             "| scene | size | pairs | `ok` | inside 95 % | NEES median | `ok` above 5 × median | ω median (°/frame) | "
             "heading: inside 95 %, NEES median (2 dof: 1.39) |", "|---|---|---|---|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        for scene in SCENES:
            for w, h in SIZES:
                clip = render_scene(scene, n_frames=args.frames, size=(w, h))
                paths = write_scene(clip, Path(tmp) / f"{scene}_{w}x{h}")
                row = sequence_row(f"{scene} {w}x{h}", paths["video"], paths["camera"], paths["groundtruth"], None, opts)
                hn = row["heading_nees"][np.isfinite(row["heading_nees"])]
                lines.append(f"| {scene} | {w}×{h} | {row['pairs']} | {row['ok_pairs']} | "
                             f"{100 * row['ok_inside_95']:.0f} % | {row['nees_median_ok']:.2f} | {row['ok_above_5x']} | "
                             f"{row['median_deg_per_frame']:.4f} | "
                             + (f"{100 * np.mean(hn <= 5.991464547107979):.0f} %, {np.median(hn):.2f}" if len(hn) else "–")
                             + " |")
                print(lines[-1], flush=True)
    lines[2] = lines[2].replace("TIME", f"{time.time() - t0:.0f}")
    lines += ["", READING]
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
