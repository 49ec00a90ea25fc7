"""Which flow method by default: accuracy and speed of every OpenCV method flowmotion offers.

    python benchmarks/flow_methods.py   # writes docs/flow_methods.md

Each method runs the full pipeline (default settings otherwise) on synth corridor and
fast_turn (20 frames, 320x240) and, where ../shared/data exists, on the first 12 frames of
tartanair_factory (640x480). Reported: median omega error (deg/frame), translation-direction
error, and frames per second of the whole run, all measured in this one run.
"""

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
import flowmotion as fm  # noqa: E402
from flowmotion.flow import FLOW_METHODS  # noqa: E402
from flowmotion.io.camera import load_camera  # noqa: E402
from flowmotion.pipeline import RunOptions  # noqa: E402
from flowmotion.synth import render_scene, write_scene  # noqa: E402
from sequences import evaluate  # noqa: E402


def main():
    work = Path(tempfile.mkdtemp())
    jobs = []
    for scene in ("corridor", "fast_turn"):
        p = write_scene(render_scene(scene, n_frames=20), work / scene)
        jobs.append((f"synth:{scene}", Path(p["video"]), Path(p["camera"]), Path(p["groundtruth"]), None))
    shared = ROOT.parent / "shared" / "data" / "tartanair_factory"
    if shared.is_dir():
        jobs.append(("tartanair (12 frames)", shared / "frames_000-099.mkv", shared / "camera.json",
                     shared / "groundtruth.tum", 12))
    rows = []
    for method in FLOW_METHODS:
        cells = []
        for name, video, cam, gt, end in jobs:
            if method == "tvl1" and name != jobs[0][0]:
                cells.append("not run (about 0.1 fps)")
                continue
            out = work / "runs" / f"{method}-{name.split(':')[-1].split()[0]}"
            t0 = time.perf_counter()
            try:
                fm.run(video, out, load_camera(cam), RunOptions(flow=method, recording=False, end=end))
            except Exception as exc:  # noqa: BLE001
                cells.append(f"failed: {type(exc).__name__}")
                continue
            elapsed = time.perf_counter() - t0
            ew, ev, _, statuses = evaluate(out, gt, None)
            none = float(np.mean(~np.isfinite(ew)))
            cells.append(f"{np.nanmedian(ew):.4f} / {np.median(ev) if len(ev) else float('nan'):.1f}° / "
                         f"{len(statuses) / elapsed:.1f} fps" + (f" ({100 * none:.0f} % no ω)" if none else ""))
        rows.append((method, cells))
        print(method, cells, flush=True)
    lines = ["# Flow methods: accuracy and speed", "",
             "Command: `python benchmarks/flow_methods.py`. Each cell: median ω error (°/frame) / median "
             "translation-direction error / frames per second of the whole pipeline (flow, 2000 samples, "
             "ego-motion, 16 region fits, writing), one run on this machine; TV-L1 runs at about 0.1 fps on "
             "640×480 and was run on the first scene only. dis-medium is the default: of the methods as fast "
             "as the rest of the pipeline it is the most accurate on the real sequence and close to the best "
             "on the synthetic ones. dis-fine (the medium preset down to full resolution) is the accuracy "
             "option: it more than halves the ω error on the corridor and cuts TartanAir's by a quarter at "
             "1.5-2x the time per frame. DeepFlow and dense RLOF are more accurate on some sequences at a "
             "tenth of the speed. The fast turn's numbers include the second, derotated flow pass "
             "(`--prewarp auto`, the default).", "",
             "| method | " + " | ".join(j[0] for j in jobs) + " |", "|---|" + "---|" * len(jobs)]
    for method, cells in rows:
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    lines.append("")
    (ROOT / "docs" / "flow_methods.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
