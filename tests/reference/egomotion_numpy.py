"""The numpy implementations the compiled kernels replaced (flowmotion before the compiled
hot path, commit a2a04df), kept as the reference tests/test_kernels.py compares against.
Copied verbatim but for ``np.linalg.solve`` in place of the LAPACK shortcut."""

import numpy as np

from flowmotion.core.epipolar import (epipolar_residuals, essential_design, project_special_symmetric,
                                      rotational_flow_basis, velocities_from_special_symmetric)
from flowmotion.core.robust import MAD_GAUSS, m_estimator_weights

MIN_GENERAL_SAMPLES = 8


def _solve_small(A, b):
    return np.linalg.solve(A, b)


class _Cfg:
    inlier_sigmas = 3.0
    scale_iterations = 3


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
    shares: for perspective rays the columns ``x, y, u1, u2``, ``c = x u2 - y u1`` (the
    third component of ``q x u``) and ``|q|^2``, so that a residual and its Jacobian are a
    few dozen operations on length-N vectors."""

    def __init__(self, q: np.ndarray, u: np.ndarray, perspective: bool):
        self.q, self.u, self.perspective = q, u, perspective
        self.q2 = np.einsum("ij,ij->i", q, q)
        if perspective:
            self.x, self.y = np.ascontiguousarray(q[:, 0]), np.ascontiguousarray(q[:, 1])
            self.u1, self.u2 = np.ascontiguousarray(u[:, 0]), np.ascontiguousarray(u[:, 1])
            self.c = self.x * self.u2 - self.y * self.u1
        else:
            self.qxu = np.cross(q, u)

    def __len__(self) -> int:
        return len(self.q)

    def subset(self, idx) -> "_Rays":
        return _Rays(self.q[idx], self.u[idx], self.perspective)

    def residuals(self, omega, v) -> np.ndarray:
        """Normalized epipolar residuals (75) of one motion (scene convention), (N,)."""
        if not self.perspective:
            return epipolar_residuals(self.q, self.u, omega, v, False, self.qxu, self.q2)
        w0, w1, w2 = omega
        v0, v1, v2 = v
        x, y = self.x, self.y
        num = v1 * self.u1 - v0 * self.u2 + v2 * self.c + (w0 * x + w1 * y + w2) * (v0 * x + v1 * y + v2) \
            - self.q2 * (w0 * v0 + w1 * v1 + w2 * v2)
        a = v1 - v2 * y
        b = v2 * x - v0
        return num / np.maximum(np.sqrt(a * a + b * b), 1e-300)

    def residuals_and_jacobian(self, omega, v):
        """Residuals r (N,) and their derivatives (6, N) by (omega, v), scene convention.

        With ``num = v.(q x u) + (w.q)(q.v) - |q|^2 (w.v)`` and ``d = |P (v x q)|``:
        ``d num/d w = (q.v) q - |q|^2 v``, ``d num/d v = q x u + (w.q) q - |q|^2 w``,
        ``d r = (d num - r d d) / d``.
        """
        if not self.perspective:
            return self._residuals_and_jacobian_spherical(omega, v)
        w0, w1, w2 = omega
        v0, v1, v2 = v
        x, y, q2 = self.x, self.y, self.q2
        qv = v0 * x + v1 * y + v2
        qw = w0 * x + w1 * y + w2
        num = v1 * self.u1 - v0 * self.u2 + v2 * self.c + qw * qv - q2 * (w0 * v0 + w1 * v1 + w2 * v2)
        a = v1 - v2 * y
        b = v2 * x - v0
        inv = 1.0 / np.maximum(np.sqrt(a * a + b * b), 1e-300)
        r = num * inv
        J = np.empty((6, len(x)))
        J[0] = (qv * x - q2 * v0) * inv
        J[1] = (qv * y - q2 * v1) * inv
        J[2] = (qv - q2 * v2) * inv
        rd = r * inv * inv  # grad d = (-b, a, b x - a y) / d
        J[3] = (qw * x - self.u2 - q2 * w0) * inv + rd * b
        J[4] = (qw * y + self.u1 - q2 * w1) * inv - rd * a
        J[5] = (self.c + qw - q2 * w2) * inv - rd * (b * x - a * y)
        return r, J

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


def _refine(rays, omega, v, weights, iterations=30, robust_scale=None, tol=1e-10, loss="cauchy",
            outlier_span=None):
    """Levenberg-Marquardt on the normalized epipolar cost (75) over omega and v on S^2.

    With ``robust_scale`` the weights are re-computed each iteration with the M-estimator
    ``loss`` (IRLS, or ``"mixture"``: MLESAC posteriors); otherwise they are fixed.
    Returns omega, v, r, J (5, N) in (omega, tangent of v), B (the tangent basis).
    """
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
            step = -_solve_small(H + mu * (np.diag(H) + 1e-30) * eye, g)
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


def _fit_rotation(q, u, w, perspective):
    """Rotation-only model (scene omega) by weighted least squares; residual norms (N,).

    Perspective rotational flow: ``u = -xy w1 + (1 + x^2) w2 - y w3``,
    ``v = -(1 + y^2) w1 + xy w2 + x w3``; spherical: ``u = w x q``.
    """
    G, b = _rotation_design(q, u, perspective)
    Gw = G * w[:, None, None]
    H = np.einsum("nki,nkj->ij", Gw, G)
    omega = np.linalg.lstsq(H, np.einsum("nki,nk->i", Gw, b), rcond=None)[0]
    res = b - G @ omega
    return omega, np.linalg.norm(res, axis=1)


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


class _HypothesisScores:
    """Squared residuals (75) of many hypotheses at the same flows, as two matrix products.

    For perspective rays the numerator ``v.(q x u) + (w.q)(q.v) - |q|^2 (w.v)`` is linear in
    ``(v, w v^T, w.v)`` and the squared denominator ``(v2 - v3 y)^2 + (v3 x - v1)^2`` in
    ``(v1^2 + v2^2, -2 v1 v3, -2 v2 v3, v3^2)``; the flows' factors are computed once.
    """

    def __init__(self, q: np.ndarray, u: np.ndarray, perspective: bool):
        self.q, self.u, self.perspective = q, u, perspective
        s = len(q)
        qxu, q2 = np.cross(q, u), np.sum(q * q, axis=1)
        self.qxu, self.q2 = qxu, q2
        if perspective:
            x, y = q[:, 0], q[:, 1]
            self.num_factors = np.concatenate([qxu, (q[:, :, None] * q[:, None, :]).reshape(s, 9), -q2[:, None]],
                                              axis=1).T  # (13, S)
            self.den_factors = np.stack([np.ones(s), x, y, x * x + y * y])  # (4, S)

    def squared_residuals(self, omega: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(B, S) for hypotheses omega, v (B, 3) (scene convention)."""
        if not self.perspective:
            r = epipolar_residuals(self.q, self.u, omega, v, False, self.qxu, self.q2)
            return r * r
        b = len(omega)
        wv = np.einsum("bi,bi->b", omega, v)
        m = np.concatenate([v, (omega[:, :, None] * v[:, None, :]).reshape(b, 9), wv[:, None]], axis=1)
        d = np.stack([v[:, 0] ** 2 + v[:, 1] ** 2, -2 * v[:, 0] * v[:, 2], -2 * v[:, 1] * v[:, 2], v[:, 2] ** 2], axis=1)
        num = m @ self.num_factors
        return num * num / np.maximum(d @ self.den_factors, 1e-300)


def _noise_scale(r, used, w, cfg=_Cfg) -> float:
    """MAD, then the RMS of the residuals within ``inlier_sigmas`` (the MAD alone is
    inflated by outliers; a Gaussian tail beyond 3 sigma holds 0.3 %)."""
    sigma = max(MAD_GAUSS * float(np.median(np.abs(r[used]))), 1e-15)
    for _ in range(cfg.scale_iterations):
        core = used & (np.abs(r) <= cfg.inlier_sigmas * sigma)
        if np.count_nonzero(core) < MIN_GENERAL_SAMPLES:
            break
        sigma = max(float(np.sqrt(np.average(r[core] ** 2, weights=w[core]))), 1e-15)
    return sigma
