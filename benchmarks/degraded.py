"""Degraded footage: are `ok` and sigma still honest when the images are worse than any the
covariance was calibrated on? Every sequence of ../shared/data and the synth scenes, as they
are and degraded three ways (issue 25, item 8):

- ``gain6``: the grey levels times 6, clipped at 255 (an over-exposed, saturated clip);
- ``32x32``: frames resized to 32 x 32 pixels (``--resize 32x32 --rescale-camera``);
- ``dark2``: the grey levels times 0.02, rounded (a clip at 2 % brightness: 0-5 grey levels).

Per clip: the share of `ok` pairs inside their 95 % ellipsoid, their median NEES (chi-squared,
3 dof: 2.37 when honest), the `ok` pairs whose omega error is above 5x the *clean* clip's median,
and the share of pairs `ok` or `pure_rotation` (honesty is not hiding).

    python benchmarks/degraded.py [--frames 40] [--only tartanair_factory,synth:corridor]
    python benchmarks/degraded.py --degradations gain1.5,gain2,gain3,gain4,dark5,dark10,240x180,200x150,160x120 \
        --name degraded_sweep

Writes docs/degraded.md and docs/degraded.json (``--name``: other file names). Degradations:
``gainG`` (grey x G, clipped), ``darkP`` (grey x P %), ``WxH`` (resized, camera rescaled).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from calibration import CHI2_95_3DOF, sequence_row  # noqa: E402
from flowmotion.io.camera import load_camera  # noqa: E402
from flowmotion.io.video import SourceSpec, open_source  # noqa: E402
from flowmotion.pipeline import RunOptions  # noqa: E402
from sequences import collect_jobs  # noqa: E402

DEGRADATIONS = ("clean", "gain6", "32x32", "dark2")
NOTES = """
## Reading

What takes `ok` away (docs/conventions.md, "Uncertainty and status"), each from the sweeps in
[degraded_sweep.md](degraded_sweep.md):

- **Effective patches** (`N²/ΣK` of the samples under the 32-px kernel): a general motion over
  fewer than 10 is `uncertain`; below 3 no covariance is reported at all, and no model is stated
  either (`ok`, `planar` and `pure_rotation` become `uncertain`: the model tests count independent
  residuals as the covariance does; at 32×32 the corridor's pairs were `planar` at 24× its clean
  ω error). 32×32 has 1.1–1.3 patches (the sandwich's meat collapses, its scores sum to zero);
  most of `gain6` keeps 9–11.
- **Saturation**: more than 55 % of a frame's pixels at 255 → `uncertain`.
- **Grey levels**: a frame spanning fewer than 16 (0.5–99.5 percentiles) → `uncertain`
  (`dark2`: 2–5 levels).

What is not met, and why: KITTI 07 and TUM fr1/xyz miss the calibration clean. KITTI's NEES is
mostly its reference's ([reference_check.md](reference_check.md)): a clock offset of about 10 ms
against frame_times.txt, a body frame turned 0.4° about x against the camera's (the car's yaw
shows as a roll bias), and single frames' pitch errors (consecutive pairs' errors anticorrelated,
−0.5); no residual-based statistic of the flow sees those (a block jackknife with 64–128 px
blocks: NEES 36–68; split-half consistency: 2.5–3.0; wider kernels 64–256 px: 33–79; the
forward-backward error: 0.29 px against TartanAir's honest 0.43), as none could: they are not in
the images. TUM's ground truth is at nominal times. The synth drone's degraded pairs
that keep a wrong general fit of the ground plane (planar against general confusion) are
`uncertain` or `planar` here, not `ok`, but their ω is 0.5 °/frame off (90× clean).
"""
TARGET_INSIDE = (0.80, 0.995)
TARGET_NEES = (1.5, 5.0)
GENERAL = ("corridor", "moving_object", "fast_turn", "tartanair_factory", "kitti_07", "tum_fr1_xyz")


def degrade(image: np.ndarray, how: str) -> np.ndarray:
    """The grey image (uint8) degraded: ``gain6`` or ``dark2`` (``32x32`` is a resize)."""
    if how.startswith("gain"):  # gain6, gain1.5: the grey levels times the gain, clipped at 255
        return np.clip(np.rint(image.astype(np.float64) * float(how[4:])), 0, 255).astype(np.uint8)
    if how.startswith("dark"):  # dark2: 2 % brightness
        return np.rint(image.astype(np.float64) * float(how[4:]) / 100).astype(np.uint8)
    raise ValueError(how)


def write_degraded(video, camera, times, how: str, out: Path, n_frames: int) -> tuple[Path, list]:
    """A PNG folder of the first ``n_frames`` frames degraded, and their times (s)."""
    import cv2

    out.mkdir(parents=True, exist_ok=True)
    info, frames = open_source(video, SourceSpec(end=n_frames, timestamps=times, fallback_fps=load_camera(camera).fps))
    stamps = []
    for frame in frames:
        cv2.imwrite(str(out / f"{frame.index:06d}.png"), degrade(frame.gray, how))
        stamps.append(frame.time)
    return out, stamps


def summarize(row: dict, clean_median: float) -> dict:
    status, nees = row["status"], row["nees"]
    ok = (status == "ok") & np.isfinite(nees)
    errors = row["errors"]
    above = int(np.sum((status == "ok") & np.isfinite(errors) & (errors > 5 * clean_median))) \
        if np.isfinite(clean_median) else 0
    kept = float(np.mean(np.isin(status, ("ok", "pure_rotation")))) if len(status) else float("nan")
    return {"pairs": row["pairs"], "ok": int((status == "ok").sum()),
            "ok_inside_95": float(np.mean(nees[ok] <= CHI2_95_3DOF)) if ok.any() else None,
            "nees_median_ok": float(np.median(nees[ok])) if ok.any() else None,
            "median_deg_per_frame": row["median_deg_per_frame"],
            "ok_above_5x_clean": above, "ok_or_pure_rotation": kept,
            "by_status": {s: n for s, (n, _) in row["by_status"].items()}}


def meets(cell: dict, general: bool) -> bool:
    inside, nees = cell["ok_inside_95"], cell["nees_median_ok"]
    calibrated = inside is None or (TARGET_INSIDE[0] <= inside <= TARGET_INSIDE[1]
                                    and TARGET_NEES[0] <= nees <= TARGET_NEES[1])
    return calibrated and cell["ok_above_5x_clean"] == 0 and (not general or cell["ok_or_pure_rotation"] >= 0.6)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--only", default="", help="comma-separated clip names (default: all)")
    ap.add_argument("--degradations", default=",".join(DEGRADATIONS[1:]),
                    help="comma-separated: gainG, darkP, WxH (the clean clip is always run)")
    ap.add_argument("--name", default="degraded", help="docs/NAME.md and docs/NAME.json")
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    args = ap.parse_args()
    kinds = ("clean",) + tuple(d for d in args.degradations.split(",") if d)
    only = {s for s in args.only.split(",") if s}
    t0 = time.time()
    table = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for name, video, cam, gt, times in collect_jobs(args.shared, args.frames, work):
            if only and name not in only:
                continue
            base = RunOptions(recording=False, jobs=1, end=args.frames)
            cells = {}
            for how in kinds:
                if how == "clean":
                    row = sequence_row(name, video, cam, gt, times, base)
                elif "x" in how:
                    size = tuple(int(v) for v in how.split("x"))
                    row = sequence_row(name, video, cam, gt, times,
                                       RunOptions(**{**base.__dict__, "resize": size, "rescale_camera": True}))
                else:
                    folder, stamps = write_degraded(video, cam, times, how, work / "degraded" / name.replace(":", "_") / how,
                                                    args.frames)
                    row = sequence_row(name, folder, cam, gt, stamps, RunOptions(**{**base.__dict__, "end": None}))
                cells[how] = row
            clean_median = cells["clean"]["median_deg_per_frame"]
            table[name] = {how: summarize(row, clean_median) for how, row in cells.items()}
            for how, cell in table[name].items():
                print(f"{name:24s} {how:6s} ok {cell['ok']:3d}/{cell['pairs']:3d} inside "
                      f"{cell['ok_inside_95'] if cell['ok_inside_95'] is None else round(100 * cell['ok_inside_95'])} % "
                      f"NEES {cell['nees_median_ok'] if cell['nees_median_ok'] is None else round(cell['nees_median_ok'], 1)} "
                      f"above5x {cell['ok_above_5x_clean']} kept {100 * cell['ok_or_pure_rotation']:.0f} % "
                      f"median {cell['median_deg_per_frame']:.4f}", flush=True)
    elapsed = time.time() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.name}.json").write_text(json.dumps(table, indent=1))
    lines = ["# Degraded footage: `ok` and σ on images worse than the calibration's", "",
             f"`python benchmarks/degraded.py --frames {args.frames} --degradations {','.join(kinds[1:])}"
             + (f" --name {args.name}" if args.name != "degraded" else "") + f"` ({elapsed:.0f} s; "
             f"{platform.processor() or platform.machine()}, Python {platform.python_version()}, "
             f"{time.strftime('%Y-%m-%d')}). Default settings; the first {args.frames} frames of every "
             "sequence of ../shared/data and of every synth scene (320×240), as they are and degraded: `gainG` "
             "(grey × G, clipped at 255: `gain6` saturates), `WxH` (resized, the camera rescaled), `darkP` (grey × "
             "P %: `dark2` is 2 % brightness, 0–5 grey levels).", "",
             "Per cell: `ok` pairs inside their 95 % ellipsoid, their median NEES (χ², 3 dof: 2.37 when honest), "
             "`ok` pairs above 5 × the clean clip's median ω error, the share of pairs `ok` or `pure_rotation`, and "
             "the ω median (°/frame, pairs with an ω). Targets (issue 25, item 8): 80–99.5 % inside, NEES 1.5–5, "
             "none above 5 ×, general scenes ≥ 60 % `ok` or `pure_rotation` (clean clips: a degraded one loses evidence "
             "by design, and `uncertain` is its honest status); ✗ marks a cell that misses one.", "",
             "| clip | " + " | ".join(kinds) + " |", "|---|" + "---|" * len(kinds)]
    for name, cells in table.items():
        general = name.split(":")[-1] in GENERAL
        out = []
        for how in kinds:
            c = cells[how]
            inside = "–" if c["ok_inside_95"] is None else f"{100 * c['ok_inside_95']:.0f} %"
            nees = "–" if c["nees_median_ok"] is None else f"{c['nees_median_ok']:.1f}"
            out.append(f"{'' if meets(c, general and how == 'clean') else '✗ '}ok {c['ok']}/{c['pairs']}: {inside}, {nees}; "
                       f">5×: {c['ok_above_5x_clean']}; kept {100 * c['ok_or_pure_rotation']:.0f} %; "
                       f"{c['median_deg_per_frame']:.4f}")
        lines.append(f"| {name} | " + " | ".join(out) + " |")
    if args.name == "degraded":
        lines += ["", NOTES.strip()]
    (args.out / f"{args.name}.md").write_text("\n".join(lines) + "\n")
    print(f"-> {args.out / (args.name + '.md')} ({elapsed:.0f} s)")


if __name__ == "__main__":
    main()
