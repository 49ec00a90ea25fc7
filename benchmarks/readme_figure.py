"""The README's picture: flowmotion's omega on the shipped sample against ground truth.

    python benchmarks/readme_figure.py   # writes docs/sample_omega.png
"""

import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import flowmotion as fm  # noqa: E402
from flowmotion.io.camera import load_camera  # noqa: E402
from flowmotion.pipeline import RunOptions  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from sequences import evaluate  # noqa: E402


def main():
    sample = ROOT / "sample_data" / "corridor"
    out = Path(tempfile.mkdtemp()) / "run"
    fm.run(sample / "corridor.mp4", out, load_camera(sample / "camera.json"), RunOptions(recording=False))
    ew, ev, series, _ = evaluate(out, sample / "groundtruth.tum", None)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([s[0] for s in series])
    w = np.degrees(np.array([s[1] for s in series]))
    wg = np.degrees(np.array([s[2] for s in series]))
    fig, ax = plt.subplots(figsize=(8, 3.2))
    for k, (c, lab) in enumerate(zip(("tab:red", "tab:green", "tab:blue"), "xyz")):
        ax.plot(t, wg[:, k], color=c, lw=4, alpha=0.3, label=f"ω{lab} ground truth")
        ax.plot(t, w[:, k], ".", color=c, ms=4, label=f"ω{lab} flowmotion")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("camera angular velocity (°/s)")
    ax.set_title(f"sample_data/corridor: median error {np.median(ew):.3f}°/frame, heading {np.median(ev):.1f}°",
                 fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(ncol=3, fontsize=8)
    fig.tight_layout()
    fig.savefig(ROOT / "docs" / "sample_omega.png", dpi=90)
    print(f"median omega error {np.median(ew):.4f} deg/frame, heading {np.median(ev):.2f} deg")


if __name__ == "__main__":
    main()
