"""Ego-motion benchmark: Ma-Kosecka-Sastry's Section 3 setup and beyond.

Writes docs/egomotion.md and docs/egomotion_*.png. Every number in one run, on the
same flows for every method (paired comparisons). Usage:

    python benchmarks/egomotion.py            # full run (500 trials per setting)
    python benchmarks/egomotion.py --trials 50 --out /tmp/bench   # quick look

Methods: the four-step linear algorithm (``egomotion_linear``), flowmotion's default
(``estimate_egomotion``), Heeger-Jepson's subspace method, and OpenCV's five-point
USAC_MAGSAC + recoverPose on ``x`` and ``x + u``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, as the speed target says
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import flowmotion as fm  # noqa: E402

WIDTH = 512
FOV_DEG = 60.0
FOCAL_PX = WIDTH / 2 / np.tan(np.radians(FOV_DEG / 2))  # 443.4 px
HALF = np.tan(np.radians(FOV_DEG / 2))
AXES = {"X": np.array([1.0, 0, 0]), "Y": np.array([0, 1.0, 0]), "Z": np.array([0, 0, 1.0])}
METHODS = ("linear", "flowmotion", "heeger_jepson", "opencv")


# ----------------------------------------------------------------------------- scenes
def scene(rng, n=50, noise_px=0.0, rot_axis="X", trans_axis="Y", ratio=1.0, deg_per_frame=1.0,
          depth=(100.0, 400.0), planar=False, pure_rotation=False):
    """One trial of the paper's setup; returns normalized x, flow u (per frame), camera omega, v.

    The camera rotates by ``deg_per_frame`` about ``rot_axis`` and translates along
    ``trans_axis`` with the translational flow of the cloud's middle point equal to
    ``ratio`` times its rotational flow (Ma et al., Section 3.1).
    """
    omega = np.radians(deg_per_frame) * AXES[rot_axis]
    z_mid = 0.5 * (depth[0] + depth[1])
    speed = 0.0 if pure_rotation else ratio * np.radians(deg_per_frame) * z_mid
    V = speed * AXES[trans_axis]
    x = rng.uniform(-HALF, HALF, (n, 2))
    if planar:
        normal = np.array([0.3, -0.2, 1.0])  # plane n . X = z_mid
        Z = z_mid / (normal[0] * x[:, 0] + normal[1] * x[:, 1] + normal[2])
    else:
        Z = rng.uniform(*depth, n)
    X = np.column_stack([x * Z[:, None], Z])
    Xdot = -np.cross(omega, X) - V  # static scene, camera motion (omega, V)
    u = (Xdot[:, :2] - x * Xdot[:, 2:3]) / Z[:, None]
    u = u + rng.normal(size=u.shape) * noise_px / FOCAL_PX
    return x, u, omega, V


def displacement_scene(rng, n, noise_px, deg_per_frame, ratio=1.0, depth=(100.0, 400.0)):
    """Finite inter-frame displacements: rotation about a random axis, translation along Y."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    rotvec = np.radians(deg_per_frame) * axis
    z_mid = 0.5 * (depth[0] + depth[1])
    t = ratio * np.radians(deg_per_frame) * z_mid * np.array([0.0, 1.0, 0.0])
    x = rng.uniform(-HALF, HALF, (n, 2))
    Z = rng.uniform(*depth, n)
    X = np.column_stack([x * Z[:, None], Z])
    Rc = Rotation.from_rotvec(rotvec).as_matrix()
    X2 = (X - t) @ Rc
    x2 = X2[:, :2] / X2[:, 2:3] + rng.normal(size=x.shape) * noise_px / FOCAL_PX
    return x, x2 - x, rotvec, t


def run_method(name, x, u, dt=None):
    if name == "linear":
        return fm.egomotion_linear(x, u)
    if name == "flowmotion":
        return fm.estimate_egomotion(x, u, focal_px=FOCAL_PX, dt=dt)
    if name == "heeger_jepson":
        return fm.egomotion_heeger_jepson(x, u)
    if name == "opencv":
        return fm.egomotion_opencv(x, u, focal_px=FOCAL_PX, threshold_px=2.0)
    raise ValueError(name)


# ----------------------------------------------------------------------------- statistics
def angle(a, b):
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    c = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def stats(omegas, vs, omega_true, v_true):
    """Paper's bias/sensitivity (degrees) plus median errors."""
    omegas = np.asarray(omegas)
    vs = np.asarray(vs)
    ok_w = np.all(np.isfinite(omegas), axis=1)
    ok_v = np.all(np.isfinite(vs), axis=1)
    out = {}
    if ok_w.any():
        W = omegas[ok_w]
        mean_w = W.mean(axis=0)
        out["rot_bias"] = float(angle(mean_w, omega_true))
        out["rot_sens"] = float(np.std(angle(W, mean_w[None])))
        out["rot_err_med"] = float(np.degrees(np.median(np.linalg.norm(W - omega_true, axis=1))))
        out["rot_err_mean"] = float(np.degrees(np.mean(np.linalg.norm(W - omega_true, axis=1))))
    if ok_v.any() and np.linalg.norm(v_true) > 0:
        Vv = vs[ok_v]
        mean_v = Vv.mean(axis=0)
        out["trans_bias"] = float(angle(mean_v, v_true))
        out["trans_sens"] = float(np.std(angle(Vv, mean_v[None])))
        out["trans_err_med"] = float(np.median(angle(Vv, v_true[None])))
        out["sign_flips"] = float(np.mean(angle(Vv, v_true[None]) > 90))
    out["no_answer"] = float(np.mean(~ok_w))
    return out


def trials(rng, n_trials, methods, **kw):
    res = {m: {"omega": [], "v": [], "status": []} for m in methods}
    truth = None
    for _ in range(n_trials):
        x, u, omega, V = scene(rng, **kw)
        truth = (omega, V / np.linalg.norm(V) if np.linalg.norm(V) > 0 else V)
        for m in methods:
            e = run_method(m, x, u)
            res[m]["omega"].append(e.omega if e.ok else np.full(3, np.nan))
            res[m]["v"].append(e.v)
            res[m]["status"].append(e.status)
    return res, truth


# ----------------------------------------------------------------------------- experiments
def exp_noise_free(rng):
    rows = []
    for m in ("linear", "flowmotion"):
        worst_w, worst_v, flips = 0.0, 0.0, 0
        for ratio in (1.0, 5.0):
            for _ in range(50):
                x, u, omega, V = scene(rng, ratio=ratio)
                e = run_method(m, x, u)
                worst_w = max(worst_w, np.linalg.norm(e.omega - omega) / np.linalg.norm(omega))
                a = angle(e.v, V)
                worst_v = max(worst_v, a)
                flips += a > 90
        rows.append((m, worst_w, worst_v, flips))
    return rows


def exp_noise(rng, n_trials):
    noise = [0.0, 0.3, 0.6, 0.9, 1.2, 1.5]
    out = {}
    for ratio in (1.0, 5.0):
        for s in noise:
            res, (w, v) = trials(rng, n_trials, METHODS, noise_px=s, ratio=ratio)
            out[(ratio, s)] = {m: stats(res[m]["omega"], res[m]["v"], w, v) for m in METHODS}
    return noise, out


def exp_axes(rng, n_trials):
    out = {}
    for ta in "XYZ":
        for ra in "XYZ":
            res, (w, v) = trials(rng, n_trials, METHODS, noise_px=0.9, rot_axis=ra, trans_axis=ta)
            out[f"{ta}-{ra}"] = {m: stats(res[m]["omega"], res[m]["v"], w, v) for m in METHODS}
    return out


def exp_normalized(rng, n_trials):
    """Fig. 6: 500 points, rotation and translation along Z, ratio 1."""
    from flowmotion.core.epipolar import to_rays

    noise = [0.3, 0.6, 0.9, 1.2, 1.5]
    out = {}
    for s in noise:
        lin, nrm, ours = [], [], []
        for _ in range(n_trials):
            x, u, omega, V = scene(rng, n=500, noise_px=s, rot_axis="Z", trans_axis="Z")
            lin.append(fm.egomotion_linear(x, u).v)
            # The paper's experiment: the linear system with rows normalized by the true
            # translation's |e3^ v^ q|, i.e. eq. (75) weights with v known.
            q, uu = to_rays(x, u)
            v_scene = -V / np.linalg.norm(V)
            d = np.linalg.norm(np.cross(v_scene, q)[:, :2], axis=1)
            nrm.append(fm.egomotion_linear(x, u, weights=1.0 / np.maximum(d, 1e-12) ** 2).v)
            ours.append(fm.estimate_egomotion(x, u, focal_px=FOCAL_PX).v)
        vt = V / np.linalg.norm(V)
        out[s] = {"unnormalized": stats(np.zeros((len(lin), 3)) + 1, lin, np.ones(3), vt)["trans_bias"],
                  "normalized (true v)": stats(np.zeros((len(nrm), 3)) + 1, nrm, np.ones(3), vt)["trans_bias"],
                  "flowmotion (75) refined": stats(np.zeros((len(ours), 3)) + 1, ours, np.ones(3), vt)["trans_bias"]}
    return noise, out


def exp_depth_variation(rng, n_trials):
    cs = [2.5, 3.0, 3.5, 4.0]
    out = {}
    for s in (0.3, 0.6, 0.9):
        for c in cs:
            res, (w, v) = trials(rng, n_trials, ("linear", "flowmotion"), n=200, noise_px=s, rot_axis="Z",
                                 trans_axis="X", depth=(100.0, 100.0 * (1 + c)))
            out[(s, c)] = {m: stats(res[m]["omega"], res[m]["v"], w, v) for m in ("linear", "flowmotion")}
    return cs, out


def exp_v0_vstar(rng, n_trials):
    noise = [0.3, 0.6, 0.9, 1.2, 1.5]
    out = {}
    for s in noise:
        v0s, vss = [], []
        for _ in range(n_trials):
            x, u, omega, V = scene(rng, noise_px=s, rot_axis="X", trans_axis="X", ratio=5.0)
            e = fm.egomotion_linear(x, u)
            v0s.append(e.v)
            vss.append(e.diagnostics.get("v_star", np.full(3, np.nan)))
        vt = V / np.linalg.norm(V)
        a = stats(np.ones((len(v0s), 3)), v0s, np.ones(3), vt)
        b = stats(np.ones((len(vss), 3)), vss, np.ones(3), vt)
        out[s] = {"v0 bias": a["trans_bias"], "v0 sens": a["trans_sens"],
                  "v* bias": b["trans_bias"], "v* sens": b["trans_sens"]}
    return noise, out


def exp_outliers(rng, n_trials):
    fractions = [0.0, 0.1, 0.2, 0.3, 0.4]
    out = {}
    for frac in fractions:
        errs = {m: [] for m in ("linear", "flowmotion", "opencv")}
        for _ in range(n_trials):
            n_in = 50
            n_out = int(round(n_in * frac / (1 - frac)))
            x, u, omega, V = scene(rng, n=n_in + n_out, noise_px=0.9)
            if n_out:
                idx = rng.choice(n_in + n_out, n_out, replace=False)
                u[idx] = rng.uniform(-1, 1, (n_out, 2)) * np.abs(u).max()
            for m in errs:
                e = run_method(m, x, u)
                errs[m].append(np.degrees(np.linalg.norm(e.omega - omega)) if e.ok else np.nan)
        out[frac] = {m: float(np.nanmedian(v)) for m, v in errs.items()}
    return fractions, out


def exp_special(rng, n_trials):
    """Pure rotation and a planar scene at 0.3 px, with the general scene for reference."""
    res = {}
    for kind in ("general", "pure_rotation", "planar"):
        errs, flagged, v_nan = [], 0, 0
        for _ in range(n_trials):
            x, u, omega, V = scene(rng, noise_px=0.3, planar=kind == "planar", pure_rotation=kind == "pure_rotation")
            e = fm.estimate_egomotion(x, u, focal_px=FOCAL_PX)
            cands = [e, *e.alternatives] if e.ok else []
            err = min((np.degrees(np.linalg.norm(c.omega - omega)) for c in cands), default=np.nan)
            errs.append(err)
            flagged += e.status == ("ok" if kind == "general" else kind)
            v_nan += bool(np.all(np.isnan(e.v)))
        res[kind] = {"rot_err_med": float(np.nanmedian(errs)), "flagged": flagged / n_trials,
                     "v_nan": v_nan / n_trials}
    return res


def exp_large_rotation(rng, n_trials):
    degs = [1, 2, 4, 6, 8]
    out = {}
    for deg in degs:
        errs = {"flowmotion (dt)": [], "flowmotion (first order)": [], "opencv": [], "linear": []}
        terr = {k: [] for k in errs}
        for _ in range(n_trials):
            x, d, rotvec, t = displacement_scene(rng, 50, 0.3, deg)
            ests = {"flowmotion (dt)": fm.estimate_egomotion(x, d, focal_px=FOCAL_PX, dt=1.0),
                    "flowmotion (first order)": fm.estimate_egomotion(x, d, focal_px=FOCAL_PX),
                    "opencv": run_method("opencv", x, d), "linear": fm.egomotion_linear(x, d)}
            for k, e in ests.items():
                errs[k].append(np.degrees(np.linalg.norm(e.omega - rotvec)) if e.ok else np.nan)
                terr[k].append(float(angle(e.v, t)) if np.all(np.isfinite(e.v)) else np.nan)
        out[deg] = {k: (float(np.nanmedian(errs[k])), float(np.nanmedian(terr[k]))) for k in errs}
    return degs, out


def exp_speed(rng, repeats=40):
    x, u, omega, V = scene(rng, n=2000, noise_px=0.9)
    out = {}
    for m in METHODS:
        run_method(m, x, u)
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            run_method(m, x, u)
            ts.append(time.perf_counter() - t0)
        out[m] = 1e3 * float(np.median(ts))
    return out


# ----------------------------------------------------------------------------- report
def fmt(v, digits=3):
    return "—" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{digits}f}"


def plot_noise(noise, res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 4, figsize=(16, 7))
    for row, ratio in enumerate((1.0, 5.0)):
        for col, key in enumerate(("trans_bias", "trans_sens", "rot_bias", "rot_err_med")):
            ax = axes[row, col]
            for m in METHODS:
                ax.plot(noise, [res[(ratio, s)][m].get(key, np.nan) for s in noise], "o-", label=m)
            ax.set_title(f"{key.replace('_', ' ')} (T/R = {ratio:g})")
            ax.set_xlabel("flow noise (px)")
            ax.set_ylabel("degrees" + (" per frame" if key == "rot_err_med" else ""))
            ax.grid(alpha=0.3)
    axes[0, 0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_lines(xs, series, xlabel, ylabel, title, path, logy=False):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, ys in series.items():
        ax.plot(xs, ys, "o-", label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if logy:
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import cv2
    import scipy

    return (f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}, "
            f"scipy {scipy.__version__}, OpenCV {cv2.__version__}; OMP/OPENBLAS threads = 1")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=500)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs")
    ap.add_argument("--seed", type=int, default=2026)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    n = args.trials
    t_start = time.time()

    exact = exp_noise_free(rng)
    noise, res = exp_noise(rng, n)
    axes = exp_axes(rng, n)
    nnoise, normalized = exp_normalized(rng, max(n // 10, 10))
    cs, depthvar = exp_depth_variation(rng, n)
    vnoise, v0v = exp_v0_vstar(rng, max(n * 2 // 5, 20))
    fracs, outl = exp_outliers(rng, n)
    special = exp_special(rng, n)
    degs, large = exp_large_rotation(rng, max(n // 2, 20))
    speed = exp_speed(rng)
    elapsed = time.time() - t_start

    plot_noise(noise, res, args.out / "egomotion_noise.png")
    plot_lines(fracs, {m: [outl[f][m] for f in fracs] for m in ("linear", "flowmotion", "opencv")},
               "outlier fraction", "median rotation error (deg/frame)", "Outliers (50 inliers, 0.9 px)",
               args.out / "egomotion_outliers.png", logy=True)
    plot_lines(degs, {k: [large[d][k][0] for d in degs] for k in large[degs[0]]}, "rotation (deg/frame)",
               "median rotation error (deg/frame)", "Finite displacements, 0.3 px",
               args.out / "egomotion_large_rotation.png", logy=True)

    base = res[(1.0, 0.9)]
    lines = [
        "# Ego-motion benchmark",
        "",
        f"Command: `python benchmarks/egomotion.py --trials {n}` (seed {args.seed}); {elapsed:.0f} s.",
        f"Machine: {machine()}.",
        "",
        "Setup (Ma, Košecká, Sastry, Section 3): 512×512 image, 60° field of view (f = "
        f"{FOCAL_PX:.1f} px), 50 points with depths uniform in [100, 400] focal lengths, Gaussian flow "
        "noise in pixels, camera rotating 1°/frame about X and translating along Y, translational/rotational "
        "flow ratio 1 or 5 at the cloud's middle point; flows are instantaneous (per frame) unless said. "
        f"{n} trials per setting; every method sees the same flows. Errors are of the camera's motion: "
        "rotation error = |ω̂ − ω| in degrees per frame; translation error = angle between directions. "
        "Bias and sensitivity as in the paper: angle between the mean estimate and the truth, and the "
        "spread of the angles between each estimate and the mean (degrees).",
        "",
        "Methods: `linear` = `egomotion_linear` (the four-step algorithm), `flowmotion` = "
        "`estimate_egomotion` (default settings but `focal_px`), `heeger_jepson` = "
        "`egomotion_heeger_jepson`, `opencv` = `egomotion_opencv` (findEssentialMat USAC_MAGSAC, 2 px, "
        "+ recoverPose on x and x + u).",
        "",
        "## Targets",
        "",
    ]
    ratio_lin = base["flowmotion"]["rot_err_med"] / base["linear"]["rot_err_med"]
    ratio_cv = base["flowmotion"]["rot_err_med"] / base["opencv"]["rot_err_med"]
    ratio_out = outl[0.3]["flowmotion"] / outl[0.0]["flowmotion"]
    lines += [
        "| target | measured | met |",
        "|---|---|---|",
    ]
    for m, ww, vv, flips in exact:
        lines.append(f"| noise-free, {m}: max |Δω|/|ω| ≤ 1e-6, v within 1e-4°, no sign flip | "
                     f"{ww:.1e}, {vv:.1e}°, {flips} flips | {'yes' if ww <= 1e-6 and vv <= 1e-4 and flips == 0 else 'NO'} |")
    lines += [
        f"| 0.9 px, T/R = 1: flowmotion median rotation error ≤ 0.7 × linear | "
        f"{base['flowmotion']['rot_err_med']:.4f} vs {base['linear']['rot_err_med']:.4f} (× {ratio_lin:.3f}) | "
        f"{'yes' if ratio_lin <= 0.7 else 'NO'} |",
        f"| 0.9 px, T/R = 1: ≤ 1.05 × OpenCV | {base['flowmotion']['rot_err_med']:.4f} vs "
        f"{base['opencv']['rot_err_med']:.4f} (× {ratio_cv:.3f}) | {'yes' if ratio_cv <= 1.05 else 'NO'} |",
        f"| 30 % outliers: median rotation error ≤ 1.5 × outlier-free (50 inliers each) | "
        f"{outl[0.3]['flowmotion']:.4f} vs {outl[0.0]['flowmotion']:.4f} (× {ratio_out:.3f}) | "
        f"{'yes' if ratio_out <= 1.5 else 'NO'} |",
        f"| pure rotation, 0.3 px: ω error ≤ 0.02°/frame, ≥ 90 % flagged, v NaN | "
        f"{special['pure_rotation']['rot_err_med']:.4f}°, {100 * special['pure_rotation']['flagged']:.1f} %, "
        f"v NaN {100 * special['pure_rotation']['v_nan']:.1f} % | "
        f"{'yes' if special['pure_rotation']['rot_err_med'] <= 0.02 and special['pure_rotation']['flagged'] >= 0.9 else 'NO'} |",
        f"| planar, 0.3 px: ≥ 90 % flagged planar, best solution's error ≤ 2 × general scene's | "
        f"{100 * special['planar']['flagged']:.1f} %, {special['planar']['rot_err_med']:.4f} vs "
        f"{special['general']['rot_err_med']:.4f} | "
        f"{'yes' if special['planar']['flagged'] >= 0.9 and special['planar']['rot_err_med'] <= 2 * special['general']['rot_err_med'] else 'NO'} |",
        f"| speed: estimate_egomotion on 2,000 samples ≤ 5 ms median, one core | {speed['flowmotion']:.2f} ms | "
        f"{'yes' if speed['flowmotion'] <= 5 else 'NO'} |",
        "",
        "## Noise (Figures 3 and 4)",
        "",
        "![noise](egomotion_noise.png)",
        "",
    ]
    for ratio in (1.0, 5.0):
        lines += [f"T/R = {ratio:g}:", "",
                  "| noise px | method | trans bias ° | trans sens ° | trans median ° | rot bias ° | rot sens ° | rot median °/frame | sign flips |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for s in noise:
            for m in METHODS:
                st = res[(ratio, s)][m]
                lines.append(f"| {s:g} | {m} | {fmt(st.get('trans_bias'), 2)} | {fmt(st.get('trans_sens'), 2)} | "
                             f"{fmt(st.get('trans_err_med'), 2)} | {fmt(st.get('rot_bias'), 2)} | "
                             f"{fmt(st.get('rot_sens'), 2)} | {fmt(st.get('rot_err_med'), 4)} | "
                             f"{fmt(100 * st.get('sign_flips', np.nan), 1)} % |")
        lines.append("")
    lines += ["## Axis combinations at 0.9 px, T/R = 1 (Figure 5)", "",
              "Translation axis – rotation axis. Translation bias / rotation median error (°/frame).", "",
              "| axes | " + " | ".join(METHODS) + " |", "|---|" + "---|" * len(METHODS)]
    for key, st in axes.items():
        lines.append(f"| {key} | " + " | ".join(f"{fmt(st[m].get('trans_bias'), 2)} / {fmt(st[m].get('rot_err_med'), 4)}"
                                              for m in METHODS) + " |")
    lines += ["", "## Normalized vs unnormalized epipolar constraint (Figure 6)", "",
              f"500 points, rotation and translation along Z, T/R = 1, {max(n // 10, 10)} trials. Translation bias (°).",
              "", "| noise px | " + " | ".join(normalized[nnoise[0]]) + " |", "|---|" + "---|" * len(normalized[nnoise[0]])]
    for s in nnoise:
        lines.append(f"| {s:g} | " + " | ".join(fmt(v, 3) for v in normalized[s].values()) + " |")
    lines += ["", "## Depth variation c = (b − a)/a (Figure 7)", "",
              "200 points, translation along X, rotation about Z, T/R = 1. Translation bias ° / rotation bias °.", "",
              "| noise px | c | linear | flowmotion |", "|---|---|---|---|"]
    for (s, c), st in depthvar.items():
        lines.append(f"| {s:g} | {c:g} | {fmt(st['linear'].get('trans_bias'), 2)} / {fmt(st['linear'].get('rot_bias'), 2)} | "
                     f"{fmt(st['flowmotion'].get('trans_bias'), 2)} / {fmt(st['flowmotion'].get('rot_bias'), 2)} |")
    lines += ["", "## v0 vs v* (Figure 8)", "",
              f"Linear algorithm, translation and rotation along X, T/R = 5, {max(n * 2 // 5, 20)} trials (degrees).", "",
              "| noise px | v0 bias | v0 sens | v* bias | v* sens |", "|---|---|---|---|---|"]
    for s in vnoise:
        st = v0v[s]
        lines.append(f"| {s:g} | {fmt(st['v0 bias'], 2)} | {fmt(st['v0 sens'], 2)} | {fmt(st['v* bias'], 2)} | {fmt(st['v* sens'], 2)} |")
    lines += ["", "## Outliers", "",
              "50 inliers at 0.9 px plus outliers (flow replaced by a uniform random vector as large as the "
              "largest flow) making up the given fraction. Median rotation error (°/frame).", "",
              "![outliers](egomotion_outliers.png)", "",
              "| outlier fraction | linear | flowmotion | opencv |", "|---|---|---|---|"]
    for f in fracs:
        lines.append(f"| {f:.0%} | {fmt(outl[f]['linear'], 4)} | {fmt(outl[f]['flowmotion'], 4)} | {fmt(outl[f]['opencv'], 4)} |")
    lines += ["", "## Pure rotation and a planar scene (0.3 px)", "",
              "| scene | status expected | flagged | v NaN | median rotation error (best returned solution) °/frame |",
              "|---|---|---|---|---|"]
    for kind, st in special.items():
        lines.append(f"| {kind} | {'ok' if kind == 'general' else kind} | {100 * st['flagged']:.1f} % | "
                     f"{100 * st['v_nan']:.1f} % | {st['rot_err_med']:.4f} |")
    lines += ["", "## Large rotations: finite displacements (1–8°/frame)", "",
              "50 points, 0.3 px, rotation about a random axis, translation along Y (T/R = 1); the flow is the "
              "displacement between two frames. `flowmotion (dt)` passes `dt`, which removes the estimated "
              "rotation exactly and re-estimates the remainder; `first order` treats the displacement as a "
              "velocity. Median rotation error °/frame / translation error °.", "",
              "![large rotation](egomotion_large_rotation.png)", "",
              "| °/frame | " + " | ".join(large[degs[0]]) + " |", "|---|" + "---|" * len(large[degs[0]])]
    for d in degs:
        lines.append(f"| {d} | " + " | ".join(f"{fmt(a, 4)} / {fmt(b, 2)}" for a, b in large[d].values()) + " |")
    lines += ["", "## Speed (2,000 samples, one core, median of 40)", "",
              "| method | ms |", "|---|---|"]
    for m, t in speed.items():
        lines.append(f"| {m} | {t:.2f} |")
    lines.append("")
    (args.out / "egomotion.md").write_text("\n".join(lines))
    print("\n".join(lines[:40]))


if __name__ == "__main__":
    main()
