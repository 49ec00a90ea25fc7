"""Baseline ego-motion estimators, same inputs and result type as flowmotion's own.

- :func:`egomotion_heeger_jepson`: Heeger and Jepson's linear subspace method, the
  comparison of Ma, Kosecka and Sastry (their Remark 3).
- :func:`egomotion_opencv`: the discrete two-view route a user would hand-roll:
  ``cv2.findEssentialMat`` (USAC_MAGSAC) and ``cv2.recoverPose`` on ``x`` and ``x + u dt``.

All return camera motion (docs/conventions.md).

References
----------
D. J. Heeger, A. D. Jepson, "Subspace methods for recovering rigid motion I: algorithm
and implementation", IJCV 7(2), 1992; A. D. Jepson, D. J. Heeger, "Linear subspace
methods for recovering translational direction", 1991.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from .egomotion import DEFAULT_FOCAL_PX, Egomotion, Status, egomotion_failure, from_scene_motion, orient_by_depth
from .epipolar import epipolar_residuals, essential_design, to_rays
from .lie import log_so3

__all__ = ["egomotion_heeger_jepson", "egomotion_opencv"]


def egomotion_heeger_jepson(x, u, projection: str = "perspective") -> Egomotion:
    """Heeger-Jepson linear subspace estimate: translation first, then rotation.

    The differential epipolar system ``[A1(u) | A2] e = 0`` (Ma et al., Remark 3) has a
    flow-dependent part ``A1`` (N x 3, multiplies v) and a part ``A2`` (N x 6) that
    depends on the image points only. Any vector ``c`` with ``c^T A2 = 0`` gives a
    constraint ``c^T A1 v = 0`` free of rotation: ``v`` is the least singular vector of
    ``(I - Q Q^T) A1`` with ``Q`` an orthonormal basis of ``range(A2)`` (equivalent to
    using every such ``c``). ``omega`` then follows by linear least squares on the
    normalized epipolar residuals with ``v`` fixed; ``v``'s sign by positive depth.

    Parameters and result as :func:`flowmotion.egomotion_linear`.
    """
    q, uu = to_rays(x, u, projection)
    n = len(q)
    method = "heeger_jepson"
    if n < 9:
        return egomotion_failure("degenerate", n, method, f"{n} flows; the subspace method needs more than 6 (use >= 9)")
    A = essential_design(q, uu)
    A1, A2 = A[:, :3], A[:, 3:]
    Q, _ = np.linalg.qr(A2)
    M = A1 - Q @ (Q.T @ A1)
    _, sv, Vt = np.linalg.svd(M, full_matrices=False)
    v = Vt[-1]
    perspective = projection == "perspective"
    # Rotation: residual r = (u . n + omega . m) / d is linear in omega for fixed v.
    nvec = np.cross(v, q)
    mvec = np.cross(nvec, q)
    d = np.linalg.norm(nvec[:, :2] if perspective else nvec, axis=1)
    d = np.maximum(d, 1e-300)
    b = -np.sum(uu * nvec, axis=1) / d
    omega = np.linalg.lstsq(mvec / d[:, None], b, rcond=None)[0]
    v, _ = orient_by_depth(q, uu, omega, v)
    r = epipolar_residuals(q, uu, omega, v, perspective)
    residual_rms = float(np.sqrt(np.mean(r * r)))
    if sv[-2] <= 1e-10 * sv[0]:
        return Egomotion(np.full(3, np.nan), np.full(3, np.nan), Status.DEGENERATE, np.ones(n, bool),
                         residual_rms=residual_rms, message="translation direction not determined",
                         diagnostics={"singular_values": sv}, method=method)
    return from_scene_motion(omega, v, Status.OK, inliers=np.ones(n, bool), residual_rms=residual_rms,
                             diagnostics={"singular_values": sv}, method=method)


def egomotion_opencv(x, u, dt: float = 1.0, focal_px: Optional[float] = None, threshold_px: float = 1.0,
                     confidence: float = 0.999, max_iters: int = 1000) -> Egomotion:
    """The discrete route: five-point essential matrix with USAC_MAGSAC, then recoverPose.

    Parameters
    ----------
    x : array_like (N, 2) normalized image points.
    u : array_like (N, 2) flow per unit time; ``x + u dt`` is the point in the next frame.
    dt : float
    focal_px : float, optional
        Pixel scale for ``threshold_px`` (default :data:`DEFAULT_FOCAL_PX`).
    threshold_px, confidence, max_iters
        Passed to ``cv2.findEssentialMat`` (threshold converted to normalized units).

    Returns
    -------
    Egomotion
        ``omega = -rotvec(R) / dt`` and ``v = -R^T t`` (camera motion) from OpenCV's
        ``x2 ~ R x1 + t``; ``status`` ``failed`` when OpenCV finds no essential matrix.
        ``diagnostics["n_solutions"]``: how many essential matrices OpenCV stacked.
    """
    import cv2

    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 2 or u.shape != x.shape:
        raise ValueError("egomotion_opencv takes (N, 2) normalized points and flows")
    n = len(x)
    method = "opencv"
    if n < 5:
        return egomotion_failure("degenerate", n, method, f"{n} correspondences; the five-point method needs 5")
    p1 = np.ascontiguousarray(x)
    p2 = np.ascontiguousarray(x + u * dt)
    K = np.eye(3)
    focal = DEFAULT_FOCAL_PX if focal_px is None else float(focal_px)
    try:
        E, mask = cv2.findEssentialMat(p1, p2, K, method=cv2.USAC_MAGSAC, prob=confidence,
                                       threshold=threshold_px / focal, maxIters=max_iters)
    except cv2.error as exc:  # pragma: no cover - OpenCV rejects the input
        return egomotion_failure("failed", n, method, f"findEssentialMat: {exc}")
    if E is None or E.shape[0] < 3:
        return egomotion_failure("failed", n, method, "findEssentialMat found no essential matrix")
    n_solutions = E.shape[0] // 3
    E = E[:3]
    try:
        _, R, t, pose_mask = cv2.recoverPose(E, p1, p2, K, mask=mask.copy())
    except cv2.error as exc:  # pragma: no cover
        return egomotion_failure("failed", n, method, f"recoverPose: {exc}")
    inliers = (pose_mask.ravel() > 0) if pose_mask is not None else mask.ravel() > 0
    omega = -log_so3(R) / dt
    v = -(R.T @ t.ravel())
    v = v / np.linalg.norm(v)
    return Egomotion(omega, v, Status.OK, inliers, diagnostics={"n_solutions": n_solutions}, method=method)
