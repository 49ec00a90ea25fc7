"""Rays and flows as the cost (75) of Ma, Kosecka and Sastry evaluates them (:class:`Rays`, the
compiled kernels' columns), and the rotation-only flow model (Kanatani's rotational field).
"""

from __future__ import annotations

from dataclasses import dataclass

from typing import Optional

import numpy as np

from .. import kernels
from ..epipolar import depths_from_flow, epipolar_residuals, rotational_flow_basis


# --------------------------------------------------------------------------- refinement
def tangent_basis(v: np.ndarray) -> np.ndarray:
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


class Rays:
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

    def subset(self, idx) -> "Rays":
        return Rays(self.q[idx], self.u[idx], self.perspective)

    def residuals(self, omega, v) -> np.ndarray:
        """Normalized epipolar residuals (75) of one motion (scene convention), (N,)."""
        if not self.perspective:
            return epipolar_residuals(self.q, self.u, omega, v, False, self.qxu, self.q2)
        return kernels.epipolar_residuals(self.x, self.y, self.u1, self.u2, vec3(omega), vec3(v))

    def residuals_and_jacobian(self, omega, v):
        """Residuals r (N,) and their derivatives (6, N) by (omega, v), scene convention.

        With ``num = v.(q x u) + (w.q)(q.v) - |q|^2 (w.v)`` and ``d = |P (v x q)|``:
        ``d num/d w = (q.v) q - |q|^2 v``, ``d num/d v = q x u + (w.q) q - |q|^2 w``,
        ``d r = (d num - r d d) / d``.
        """
        if not self.perspective:
            return self._residuals_and_jacobian_spherical(omega, v)
        return kernels.residuals_jacobian(self.x, self.y, self.u1, self.u2, vec3(omega), vec3(v))

    def depths(self, omega, v) -> np.ndarray:
        """Depths (Remark 2, :func:`depths_from_flow`) of scene motion ``(omega, v)``."""
        if not self.perspective:
            return depths_from_flow(self.q, self.u, omega, v)
        return kernels.depths(self.x, self.y, self.u1, self.u2, vec3(omega), vec3(v))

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


def rotation_matrix(rotation_vector) -> np.ndarray:
    """``exp_so3`` of one rotation vector (compiled: a pass's bookkeeping)."""
    return kernels.rotation_matrix(vec3(rotation_vector))


def vec3(a) -> np.ndarray:
    """A float64 3-vector for the kernels."""
    return np.ascontiguousarray(a, dtype=np.float64)


def as_weights(w) -> np.ndarray:
    return np.ascontiguousarray(w, dtype=np.float64)


# --------------------------------------------------------------------------- models for selection
def rotation_design(q, u, perspective):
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


def fit_rotation(q, u, w, perspective):
    """Rotation-only model (scene omega) by weighted least squares; residual norms (N,).

    Perspective rotational flow: ``u = -xy w1 + (1 + x^2) w2 - y w3``,
    ``v = -(1 + y^2) w1 + xy w2 + x w3``; spherical: ``u = w x q``.
    """
    if perspective:
        omega, res, ok = kernels.fit_rotation(*kernel_columns(q, u), as_weights(w))
        if ok:
            return omega, res
    G, b = rotation_design(q, u, perspective)
    Gw = G * w[:, None, None]
    H = np.einsum("nki,nkj->ij", Gw, G)
    omega = np.linalg.lstsq(H, np.einsum("nki,nk->i", Gw, b), rcond=None)[0]  # also for a singular H
    res = b - G @ omega
    return omega, np.linalg.norm(res, axis=1)


def kernel_columns(q, u):
    """The contiguous columns ``x, y, u1, u2`` of perspective rays and flows (for the kernels)."""
    return (np.ascontiguousarray(q[:, 0]), np.ascontiguousarray(q[:, 1]), np.ascontiguousarray(u[:, 0]),
            np.ascontiguousarray(u[:, 1]))


def flow_span(u, used) -> float:
    """The 95th percentile (by rank) of the used flows' magnitudes."""
    mags = np.sqrt(np.einsum("ij,ij->i", u[used], u[used]))
    k95 = int(0.95 * (len(mags) - 1))
    return float(np.partition(mags, k95)[k95])


def rms(values: np.ndarray, mask: Optional[np.ndarray] = None) -> float:
    """RMS of ``values[mask]`` (all without a mask; NaN when empty)."""
    mask = np.ones(len(values), bool) if mask is None else mask
    return float(kernels.masked_rms(np.ascontiguousarray(values, dtype=np.float64), mask))


@dataclass(frozen=True)
class PassFlows:
    """One estimation pass's flows as its phases use them: the rays and flows, their weights
    ``w`` (0: not used), ``used`` (``w > 0``), the outliers' span (flow units: outliers are
    modelled as uniform over +-span) and, once the noise scale is known, the inlier threshold
    ``tau`` of the normalized epipolar distance."""

    rays: Rays
    w: np.ndarray
    used: np.ndarray
    span: float
    tau: float = float("nan")
