"""Accuracy metrics against ground truth (pure numpy): per-pair rotation-rate and heading
errors, relative pose error, absolute trajectory error after Sim(3) alignment (Umeyama),
and gyroscope integration with axis-mapping and time-offset estimation.

All angular velocities are the camera's, in camera axes, rad/s (docs/conventions.md).

References
----------
S. Umeyama, "Least-squares estimation of transformation parameters between two point
patterns", IEEE PAMI 13(4), 1991. J. Sturm et al., "A benchmark for the evaluation of
RGB-D SLAM systems", IROS 2012 (RPE, ATE).
"""

from __future__ import annotations

from itertools import permutations, product
from typing import Optional

import numpy as np

from ._checks import as_float_array, check_last_dims
from .lie import exp_so3, log_so3

__all__ = [
    "umeyama",
    "align_trajectories",
    "absolute_trajectory_error",
    "relative_pose_error",
    "step_lengths",
    "scale_drift",
    "step_ratio_errors",
    "reference_rows",
    "angle_between",
    "error_statistics",
    "rates_from_poses",
    "pair_rates",
    "integrate_gyro",
    "AXIS_MAPPINGS",
    "estimate_gyro_alignment",
    "reference_misfit",
    "pair_and_frame_errors",
]


def umeyama(source, target, with_scale: bool = True):
    """Similarity ``target ~ s R source + t`` minimising the squared distances (Umeyama 1991).

    Parameters
    ----------
    source, target : array_like (N, 3)
    with_scale : bool
        False gives the rigid (SE(3)) alignment, ``s = 1``.

    Returns
    -------
    s : float, R : ndarray (3, 3) proper rotation, t : ndarray (3,)
    """
    X = check_last_dims(as_float_array(source, "source"), (3,), "source")
    Y = check_last_dims(as_float_array(target, "target"), (3,), "target")
    if X.shape != Y.shape or len(X) < 3:
        raise ValueError("umeyama needs two (N, 3) point sets, N >= 3")
    mx, my = X.mean(axis=0), Y.mean(axis=0)
    Xc, Yc = X - mx, Y - my
    cov = Yc.T @ Xc / len(X)
    U, d, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_x = np.mean(np.sum(Xc * Xc, axis=1))
    s = float(np.trace(np.diag(d) @ S) / var_x) if (with_scale and var_x > 0) else 1.0
    t = my - s * R @ mx
    return s, R, t


def align_trajectories(est_positions, gt_positions, est_R, gt_R) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity ``gt ~ s R est + t`` that shows an estimated trajectory beside its
    ground truth: :func:`umeyama` on the positions, as ``flowmotion eval`` aligns them, with
    the cases positions do not decide taken from the cameras' orientations.

    Parameters
    ----------
    est_positions, gt_positions : array_like (N, 3)
        Positions of the same frames (rows with a NaN are left out).
    est_R, gt_R : array_like (N, 3, 3)
        Their camera-to-world rotations.

    Returns
    -------
    s : float, R : ndarray (3, 3), t : ndarray (3,)

    Notes
    -----
    Without translation in either trajectory (a pure rotation) the first poses are made to
    coincide (``s = 1``). Positions on a line leave the turn about it free (Umeyama may then
    pick a half turn): ``R`` is the rotation closest to ``sum_k Rgt_k Rest_k^T`` and ``s, t``
    the least-squares scale and shift with that ``R``.
    """
    e, g = np.asarray(est_positions, float), np.asarray(gt_positions, float)
    eR, gR = np.asarray(est_R, float), np.asarray(gt_R, float)
    good = np.all(np.isfinite(e), axis=1) & np.all(np.isfinite(g), axis=1)
    moves = good.sum() >= 3 and np.ptp(e[good], axis=0).max() > 1e-9 and np.ptp(g[good], axis=0).max() > 1e-9
    if not moves:
        R = gR[0] @ eR[0].T
        return 1.0, R, g[0] - R @ e[0]
    s, R, t = umeyama(e[good], g[good], with_scale=True)
    sv = np.linalg.svd(e[good] - e[good].mean(axis=0), compute_uv=False)
    if sv[1] > 0.01 * sv[0] and np.isfinite(s) and s > 0:
        return s, R, t
    U, _, Vt = np.linalg.svd(np.einsum("nij,nkj->ik", gR[good], eR[good]))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    xc, yc = e[good] - e[good].mean(axis=0), g[good] - g[good].mean(axis=0)
    s = float(np.sum((xc @ R.T) * yc) / max(np.sum(xc * xc), 1e-300))
    s = s if np.isfinite(s) and s > 0 else 1.0
    return s, R, g[good].mean(axis=0) - s * R @ e[good].mean(axis=0)


def absolute_trajectory_error(est_positions, gt_positions, with_scale: bool = True) -> dict:
    """ATE: RMS/mean/median/max of position differences after Sim(3) (or SE(3)) alignment.

    Returns a dict with the statistics (units of the ground truth), ``scale``, ``R``, ``t``
    and ``aligned`` (N, 3), the estimate mapped into the ground truth's frame.
    """
    est = np.asarray(est_positions, float)
    gt = np.asarray(gt_positions, float)
    ok = np.all(np.isfinite(est), axis=1) & np.all(np.isfinite(gt), axis=1)
    if ok.sum() < 3:
        return {"rmse": np.nan, "mean": np.nan, "median": np.nan, "max": np.nan, "scale": np.nan, "n": int(ok.sum())}
    s, R, t = umeyama(est[ok], gt[ok], with_scale)
    aligned = (s * (R @ est.T)).T + t
    err = np.linalg.norm(aligned[ok] - gt[ok], axis=1)
    return {"rmse": float(np.sqrt(np.mean(err ** 2))), "mean": float(err.mean()), "median": float(np.median(err)),
            "max": float(err.max()), "scale": s, "R": R, "t": t, "aligned": aligned, "n": int(ok.sum())}


def angle_between(a, b) -> np.ndarray:
    """Angle in degrees between vectors (..., 3); NaN where either is NaN or zero."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    na, nb = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.sum(a * b, axis=-1) / (na * nb)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def relative_pose_error(est_R, est_t, gt_R, gt_t, delta: int = 1) -> dict:
    """RPE over ``delta`` frames: rotation error (degrees) of ``(Rg_i^T Rg_j)^T (Re_i^T Re_j)`` and
    the angle (degrees) between the relative translation directions (scale-free)."""
    eR, et, gR, gt_ = (np.asarray(a, float) for a in (est_R, est_t, gt_R, gt_t))
    n = len(eR)
    rot, direction = [], []
    for i in range(n - delta):
        j = i + delta
        dE = eR[i].T @ eR[j]
        dG = gR[i].T @ gR[j]
        rot.append(np.degrees(np.linalg.norm(log_so3(dG.T @ dE))))
        direction.append(float(angle_between(eR[i].T @ (et[j] - et[i]), gR[i].T @ (gt_[j] - gt_[i]))))
    return {"rotation_deg": np.array(rot), "direction_deg": np.array(direction)}


def step_lengths(positions) -> np.ndarray:
    """Lengths ``|p_{k+1} - p_k|`` (N - 1,) of the steps of positions (N, 3)."""
    p = check_last_dims(as_float_array(positions, "positions"), (3,), "positions")
    return np.linalg.norm(np.diff(p, axis=0), axis=1)


def scale_drift(est_positions, gt_positions, scale: float, min_step: float = 1e-9) -> np.ndarray:
    """Per step, the relative error of its length after the global Sim(3) ``scale``,
    ``scale |e_k| / |g_k| - 1`` (N - 1,): 0 where the trajectory's scale holds; NaN where either
    step is below ``min_step`` (the camera did not move, or the estimate has no length there)."""
    e, g = step_lengths(est_positions), step_lengths(gt_positions)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where((g > min_step) & (e > min_step), scale * e / g - 1.0, np.nan)


def step_ratio_errors(est_steps, gt_steps, reference=None, min_step: float = 1e-9) -> np.ndarray:
    """Relative error of each step-length ratio, ``(e_k / e_r) / (g_k / g_r) - 1`` (N - 1,) for
    step lengths (N,) and steps ``k = 1 .. N - 1``: what a relative scale between pairs gets
    wrong, whatever the global scale. ``r = k - 1``, or ``reference[k]`` where given (an index
    array (N,); negative: the previous step). NaN where a step is below ``min_step``."""
    e = np.asarray(est_steps, float)
    g = np.asarray(gt_steps, float)
    if e.shape != g.shape or e.ndim != 1:
        raise ValueError(f"est_steps and gt_steps must be 1-D of one length, got {e.shape} and {g.shape}")
    k = np.arange(1, len(e))
    r = k - 1
    if reference is not None:
        ref = np.asarray(reference, dtype=int)
        if ref.shape != e.shape:
            raise ValueError(f"reference must have the steps' shape {e.shape}, got {ref.shape}")
        r = np.where((ref[1:] >= 0) & (ref[1:] < k), ref[1:], r)
    with np.errstate(invalid="ignore", divide="ignore"):
        good = (e[k] > min_step) & (e[r] > min_step) & (g[k] > min_step) & (g[r] > min_step)
        return np.where(good, (e[k] / e[r]) / (g[k] / g[r]) - 1.0, np.nan)


def reference_rows(frames, reference_frames) -> np.ndarray:
    """The row index (N,) of each row's reference frame (``motion.csv`` → ``scale_reference``)
    among the rows' ``frames`` (N,); -1 for a negative reference or a frame that is no row."""
    where = {int(f): i for i, f in enumerate(np.asarray(frames).tolist())}
    return np.array([where.get(int(f), -1) if f >= 0 else -1 for f in np.asarray(reference_frames).tolist()],
                    dtype=int)


STATISTICS = ("rmse", "mean", "median", "std", "min", "max", "sse")  # evo's, in its order


def error_statistics(values, groups=None) -> dict:
    """Statistics of the finite values, overall and per group label: evo's ``rmse, mean,
    median, std, min, max, sse``, plus ``n``, ``rms`` (= ``rmse``) and ``p95``.

    Examples
    --------
    >>> error_statistics([3.0, 4.0])["all"]["rmse"]
    3.5355339059327378
    """
    v = np.asarray(values, float)

    def stats(x):
        x = x[np.isfinite(x)]
        if not len(x):
            return {"n": 0, **{k: np.nan for k in STATISTICS}, "rms": np.nan, "p95": np.nan}
        rmse = float(np.sqrt(np.mean(x * x)))
        return {"n": int(len(x)), "rmse": rmse, "mean": float(x.mean()), "median": float(np.median(x)),
                "std": float(x.std()), "min": float(x.min()), "max": float(x.max()), "sse": float(np.sum(x * x)),
                "rms": rmse, "p95": float(np.percentile(x, 95))}

    out = {"all": stats(v)}
    if groups is not None:
        g = np.asarray(groups)
        out["by_status"] = {str(k): stats(v[g == k]) for k in sorted(set(g.tolist()))}
    return out


def pair_rates(Ra, ta, Rb, tb, dt) -> tuple[np.ndarray, np.ndarray]:
    """Camera motion between two camera-to-world poses ``(Ra, ta)`` and ``(Rb, tb)`` taken
    ``dt`` s apart: the angular velocity ``rotvec(Ra^T Rb) / dt`` (rad/s, camera axes of a)
    and the unit direction of ``Ra^T (tb - ta)`` (NaN without translation).

    Parameters
    ----------
    Ra, Rb : array_like (..., 3, 3)
    ta, tb : array_like (..., 3)
    dt : float or array_like (...)

    Returns
    -------
    omega, v : ndarray (..., 3)
    """
    Ra, Rb = np.asarray(Ra, float), np.asarray(Rb, float)
    d = np.einsum("...ji,...j->...i", Ra, np.asarray(tb, float) - np.asarray(ta, float))
    omega = log_so3(np.swapaxes(Ra, -1, -2) @ Rb) / np.asarray(dt, float)[..., None]
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.where(norm > 1e-12, d / norm, np.nan)
    return omega, v


def rates_from_poses(R, t, times) -> tuple[np.ndarray, np.ndarray]:
    """Per consecutive pair: camera angular velocity ``rotvec(R_k^T R_k+1)/dt`` (rad/s) and the
    unit direction of ``R_k^T (t_k+1 - t_k)`` (NaN without translation): :func:`pair_rates`."""
    R = np.asarray(R, float)
    t = np.asarray(t, float)
    return pair_rates(R[:-1], t[:-1], R[1:], t[1:], np.diff(np.asarray(times, float)))


def integrate_gyro(t_gyro, w_gyro, t0, t1, axis_map=None, offset: float = 0.0) -> np.ndarray:
    """Rotation vector (rad, camera axes) of the gyroscope's rotation over ``[t0, t1]`` (camera time).

    Parameters
    ----------
    t_gyro : (K,) s, w_gyro : (K, 3) rad/s in the gyroscope's axes.
    t0, t1 : arrays (M,) interval ends in camera time; gyro time = camera time - ``offset``.
    axis_map : (3, 3), optional
        ``omega_camera = axis_map @ omega_gyro``.

    Notes
    -----
    Samples are linearly interpolated at the interval ends and integrated exactly on SO(3)
    (a product of ``exp`` steps of the trapezoidal increments).
    """
    tg = np.asarray(t_gyro, float)
    wg = np.asarray(w_gyro, float)
    M = np.eye(3) if axis_map is None else np.asarray(axis_map, float)
    wc = wg @ M.T
    out = np.full((len(np.atleast_1d(t0)), 3), np.nan)
    for k, (a, b) in enumerate(zip(np.atleast_1d(t0) - offset, np.atleast_1d(t1) - offset)):
        if a < tg[0] or b > tg[-1] or not b > a:
            continue
        inner = (tg > a) & (tg < b)
        ts = np.concatenate([[a], tg[inner], [b]])
        ws = np.column_stack([np.interp(ts, tg, wc[:, i]) for i in range(3)])
        R = np.eye(3)
        for i in range(len(ts) - 1):
            R = R @ exp_so3(0.5 * (ws[i] + ws[i + 1]) * (ts[i + 1] - ts[i]))
        out[k] = log_so3(R)
    return out


def _proper_signed_permutations() -> list[np.ndarray]:
    out = []
    for perm in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            for row, (col, sg) in enumerate(zip(perm, signs)):
                M[row, col] = sg
            if np.linalg.det(M) > 0:
                out.append(M)
    return out


AXIS_MAPPINGS = _proper_signed_permutations()  # the 24 axis-aligned rotations


MIN_GYRO_OVERLAP = 0.8  # share of the best-covered offset's intervals an offset must keep to be scored


def estimate_gyro_alignment(t_gyro, w_gyro, t_frames, omega_est, max_offset: float = 0.5,
                            step: Optional[float] = None) -> dict:
    """Axis mapping and time offset that best align a gyroscope log with estimated rates.

    For each of the 24 axis-aligned rotations and each offset on a grid, the gyroscope is
    averaged over every frame interval (a cumulative integral, interpolated at the frame
    times) and compared with the estimated ``omega`` (rad/s, (M, 3), NaN rows ignored) by
    the normalized cross-correlation of all three components; the offset is then refined
    by a parabola through the best grid point and its neighbours.

    Returns ``{"axis_map", "offset", "correlation"}`` with ``omega_camera = axis_map @ omega_gyro``
    and gyro time = camera time - offset.
    """
    tg = np.asarray(t_gyro, float)
    wg = np.asarray(w_gyro, float)
    tf = np.asarray(t_frames, float)
    est = np.asarray(omega_est, float)
    dt = np.diff(tf)
    if step is None:
        step = max(float(np.median(dt)) / 10.0, float(np.median(np.diff(tg))))
    offsets = np.arange(-max_offset, max_offset + step / 2, step)
    cum = np.vstack([np.zeros(3), np.cumsum(0.5 * (wg[1:] + wg[:-1]) * np.diff(tg)[:, None], axis=0)])
    ok = np.all(np.isfinite(est), axis=1)
    scores = np.full((len(AXIS_MAPPINGS), len(offsets)), -np.inf)
    # Offsets that leave only a few intervals inside the log fit noise (a log of noise
    # correlated 0.8 at an offset that kept 6 of 15 intervals): every offset scored must keep
    # most of the intervals the best-covered offset keeps.
    counts = np.array([np.sum(ok & (tf[:-1] - off >= tg[0]) & (tf[1:] - off <= tg[-1])) for off in offsets])
    least = max(5, int(np.ceil(MIN_GYRO_OVERLAP * counts.max()))) if len(counts) else 5
    for j, off in enumerate(offsets):
        a, b = tf[:-1] - off, tf[1:] - off
        inside = (a >= tg[0]) & (b <= tg[-1])
        use = ok & inside
        if use.sum() < least:
            continue
        mean_w = np.column_stack([(np.interp(b, tg, cum[:, i]) - np.interp(a, tg, cum[:, i])) / dt for i in range(3)])
        g = mean_w[use] - mean_w[use].mean(axis=0)
        ee = est[use] - est[use].mean(axis=0)
        denom = np.sqrt(np.sum(g * g) * np.sum(ee * ee))
        if denom <= 0:
            continue
        for k, M in enumerate(AXIS_MAPPINGS):
            scores[k, j] = float(np.sum((g @ M.T) * ee) / denom)
    k, j = np.unravel_index(np.argmax(scores), scores.shape)
    offset = float(offsets[j])
    if 0 < j < len(offsets) - 1 and np.all(np.isfinite(scores[k, j - 1:j + 2])):
        y0, y1, y2 = scores[k, j - 1:j + 2]
        den = y0 - 2 * y1 + y2
        if den < 0:
            offset += float(0.5 * (y0 - y2) / den * step)
    return {"axis_map": AXIS_MAPPINGS[k], "offset": offset, "correlation": float(scores[k, j])}


def reference_misfit(errors, reference_rates, reference_accelerations, covariances=None,
                     prior_offset_s: float = 0.02, prior_turn_rad: float = 0.0175) -> dict:
    """A reference's clock offset and the turn of its body frame against the camera's, from the
    errors of angular velocities measured against it (generalised least squares).

    A reference sampled ``o`` seconds late and turned by a small rotation ``delta`` shows the
    camera's angular velocity as ``omega_est ~ exp(delta) omega_ref(t + o)``; to first order

        e = omega_est - omega_ref = -[omega_ref]_x delta + o d(omega_ref)/dt,

    linear in ``(delta, o)``. The turn makes an error proportional to the motion (a driving
    camera's yaw shows as a roll bias); the offset one proportional to the angular
    acceleration. Each is observable only through the motion: a turn about the axis the camera
    turns about, or an offset under constant rates, are not. Zero-mean Gaussian priors of
    ``prior_turn_rad`` and ``prior_offset_s`` keep those directions at 0, and the returned
    σ says which directions the data determined (σ near the prior: not).

    Parameters
    ----------
    errors : array_like (N, 3)
        ``omega_est - omega_ref`` per pair (rad/s, camera axes); rows with a non-finite value
        are left out.
    reference_rates : array_like (N, 3)
        ``omega_ref`` (rad/s).
    reference_accelerations : array_like (N, 3)
        ``d omega_ref / dt`` (rad/s^2).
    covariances : array_like (N, 3, 3), optional
        Covariance of each error (rad^2/s^2); the identity when omitted.
    prior_offset_s, prior_turn_rad : float
        Prior standard deviations (s, rad).

    Returns
    -------
    dict
        ``offset_s``, ``offset_sigma_s``, ``turn_rad`` (3,) (a rotation vector), ``turn_sigma_rad``
        (3,), ``covariance`` (4, 4) of ``(delta, o)``, ``n`` (pairs used).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> w = rng.normal(size=(200, 3)); dw = rng.normal(size=(200, 3))
    >>> e = np.cross([0.0, 0.0, 0.01], w) + 0.008 * dw  # delta x omega + o d(omega)/dt
    >>> fit = reference_misfit(e, w, dw, np.broadcast_to(1e-6 * np.eye(3), (200, 3, 3)))
    >>> round(fit["offset_s"], 4), np.round(fit["turn_rad"], 4).tolist()
    (0.008, [0.0, 0.0, 0.01])
    """
    e = check_last_dims(as_float_array(errors, "errors"), (3,), "errors")
    w = check_last_dims(as_float_array(reference_rates, "reference_rates"), (3,), "reference_rates")
    dw = check_last_dims(as_float_array(reference_accelerations, "reference_accelerations"), (3,),
                         "reference_accelerations")
    if e.ndim != 2 or w.shape != e.shape or dw.shape != e.shape:
        raise ValueError(f"errors, reference_rates, reference_accelerations (N, 3) expected, got "
                         f"{e.shape}, {w.shape}, {dw.shape}")
    if covariances is None:
        C = np.broadcast_to(np.eye(3), (len(e), 3, 3))
    else:
        C = check_last_dims(as_float_array(covariances, "covariances"), (3, 3), "covariances")
        if C.shape != (len(e), 3, 3):
            raise ValueError(f"covariances (N, 3, 3) expected, got {C.shape}")
    if not (prior_offset_s > 0 and prior_turn_rad > 0):
        raise ValueError("prior_offset_s and prior_turn_rad must be positive")
    keep = (np.all(np.isfinite(e), axis=1) & np.all(np.isfinite(w), axis=1) & np.all(np.isfinite(dw), axis=1)
            & np.all(np.isfinite(C), axis=(1, 2)))
    normal = np.diag([prior_turn_rad ** -2] * 3 + [prior_offset_s ** -2])
    rhs = np.zeros(4)
    for ek, wk, dwk, Ck in zip(e[keep], w[keep], dw[keep], C[keep]):
        # d(delta x w)/d(delta) = -[w]_x
        A = np.column_stack([-np.array([[0.0, -wk[2], wk[1]], [wk[2], 0.0, -wk[0]], [-wk[1], wk[0], 0.0]]), dwk])
        try:
            Wk = np.linalg.inv(Ck)
        except np.linalg.LinAlgError:
            continue
        normal += A.T @ Wk @ A
        rhs += A.T @ Wk @ ek
    covariance = np.linalg.inv(normal)
    x = covariance @ rhs
    sigma = np.sqrt(np.diag(covariance))
    return {"offset_s": float(x[3]), "offset_sigma_s": float(sigma[3]), "turn_rad": x[:3],
            "turn_sigma_rad": sigma[:3], "covariance": covariance, "n": int(keep.sum())}


def pair_and_frame_errors(errors) -> dict:
    """Split consecutive pairs' errors into a part of each pair and a part of each frame.

    Pair ``k`` compares frames ``k`` and ``k+1``. An error of the reference's pose (or
    time) of one frame enters the two pairs that share it with opposite signs, an error of
    a pair's own measurement only that pair:

        e_k = m_k + (f_{k+1} - f_k),   m, f white and independent,

    so the lag-1 autocovariance is ``gamma_1 = -var(f)`` and the variance
    ``gamma_0 = var(m) + 2 var(f)``, per axis. Independent per-pair errors have
    ``gamma_1 = 0``; a slowly varying error (a clock offset times the angular
    acceleration) makes it positive and so hides frame errors (the split is then
    conservative: ``var(f)`` too small).

    Parameters
    ----------
    errors : array_like (N, k)
        Errors of N consecutive pairs (rows in order, each pair's second frame the next
        pair's first); NaN rows (pairs without an estimate) break the chain. Each column's
        mean is removed first.

    Returns
    -------
    dict
        ``pair_var`` (k,) ``max(gamma_0 + 2 gamma_1, 0)``, ``frame_var`` (k,)
        ``max(-gamma_1, 0)``, ``lag1_correlation`` (k,) ``gamma_1 / gamma_0``,
        ``frame_significant`` (k,) whether that correlation is below ``-2 / sqrt(n_lags)``
        (twice its standard error for independent errors: below it, the frame part is not
        told apart from chance), ``n_pairs`` and ``n_lags`` (consecutive finite pairs used).
        NaN (and not significant) with fewer than 3 lags.

    Examples
    --------
    >>> rng = np.random.default_rng(1)
    >>> f = rng.normal(size=(20001, 1)); m = 0.5 * rng.normal(size=(20000, 1))
    >>> split = pair_and_frame_errors(m + np.diff(f, axis=0))
    >>> round(float(split["frame_var"][0]), 1), round(float(split["pair_var"][0]), 1)
    (1.0, 0.2)
    """
    e = as_float_array(errors, "errors")
    if e.ndim == 1:
        e = e[:, None]
    if e.ndim != 2:
        raise ValueError(f"errors (N, k) expected, got {e.shape}")
    finite = np.all(np.isfinite(e), axis=1)
    k = e.shape[1]
    lags = finite[:-1] & finite[1:]
    out = {"n_pairs": int(finite.sum()), "n_lags": int(lags.sum())}
    if lags.sum() < 3:
        nan = np.full(k, np.nan)
        return {**out, "pair_var": nan, "frame_var": nan.copy(), "lag1_correlation": nan.copy(),
                "frame_significant": np.zeros(k, bool)}
    centred = np.where(finite[:, None], e - e[finite].mean(axis=0), np.nan)
    gamma0 = np.mean(centred[finite] ** 2, axis=0)
    gamma1 = np.mean(centred[:-1][lags] * centred[1:][lags], axis=0)
    correlation = gamma1 / gamma0
    return {**out, "pair_var": np.maximum(gamma0 + 2 * gamma1, 0.0), "frame_var": np.maximum(-gamma1, 0.0),
            "lag1_correlation": correlation, "frame_significant": correlation < -2.0 / np.sqrt(lags.sum())}
