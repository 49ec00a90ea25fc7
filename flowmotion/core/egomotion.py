"""Camera angular velocity and translation direction from optical flow.

Public estimators return :class:`Egomotion` with **camera** motion in camera axes
(docs/conventions.md): ``omega`` is what a rigidly mounted gyroscope reads, ``v`` the
unit direction of the camera's own translation. Ma, Kosecka and Sastry's (omega, v) are
the scene's motion relative to the camera, the negatives of ours; the maths below
(:mod:`flowmotion.core.epipolar`) uses theirs and converts once, in :func:`from_scene_motion`.

Inputs everywhere: ``x`` (N, 2) normalized image points (or (N, 3) unit bearings with
``projection="spherical"``) and ``u`` flow at those points in the same units per unit
time. With ``dt`` given, ``x + u * dt`` is taken as the position in the next frame (a
finite displacement) and the estimators correct for the rotation's second-order terms.

References
----------
Y. Ma, J. Kosecka, S. Sastry, "Linear Differential Algorithm for Motion Recovery: A
Geometric Approach", IJCV 36(1), 2000.
K. Kanatani, "Transformation of Optical Flow by Camera Rotation", IEEE PAMI 10(2), 1988
(the planar model).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Optional

import numpy as np

from .defaults import AMBIGUITY_PX, FLOW_PRECISION_PX, THRESHOLD_PX
from . import kernels
from ._checks import as_float_array
from .epipolar import (
    best_omega_for_directions,
    depths_from_flow,
    epipolar_residuals,
    essential_design,
    project_special_symmetric,
    rotational_flow_basis,
    to_rays,
    velocities_from_special_symmetric,
)
from .lie import exp_so3
from .planar_fit import PLANAR_MOMENT_MAPS, fit_planar_flow, planar_design
from .planar_flow import params_array
from .robust import M_ESTIMATORS, MAD_GAUSS, m_estimator_weights
from .uncertainty import (MIN_EFFECTIVE_PATCHES, FlowErrorModel, effective_patches, inflate_heading,
                          sandwich_covariance, sandwich_from_parts)

__all__ = [
    "Egomotion",
    "EstimatorConfig",
    "PlaneGeometry",
    "Status",
    "STATUSES",
    "OMEGA_STATUSES",
    "DEFAULT_FOCAL_PX",
    "egomotion_failure",
    "egomotion_linear",
    "egomotion_vehicle",
    "estimate_egomotion",
    "from_scene_motion",
    "orient_by_depth",
]


class Status(StrEnum):
    """What a frame pair's estimate is (docs/conventions.md; ``str(Status.OK) == "ok"``)."""

    OK = "ok"  # general motion, omega and v
    AMBIGUOUS = "ambiguous"  # general motion, but another minimum with a different rotation fits as well
    UNCERTAIN = "uncertain"  # general motion, but omega's uncertainty is above the run's precision (weak evidence)
    PURE_ROTATION = "pure_rotation"  # no translation detected: omega, v NaN
    PLANAR = "planar"  # the flow is that of a plane: Kanatani's closed form, two solutions
    DEGENERATE = "degenerate"  # too few usable flows, or a flow that does not explain the images (noise)
    FAILED = "failed"  # no motion explains the flows
    DUPLICATE = "duplicate"  # the second frame repeats the first (a duplicated frame): nothing measured

    @property
    def has_omega(self) -> bool:
        """Whether an estimate of this status comes with an angular velocity."""
        return self in (Status.OK, Status.AMBIGUOUS, Status.UNCERTAIN, Status.PURE_ROTATION, Status.PLANAR)


STATUSES = tuple(str(s) for s in Status)
OMEGA_STATUSES = tuple(str(s) for s in Status if s.has_omega)  # statuses that come with an omega
DEFAULT_FOCAL_PX = 500.0  # the pixel scale assumed for pixel thresholds when none is given
MIN_GENERAL_SAMPLES = 8
PLANAR_SEED_SAMPLES = 400  # inliers the planar solutions that seed other basins are fitted on (phase 6)


@dataclass(frozen=True)
class PlaneGeometry:
    """The plane of a ``planar`` estimate (Kanatani's Appendix H), camera axes of frame k.

    Attributes
    ----------
    normal : ndarray (3,)
        Unit normal of the plane ``Z = r + p X + q Y`` (towards the camera's side).
    gradient : tuple (p, q)
        Its gradient; the plane meets the optical axis at depth ``r``.
    speed_over_depth : float
        ``|V| / r``: the camera's speed over the plane's depth on the optical axis (1/s).
    in_front : float
        Share of the inliers that this interpretation puts in front of the camera.
    """

    normal: np.ndarray
    gradient: tuple
    speed_over_depth: float
    in_front: float


@dataclass(frozen=True)
class Egomotion:
    """Camera motion estimated from one flow field.

    Attributes
    ----------
    omega : ndarray (3,)
        Camera angular velocity in camera axes (OpenCV: x right, y down, z forward),
        rad per unit time of the flow. NaN when ``status`` is ``degenerate``/``failed``.
    v : ndarray (3,)
        Unit direction of the camera's own translation in camera axes; NaN where not
        observable (``pure_rotation``, ``degenerate``, ``failed``).
    status : Status
        ``ok``, ``ambiguous``, ``pure_rotation``, ``planar``, ``degenerate`` or ``failed``.
    inliers : ndarray (N,) of bool or None
    covariance : ndarray (6, 6) or None
        Covariance of ``(omega, v)``; the ``v`` block has rank 2 (tangent to the sphere)
        and is NaN where ``v`` is.
    alternatives : tuple of Egomotion
        Other solutions that explain the flow as well (e.g. the second planar solution).
    model : str
        The model the flow was explained by: ``general``, ``rotation``, ``planar`` (empty
        for the baselines).
    robust_cost : float
        Cauchy cost of the epipolar residuals of this solution (comparable between a
        solution and its alternatives; NaN where not computed).
    sigma : float
        Robust noise scale of the epipolar distance, units of the flow.
    residual_rms : float
        RMS residual over the inliers, units of the flow (per unit time).
    plane : PlaneGeometry or None
        The plane of a planar interpretation.
    omega_gap : float
        Largest ``|omega_alt - omega|`` over the competing minima that made the estimate
        ``ambiguous`` (NaN otherwise).
    message : str
        Why an estimate is ``degenerate`` or ``failed``.
    structure : flowmotion.core.scale.PairStructure or None
        The scene's inverse depths this solution implies (units of its step length), set by
        the pipeline's pair stage for the relative scale between pairs; None elsewhere.
    diagnostics : dict
        Method-specific numbers for a reader (singular values, eigenvalues, model tests);
        never needed to use the result.
    method : str
    """

    omega: np.ndarray
    v: np.ndarray
    status: Status
    inliers: Optional[np.ndarray] = None
    covariance: Optional[np.ndarray] = None
    alternatives: tuple = ()
    model: str = ""
    robust_cost: float = float("nan")
    sigma: float = float("nan")
    residual_rms: float = float("nan")
    plane: Optional[PlaneGeometry] = None
    omega_gap: float = float("nan")
    message: str = ""
    diagnostics: dict = field(default_factory=dict)
    method: str = ""
    structure: Optional[object] = None

    def __post_init__(self):
        object.__setattr__(self, "status", Status(self.status))

    @property
    def ok(self) -> bool:
        """Whether ``omega`` is available (status ``ok``, ``ambiguous``, ``uncertain``, ``pure_rotation`` or ``planar``)."""
        return self.status.has_omega

    @property
    def candidates(self) -> tuple:
        """This solution and its alternatives, in the estimator's order."""
        return (self, *self.alternatives)


def _nan3() -> np.ndarray:
    return np.full(3, np.nan)


def egomotion_failure(status: str, n: int, method: str, message: str) -> Egomotion:
    """A ``degenerate`` or ``failed`` result for ``n`` flows: NaN motion, no inliers, the reason."""
    return Egomotion(_nan3(), _nan3(), status, np.zeros(n, bool), message=message, method=method)


def from_scene_motion(omega_scene, v_scene, status, **fields) -> Egomotion:
    """Camera motion from Ma's scene motion ``(omega, v)``: the one sign change.

    ``v`` is normalized (NaN when it has no direction); ``fields`` are the other
    :class:`Egomotion` attributes.
    """
    v = np.asarray(v_scene, dtype=float)
    norm = np.linalg.norm(v)
    v = -v / norm if np.isfinite(norm) and norm > 0 else _nan3()
    if "alternatives" in fields:
        fields["alternatives"] = tuple(fields["alternatives"])
    return Egomotion(-np.asarray(omega_scene, dtype=float), v, status, **fields)


@dataclass(frozen=True)
class EstimatorConfig:
    """The constants of :func:`estimate_egomotion`'s phases, in one place.

    Pixel quantities are per frame (per unit time of the flow when ``dt`` is not given)
    and are converted with ``focal_px``. The defaults were set by the measurements in
    docs/estimators.md and docs/accuracy.md.

    Attributes
    ----------
    max_hypotheses : int
        RANSAC hypotheses at most (the default of ``estimate_egomotion(max_hypotheses=)``).
    ransac_batch : int
        Minimal-sample hypotheses solved per vectorised call (phase 1).
    ransac_score_samples : int
        Flows (weighted draw) that score every hypothesis (phase 1).
    basin_samples : int
        Flows refined from the start to check its basin (phase 2).
    basin_iterations : int
        Levenberg-Marquardt iterations of that check.
    behind_fraction : float
        A solution that puts more than this share of the points behind the camera (for
        either sign of v) is in a wrong basin of the cost (phases 2 and 6).
    global_samples, global_directions, global_iterations : int
        The hemisphere search that replaces a start in a wrong basin: flows, grid
        directions and refinement iterations (phase 2).
    noise_floor_px : float
        Floor of the robust noise scale (phase 3).
    inlier_floor_px : float
        Floor of the inlier threshold ``tau = max(inlier_sigmas * sigma, inlier_floor)``.
    inlier_sigmas : float
        Inliers are within this many noise scales (phase 3).
    scale_iterations : int
        Re-estimations of the noise scale from the residuals within ``inlier_sigmas``.
    final_iterations, small_final_iterations, small_sample : int
        LM iterations on all flows (phase 4); ``small_final_iterations`` when there are at
        most ``small_sample`` flows.
    small_cleanup_iterations : int
        LM iterations of the depth cleanup (phase 7) on at most ``small_sample`` flows.
    cauchy_c : float
        Cauchy constant (in noise scales) of the robust cost that compares minima.
    basin_cost_ratio : float
        Minima within this factor of the best robust cost are alternatives (phase 6).
    marginal_planar_ratio : float
        The planar model counts as only just rejected when its F statistic is below this
        multiple of the critical value: then its two solutions seed other basins (phase 6).
    basin_seed_iterations : int
        LM iterations from each seed.
    behind_drop_fraction : float
        When at most this share of the inliers is behind the camera they are dropped
        without re-fitting (phase 7).
    diagnostic_samples : int
        Flows whose 9-column linear system gives the singular-value diagnostics.
    planar_tol : float
        Relative convergence tolerance of the robust planar fit (planar model).
    derotation_tol : float
        With ``dt``: the derotation passes stop once the remaining rotation is below this
        (rad per frame) or below half its own uncertainty.
    derotation_noise_fraction : float
        With ``dt``: the passes also stop once the first-order model's error from the
        remaining rotation, ``|rho|^2 (1 + |x|^2_max)``, is below this fraction of the flow's
        noise per frame (0: off).
    rotation_iterations : int
        With ``dt``: derotation passes after the first, at most (the default of
        ``estimate_egomotion(rotation_iterations=)``).
    light_first_pass : bool
        With ``dt``: the first pass only finds the rotation to remove (start, basin check
        and ``coarse_iterations`` of LM on ``coarse_samples`` flows), the model is chosen
        on the derotated flow.
    coarse_samples, coarse_iterations : int
    warm_start : bool
        The passes after the first start from the previous pass's solution or from the
        linear solution on its inliers, whichever ``start_iterations`` of LM on
        ``coarse_samples`` flows fit better (else always from the linear solution).
    start_iterations : int
    reuse_decision : bool
        Keep the first pass's model for the later passes (False: every pass decides on its
        own derotated flow, as measured best).
    local_optimization : int
        RANSAC: the best this-many hypotheses are refined by iterated linear fits on the
        score samples within the threshold (LO-RANSAC; 0: off).
    min_parallax_precisions : float
        Phase 5: translation is accepted only when the flow it explains (the median over the
        inliers of the flow the general fit's rotation leaves) exceeds this many
        ``flow_precision_px``; else the pair is a pure rotation (0: the F-tests alone).
    """

    max_hypotheses: int = 256
    ransac_batch: int = 256
    ransac_score_samples: int = 128
    basin_samples: int = 150
    basin_iterations: int = 8
    behind_fraction: float = 0.05
    global_samples: int = 100
    global_directions: int = 100
    global_iterations: int = 6
    noise_floor_px: float = 0.005
    inlier_floor_px: float = 0.015
    inlier_sigmas: float = 3.0
    scale_iterations: int = 3
    final_iterations: int = 5
    small_final_iterations: int = 12
    small_sample: int = 150
    small_cleanup_iterations: int = 10
    cauchy_c: float = M_ESTIMATORS["cauchy"]
    basin_cost_ratio: float = 1.5
    marginal_planar_ratio: float = 10.0
    basin_seed_iterations: int = 6
    behind_drop_fraction: float = 0.01
    diagnostic_samples: int = 100
    planar_tol: float = 1e-6
    derotation_tol: float = 1e-7
    derotation_noise_fraction: float = 0.01
    rotation_iterations: int = 3
    light_first_pass: bool = True
    coarse_samples: int = 500
    coarse_iterations: int = 8
    warm_start: bool = False
    start_iterations: int = 3
    reuse_decision: bool = False
    local_optimization: int = 0
    min_parallax_precisions: float = 2.0


DEFAULT_CONFIG = EstimatorConfig()


# --------------------------------------------------------------------------- linear
def _null_vectors(A: np.ndarray) -> np.ndarray:
    """Unit null vectors (..., n) of m x n systems A (..., m, n), m < n: the last column of
    the complete Q of A^T, applied as Householder reflectors (``qr(mode="raw")``) to e_n
    rather than formed (half the cost of ``mode="complete"`` for RANSAC's batches)."""
    shape = A.shape
    At = np.swapaxes(A.reshape(-1, shape[-2], shape[-1]), -1, -2)  # (B, n, m)
    h, tau = np.linalg.qr(At, mode="raw")  # h: (B, m, n), reflector k is (0.., 1, h[k, k+1:])
    b, m, n = h.shape
    e = np.zeros((b, n))
    e[:, -1] = 1.0
    for k in range(m - 1, -1, -1):
        ek = e[:, k] + np.einsum("bi,bi->b", h[:, k, k + 1:], e[:, k + 1:])  # v_k . e
        f = tau[:, k] * ek
        e[:, k] -= f
        e[:, k + 1:] -= f[:, None] * h[:, k, k + 1:]
    return e.reshape(shape[:-2] + (n,))


def _linear_solve(A: np.ndarray):
    """Batched steps 1-3 of the four-step algorithm on designs A (..., m, 9).

    Returns scene (omega, v0) with |v0| = 1, the singular values, s's eigenvalues, |v0|
    before rescaling and v* (the translation from the special symmetric part, eq. 66).
    """
    if A.shape[-2] < 9:
        # Minimal sets (RANSAC): the null vector is the last column of the complete Q of A^T
        # (a thin SVD would not contain it at all), here Q e_9 from the Householder reflectors.
        e = _null_vectors(A)
        sv = np.full(A.shape[:-2] + (A.shape[-2],), np.nan)
    else:
        _, sv, Vt = np.linalg.svd(A, full_matrices=False)
        e = Vt[..., -1, :]
    v0 = e[..., :3]
    norm = np.linalg.norm(v0, axis=-1, keepdims=True)
    e = e / np.where(norm > 0, norm, 1.0)
    v0 = e[..., :3]
    s1, s2, s3, s4, s5, s6 = (e[..., k] for k in range(3, 9))
    s = np.stack([np.stack([s1, s2, s3], -1), np.stack([s2, s4, s5], -1), np.stack([s3, s5, s6], -1)], -2)
    sigma, V1, lam = project_special_symmetric(s)
    omegas, vs = velocities_from_special_symmetric(sigma, V1)
    best = np.argmax(np.einsum("...ki,...i->...k", vs, v0), axis=-1)  # eq. (66)
    omega = np.take_along_axis(omegas, best[..., None, None], axis=-2)[..., 0, :]
    v_star = np.take_along_axis(vs, best[..., None, None], axis=-2)[..., 0, :]
    return omega, v0, sv, lam, norm[..., 0], v_star


def _linear_start(rays: "_Rays", w):
    """The four-step linear solution (scene omega, v0, singular values, eigenvalues) of the
    flows weighted ``w`` (perspective: one compiled pass, :func:`kernels.linear_motion`)."""
    if rays.perspective:
        omega, v0, sv, lam, ok = kernels.linear_motion(rays.x, rays.y, rays.u1, rays.u2, _weights(w))
        return (omega, v0, sv, lam) if ok else (np.full(3, np.nan), np.full(3, np.nan), sv, lam)
    return _linear_solve(essential_design(rays.q, rays.u) * np.sqrt(w)[:, None])[:4]


def orient_by_depth(q, u, omega, v, weights=None):
    """Remark 2: the sign of ``v`` (scene convention) that puts the (weighted) majority of
    points in front of the camera; returns ``(v, depths)``.

    Parameters
    ----------
    q, u : ndarray (N, 3)
        Rays and flows (:func:`flowmotion.core.epipolar.to_rays`).
    omega, v : ndarray (3,)
        Scene motion (Ma's convention).
    weights : ndarray (N,), optional
    """
    lam = depths_from_flow(q, u, omega, v)
    w = np.ones(len(lam)) if weights is None else weights
    return (v, lam) if np.sum(w * np.sign(lam)) >= 0 else (-v, -lam)


def egomotion_linear(x, u, projection: str = "perspective", weights=None) -> Egomotion:
    """Ma-Kosecka-Sastry four-step linear algorithm, eq. (49)-(67).

    Parameters
    ----------
    x : array_like (N, 2) normalized points, or (N, 3) unit bearings (spherical).
    u : array_like, shape of ``x``: flow per unit time.
    projection : {"perspective", "spherical"}
    weights : array_like (N,), optional
        Row weights of the linear system (e.g. flow confidence).

    Returns
    -------
    Egomotion
        Camera motion; ``v`` is ``v0`` of step 2 (eq. 67), oriented by positive depth
        (Remark 2). ``diagnostics``: ``singular_values`` of the N x 9 system,
        ``eigenvalues`` of its symmetric part, ``v_star`` (the camera direction from
        the special symmetric part, eq. 66), ``residual_rms``.

    Notes
    -----
    1. ``e`` = right singular vector of the smallest singular value of ``A`` (eq. 50-53,
       61), rescaled so that ``|v0| = 1`` (footnote 4).
    2. ``s`` projected onto the special symmetric space (Theorem 5, eq. 63) after the
       clamps of Remark 1.
    3. The four velocities of eq. (64)-(65); 4. the one with ``v* . v0`` largest (66).
    Needs N >= 8 flows in general position with depth variation; status ``degenerate``
    when the null space of ``A`` is not one-dimensional (pure rotation, Theorem 6, or a
    planar scene).

    Examples
    --------
    >>> import numpy as np
    >>> from flowmotion import egomotion_linear
    >>> rng = np.random.default_rng(0)
    >>> X = np.column_stack([rng.uniform(-1, 1, (40, 2)), np.ones(40)]) * rng.uniform(2, 8, (40, 1))
    >>> omega_cam, v_cam = np.array([0.01, -0.02, 0.005]), np.array([0.3, 0.0, 1.0])
    >>> Xdot = -np.cross(omega_cam, X) - v_cam          # static scene, moving camera
    >>> x = X[:, :2] / X[:, 2:]
    >>> u = (Xdot[:, :2] - x * Xdot[:, 2:]) / X[:, 2:]
    >>> est = egomotion_linear(x, u)
    >>> str(est.status), bool(np.allclose(est.omega, omega_cam)), bool(np.allclose(est.v, v_cam / np.linalg.norm(v_cam)))
    ('ok', True, True)
    """
    q, uu = to_rays(x, u, projection)
    n = len(q)
    method = "linear"
    if n < MIN_GENERAL_SAMPLES:
        return egomotion_failure("degenerate", n, method, f"{n} flows; the linear algorithm needs at least 8")
    w = np.ones(n) if weights is None else as_float_array(weights, "weights").ravel()
    A = essential_design(q, uu) * np.sqrt(w)[:, None]
    omega, v0, sv, lam, vnorm, v_star = _linear_solve(A)
    if n < 9:
        sv = np.linalg.svd(A, compute_uv=False)
    diagnostics = {"singular_values": sv, "eigenvalues": lam}
    if sv[-2] <= 1e-10 * sv[0] or vnorm <= 1e-12:
        return Egomotion(_nan3(), _nan3(), Status.DEGENERATE, np.ones(n, bool), diagnostics=diagnostics, method=method,
                         message="the linear system has a null space of dimension > 1 (pure rotation or "
                                 "planar scene) or no translation part")
    v0, _ = orient_by_depth(q, uu, omega, v0, w)
    # v* of eq. (66), oriented like v0, as a camera direction (Fig. 8 of the paper).
    diagnostics["v_star"] = -v_star * (np.sign(v_star @ v0) or 1.0)
    r = epipolar_residuals(q, uu, omega, v0, projection == "perspective")
    return from_scene_motion(omega, v0, Status.OK, inliers=np.ones(n, bool), residual_rms=float(np.sqrt(np.mean(r * r))),
                             diagnostics=diagnostics, method=method)


# --------------------------------------------------------------------------- vehicle
def egomotion_vehicle(x, u, axis=(0.0, 0.0, 1.0), projection: str = "perspective", weights=None) -> Egomotion:
    """Nonholonomic variant of the aircraft example, eq. (70)-(71): translation along a known axis.

    Parameters
    ----------
    x, u, projection, weights
        As in :func:`egomotion_linear`.
    axis : array_like (3,)
        Direction of the camera's travel in camera axes (e.g. ``(0, 0, 1)`` for a camera
        looking along the vehicle's forward axis; the paper's aircraft uses its x axis).

    Returns
    -------
    Egomotion
        ``v = +-axis`` (sign by positive depth), ``omega`` from the four-parameter system;
        needs at least 3 flows.

    Notes
    -----
    In coordinates where the axis is ``e1`` the scene velocity is ``(v1, 0, 0)`` and
    ``s1 = s5 = 0``, ``s4 = s6``; the constraint is ``a . e = 0`` with
    ``e = (v1, s2, s3, s4)`` and ``a = (u3 y - u2 z, 2xy, 2xz, y^2 + z^2)`` (71). Then
    ``omega = (-s4, 2 s2, 2 s3) / v1`` (scene convention).
    """
    q, uu = to_rays(x, u, projection)
    n = len(q)
    method = "vehicle"
    axis = as_float_array(axis, "axis").ravel()
    if axis.shape != (3,) or not np.linalg.norm(axis) > 0:
        raise ValueError("axis must be a non-zero 3-vector")
    axis = axis / np.linalg.norm(axis)
    if n < 3:
        return egomotion_failure("degenerate", n, method, f"{n} flows; the vehicle model needs at least 3")
    # Rotation Ra with Ra @ axis = e1; work with q' = Ra q, u' = Ra u.
    e1 = np.array([1.0, 0.0, 0.0])
    c = np.cross(axis, e1)
    sn, cs = np.linalg.norm(c), float(axis @ e1)
    Ra = exp_so3(c / sn * np.arctan2(sn, cs)) if sn > 1e-12 else (np.eye(3) if cs > 0 else np.diag([-1.0, -1.0, 1.0]))
    qa, ua = q @ Ra.T, uu @ Ra.T
    x_, y_, z_ = qa[:, 0], qa[:, 1], qa[:, 2]
    A = np.column_stack([ua[:, 2] * y_ - ua[:, 1] * z_, 2 * x_ * y_, 2 * x_ * z_, y_ * y_ + z_ * z_])
    w = np.ones(n) if weights is None else as_float_array(weights, "weights").ravel()
    _, sv, Vt = np.linalg.svd(A * np.sqrt(w)[:, None], full_matrices=n < 4)  # null vector of 3 x 4
    e = Vt[-1]
    diagnostics = {"singular_values": sv}
    if abs(e[0]) < 1e-12 or (len(sv) == 4 and sv[-2] <= 1e-10 * sv[0]):
        return Egomotion(_nan3(), _nan3(), Status.DEGENERATE, np.ones(n, bool), diagnostics=diagnostics, method=method,
                         message="no translation part along the axis, or too few independent flows")
    e = e / e[0]
    omega_a = np.array([-e[3], 2 * e[1], 2 * e[2]])
    omega = Ra.T @ omega_a
    v, _ = orient_by_depth(q, uu, omega, Ra.T @ e1, w)
    r = epipolar_residuals(q, uu, omega, v, projection == "perspective")
    return from_scene_motion(omega, v, Status.OK, inliers=np.ones(n, bool), residual_rms=float(np.sqrt(np.mean(r * r))),
                             diagnostics=diagnostics, method=method)


# --------------------------------------------------------------------------- refinement
def _tangent_basis(v: np.ndarray) -> np.ndarray:
    """Orthonormal 3x2 basis of the plane perpendicular to the unit vector v."""
    # b1 = v x e_k, b2 = v x b1, written out on Python floats (numpy's per-call overhead on
    # 3-vectors is most of the cost of a Levenberg-Marquardt iteration's bookkeeping).
    v0, v1, v2 = float(v[0]), float(v[1]), float(v[2])
    a0, a1, a2 = abs(v0), abs(v1), abs(v2)
    k = 0 if a0 <= a1 and a0 <= a2 else (1 if a1 <= a2 else 2)  # np.argmin: the first minimum
    if k == 0:
        b = (0.0, v2, -v1)
    elif k == 1:
        b = (-v2, 0.0, v0)
    else:
        b = (v1, -v0, 0.0)
    norm = np.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
    b10, b11, b12 = b[0] / norm, b[1] / norm, b[2] / norm
    return np.array([[b10, v1 * b12 - v2 * b11], [b11, v2 * b10 - v0 * b12], [b12, v0 * b11 - v1 * b10]])


class _Rays:
    """Rays ``q`` (N, 3) and flows ``u`` (N, 3) with what every evaluation of the cost (75)
    needs: for perspective rays the contiguous columns ``x, y, u1, u2`` the compiled kernels
    (:mod:`flowmotion.core.kernels`) take; spherical rays are evaluated with numpy."""

    def __init__(self, q: np.ndarray, u: np.ndarray, perspective: bool):
        self.q, self.u, self.perspective = q, u, perspective
        if perspective:
            self.x, self.y = np.ascontiguousarray(q[:, 0]), np.ascontiguousarray(q[:, 1])
            self.u1, self.u2 = np.ascontiguousarray(u[:, 0]), np.ascontiguousarray(u[:, 1])
        else:
            self.q2 = np.einsum("ij,ij->i", q, q)
            self.qxu = np.cross(q, u)

    def __len__(self) -> int:
        return len(self.q)

    def subset(self, idx) -> "_Rays":
        return _Rays(self.q[idx], self.u[idx], self.perspective)

    def residuals(self, omega, v) -> np.ndarray:
        """Normalized epipolar residuals (75) of one motion (scene convention), (N,)."""
        if not self.perspective:
            return epipolar_residuals(self.q, self.u, omega, v, False, self.qxu, self.q2)
        return kernels.epipolar_residuals(self.x, self.y, self.u1, self.u2, _vec3(omega), _vec3(v))

    def residuals_and_jacobian(self, omega, v):
        """Residuals r (N,) and their derivatives (6, N) by (omega, v), scene convention.

        With ``num = v.(q x u) + (w.q)(q.v) - |q|^2 (w.v)`` and ``d = |P (v x q)|``:
        ``d num/d w = (q.v) q - |q|^2 v``, ``d num/d v = q x u + (w.q) q - |q|^2 w``,
        ``d r = (d num - r d d) / d``.
        """
        if not self.perspective:
            return self._residuals_and_jacobian_spherical(omega, v)
        return kernels.residuals_jacobian(self.x, self.y, self.u1, self.u2, _vec3(omega), _vec3(v))

    def depths(self, omega, v) -> np.ndarray:
        """Depths (Remark 2, :func:`depths_from_flow`) of scene motion ``(omega, v)``."""
        if not self.perspective:
            return depths_from_flow(self.q, self.u, omega, v)
        return kernels.depths(self.x, self.y, self.u1, self.u2, _vec3(omega), _vec3(v))

    def _residuals_and_jacobian_spherical(self, omega, v):
        q, q2 = self.q, self.q2
        qv = q @ v
        qw = q @ omega
        num = self.qxu @ v + qw * qv - q2 * (omega @ v)
        d = np.sqrt(np.maximum((v @ v) * q2 - qv * qv, 1e-300))
        grad_d = (q2[:, None] * v[None, :] - qv[:, None] * q) / d[:, None]
        r = num / d
        grad_num_v = self.qxu + qw[:, None] * q - q2[:, None] * omega[None, :]
        J_v = (grad_num_v - r[:, None] * grad_d) / d[:, None]
        J_w = (qv[:, None] * q - q2[:, None] * v[None, :]) / d[:, None]
        return r, np.concatenate([J_w.T, J_v.T], axis=0)


def _rotation(rotation_vector) -> np.ndarray:
    """``exp_so3`` of one rotation vector (compiled: a pass's bookkeeping)."""
    return kernels.rotation_matrix(_vec3(rotation_vector))


def _vec3(a) -> np.ndarray:
    """A float64 3-vector for the kernels."""
    return np.ascontiguousarray(a, dtype=np.float64)


def _weights(w) -> np.ndarray:
    return np.ascontiguousarray(w, dtype=np.float64)


_LOSS_CODES = {"cauchy": kernels.LOSS_CAUCHY, "huber": kernels.LOSS_HUBER, "tukey": kernels.LOSS_TUKEY,
               "mixture": kernels.LOSS_MIXTURE}


def _mixture_posterior(r, state):
    """E-step of a Gaussian-inlier / uniform-outlier mixture on residuals (MLESAC).

    ``state = [sigma, inlier_fraction, outlier_density]`` is updated in place (M-step for
    sigma and the fraction); returns each residual's posterior probability of being an inlier.
    """
    sigma, eps, density = state
    g = np.exp(-0.5 * (r / sigma) ** 2) / (np.sqrt(2 * np.pi) * sigma)
    post = eps * g / (eps * g + (1 - eps) * density)
    total = post.sum()
    if total > 0:
        state[1] = min(max(float(total) / len(r), 0.05), 0.999)
        state[0] = max(float(np.sqrt(np.sum(post * r * r) / total)), sigma * 0.5)
    return post


def _refine(rays: _Rays, omega, v, weights, iterations=30, robust_scale=None, tol=1e-10, loss="cauchy",
            outlier_span=None):
    """Levenberg-Marquardt on the normalized epipolar cost (75) over omega and v on S^2.

    With ``robust_scale`` the weights are re-computed each iteration with the M-estimator
    ``loss`` (IRLS, or ``"mixture"``: MLESAC posteriors); otherwise they are fixed.
    Returns omega, v, r, J (5, N) in (omega, tangent of v), B (the tangent basis).
    Perspective rays: :func:`flowmotion.core.kernels.refine`; spherical: numpy.
    """
    if rays.perspective:
        code = kernels.LOSS_FIXED if robust_scale is None else _LOSS_CODES[loss]
        return kernels.refine(rays.x, rays.y, rays.u1, rays.u2, _vec3(omega), _vec3(v), _weights(weights),
                              int(iterations), code, 0.0 if robust_scale is None else float(robust_scale),
                              0.0 if outlier_span is None else float(outlier_span), float(tol))
    mu = 1e-6
    w = weights
    r, J6 = rays.residuals_and_jacobian(omega, v)
    mixture = None
    if loss == "mixture":
        # Outliers: uniform over +-outlier_span (the flow's own magnitude scale).
        mixture = [robust_scale, 0.9, 1.0 / (2.0 * max(outlier_span, 3 * robust_scale))]
    eye = np.eye(5)
    for _ in range(iterations):
        if mixture is not None:
            w = weights * _mixture_posterior(r, mixture)
        elif robust_scale is not None:
            w = weights * m_estimator_weights(r / robust_scale, loss)
        B = _tangent_basis(v)
        J = np.concatenate([J6[:3], B.T @ J6[3:]], axis=0)
        JW = J * w
        H = JW @ J.T
        g = JW @ r
        cost = float(w @ (r * r))
        improved = False
        for _ in range(8):
            step = -np.linalg.solve(H + mu * (np.diag(H) + 1e-30) * eye, g)
            omega_new = omega + step[:3]
            v_new = v + B @ step[3:]
            v_new /= np.sqrt(v_new @ v_new)
            r_new, J6_new = rays.residuals_and_jacobian(omega_new, v_new)
            if w @ (r_new * r_new) <= cost:
                omega, v, r, J6 = omega_new, v_new, r_new, J6_new
                mu = max(mu / 10, 1e-12)
                improved = True
                break
            mu *= 10
        if not improved or np.sqrt(step @ step) < tol * (1 + np.sqrt(omega @ omega)):
            break
    B = _tangent_basis(v)
    J = np.concatenate([J6[:3], B.T @ J6[3:]], axis=0)
    return omega, v, r, J, B


def _covariance(J, B, w, sigma):
    """Covariance (6x6) of (omega, v) from the Jacobian J (5, N) in (omega, tangent of v)."""
    H = kernels.weighted_normal(np.ascontiguousarray(J), _weights(w))
    lam, V = np.linalg.eigh(H)
    if not np.all(np.isfinite(lam)) or lam[0] <= 1e-12 * max(lam[-1], 1e-300) or not np.isfinite(sigma):
        return None  # not determined to first order (a degenerate direction)
    C5 = (V / lam) @ V.T * sigma ** 2
    M = np.zeros((6, 5))
    M[:3, :3] = np.eye(3)
    M[3:, 3:] = B
    return M @ C5 @ M.T


# --------------------------------------------------------------------------- models for selection
def _rotation_design(q, u, perspective):
    """The rotational flow's design ``G`` (N, d, 3) and the flow components ``b`` (N, d) it
    predicts (perspective: the image-plane components, d = 2; spherical: d = 3)."""
    if not perspective:
        return rotational_flow_basis(q, perspective), u
    x, y = q[:, 0], q[:, 1]
    G = np.empty((len(q), 2, 3))
    G[:, 0, 0] = -x * y
    G[:, 0, 1] = 1 + x * x
    G[:, 0, 2] = -y
    G[:, 1, 0] = -(1 + y * y)
    G[:, 1, 1] = x * y
    G[:, 1, 2] = x
    return G, u[:, :2]


def _fit_rotation(q, u, w, perspective):
    """Rotation-only model (scene omega) by weighted least squares; residual norms (N,).

    Perspective rotational flow: ``u = -xy w1 + (1 + x^2) w2 - y w3``,
    ``v = -(1 + y^2) w1 + xy w2 + x w3``; spherical: ``u = w x q``.
    """
    if perspective:
        omega, res, ok = kernels.fit_rotation(*_columns(q, u), _weights(w))
        if ok:
            return omega, res
    G, b = _rotation_design(q, u, perspective)
    Gw = G * w[:, None, None]
    H = np.einsum("nki,nkj->ij", Gw, G)
    omega = np.linalg.lstsq(H, np.einsum("nki,nk->i", Gw, b), rcond=None)[0]  # also for a singular H
    res = b - G @ omega
    return omega, np.linalg.norm(res, axis=1)


def _columns(q, u):
    """The contiguous columns ``x, y, u1, u2`` of perspective rays and flows (for the kernels)."""
    return (np.ascontiguousarray(q[:, 0]), np.ascontiguousarray(q[:, 1]), np.ascontiguousarray(u[:, 0]),
            np.ascontiguousarray(u[:, 1]))


def _select_model(rss: dict, n: int, confidence: float, rss_floor: float = 0.0):
    """Which model explains the flows: ``rotation``, ``planar`` or ``general``.

    Counting each flow's depth as a parameter, rotation only (3 parameters, residual
    dimension 2N) is nested in the planar model (8, a linear family) which is nested in
    the general one (5 + N; with the depths eliminated its residual sum of squares is
    that of the normalized epipolar distances (75), N - 5 degrees of freedom).

    - Translation is detected when (a) rotation only is rejected against the linear
      planar family, ``F = ((RSS_rot - RSS_pl) / 5) / (RSS_pl / (2N - 8))`` above the
      F(5, 2N - 8) quantile (an exact test of nested linear models), or (b) it is rejected
      against the general model, ``F = ((RSS_rot - RSS_g) / (N + 2 + d)) / (RSS_g / (N - 5 - d))``
      above the F(N + 2 + d, N - 5 - d) quantile. Without translation the direction ``v``
      is not identified, the general fit is not regular (Davies' problem) and absorbs
      more noise than its parameter count says: ``d = min(N / 4, 2.5 sqrt(N))`` extra
      parameters, calibrated by simulation (pure rotations of random clouds, 60 degree
      field of view, N = 30 to 1000: about 1 % false detections).
    - With translation, planar is kept unless rejected against the general model,
      ``F = ((RSS_pl - RSS_g) / (N - 3)) / (RSS_g / (N - 5))`` (regular: ``v`` is identified).

    All tests at ``confidence``. The general model's residual sum of squares in the
    denominators is floored at ``rss_floor`` (the flow's precision: below it a better fit
    is no evidence). Returns the model and the statistics.
    """
    from scipy.special import fdtri  # inverse F distribution (scipy.stats' ppf is ~1000x slower)

    tests: dict = {}
    dof_g = n - 5
    if dof_g < 3 or max(rss["general"], rss_floor) <= 0:
        return "general", tests
    # rss_floor = sigma_min^2 * N: per residual dimension; the general model has N - 5 of
    # them, the planar 2N - 8 (two flow components per sample).
    rss = dict(rss)
    rss["general"] = max(rss["general"], rss_floor * dof_g / max(n, 1))
    if "planar" in rss:
        rss["planar"] = max(rss["planar"], rss["general"], rss_floor * (2 * n - 8) / max(n, 1))
    rss["rotation"] = max(rss["rotation"], rss.get("planar", rss["general"]))

    def f_test(name, num, dof_num, den, dof_den):
        F = (num / dof_num) / (den / dof_den) if den > 0 else np.inf
        tests[name] = {"F": float(F), "critical": float(fdtri(dof_num, dof_den, confidence))}
        return F > tests[name]["critical"]

    planar = "planar" in rss
    translation = False
    if planar and 2 * n > 8:
        translation |= f_test("rotation_vs_planar", rss["rotation"] - rss["planar"], 5, rss["planar"], 2 * n - 8)
    extra = min(0.25 * n, 2.5 * np.sqrt(n))
    if dof_g - extra > 2:
        translation |= f_test("rotation_vs_general", rss["rotation"] - rss["general"], n + 2 + extra,
                              rss["general"], dof_g - extra)
    if not translation:
        return "rotation", tests
    if planar and n > 3 and not f_test("planar_vs_general", rss["planar"] - rss["general"], n - 3,
                                        rss["general"], dof_g):
        return "planar", tests
    return "general", tests


# --------------------------------------------------------------------------- global search over v
def _hemisphere(n: int) -> np.ndarray:
    """Fibonacci directions covering the half sphere z >= 0 (v and -v have the same cost)."""
    k = np.arange(n) + 0.5
    z = k / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * k
    rho = np.sqrt(1.0 - z * z)
    return np.column_stack([rho * np.cos(phi), rho * np.sin(phi), z])


_GRIDS: dict = {}


def _global_seeds(q, u, w, perspective, sigma, cfg: EstimatorConfig, n_best=1, separation_deg=15.0):
    """Directions of the lowest robust (Cauchy) cost on a hemisphere grid, well separated."""
    grid = _GRIDS.get(cfg.global_directions)
    if grid is None:
        grid = _GRIDS[cfg.global_directions] = _hemisphere(cfg.global_directions)
    c = cfg.cauchy_c * sigma
    if perspective:
        omega, cost = kernels.global_costs(*_columns(q, u), _weights(w), grid, float(c))
    else:
        omega, r = best_omega_for_directions(q, u, grid, w, perspective)
        cost = np.sum(w[None] * np.log1p((r / c) ** 2), axis=1)
    order = np.argsort(cost, kind="stable")
    seeds = []
    cos_sep = np.cos(np.deg2rad(separation_deg))
    for k in order:
        if all(abs(grid[k] @ s[1]) < cos_sep for s in seeds):
            seeds.append((omega[k], grid[k]))
        if len(seeds) == n_best:
            break
    return seeds


def _robust_cost(r, w, sigma, cfg: EstimatorConfig):
    """Cauchy cost ``sum w log(1 + (r / c sigma)^2)`` of residuals that compares minima."""
    return float(kernels.cauchy_cost(r, _weights(w), float(cfg.cauchy_c * sigma)))


# --------------------------------------------------------------------------- RANSAC
def _ransac(q, u, weights, threshold, perspective, rng, confidence, max_hypotheses, cfg: EstimatorConfig):
    """MSAC over 8-flow linear hypotheses, in batches; returns the best (omega, v).

    Each batch draws ``cfg.ransac_batch`` minimal samples (weighted, with replacement: a
    repeated flow only weakens that hypothesis), solves them by the linear algorithm and
    scores them on ``cfg.ransac_score_samples`` flows by ``sum min(r^2, threshold^2)`` of the
    residuals (75) (perspective rays: one compiled pass, :func:`kernels.ransac_batch`). The
    count adapts: hypotheses until the chance of having missed an all-inlier sample is below
    ``1 - confidence``. With ``cfg.local_optimization = k`` the k best hypotheses are then
    refined by iterated linear fits on the score samples within the threshold (LO-RANSAC,
    Chum et al. 2003).
    """
    n = len(q)
    p = weights / weights.sum()
    cumulative = np.cumsum(p)
    score_idx = (np.arange(n) if n <= cfg.ransac_score_samples
                 else rng.choice(n, cfg.ransac_score_samples, replace=False, p=p))
    qs, us = q[score_idx], u[score_idx]
    thr2 = threshold ** 2
    if perspective:
        columns, score_columns = _columns(q, u), _columns(qs, us)

        def squared_residuals(om, v):
            return kernels.epipolar_residuals(*score_columns, _vec3(om), _vec3(v)) ** 2

        def hypotheses(draws):
            return kernels.ransac_batch(*columns, cumulative, draws, *score_columns, thr2)
    else:
        qxu, q2 = np.cross(qs, us), np.sum(qs * qs, axis=1)

        def squared_residuals(om, v):
            return epipolar_residuals(qs, us, om, v, False, qxu, q2) ** 2

        def hypotheses(draws):
            idx = np.minimum(np.searchsorted(cumulative, draws * cumulative[-1]), n - 1)
            A = essential_design(q[idx].reshape(-1, 3), u[idx].reshape(-1, 3)).reshape(len(draws), -1, 9)
            om, v0 = _linear_solve(A)[:2]
            r2 = epipolar_residuals(qs, us, om, v0, False, qxu, q2) ** 2
            cost = np.sum(np.minimum(r2, thr2), axis=1)
            return om, v0, np.where(np.isfinite(cost), cost, np.inf), np.mean(r2 < thr2, axis=1)

    best = (np.inf, None, None)
    pool: list = []  # (cost, omega, v) of the best hypotheses, for local optimization
    keep = int(cfg.local_optimization)
    needed = max_hypotheses
    done = 0
    batch = cfg.ransac_batch
    while done < min(needed, max_hypotheses):
        omega, v0, cost, inside = hypotheses(rng.random((batch, MIN_GENERAL_SAMPLES)))
        k = int(np.argmin(cost))
        if keep:
            top = np.argsort(cost)[:keep]
            pool = sorted(pool + [(float(cost[j]), omega[j], v0[j]) for j in top], key=lambda c: c[0])[:keep]
        if cost[k] < best[0]:
            best = (cost[k], omega[k], v0[k])
            ratio = min(max(float(inside[k]), 1e-3), 1 - 1e-9)
            p_good = ratio ** MIN_GENERAL_SAMPLES
            needed = (max_hypotheses if p_good < 1e-12
                      else int(min(np.ceil(np.log(1 - confidence) / np.log1p(-p_good)), max_hypotheses)))
        done += batch
    for cost0, om, v in pool:
        for _ in range(3):
            inl = squared_residuals(om, v) < thr2
            if np.count_nonzero(inl) < MIN_GENERAL_SAMPLES + 1:
                break
            om_new, v_new = _linear_solve(essential_design(qs[inl], us[inl]))[:2]
            c_new = float(np.sum(np.minimum(squared_residuals(om_new, v_new), thr2)))
            if not c_new < cost0:
                break
            cost0, om, v = c_new, om_new, v_new
        if cost0 < best[0]:
            best = (cost0, om, v)
    return best[1], best[2], done


# --------------------------------------------------------------------------- default estimator
def estimate_egomotion(x, u, *, projection: str = "perspective", weights=None, dt: Optional[float] = None,
                       focal_px: Optional[float] = None, threshold_px: float = THRESHOLD_PX, confidence: float = 0.999,
                       max_hypotheses: Optional[int] = None, select_model: bool = True, model_confidence: float = 0.99,
                       flow_precision_px: float = FLOW_PRECISION_PX, seed: Optional[int] = 0,
                       rotation_iterations: Optional[int] = None, ambiguity_px: float = AMBIGUITY_PX,
                       config: Optional[EstimatorConfig] = None, start: Optional[Egomotion] = None,
                       flow_error: Optional[FlowErrorModel] = None) -> Egomotion:
    """Robust, refined, degeneracy-aware camera motion from flow: flowmotion's default.

    Parameters
    ----------
    x : array_like (N, 2) normalized points, or (N, 3) unit bearings (spherical).
    u : array_like, shape of ``x``: flow per unit time.
    projection : {"perspective", "spherical"}
    weights : array_like (N,), optional
        Prior confidence of each flow (RANSAC sampling and all fits).
    dt : float, optional
        Frame interval: ``x + u * dt`` is the point's position in the next frame. The
        rotation over the frame is then removed exactly (rotational homography) and the
        remaining small motion re-estimated, up to ``rotation_iterations`` times (with the
        model chosen on the first pass), so large rotations per frame are not biased by
        the first-order flow model. ``omega`` is ``rotvec(R) / dt`` for the inter-frame
        rotation ``R``.
    focal_px : float, optional
        Focal length in pixels that pixel thresholds refer to; default
        :data:`DEFAULT_FOCAL_PX` (500 px, a typical 640-px-wide camera).
    threshold_px : float
        RANSAC inlier threshold on the epipolar distance, pixels per frame (per unit time
        of ``u`` when ``dt`` is not given). The final inlier threshold adapts: 3 robust
        sigmas of the residuals.
    confidence, max_hypotheses
        Adaptive RANSAC stopping: hypotheses until the chance of having missed an
        all-inlier sample is below ``1 - confidence``, at most ``max_hypotheses``
        (default ``config.max_hypotheses``, 2000).
    select_model : bool
        Model selection by nested F-tests between the general, rotation-only and planar
        models (:func:`_select_model`).
    model_confidence : float
        Confidence at which a simpler model must be rejected before the general one is used.
    flow_precision_px : float
        Floor of the noise scale in the model tests, pixels per frame (per unit time of ``u``
        when ``dt`` is not given): real flow fields have errors that are smooth and
        correlated over the image, so a residual below this precision is not evidence for
        the more complex model.
    seed : int or None
        Random seed of the sampler (reproducible by default).
    ambiguity_px : float
        A general-motion estimate is ``ambiguous`` when another local minimum of the cost
        (in ``alternatives``, robust cost within 1.5x) has an angular velocity that differs
        by more than ``ambiguity_px / focal_px`` rad per frame (``dt``; per unit time
        without it) - a rotation about an axis in the image plane that moves the image
        centre by that many pixels: the flow does not decide between them.
    config : EstimatorConfig, optional
        The phases' constants (:class:`EstimatorConfig`).
    start : Egomotion, optional
        With ``dt``: an estimate of the same motion from other flow of the same pair (the
        pipeline's first pass before a derotated second one). The flow is derotated by its
        rotation at once and the first pass starts from it: no RANSAC, no basin check.
    flow_error : FlowErrorModel, optional
        How the flow's errors are correlated over the image, and the calibration of the
        covariance (:mod:`flowmotion.core.uncertainty`; the pipeline passes its flow
        method's). The reported ``covariance`` is then the spatial sandwich
        ``kappa^2 H^-1 M H^-1`` at the final estimate. None: independent samples,
        ``sigma^2 (J^T W J)^-1``. It never changes the estimate itself.

    Returns
    -------
    Egomotion
        ``status``: ``ok`` (general motion), ``ambiguous`` (general motion, but another
        minimum with a different rotation fits about as well: the lowest cost is returned,
        the others are in ``alternatives``), ``pure_rotation`` (``v`` NaN), ``planar``
        (Kanatani's closed form; the second solution and the general model's solution in
        ``alternatives``, the plane in ``plane``), ``degenerate`` (too few flows) or
        ``failed``. ``model``, ``robust_cost``, ``sigma`` (robust noise scale of the
        epipolar distance), ``residual_rms`` (inliers, units of ``u``). ``diagnostics``:
        ``model_tests`` (F statistics and critical values), ``hypotheses``,
        ``singular_values`` of the linear system on the start's subsample, ``rotation_iterations``.

    Notes
    -----
    The phases (constants in :class:`EstimatorConfig`):

    1. Robust start: MSAC over hypotheses of the eight-flow linear algorithm (vectorised
       batches, adaptive count), scored on the normalized epipolar distance (75).
    2. Basin check: the start refined on a subsample; if it puts more than 5 % of the
       points behind the camera, a hemisphere search over ``v`` (``omega`` solved in
       closed form per direction) competes with it.
    3. Noise scale (MAD, then the RMS within 3 sigma) and inliers.
    4. Refinement: Levenberg-Marquardt over ``omega`` and ``v`` on the sphere minimising
       (75) - under isotropic Gaussian flow noise the exact maximum-likelihood cost with
       the depths eliminated (the residual is the distance from the measured flow to the
       line of flows the motion allows at that point) - with mixture-model (MLESAC)
       weights. Covariance ``sigma^2 (J^T W J)^-1`` (with ``flow_error``: the spatial
       sandwich of :mod:`flowmotion.core.uncertainty`, once, at the final estimate).
    5. Model selection by nested F-tests. Counting each flow's depth as a parameter,
       rotation only (3 parameters) is nested in the planar model (8: rotation,
       translation, plane) which is nested in the general one (5 + N); the general
       model's residual sum of squares with the depths eliminated is that of (75) with
       N - 5 degrees of freedom. A simpler model is kept unless its extra residual is
       significant at ``model_confidence``: rotation only gives ``pure_rotation``
       (Theorem 6: ``v`` unobservable) with ``omega`` from the rotation fit; planar gives
       ``planar`` with the two solutions of Kanatani's Appendix H converted to camera
       motion, the one that keeps every sample in front of the camera first.
    6. Basins: when the planar model is only just rejected and the solution puts points
       behind the camera, refinement from both planar solutions as well; minima within
       1.5x of the best robust cost are ``alternatives``.
    7. Depth cleanup: flows that imply a negative depth are dropped and the fit redone.
    Sign of ``v`` by positive depth (Remark 2).
    """
    cfg = DEFAULT_CONFIG if config is None else config
    if flow_error is not None and not isinstance(flow_error, FlowErrorModel):
        raise TypeError(f"flow_error must be a flowmotion.FlowErrorModel or None, got {type(flow_error).__name__}")
    rotation_iterations = cfg.rotation_iterations if rotation_iterations is None else int(rotation_iterations)
    q, uu = to_rays(x, u, projection)
    n = len(q)
    perspective = projection == "perspective"
    method = "estimate_egomotion"
    w = np.ones(n) if weights is None else as_float_array(weights, "weights").ravel()
    if w.shape[0] != n or np.any(w < 0) or not np.all(np.isfinite(w)):
        raise ValueError("weights must be finite, non-negative, one per flow")
    finite = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(uu), axis=1)
    w = np.where(finite, w, 0.0)
    q = np.where(finite[:, None], q, 0.0)
    uu = np.where(finite[:, None], uu, 0.0)
    if np.count_nonzero(w) < MIN_GENERAL_SAMPLES:
        return egomotion_failure("degenerate", n, method, f"{np.count_nonzero(w)} usable flows; at least 8 are needed")
    focal = DEFAULT_FOCAL_PX if focal_px is None else float(focal_px)
    if not focal > 0:
        raise ValueError("focal_px must be positive")
    if dt is not None and not (np.isfinite(dt) and dt > 0):
        raise ValueError("dt must be positive")
    rng = np.random.default_rng(seed)
    frame = 1.0 if dt is None else float(dt)
    units = _Units(px=1.0 / (focal * frame), threshold_px=threshold_px, precision_px=flow_precision_px,
                   confidence=confidence,
                   max_hypotheses=cfg.max_hypotheses if max_hypotheses is None else int(max_hypotheses),
                   select_model=select_model,
                   model_confidence=model_confidence, focal=focal,
                   min_parallax_precisions=cfg.min_parallax_precisions)

    if dt is None:
        est = _velocity_estimate(q, uu, w, perspective, units, cfg, rng)[0]
        est = _with_flow_error(est, q, uu, w, perspective, focal, flow_error, cfg)
        return _mark_ambiguous(replace(est, method=method), ambiguity_px * units.px)

    # Finite displacements: remove the estimated inter-frame rotation exactly and
    # re-estimate the small remainder; the rotation is accumulated on SO(3). The first
    # pass chooses the model; the later passes refine within it.
    q2 = q + uu * dt
    if perspective:
        q2[:, 2] = 1.0
    else:
        q2 /= np.linalg.norm(q2, axis=1, keepdims=True)
    R = np.eye(3)  # scene rotation over the frame, q2 ~ R q1 + t
    reach = 1.0 + float(np.max(np.einsum("ij,ij->i", q[:, :2], q[:, :2]))) if perspective else 1.0
    est = None
    decision = None
    given = start if start is not None and start.ok and np.all(np.isfinite(start.omega)) else None
    start = None
    if given is not None:
        R = _rotation(-given.omega * dt)
        v_given = -given.v if np.all(np.isfinite(given.v)) else None
        start = (np.zeros(3), v_given) if v_given is not None else None
    if perspective:
        x1, y1, x2, y2 = (np.ascontiguousarray(a) for a in (q[:, 0], q[:, 1], q2[:, 0], q2[:, 1]))
        flow = np.zeros_like(q)
    for it in range(max(1, rotation_iterations + 1)):
        if perspective:  # R^T q2, back on the image plane
            flow[:, 0], flow[:, 1] = kernels.derotated_flow(x1, y1, x2, y2, R, float(dt))
        else:
            q2r = q2 @ R  # R^T q2, row-wise
            flow = (q2r / np.linalg.norm(q2r, axis=1, keepdims=True) - q) / dt
        # Every pass chooses the model again on its own derotated flow (choosing once, on
        # the first pass, was measured worse: docs/estimators.md). With light_first_pass
        # the first pass only finds the rotation to remove, on a subsample.
        light = cfg.light_first_pass and it == 0 and rotation_iterations > 0 and given is None
        est, decision = _velocity_estimate(q, flow, w, perspective, units, cfg, rng,
                                           decision=decision if cfg.reuse_decision else None,
                                           start=start, light=light)
        if not est.ok:
            break
        step = -est.omega * dt  # scene rotation vector of the remainder
        R = R @ _rotation(step)
        if cfg.warm_start and np.all(np.isfinite(est.v)):
            # The next pass starts where this one ended (no remaining rotation, the
            # translation direction seen from the newly derotated frame), or from the linear
            # solution on this pass's inliers, whichever a short refinement fits better.
            start = _Start(np.zeros(3), _rotation(step).T @ -est.v, est.inliers)
        else:
            start = est.inliers  # the linear solution on these flows
        # Converged once the update is below half its own uncertainty, below
        # derotation_tol, or so small that the first-order model's error from it,
        # |rho|^2 (1 + |x|^2), is a small fraction of the flow's noise per frame.
        cov = est.covariance
        spread = float(np.sqrt(np.nansum(np.diag(cov)[:3]))) * dt if cov is not None else 0.0
        noise = est.sigma * dt if np.isfinite(est.sigma) else 0.0
        second_order = np.sqrt(cfg.derotation_noise_fraction * noise / reach)
        if not light and np.linalg.norm(step) < max(cfg.derotation_tol, 0.5 * spread, second_order):
            break
    if not est.ok:
        return replace(est, method=method)
    est = _with_flow_error(est, q, flow, w, perspective, focal, flow_error, cfg)
    omega_cam = -kernels.rotation_vector(R) / dt
    diagnostics = {**est.diagnostics, "rotation_iterations": it + 1}
    alternatives = tuple(replace(a, omega=-kernels.rotation_vector(R @ _rotation(-(a.omega - est.omega) * dt)) / dt)
                         for a in est.alternatives)
    est = replace(est, omega=omega_cam, alternatives=alternatives, diagnostics=diagnostics, method=method)
    return _mark_ambiguous(est, ambiguity_px * units.px)


def _general_covariance(q, u, w, perspective, focal, model: FlowErrorModel, omega, v, inliers):
    """Spatial sandwich covariance (6x6) of a general-motion estimate (camera convention)."""
    omega_s, v_s = -np.asarray(omega, float), -np.asarray(v, float)  # scene motion
    wi = _weights(w * inliers)
    if perspective:
        H, meat, n_scored, B = kernels.general_sandwich(*_columns(q, u), wi, omega_s, v_s,
                                                         np.ascontiguousarray(q[:, 0] * focal),
                                                         np.ascontiguousarray(q[:, 1] * focal),
                                                         float(model.correlation_px), float(model.cell_px))
        C5 = sandwich_from_parts(H, meat, int(n_scored), model)
    else:
        r, J6 = _Rays(q, u, perspective).residuals_and_jacobian(omega_s, v_s)
        B = _tangent_basis(v_s)
        J = np.ascontiguousarray(np.concatenate([J6[:3], B.T @ J6[3:]], axis=0))
        H, scores = kernels.gauss_newton_parts(J, wi, r)
        C5 = sandwich_covariance(H, scores, q[:, :2] * focal, model)
    if C5 is None:
        return None
    M = np.zeros((6, 5))
    M[:3, :3] = np.eye(3)
    M[3:, 3:] = B
    return inflate_heading(M @ C5 @ M.T, model)


def _rotation_covariance(q, u, w, perspective, focal, model: FlowErrorModel, omega, inliers):
    """Spatial sandwich covariance (6x6, NaN outside the omega block) of a rotation-only fit."""
    G, b = _rotation_design(q, u, perspective)
    wi = w * inliers
    res = b - G @ -np.asarray(omega, float)  # the fit is in scene convention
    Gw = G * wi[:, None, None]
    C3 = sandwich_covariance(np.einsum("nki,nkj->ij", Gw, G), np.einsum("nki,nk->ni", Gw, res),
                             q[:, :2] * focal, model)
    cov = np.full((6, 6), np.nan)
    if C3 is not None:
        cov[:3, :3] = C3
    return cov


def _with_flow_error(est: Egomotion, q, u, w, perspective, focal, model: Optional[FlowErrorModel],
                     cfg: EstimatorConfig) -> Egomotion:
    """``est`` and its alternatives with the covariance of :mod:`flowmotion.core.uncertainty`
    (``u``: the flow the estimate was made on; with ``dt``, the last pass's derotated flow)."""
    if model is None:
        return est
    planar = {}
    if est.status == Status.PLANAR:  # the planar solutions share one planar fit
        solutions = [e for e in est.candidates if e.status == Status.PLANAR]
        covs = _planar_covariances(q, u, w, perspective, focal, model, est.inliers,
                                   [(e.omega, e.v) for e in solutions], cfg)
        planar = {id(e): c for e, c in zip(solutions, covs)}

    def covariance_of(e: Egomotion) -> Egomotion:
        if id(e) in planar:
            return replace(e, covariance=planar[id(e)])
        if not e.ok or not np.all(np.isfinite(e.omega)):
            return e
        if e.status == Status.PURE_ROTATION:
            return replace(e, covariance=_rotation_covariance(q, u, w, perspective, focal, model, e.omega, e.inliers))
        if e.status == Status.PLANAR or not np.all(np.isfinite(e.v)):
            return e
        return replace(e, covariance=_general_covariance(q, u, w, perspective, focal, model, e.omega, e.v, e.inliers))

    def report(e: Egomotion) -> Egomotion:
        e = covariance_of(e)
        if e.covariance is None or e.inliers is None or model.correlation_px <= 0:
            return e
        # Too few independent patches for the residuals to show the error: no covariance (it
        # collapses: the scores sum to zero), no ok (uncertainty.MIN_EFFECTIVE_PATCHES).
        scored = (np.asarray(w, float) * np.asarray(e.inliers, float)) > 0
        patches = effective_patches(q[scored, :2] * focal, model.correlation_px, model.cell_px)
        diagnostics = {**e.diagnostics, "effective_patches": patches}
        if patches >= MIN_EFFECTIVE_PATCHES:
            return replace(e, diagnostics=diagnostics)
        why = (f"the flows span {patches:.1f} independent {model.correlation_px:g}-px patches of the flow's error, "
               f"fewer than {MIN_EFFECTIVE_PATCHES:g}: no covariance can be told from their residuals"
               + ("" if e.status == Status.OK else f", nor a model ({e.status})"))
        # The model tests (pure rotation, planar: nested F tests on the residuals) count
        # independent residuals as the covariance does: at 32x32 (1.2 patches) 79 of 89 pairs
        # were `planar` at 24x the clean clip's omega error. Not stated, like ok.
        stated = (Status.OK, Status.PLANAR, Status.PURE_ROTATION)
        return replace(e, covariance=None, diagnostics=diagnostics, message=why,
                       status=Status.UNCERTAIN if e.status in stated else e.status)

    return replace(report(est), alternatives=tuple(report(a) for a in est.alternatives))


def _mark_ambiguous(est: Egomotion, max_gap: float) -> Egomotion:
    """Status ``ambiguous`` for a general-motion estimate with an alternative minimum whose
    angular velocity differs by more than ``max_gap`` (rad per unit time)."""
    if est.status != Status.OK:
        return est
    gaps = [float(np.linalg.norm(a.omega - est.omega)) for a in est.alternatives
            if a.status == Status.OK and np.all(np.isfinite(a.omega))]
    if max(gaps, default=0.0) <= max_gap:
        return est
    return replace(est, status=Status.AMBIGUOUS, omega_gap=max(gaps))


@dataclass(frozen=True)
class _Units:
    """The settings of one call, with pixels per frame converted to flow units."""

    px: float  # one pixel per frame in flow units
    threshold_px: float
    precision_px: float
    confidence: float
    max_hypotheses: int
    select_model: bool
    model_confidence: float
    focal: float
    min_parallax_precisions: float = 0.0


@dataclass(frozen=True)
class _Decision:
    """The model chosen on the first pass (phase 5) and its test statistics."""

    model: str
    tests: dict


@dataclass
class _Fit:
    """A general-model solution on all flows (scene convention) during the phases."""

    omega: np.ndarray
    v: np.ndarray
    r: np.ndarray
    J: np.ndarray
    B: np.ndarray
    inliers: np.ndarray
    depth: np.ndarray
    sigma: float
    covariance: Optional[np.ndarray]


def _velocity_estimate(q, u, w, perspective, units: _Units, cfg: EstimatorConfig, rng, decision=None,
                       start=None, light=False):
    """One differential estimate (flow per unit time of ``u``): the phases of
    :func:`estimate_egomotion`. With ``decision`` the model is not chosen again; ``start``
    replaces the robust start and the basin check: the inliers of a previous pass (start
    from the linear solution on them) or a scene ``(omega, v)``; ``light`` stops after
    phase 4, refined on at most ``cfg.coarse_samples`` flows. Returns the estimate and the
    model decision."""
    n = len(q)
    method = "estimate_egomotion"
    rays = _Rays(q, u, perspective)
    # The RANSAC threshold is in pixels per unit time of u (the estimator's documented
    # unit: per second in the pipeline, where 2 px/s is 0.067 px per frame at 30 fps - a
    # narrow consensus among the most precise flows, which the accuracy depends on).
    thr = units.threshold_px / units.focal
    noise_floor = cfg.noise_floor_px * units.px
    inlier_floor = cfg.inlier_floor_px * units.px
    used = w > 0

    # 1. Robust start.
    hypotheses = 0
    sv = lam = None
    if isinstance(start, _Start):
        omega, v = _choose_start(rays, w, used, start, cfg, rng)
    elif isinstance(start, tuple):
        omega, v = start
    elif start is not None and np.count_nonzero(start) >= MIN_GENERAL_SAMPLES:
        omega, v, sv, lam = _linear_start(rays, w * start)
    else:
        omega, v, hypotheses = _ransac(q, u, w, thr, perspective, rng, units.confidence, units.max_hypotheses, cfg)
    if omega is None or not np.all(np.isfinite(omega)) or not np.all(np.isfinite(v)):
        return egomotion_failure("failed", n, method, "no usable hypothesis"), decision
    # Outliers are modelled as uniform over +-span, the flows' own magnitude scale.
    span = float(kernels.flow_span(np.ascontiguousarray(u[:, 0]), np.ascontiguousarray(u[:, 1]), used, 0.95)) \
        if perspective else _span(u, used)

    # 2. Basin check on a subsample.
    if hypotheses:
        omega, v, sv, lam = _check_basin(rays, w, used, omega, v, span, noise_floor, inlier_floor, rng, cfg)

    diagnostics = {"hypotheses": hypotheses}
    if sv is not None:
        diagnostics["singular_values"] = sv
    iterations = cfg.final_iterations if n > cfg.small_sample else cfg.small_final_iterations
    statistics = None
    if perspective and not light:
        # 3-5 (noise scale, inliers, refinement on all flows, the model tests' sums) in one
        # compiled pass.
        (agree, sigma, tau, omega_f, v_f, r_f, J_f, B_f, inliers_f, depth_f, sigma_f, cov_f, cov_ok, rms_f,
         statistics) = kernels.general_pass(rays.x, rays.y, rays.u1, rays.u2, _weights(w), used, _vec3(omega),
                                            _vec3(v), float(cfg.inlier_sigmas), int(cfg.scale_iterations),
                                            float(inlier_floor), int(iterations), float(span), MIN_GENERAL_SAMPLES,
                                            MAD_GAUSS, *PLANAR_MOMENT_MAPS)
        if not agree:
            return egomotion_failure("failed", n, method, "fewer than 8 flows agree with any motion"), decision
        fit = _Fit(omega_f, v_f, r_f, J_f, B_f, inliers_f, depth_f, float(sigma_f), cov_f if cov_ok else None)
        common = {"model": "general", "sigma": fit.sigma, "residual_rms": float(rms_f), "method": method}
        return _after_general_fit(rays, q, u, w, used, fit, tau, span, units, cfg, diagnostics, common, decision,
                                  statistics, method)

    # 3. Noise scale and inliers.
    r = rays.residuals(omega, v)
    sigma = _noise_scale(r, used, w, cfg)
    tau = max(cfg.inlier_sigmas * sigma, inlier_floor)
    if np.count_nonzero(used & (np.abs(r) <= tau)) < MIN_GENERAL_SAMPLES:
        return egomotion_failure("failed", n, method, "fewer than 8 flows agree with any motion"), decision

    # 4. Refinement on all flows (a light pass: on a subsample).
    if light:
        sub = np.flatnonzero(used)
        if len(sub) > cfg.coarse_samples:
            sub = np.sort(rng.choice(sub, cfg.coarse_samples, replace=False))
        rays_s = rays.subset(sub)
        omega, v, r_s, J, B = _refine(rays_s, omega, v, w[sub], iterations=cfg.coarse_iterations, robust_scale=sigma,
                                      loss="mixture", outlier_span=span)
        return from_scene_motion(omega, v, Status.OK, inliers=used & (np.abs(rays.residuals(omega, v)) <= tau),
                                 model="general", method=method, diagnostics=diagnostics), decision
    fit = _refine_general(rays, w, used, omega, v, sigma, tau, span, iterations)
    common = {"model": "general", "sigma": fit.sigma, "residual_rms": _rms(fit.r, fit.inliers), "method": method}
    return _after_general_fit(rays, q, u, w, used, fit, tau, span, units, cfg, diagnostics, common, decision,
                              statistics, method)


def _after_general_fit(rays, q, u, w, used, fit: "_Fit", tau, span, units, cfg, diagnostics, common, decision,
                       statistics, method):
    """Phases 5-7 after the general model's fit on all flows: model selection (from the
    statistics of :func:`kernels.general_pass` where given), the planar and rotation
    results, other basins, the depth cleanup; returns the estimate and the decision."""
    perspective = rays.perspective
    wi = w * fit.inliers
    omega_rot = res_rot = None
    if units.select_model and decision is None:
        decision, (omega_rot, res_rot) = _decide_model(q, u, wi, fit, perspective, units, statistics)
    elif decision is None:
        decision = _Decision("general", {})
    if decision.tests:
        diagnostics["model_tests"] = decision.tests
    if decision.model == "rotation":
        if omega_rot is None:
            omega_rot, res_rot = _fit_rotation(q, u, wi, perspective)
        return _rotation_result(q, fit.inliers, omega_rot, res_rot, perspective, diagnostics, common), decision
    if decision.model == "planar":
        planar = _planar_solutions(q, u, wi, fit.inliers, diagnostics, method, cfg)
        if planar is not None:
            # The general model's solution stays available (last alternative): where the
            # planar model is accepted for a scene that is not quite planar, it may be the
            # right one, and a caller with a history can tell.
            general = from_scene_motion(fit.omega, fit.v, Status.OK, inliers=fit.inliers, covariance=fit.covariance,
                                        diagnostics=diagnostics, **common)
            return replace(planar, alternatives=(*planar.alternatives, general)), decision

    # 6. Other basins of the general cost (nearly planar scenes).
    basins, base_cost = _planar_basins(rays, w, used, fit, tau, span, decision, cfg, method)

    # 7. Depth cleanup.
    fit = _drop_behind(rays, w, used, fit, tau, span, cfg)
    common.update(sigma=fit.sigma, residual_rms=_rms(fit.r, fit.inliers))

    # Assemble: the lowest robust cost leads; the others stay as alternatives for the
    # caller (the pipeline chooses by continuity among those that fit about as well).
    alternatives = [from_scene_motion(b.omega, b.v, Status.OK, inliers=b.inliers, covariance=b.covariance,
                                      model="general", robust_cost=b.cost, sigma=b.sigma, method=method,
                                      diagnostics={"basin": "planar-seeded"})
                    for b in sorted(basins, key=lambda b: b.cost)]
    if basins:
        diagnostics["basin_costs"] = [base_cost] + [b.cost for b in basins]
    primary = from_scene_motion(fit.omega, fit.v, Status.OK, inliers=fit.inliers, covariance=fit.covariance,
                                alternatives=alternatives, robust_cost=base_cost, diagnostics=diagnostics, **common)
    if alternatives and alternatives[0].robust_cost < base_cost:
        best = alternatives[0]
        others = (replace(primary, alternatives=()), *alternatives[1:])
        return replace(best, residual_rms=primary.residual_rms, diagnostics={**diagnostics, "basin": "planar-seeded"},
                       alternatives=others), decision
    return primary, decision


@dataclass(frozen=True)
class _Start:
    """Where a derotation pass may start: the previous pass's solution (scene omega, v in
    the newly derotated frame) or the linear solution on its inliers."""

    omega: np.ndarray
    v: np.ndarray
    inliers: np.ndarray


def _choose_start(rays: "_Rays", w, used, start: _Start, cfg: EstimatorConfig, rng):
    """Of the warm start and the linear restart, the one a short LM refinement on a
    subsample fits better (Cauchy cost): a warm start keeps the previous basin, the linear
    solution of the derotated flow can leave a wrong one (fast turns)."""
    candidates = [(start.omega, start.v)]
    if np.count_nonzero(start.inliers) >= MIN_GENERAL_SAMPLES:
        om, v = _linear_start(rays, w * start.inliers)[:2]
        if np.all(np.isfinite(om)) and np.all(np.isfinite(v)):
            candidates.append((om, v))
    if len(candidates) == 1:
        return candidates[0]
    sub = np.flatnonzero(used)
    if len(sub) > cfg.coarse_samples:
        sub = np.sort(rng.choice(sub, cfg.coarse_samples, replace=False))
    rs, ws = rays.subset(sub), w[sub]
    r0 = rs.residuals(*candidates[0])
    sigma = max(MAD_GAUSS * float(np.median(np.abs(r0))), 1e-15)
    best = None
    for om, v in candidates:
        om, v, r, _, _ = _refine(rs, om, v, ws, iterations=cfg.start_iterations, robust_scale=sigma)
        cost = _robust_cost(r, ws, sigma, cfg)
        if best is None or cost < best[0]:
            best = (cost, om, v)
    return best[1], best[2]


def _span(u, used) -> float:
    """The 95th percentile (by rank) of the used flows' magnitudes."""
    mags = np.sqrt(np.einsum("ij,ij->i", u[used], u[used]))
    k95 = int(0.95 * (len(mags) - 1))
    return float(np.partition(mags, k95)[k95])


def _rms(values: np.ndarray, mask: Optional[np.ndarray] = None) -> float:
    """RMS of ``values[mask]`` (all without a mask; NaN when empty)."""
    mask = np.ones(len(values), bool) if mask is None else mask
    return float(kernels.masked_rms(np.ascontiguousarray(values, dtype=np.float64), mask))


def _noise_scale(r, used, w, cfg: EstimatorConfig) -> float:
    """MAD, then the RMS of the residuals within ``inlier_sigmas`` (the MAD alone is
    inflated by outliers; a Gaussian tail beyond 3 sigma holds 0.3 %)."""
    return float(kernels.noise_scale(r, used, _weights(w), MAD_GAUSS, float(cfg.inlier_sigmas),
                                     int(cfg.scale_iterations), MIN_GENERAL_SAMPLES))


def _check_basin(rays: _Rays, w, used, omega, v, span, noise_floor, inlier_floor, rng, cfg):
    """Phase 2. The cost has separate basins (the rotation/translation ambiguity of small
    fields of view): the RANSAC start is refined on a subsample; when it puts many points
    behind the camera (either sign of v: the mark of a wrong basin), the best directions of
    a global search compete with it. Returns omega, v and the linear system's diagnostics
    (singular values) on the subsample."""
    r = rays.residuals(omega, v)
    sigma = max(MAD_GAUSS * float(kernels.masked_abs_median(r, used)), noise_floor, 1e-12)
    cand = kernels.abs_within(r, used, max(cfg.inlier_sigmas * sigma, inlier_floor))
    idx = np.flatnonzero(cand if np.count_nonzero(cand) >= MIN_GENERAL_SAMPLES else used)
    if len(idx) > cfg.basin_samples:
        idx = rng.choice(idx, cfg.basin_samples, replace=False)
    sub = rays.subset(idx)
    ws = w[idx]
    d = slice(0, cfg.diagnostic_samples)
    # The conditioning of the linear system there (a diagnostic: singular values only).
    sv = np.linalg.svd(essential_design(sub.q[d], sub.u[d]) * np.sqrt(ws[d])[:, None], compute_uv=False)
    lam = None
    omega, v, r_s, _, _ = _refine(sub, omega, v, ws, iterations=cfg.basin_iterations, robust_scale=sigma,
                                  loss="mixture", outlier_span=span)
    behind = min(kernels.behind_fractions(sub.depths(omega, v)))
    if behind > cfg.behind_fraction:
        best = (_robust_cost(r_s, ws, sigma, cfg), omega, v)
        g = slice(0, cfg.global_samples)
        for om_s, v_s in _global_seeds(sub.q[g], sub.u[g], ws[g], rays.perspective, sigma, cfg, n_best=1):
            om_s, v_s, r_g, _, _ = _refine(sub, om_s, v_s, ws, iterations=cfg.global_iterations, robust_scale=sigma)
            cost = _robust_cost(r_g, ws, sigma, cfg)
            if cost < best[0]:
                best = (cost, om_s, v_s)
        omega, v = best[1], best[2]
    return omega, v, sv, lam


def _refine_general(rays: _Rays, w, used, omega, v, sigma, tau, span, iterations) -> _Fit:
    """Phase 4: mixture-weighted LM on all flows, inliers, orientation, noise and covariance."""
    omega, v, r, J, B = _refine(rays, omega, v, w, iterations=iterations, robust_scale=sigma, loss="mixture",
                                outlier_span=span)
    return _finish_fit(rays, w, omega, v, r, J, B, kernels.abs_within(r, used, tau))


def _finish_fit(rays: _Rays, w, omega, v, r, J, B, inliers) -> _Fit:
    """A solution's orientation by depth (Remark 2), inliers' noise scale and covariance."""
    if rays.perspective:
        v, depth, sigma, cov, ok = kernels.finish_fit(rays.x, rays.y, rays.u1, rays.u2, _weights(w), _vec3(omega),
                                                      _vec3(v), r, np.ascontiguousarray(J), B, inliers)
        return _Fit(omega, v, r, J, B, inliers, depth, float(sigma), cov if ok else None)
    wi = w * inliers
    v, depth = orient_by_depth(rays.q, rays.u, omega, v, wi)
    n_in = np.count_nonzero(inliers)
    dof = max(n_in - 5, 1)
    sigma = float(np.sqrt((wi @ (r * r)) / max(np.sum(wi), 1e-300) * n_in / dof)) if n_in else np.nan
    return _Fit(omega, v, r, J, B, inliers, depth, sigma, _covariance(J, B, wi, sigma))


def _decide_model(q, u, wi, fit: _Fit, perspective, units: _Units, statistics=None):
    """Phase 5: the nested F-tests of :func:`_select_model` on the inliers, and the
    parallax test (``statistics``: :func:`kernels.model_statistics` of the fit, when already
    computed). Returns the decision and the rotation-only fit (scene omega, residual norms)
    that the tests made."""
    n_in = int(np.count_nonzero(fit.inliers))
    wi = _weights(wi)
    if perspective:
        if statistics is None:
            statistics = kernels.model_statistics(*_columns(q, u), wi, fit.r, _vec3(fit.omega), fit.inliers,
                                                  *PLANAR_MOMENT_MAPS)
        rss_general, omega_rot, res_rot, rss_rotation, _, rss_planar, planar_ok, parallax = statistics
        rss = {"general": float(rss_general), "rotation": float(rss_rotation)}
        if planar_ok:
            rss["planar"] = float(rss_planar)
    else:
        omega_rot, res_rot = _fit_rotation(q, u, wi, perspective)
        rss = {"general": float(wi @ (fit.r * fit.r)), "rotation": float(wi @ (res_rot * res_rot))}
        G, b = _rotation_design(q, u, perspective)
        left = np.linalg.norm(b - G @ fit.omega, axis=1)
        parallax = float(np.median(left[fit.inliers])) if fit.inliers.any() else 0.0
    precision = units.precision_px * units.px
    model, tests = _select_model(rss, n_in, units.model_confidence, precision ** 2 * float(np.sum(wi)))
    if model != "rotation" and units.min_parallax_precisions > 0:
        # Effect size: the flow the translation explains must exceed the flow's precision.
        # Coarse-to-fine flow errs smoothly (tenths of a pixel on a rotation's displacement)
        # and a translation soaks such an error up, significantly by the F-tests, whose
        # samples are not independent.
        parallax_px = float(parallax) / units.px
        needed = units.min_parallax_precisions * units.precision_px
        tests["parallax"] = {"px": parallax_px, "needed_px": needed}
        if parallax_px < needed:
            model = "rotation"
    return _Decision(model, tests), (omega_rot, res_rot)


def _rotation_result(q, inliers, omega_rot, res_rot, perspective, diagnostics, common) -> Egomotion:
    """A ``pure_rotation`` estimate from the rotation-only fit, with its covariance."""
    n_in = int(inliers.sum())
    cov = np.full((6, 6), np.nan)
    G = rotational_flow_basis(q[inliers], perspective).reshape(-1, 3)
    per_axis = np.sum(res_rot[inliers] ** 2) / max(2 * n_in - 3, 1)
    try:
        cov[:3, :3] = np.linalg.inv(G.T @ G) * per_axis
    except np.linalg.LinAlgError:
        pass
    fields = {**common, "model": "rotation", "residual_rms": _rms(res_rot, inliers)}
    return from_scene_motion(omega_rot, _nan3(), Status.PURE_ROTATION, inliers=inliers, covariance=cov,
                             diagnostics=diagnostics, **fields)


@dataclass(frozen=True)
class _Basin:
    cost: float
    omega: np.ndarray
    v: np.ndarray
    inliers: np.ndarray
    covariance: Optional[np.ndarray]
    sigma: float


def _planar_basins(rays: _Rays, w, used, fit: _Fit, tau, span, decision: _Decision, cfg, method) -> tuple[list, float]:
    """Phase 6. A nearly planar scene leaves the general model's cost with the planar twin's
    basin beside the true one (the two interpretations of Kanatani's closed form). When the
    planar model is only just rejected and the solution puts more than ``behind_fraction``
    of the inliers behind the camera, refine from both planar solutions as well; minima
    within ``basin_cost_ratio`` of the base cost are kept. Returns them and the base cost."""
    pg = decision.tests.get("planar_vs_general")
    behind = float(np.mean(fit.depth[fit.inliers] < 0)) if fit.inliers.any() else 0.0
    seeds = []  # (omega, v) starts of other basins, scene motion
    if rays.perspective and pg is not None and pg["F"] < cfg.marginal_planar_ratio * pg["critical"] \
            and behind > cfg.behind_fraction:
        # The seeds are refined on all flows below: their plane is fitted on at most
        # PLANAR_SEED_SAMPLES evenly spaced inliers.
        seed_idx = np.flatnonzero(fit.inliers)
        if len(seed_idx) > PLANAR_SEED_SAMPLES:
            seed_idx = seed_idx[np.linspace(0, len(seed_idx) - 1, PLANAR_SEED_SAMPLES).astype(int)]
        planar = _planar_solutions(rays.q[seed_idx], rays.u[seed_idx], w[seed_idx], np.ones(len(seed_idx), bool), {},
                                   method, cfg)
        if planar is not None:
            seeds += [(-c.omega, -c.v) for c in planar.candidates]
    if not seeds:
        return [], np.nan
    base_cost = _robust_cost(fit.r, w * used, fit.sigma, cfg)
    spread = 3 * max(float(np.sqrt(np.trace(fit.covariance[:3, :3]))) if fit.covariance is not None else 0.0, 1e-9)
    basins: list = []
    for om_0, v_0 in seeds:
        if not (np.all(np.isfinite(om_0)) and np.all(np.isfinite(v_0))):
            continue
        om_c, v_c, r_c, J_c, B_c = _refine(rays, om_0, v_0, w, iterations=cfg.basin_seed_iterations,
                                           robust_scale=fit.sigma, loss="mixture", outlier_span=span)
        cost_c = _robust_cost(r_c, w * used, fit.sigma, cfg)
        distinct = np.linalg.norm(om_c - fit.omega) > spread and all(
            np.linalg.norm(om_c - b.omega) > spread for b in basins)
        if distinct and cost_c <= cfg.basin_cost_ratio * base_cost:
            inl_c = used & (np.abs(r_c) <= tau)
            basin = _finish_fit(rays, w, om_c, v_c, r_c, J_c, B_c, inl_c)
            basins.append(_Basin(cost_c, basin.omega, basin.v, inl_c, basin.covariance, basin.sigma))
    return basins, base_cost


def _drop_behind(rays: _Rays, w, used, fit: _Fit, tau, span, cfg) -> _Fit:
    """Phase 7. An outlier can hide along its epipolar line, but then it implies a random
    depth, half the time a negative one: drop those (a few: without re-fitting) and re-fit."""
    front = fit.inliers & (fit.depth > 0)
    n_front, n_in = np.count_nonzero(front), np.count_nonzero(fit.inliers)
    if MIN_GENERAL_SAMPLES <= n_front and n_in - n_front <= cfg.behind_drop_fraction * n_in:
        return replace(fit, inliers=front)
    if MIN_GENERAL_SAMPLES <= n_front < n_in:
        iterations = cfg.final_iterations if len(rays) > cfg.small_sample else cfg.small_cleanup_iterations
        omega, v, r, J, B = _refine(rays, fit.omega, fit.v, w * (used & (fit.depth > 0)), iterations=iterations,
                                    robust_scale=fit.sigma, loss="mixture", outlier_span=span)
        refit = _finish_fit(rays, w, omega, v, r, J, B, front & (np.abs(r) <= tau))
        return replace(refit, depth=fit.depth)
    return fit


def _planar_candidates(q, inliers, params) -> list:
    """Kanatani's solutions (Appendix H) of planar-flow ``params`` as camera motion:
    ``(share of the inliers in front, omega, unit v, gradient (p, q), |V| / r)``, most
    consistent first, and the solutions' status (:func:`kernels.planar_candidates`)."""
    count, consistent, omegas, vs, norms, gradients, code = kernels.planar_candidates(
        np.ascontiguousarray(q[inliers, 0]), np.ascontiguousarray(q[inliers, 1]),
        np.ascontiguousarray(params_array(params), dtype=np.float64))
    status = _PLANAR_MOTION_STATUS[int(code)]
    return [(float(consistent[k]), omegas[k], vs[k], (float(gradients[k, 0]), float(gradients[k, 1])),
             float(norms[k])) for k in range(count)], status


_PLANAR_MOTION_STATUS = {kernels.PLANAR_MOTION_OK: "ok", kernels.PLANAR_MOTION_ZERO_TENSOR: "zero_tensor",
                         kernels.PLANAR_MOTION_REPEATED: "repeated_root", kernels.PLANAR_MOTION_COINCIDENT: "coincident",
                         kernels.PLANAR_MOTION_AT_INFINITY: "one_at_infinity"}


def _planar_covariances(q, u, w, perspective, focal, model: FlowErrorModel, inliers, solutions, cfg):
    """Covariances (6x6) of planar solutions (camera ``(omega, v)`` pairs): the spatial
    sandwich of the eight planar-flow parameters, propagated through Kanatani's closed form
    by central differences (each perturbed solution matched to its own by omega)."""
    if not perspective:
        return [None] * len(solutions)
    wi = w * inliers
    fit = fit_planar_flow(q[:, 0], q[:, 1], u[:, 0], u[:, 1], weights=wi, robust="cauchy", tol=cfg.planar_tol)
    if not fit.ok:
        return [None] * len(solutions)
    theta = fit.params.as_array()
    G = planar_design(q[:, 0], q[:, 1]).reshape(len(q), 2, 8)
    fw = fit.weights
    res = u[:, :2] - G @ theta
    Gw = G * fw[:, None, None]
    C8 = sandwich_covariance(np.einsum("nki,nkj->ij", Gw, G), np.einsum("nki,nk->ni", Gw, res), q[:, :2] * focal,
                             model)
    if C8 is None:
        return [None] * len(solutions)
    steps = 1e-3 * np.sqrt(np.clip(np.diag(C8), 1e-300, None))
    covs = []
    for omega0, v0 in solutions:
        J = np.zeros((6, 8))
        ok = True
        for k in range(8):
            ends = []
            for sign in (1.0, -1.0):
                th = theta.copy()
                th[k] += sign * steps[k]
                cands = _planar_candidates(q, inliers, th)[0]
                if not cands:
                    ok = False
                    break
                c = min(cands, key=lambda c: float(np.linalg.norm(c[1] - omega0)))
                v = c[2] if float(c[2] @ v0) >= 0 else -c[2]
                ends.append(np.concatenate([c[1], v]))
            if not ok:
                break
            J[:, k] = (ends[0] - ends[1]) / (2 * steps[k])
        covs.append(inflate_heading(J @ C8 @ J.T, model) if ok and np.all(np.isfinite(J)) else None)
    return covs


def _planar_solutions(q, u, w, inliers, diagnostics, method, cfg: EstimatorConfig) -> Optional[Egomotion]:
    """Camera motion from Kanatani's closed form on a robust planar fit (normalized units)."""
    fit = fit_planar_flow(q[:, 0], q[:, 1], u[:, 0], u[:, 1], weights=w, robust="cauchy", tol=cfg.planar_tol)
    if not fit.ok:
        return None
    candidates, planar_status = _planar_candidates(q, inliers, fit.params)
    if not candidates:
        return None
    results = []
    for consistent, omega_cam, v_cam, (p, q_), speed_over_depth in candidates:
        normal = np.array([-p, -q_, 1.0])
        plane = PlaneGeometry(normal / np.linalg.norm(normal), (p, q_), float(speed_over_depth), consistent)
        results.append(Egomotion(omega_cam, v_cam, Status.PLANAR, inliers, None, (), model="planar",
                                 residual_rms=fit.residual_rms, plane=plane,
                                 diagnostics={**diagnostics, "planar_status": planar_status}, method=method))
    return replace(results[0], alternatives=tuple(results[1:]))
