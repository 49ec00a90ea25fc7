"""Compiled kernels of the per-pair hot path (numba ``@njit``, cached on disk).

The estimator (:mod:`flowmotion.core.egomotion`), the batched region fits
(:mod:`flowmotion.core.planar_fit`) and the sampler (:mod:`flowmotion.samples`) spend their
time in loops over a few thousand flow samples. Written as numpy expressions those loops
cost thousands of small array calls per frame pair, and most of the time was the calls'
dispatch, not their arithmetic; here each loop is one fused pass over the samples.

Every kernel computes what a numpy expression in the calling module computed before (the
formulas are cited there, with the paper's equations); ``tests/test_kernels.py`` compares
each with a plain numpy reference on random input. Conventions are those of
:mod:`flowmotion.core.epipolar`: Ma's scene motion ``(omega, v)``, perspective rays
``q = (x, y, 1)`` and flows ``u = (u1, u2, 0)``.

All kernels live in this one file on purpose: numba's on-disk cache tracks the source file
of a compiled function, not the files of the functions it calls, so a helper in another file
could change without the kernels that inline it being recompiled.

Compilation happens once per machine and Python environment (``cache=True``: the compiled
code is stored beside this file in ``__pycache__``, or in numba's per-user cache directory
when that is not writable); later runs load it in milliseconds.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Reassociation lets LLVM vectorise the reductions over samples; no flag that assumes the
# absence of NaN or infinity (the kernels test for them).
_FAST = {"reassoc", "contract", "nsz"}
# error_model="numpy": a division by zero gives inf or NaN as in numpy, not an exception.
_JIT = dict(cache=True, nogil=True, fastmath=_FAST, error_model="numpy")
_JIT_EXACT = dict(cache=True, nogil=True, error_model="numpy")  # medians, sorts: no reassociation

LOSS_FIXED, LOSS_CAUCHY, LOSS_HUBER, LOSS_TUKEY, LOSS_MIXTURE = 0, 1, 2, 3, 4
CAUCHY_C, HUBER_C, TUKEY_C = 2.385, 1.345, 4.685  # flowmotion.core.robust.M_ESTIMATORS
SQRT_2PI = float(np.sqrt(2.0 * np.pi))


# --------------------------------------------------------------------------- small dense algebra
@njit(**_JIT)
def lu_solve(A, b):
    """Solve ``A x = b`` for one small square system by LU with partial pivoting (LAPACK's
    ``gesv``). Returns ``(x, ok)``; ``ok`` is False for an exactly singular pivot."""
    n = A.shape[0]
    M = A.copy()
    x = b.copy()
    for k in range(n):
        p = k
        big = abs(M[k, k])
        for i in range(k + 1, n):
            if abs(M[i, k]) > big:
                big = abs(M[i, k])
                p = i
        if big == 0.0:
            return x, False
        if p != k:
            for j in range(n):
                M[k, j], M[p, j] = M[p, j], M[k, j]
            x[k], x[p] = x[p], x[k]
        inv = 1.0 / M[k, k]
        for i in range(k + 1, n):
            f = M[i, k] * inv
            if f != 0.0:
                for j in range(k + 1, n):
                    M[i, j] -= f * M[k, j]
                x[i] -= f * x[k]
    for k in range(n - 1, -1, -1):
        s = x[k]
        for j in range(k + 1, n):
            s -= M[k, j] * x[j]
        x[k] = s / M[k, k]
    return x, True


@njit(**_JIT)
def null_vector_into(A, T, vs, taus, e):
    """Unit null vector of an ``m x n`` system ``A`` (m < n) into ``e`` (n,): the last column
    of the complete Q of ``A^T`` from Householder reflections (LAPACK's ``geqrf`` sign
    convention). ``T`` (n, m), ``vs`` (m, n), ``taus`` (m,) are work buffers."""
    m, n = A.shape
    for i in range(n):
        for j in range(m):
            T[i, j] = A[j, i]
    for k in range(m):
        alpha = T[k, k]
        xnorm2 = 0.0
        for i in range(k + 1, n):
            xnorm2 += T[i, k] * T[i, k]
        for i in range(n):
            vs[k, i] = 0.0
        if xnorm2 == 0.0:
            taus[k] = 0.0
            continue
        beta = -np.sqrt(alpha * alpha + xnorm2)
        if alpha < 0:
            beta = -beta
        tau = (beta - alpha) / beta
        scale = 1.0 / (alpha - beta)
        vs[k, k] = 1.0
        for i in range(k + 1, n):
            vs[k, i] = T[i, k] * scale
        taus[k] = tau
        for j in range(k, m):  # apply H_k = I - tau v v^T to the remaining columns
            d = 0.0
            for i in range(k, n):
                d += vs[k, i] * T[i, j]
            d *= tau
            for i in range(k, n):
                T[i, j] -= d * vs[k, i]
    for i in range(n):
        e[i] = 0.0
    e[n - 1] = 1.0
    for k in range(m - 1, -1, -1):  # Q e_n = H_0 ... H_{m-1} e_n
        if taus[k] == 0.0:
            continue
        d = 0.0
        for i in range(k, n):
            d += vs[k, i] * e[i]
        d *= taus[k]
        for i in range(k, n):
            e[i] -= d * vs[k, i]


@njit(**_JIT)
def null_vector(A):
    """Unit null vector of an ``m x n`` system (m < n) (:func:`null_vector_into`)."""
    m, n = A.shape
    e = np.empty(n)
    null_vector_into(A, np.empty((n, m)), np.empty((m, n)), np.empty(m), e)
    return e


@njit(**_JIT)
def r_factor(A):
    """The upper-triangular ``R`` (n, n) of a Householder QR of ``A`` (m, n), m >= n: the
    same singular values and right singular vectors as ``A`` at the cost of one pass."""
    m, n = A.shape
    T = A.copy()
    v = np.empty(m)
    for k in range(n):
        xnorm2 = 0.0
        for i in range(k + 1, m):
            xnorm2 += T[i, k] * T[i, k]
        if xnorm2 == 0.0:
            continue
        alpha = T[k, k]
        beta = -np.sqrt(alpha * alpha + xnorm2)
        if alpha < 0:
            beta = -beta
        tau = (beta - alpha) / beta
        scale = 1.0 / (alpha - beta)
        v[k] = 1.0
        for i in range(k + 1, m):
            v[i] = T[i, k] * scale
        for j in range(k, n):
            d = 0.0
            for i in range(k, m):
                d += v[i] * T[i, j]
            d *= tau
            for i in range(k, m):
                T[i, j] -= d * v[i]
    R = np.zeros((n, n))
    for i in range(n):
        for j in range(i, n):
            R[i, j] = T[i, j]
    return R


@njit(**_JIT)
def _eig_vector(a00, a01, a02, a11, a12, a22, lam):
    """Unit eigenvector of a symmetric 3x3 for eigenvalue ``lam``: the largest cross product
    of two rows of ``A - lam I``."""
    m00, m11, m22 = a00 - lam, a11 - lam, a22 - lam
    # rows r0 = (m00, a01, a02), r1 = (a01, m11, a12), r2 = (a02, a12, m22)
    c0 = (a01 * a12 - a02 * m11, a02 * a01 - m00 * a12, m00 * m11 - a01 * a01)
    c1 = (a01 * m22 - a02 * a12, a02 * a02 - m00 * m22, m00 * a12 - a01 * a02)
    c2 = (m11 * m22 - a12 * a12, a12 * a02 - a01 * m22, a01 * a12 - m11 * a02)
    n0 = c0[0] * c0[0] + c0[1] * c0[1] + c0[2] * c0[2]
    n1 = c1[0] * c1[0] + c1[1] * c1[1] + c1[2] * c1[2]
    n2 = c2[0] * c2[0] + c2[1] * c2[1] + c2[2] * c2[2]
    if n0 >= n1 and n0 >= n2:
        c, nn = c0, n0
    elif n1 >= n2:
        c, nn = c1, n1
    else:
        c, nn = c2, n2
    inv = 1.0 / np.sqrt(max(nn, 1e-300))
    return c[0] * inv, c[1] * inv, c[2] * inv


@njit(**_JIT)
def eigh_sym3(a00, a01, a02, a11, a12, a22, V):
    """Eigenvalues (descending) of a symmetric 3x3 and its eigenvectors into the columns of
    ``V`` (3, 3), closed form (:func:`flowmotion.core.epipolar.eigh_symmetric_3x3`)."""
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0)
    safe = p if p > 0 else 1.0
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    ratio = det / (2.0 * safe * safe * safe)
    ratio = min(max(ratio, -1.0), 1.0)
    phi = np.arccos(ratio) / 3.0
    l1 = q + 2.0 * p * np.cos(phi)
    l3 = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    l2 = 3.0 * q - l1 - l3
    v1 = _eig_vector(a00, a01, a02, a11, a12, a22, l1)
    v3 = _eig_vector(a00, a01, a02, a11, a12, a22, l3)
    d = v3[0] * v1[0] + v3[1] * v1[1] + v3[2] * v1[2]
    w0, w1, w2 = v3[0] - d * v1[0], v3[1] - d * v1[1], v3[2] - d * v1[2]
    nn = max(np.sqrt(w0 * w0 + w1 * w1 + w2 * w2), 1e-300)
    w0, w1, w2 = w0 / nn, w1 / nn, w2 / nn
    V[0, 0], V[1, 0], V[2, 0] = v1[0], v1[1], v1[2]
    V[0, 2], V[1, 2], V[2, 2] = w0, w1, w2
    V[0, 1] = w1 * v1[2] - w2 * v1[1]  # v2 = v3 x v1
    V[1, 1] = w2 * v1[0] - w0 * v1[2]
    V[2, 1] = w0 * v1[1] - w1 * v1[0]
    return l1, l2, l3


@njit(**_JIT)
def _det3(M):
    return (M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1]) - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
            + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]))


@njit(**_JIT)
def motion_from_essential(e, V1, V, U, out):
    """Steps 2-4 of the four-step algorithm (Ma et al. eq. 61-66) on an essential vector
    ``e`` (9,): writes scene ``(omega, v0)`` with ``|v0| = 1`` into ``out`` (6,) and returns
    ``(ok, eigenvalues of s)``. ``V1, V, U`` (3, 3) are work buffers."""
    norm = np.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    if not norm > 0:
        return False, np.nan, np.nan, np.nan
    inv = 1.0 / norm
    out[3], out[4], out[5] = e[0] * inv, e[1] * inv, e[2] * inv
    lam1, lam2, lam3 = eigh_sym3(e[3] * inv, e[4] * inv, e[5] * inv, e[6] * inv, e[7] * inv, e[8] * inv, V1)
    if _det3(V1) < 0:
        for i in range(3):
            for j in range(3):
                V1[i, j] = -V1[i, j]
    l1 = max(lam1, 0.0)  # Remark 1's clamps, then Theorem 5's projection (eq. 63)
    l2 = lam2
    l3 = min(lam3, 0.0)
    sig1 = (2 * l1 + l2 - l3) / 3
    sig2 = (l1 + 2 * l2 + l3) / 3
    sig3 = (2 * l3 + l2 - l1) / 3
    lam = sig1 - sig3
    ratio = -sig2 / lam if lam > 0 else 0.0
    theta = np.arccos(min(max(ratio, -1.0), 1.0))
    a = theta / 2 - np.pi / 2
    ca, sa = np.cos(a), np.sin(a)
    ct, st = np.cos(theta), np.sin(theta)
    for i in range(3):  # V = V1 R_Y(a)^T; U = -V R_Y(theta) (velocities_from_special_symmetric)
        V[i, 0] = ca * V1[i, 0] + sa * V1[i, 2]
        V[i, 1] = V1[i, 1]
        V[i, 2] = -sa * V1[i, 0] + ca * V1[i, 2]
    for i in range(3):
        U[i, 0] = -(ct * V[i, 0] - st * V[i, 2])
        U[i, 1] = -V[i, 1]
        U[i, 2] = -(st * V[i, 0] + ct * V[i, 2])
    du = _det3(U)
    v0, v1, v2 = out[3], out[4], out[5]
    best = -np.inf
    for k in range(4):  # eq. (65)'s four velocities, the one with v . v0 largest (66)
        sign = 1.0 if k % 2 == 0 else -1.0
        if k < 2:  # (omega, v) = +-(lam det(U) U e3, V e3)
            d = sign * (V[0, 2] * v0 + V[1, 2] * v1 + V[2, 2] * v2)
            if d > best:
                best = d
                for i in range(3):
                    out[i] = sign * lam * U[i, 2] * du
        else:  # +-(lam V e3, det(U) U e3)
            d = sign * du * (U[0, 2] * v0 + U[1, 2] * v1 + U[2, 2] * v2)
            if d > best:
                best = d
                for i in range(3):
                    out[i] = sign * lam * V[i, 2]
    return True, lam1, lam2, lam3


@njit(**_JIT)
def linear_motion(x, y, u1, u2, w):
    """The four-step linear algorithm (Ma et al. eq. 49-66) on weighted perspective flows:
    scene ``(omega (3,), v0 (3,), singular values of the N x 9 system (9,), eigenvalues of
    its symmetric part (3,), ok)``; the null vector from the SVD of the system's R factor."""
    n = x.shape[0]
    A = np.empty((n, 9))
    for i in range(n):
        sw = np.sqrt(w[i])
        xi, yi, a1, a2 = x[i], y[i], u1[i], u2[i]
        A[i, 0] = -a2 * sw
        A[i, 1] = a1 * sw
        A[i, 2] = (a2 * xi - a1 * yi) * sw
        A[i, 3] = xi * xi * sw
        A[i, 4] = 2 * xi * yi * sw
        A[i, 5] = 2 * xi * sw
        A[i, 6] = yi * yi * sw
        A[i, 7] = 2 * yi * sw
        A[i, 8] = sw
    R = r_factor(A)
    _, sv, Vt = np.linalg.svd(R)
    e = Vt[8].copy()
    out = np.full(6, np.nan)
    ok, l1, l2, l3 = motion_from_essential(e, np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), out)
    lam = np.array([l1, l2, l3])
    return out[:3].copy(), out[3:].copy(), sv, lam, ok


@njit(**_JIT)
def tangent_basis(v):
    """Orthonormal 3x2 basis of the plane perpendicular to the unit vector ``v``."""
    v0, v1, v2 = v[0], v[1], v[2]
    a0, a1, a2 = abs(v0), abs(v1), abs(v2)
    if a0 <= a1 and a0 <= a2:
        b0, b1, b2 = 0.0, v2, -v1
    elif a1 <= a2:
        b0, b1, b2 = -v2, 0.0, v0
    else:
        b0, b1, b2 = v1, -v0, 0.0
    norm = np.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    b0, b1, b2 = b0 / norm, b1 / norm, b2 / norm
    B = np.empty((3, 2))
    B[0, 0], B[1, 0], B[2, 0] = b0, b1, b2
    B[0, 1] = v1 * b2 - v2 * b1
    B[1, 1] = v2 * b0 - v0 * b2
    B[2, 1] = v0 * b1 - v1 * b0
    return B


# --------------------------------------------------------------------------- the epipolar cost (75)
@njit(**_JIT)
def epipolar_residuals(x, y, u1, u2, omega, v):
    """Normalized epipolar residuals (Ma et al. eq. 75) of one scene motion, perspective rays."""
    n = x.shape[0]
    w0, w1, w2 = omega[0], omega[1], omega[2]
    v0, v1, v2 = v[0], v[1], v[2]
    wv = w0 * v0 + w1 * v1 + w2 * v2
    r = np.empty(n)
    for i in range(n):
        xi, yi = x[i], y[i]
        q2 = xi * xi + yi * yi + 1.0
        num = v1 * u1[i] - v0 * u2[i] + v2 * (xi * u2[i] - yi * u1[i]) \
            + (w0 * xi + w1 * yi + w2) * (v0 * xi + v1 * yi + v2) - q2 * wv
        a = v1 - v2 * yi
        b = v2 * xi - v0
        r[i] = num / max(np.sqrt(a * a + b * b), 1e-300)
    return r


@njit(**_JIT)
def _residuals_jacobian(x, y, u1, u2, w0, w1, w2, v0, v1, v2, r, J, weights):
    """Residuals (75) into ``r`` (N,) and their derivatives by (omega, v) into ``J`` (6, N);
    returns ``sum weights r^2``."""
    n = x.shape[0]
    wv = w0 * v0 + w1 * v1 + w2 * v2
    cost = 0.0
    for i in range(n):
        xi, yi, a1, a2 = x[i], y[i], u1[i], u2[i]
        q2 = xi * xi + yi * yi + 1.0
        c = xi * a2 - yi * a1
        qv = v0 * xi + v1 * yi + v2
        qw = w0 * xi + w1 * yi + w2
        num = v1 * a1 - v0 * a2 + v2 * c + qw * qv - q2 * wv
        a = v1 - v2 * yi
        b = v2 * xi - v0
        inv = 1.0 / max(np.sqrt(a * a + b * b), 1e-300)
        ri = num * inv
        r[i] = ri
        cost += weights[i] * ri * ri
        J[0, i] = (qv * xi - q2 * v0) * inv
        J[1, i] = (qv * yi - q2 * v1) * inv
        J[2, i] = (qv - q2 * v2) * inv
        rd = ri * inv * inv
        J[3, i] = (qw * xi - a2 - q2 * w0) * inv + rd * b
        J[4, i] = (qw * yi + a1 - q2 * w1) * inv - rd * a
        J[5, i] = (c + qw - q2 * w2) * inv - rd * (b * xi - a * yi)
    return cost


@njit(**_JIT)
def residuals_jacobian(x, y, u1, u2, omega, v):
    """``(r (N,), J (6, N))``: residuals (75) and their derivatives by (omega, v)."""
    n = x.shape[0]
    r = np.empty(n)
    J = np.empty((6, n))
    _residuals_jacobian(x, y, u1, u2, omega[0], omega[1], omega[2], v[0], v[1], v[2], r, J, np.zeros(n))
    return r, J


@njit(**_JIT)
def _robust_weights(r, weights, loss, scale, state, out):
    """IRLS weights of the residuals ``r`` into ``out``: the prior ``weights`` times the
    M-estimator's ``psi(z)/z`` of ``z = |r| / scale`` or, for the mixture, the MLESAC
    posterior of a Gaussian inlier / uniform outlier mixture (``state = [sigma,
    inlier_fraction, outlier_density]`` updated by its M-step)."""
    n = r.shape[0]
    if loss == LOSS_MIXTURE:
        sigma, eps, density = state[0], state[1], state[2]
        norm = 1.0 / (SQRT_2PI * sigma)
        total = 0.0
        total_r2 = 0.0
        for i in range(n):
            z = r[i] / sigma
            g = np.exp(-0.5 * z * z) * norm
            post = eps * g / (eps * g + (1 - eps) * density)
            total += post
            total_r2 += post * r[i] * r[i]
            out[i] = weights[i] * post
        if total > 0:
            state[1] = min(max(total / n, 0.05), 0.999)
            state[0] = max(np.sqrt(total_r2 / total), sigma * 0.5)
        return
    inv = 1.0 / scale
    for i in range(n):
        z = abs(r[i]) * inv
        if loss == LOSS_CAUCHY:
            t = z / CAUCHY_C
            out[i] = weights[i] / (1.0 + t * t)
        elif loss == LOSS_HUBER:
            out[i] = weights[i] * (1.0 if z <= HUBER_C else HUBER_C / max(z, 1e-300))
        elif loss == LOSS_TUKEY:
            t = z / TUKEY_C
            out[i] = weights[i] * ((1.0 - t * t) ** 2 if t < 1.0 else 0.0)
        else:
            out[i] = weights[i]


@njit(**_JIT)
def _normal_5(J6, r, w, B, H, g):
    """Gauss-Newton's ``H = J W J^T`` (5, 5) and ``g = J W r`` (5,) with ``J`` the
    derivatives by (omega, tangent of v): rows 3-5 of ``J6`` projected on the basis ``B``.
    Returns ``sum w r^2``."""
    n = r.shape[0]
    b00, b10, b20, b01, b11, b21 = B[0, 0], B[1, 0], B[2, 0], B[0, 1], B[1, 1], B[2, 1]
    h00 = h01 = h02 = h03 = h04 = h11 = h12 = h13 = h14 = h22 = h23 = h24 = h33 = h34 = h44 = 0.0
    g0 = g1 = g2 = g3 = g4 = 0.0
    cost = 0.0
    for i in range(n):
        wi = w[i]
        ri = r[i]
        j0, j1, j2 = J6[0, i], J6[1, i], J6[2, i]
        j3 = b00 * J6[3, i] + b10 * J6[4, i] + b20 * J6[5, i]
        j4 = b01 * J6[3, i] + b11 * J6[4, i] + b21 * J6[5, i]
        a0, a1, a2, a3, a4 = wi * j0, wi * j1, wi * j2, wi * j3, wi * j4
        h00 += a0 * j0
        h01 += a0 * j1
        h02 += a0 * j2
        h03 += a0 * j3
        h04 += a0 * j4
        h11 += a1 * j1
        h12 += a1 * j2
        h13 += a1 * j3
        h14 += a1 * j4
        h22 += a2 * j2
        h23 += a2 * j3
        h24 += a2 * j4
        h33 += a3 * j3
        h34 += a3 * j4
        h44 += a4 * j4
        g0 += a0 * ri
        g1 += a1 * ri
        g2 += a2 * ri
        g3 += a3 * ri
        g4 += a4 * ri
        cost += wi * ri * ri
    H[0, 0], H[0, 1], H[0, 2], H[0, 3], H[0, 4] = h00, h01, h02, h03, h04
    H[1, 1], H[1, 2], H[1, 3], H[1, 4] = h11, h12, h13, h14
    H[2, 2], H[2, 3], H[2, 4] = h22, h23, h24
    H[3, 3], H[3, 4] = h33, h34
    H[4, 4] = h44
    for a in range(5):
        for b in range(a):
            H[a, b] = H[b, a]
    g[0], g[1], g[2], g[3], g[4] = g0, g1, g2, g3, g4
    return cost


@njit(**_JIT)
def refine(x, y, u1, u2, omega, v, weights, iterations, loss, robust_scale, outlier_span, tol):
    """Levenberg-Marquardt on the normalized epipolar cost (75) over omega and v on S^2.

    ``loss``: LOSS_FIXED (weights as given), an M-estimator (weights recomputed each
    iteration at ``robust_scale``) or LOSS_MIXTURE (MLESAC posteriors, outliers uniform over
    ``+-max(outlier_span, 3 robust_scale)``). Returns omega, v, r (N,), J (5, N) in
    (omega, tangent of v) and the tangent basis B (3, 2) - as
    :func:`flowmotion.core.egomotion._refine`.
    """
    n = x.shape[0]
    omega = omega.copy()
    v = v.copy()
    r = np.empty(n)
    J6 = np.empty((6, n))
    r_new = np.empty(n)
    J6_new = np.empty((6, n))
    w = weights.copy()
    state = np.zeros(3)
    if loss == LOSS_MIXTURE:
        state[0] = robust_scale
        state[1] = 0.9
        state[2] = 1.0 / (2.0 * max(outlier_span, 3 * robust_scale))
    _residuals_jacobian(x, y, u1, u2, omega[0], omega[1], omega[2], v[0], v[1], v[2], r, J6, w)
    mu = 1e-6
    H = np.zeros((5, 5))
    g = np.zeros(5)
    A = np.zeros((5, 5))
    step = np.zeros(5)
    for _ in range(iterations):
        if loss != LOSS_FIXED:
            _robust_weights(r, weights, loss, robust_scale, state, w)
        B = tangent_basis(v)
        cost = _normal_5(J6, r, w, B, H, g)
        improved = False
        for _t in range(8):
            for a in range(5):
                for b in range(5):
                    A[a, b] = H[a, b]
                A[a, a] += mu * (H[a, a] + 1e-30)
            sol, ok = lu_solve(A, g)
            if not ok:
                break
            for a in range(5):
                step[a] = -sol[a]
            wn0, wn1, wn2 = omega[0] + step[0], omega[1] + step[1], omega[2] + step[2]
            vn0 = v[0] + B[0, 0] * step[3] + B[0, 1] * step[4]
            vn1 = v[1] + B[1, 0] * step[3] + B[1, 1] * step[4]
            vn2 = v[2] + B[2, 0] * step[3] + B[2, 1] * step[4]
            vn = np.sqrt(vn0 * vn0 + vn1 * vn1 + vn2 * vn2)
            vn0, vn1, vn2 = vn0 / vn, vn1 / vn, vn2 / vn
            cost_new = _residuals_jacobian(x, y, u1, u2, wn0, wn1, wn2, vn0, vn1, vn2, r_new, J6_new, w)
            if cost_new <= cost:
                omega[0], omega[1], omega[2] = wn0, wn1, wn2
                v[0], v[1], v[2] = vn0, vn1, vn2
                r, r_new = r_new, r
                J6, J6_new = J6_new, J6
                mu = max(mu / 10, 1e-12)
                improved = True
                break
            mu *= 10
        size = np.sqrt(step[0] ** 2 + step[1] ** 2 + step[2] ** 2 + step[3] ** 2 + step[4] ** 2)
        if not improved or size < tol * (1 + np.sqrt(omega[0] ** 2 + omega[1] ** 2 + omega[2] ** 2)):
            break
    B = tangent_basis(v)
    J = np.empty((5, n))
    for i in range(n):
        J[0, i] = J6[0, i]
        J[1, i] = J6[1, i]
        J[2, i] = J6[2, i]
        J[3, i] = B[0, 0] * J6[3, i] + B[1, 0] * J6[4, i] + B[2, 0] * J6[5, i]
        J[4, i] = B[0, 1] * J6[3, i] + B[1, 1] * J6[4, i] + B[2, 1] * J6[5, i]
    return omega, v, r, J, B


@njit(**_JIT)
def gauss_newton_parts(J, w, r):
    """``H = (J w) J^T`` (k, k) and the scores ``s_i = w_i r_i J_i`` (N, k) of a fit."""
    k, n = J.shape
    H = np.zeros((k, k))
    S = np.empty((n, k))
    for i in range(n):
        wi = w[i]
        for a in range(k):
            wa = wi * J[a, i]
            S[i, a] = wa * r[i]
            for b in range(a, k):
                H[a, b] += wa * J[b, i]
    for a in range(k):
        for b in range(a):
            H[a, b] = H[b, a]
    return H, S


@njit(**_JIT)
def weighted_normal(J, w):
    """``(J w) J^T`` (k, k)."""
    k, n = J.shape
    H = np.zeros((k, k))
    for i in range(n):
        wi = w[i]
        for a in range(k):
            wa = wi * J[a, i]
            for b in range(a, k):
                H[a, b] += wa * J[b, i]
    for a in range(k):
        for b in range(a):
            H[a, b] = H[b, a]
    return H


# --------------------------------------------------------------------------- rotations
@njit(**_JIT)
def rotation_matrix(w):
    """``exp(hat(w))`` of a rotation vector (3,) (Rodrigues; Taylor series below 1e-4 rad,
    as :func:`flowmotion.core.lie.exp_so3`)."""
    t2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    theta = np.sqrt(t2)
    if theta < 1e-4:
        a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
    else:
        a = np.sin(theta) / theta
        b = (1.0 - np.cos(theta)) / t2
    K = np.zeros((3, 3))
    K[0, 1], K[0, 2], K[1, 2] = -w[2], w[1], -w[0]
    K[1, 0], K[2, 0], K[2, 1] = w[2], -w[1], w[0]
    R = np.eye(3)
    for i in range(3):
        for j in range(3):
            kk = 0.0
            for m in range(3):
                kk += K[i, m] * K[m, j]
            R[i, j] += a * K[i, j] + b * kk
    return R


@njit(**_JIT)
def rotation_vector(R):
    """Rotation vector (3,), angle in [0, pi], of a rotation matrix: through the quaternion
    (Shepperd's choice of the largest component), accurate near 0 and near pi."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    d = np.array([R[0, 0], R[1, 1], R[2, 2], tr])
    k = 3
    for i in range(3):
        if d[i] > d[k]:
            k = i
    q = np.empty(4)  # x, y, z, w
    if k == 3:
        q[3] = 1.0 + tr
        q[0] = R[2, 1] - R[1, 2]
        q[1] = R[0, 2] - R[2, 0]
        q[2] = R[1, 0] - R[0, 1]
    else:
        i = k
        j = (i + 1) % 3
        m = (j + 1) % 3
        q[i] = 1.0 - tr + 2.0 * R[i, i]
        q[j] = R[j, i] + R[i, j]
        q[m] = R[m, i] + R[i, m]
        q[3] = R[m, j] - R[j, m]
    norm = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    for i in range(4):
        q[i] /= norm
    if q[3] < 0:
        for i in range(4):
            q[i] = -q[i]
    s = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2])
    angle = 2.0 * np.arctan2(s, q[3])
    out = np.zeros(3)
    if s > 1e-300:
        f = angle / s
    else:
        f = 2.0 / q[3]  # small angle: 2 q_xyz
    for i in range(3):
        out[i] = f * q[i]
    return out


@njit(**_JIT)
def derotated_flow(x, y, x2, y2, R, dt):
    """Flow (u1, u2) per unit time from rays (x, y, 1) to the end points (x2, y2, 1) seen
    through the rotation removed: ``R^T q2`` put back on the image plane."""
    n = x.shape[0]
    u1 = np.empty(n)
    u2 = np.empty(n)
    inv_dt = 1.0 / dt
    for i in range(n):
        a, b = x2[i], y2[i]
        p0 = R[0, 0] * a + R[1, 0] * b + R[2, 0]
        p1 = R[0, 1] * a + R[1, 1] * b + R[2, 1]
        p2 = R[0, 2] * a + R[1, 2] * b + R[2, 2]
        u1[i] = (p0 / p2 - x[i]) * inv_dt
        u2[i] = (p1 / p2 - y[i]) * inv_dt
    return u1, u2


# --------------------------------------------------------------------------- RANSAC
@njit(**_JIT)
def ransac_batch(x, y, u1, u2, cumulative, draws, xs, ys, us1, us2, thr2):
    """Score minimal-sample hypotheses of the eight-flow linear algorithm (MSAC).

    ``draws`` (B, 8) uniform numbers pick the flows of each hypothesis by inverse transform
    of the weights' ``cumulative`` sum; each hypothesis is solved (null vector of its 8 x 9
    system, eq. 50-53; steps 2-4, eq. 61-66) and scored on the score samples ``xs, ys, us1,
    us2`` by ``sum min(r^2, thr2)`` of the residuals (75). Returns omega (B, 3), v (B, 3),
    cost (B,) (inf for an unusable hypothesis) and the share of score samples within the
    threshold of each.
    """
    n = x.shape[0]
    nb = draws.shape[0]
    s = xs.shape[0]
    omegas = np.full((nb, 3), np.nan)
    vs = np.full((nb, 3), np.nan)
    costs = np.full(nb, np.inf)
    inside = np.zeros(nb)
    A = np.empty((8, 9))
    T = np.empty((9, 8))
    refl = np.empty((8, 9))
    taus = np.empty(8)
    e = np.empty(9)
    V1 = np.empty((3, 3))
    V = np.empty((3, 3))
    U = np.empty((3, 3))
    out = np.empty(6)
    total = cumulative[n - 1]
    for b in range(nb):
        for k in range(8):
            j = np.searchsorted(cumulative, draws[b, k] * total)
            if j > n - 1:
                j = n - 1
            xi, yi, a1, a2 = x[j], y[j], u1[j], u2[j]
            A[k, 0] = -a2
            A[k, 1] = a1
            A[k, 2] = a2 * xi - a1 * yi
            A[k, 3] = xi * xi
            A[k, 4] = 2 * xi * yi
            A[k, 5] = 2 * xi
            A[k, 6] = yi * yi
            A[k, 7] = 2 * yi
            A[k, 8] = 1.0
        null_vector_into(A, T, refl, taus, e)
        ok = motion_from_essential(e, V1, V, U, out)[0]
        if not ok:
            continue
        w0, w1, w2 = out[0], out[1], out[2]
        v0, v1, v2 = out[3], out[4], out[5]
        if not (np.isfinite(w0) and np.isfinite(w1) and np.isfinite(w2)):
            continue
        wv = w0 * v0 + w1 * v1 + w2 * v2
        cost = 0.0
        count = 0
        for i in range(s):
            xi, yi = xs[i], ys[i]
            q2 = xi * xi + yi * yi + 1.0
            num = v1 * us1[i] - v0 * us2[i] + v2 * (xi * us2[i] - yi * us1[i]) \
                + (w0 * xi + w1 * yi + w2) * (v0 * xi + v1 * yi + v2) - q2 * wv
            a = v1 - v2 * yi
            bb = v2 * xi - v0
            r2 = num * num / max(a * a + bb * bb, 1e-300)
            if r2 < thr2:
                cost += r2
                count += 1
            else:
                cost += thr2
        if np.isfinite(cost):
            costs[b] = cost
            inside[b] = count / max(s, 1)
            omegas[b, 0], omegas[b, 1], omegas[b, 2] = w0, w1, w2
            vs[b, 0], vs[b, 1], vs[b, 2] = v0, v1, v2
    return omegas, vs, costs, inside


# --------------------------------------------------------------------------- scales, depths, models
@njit(**_JIT_EXACT)
def noise_scale(r, used, w, mad_gauss, inlier_sigmas, iterations, min_samples):
    """MAD of ``r[used]``, then the weighted RMS of the residuals within ``inlier_sigmas``
    scales, ``iterations`` times (``flowmotion.core.egomotion._noise_scale``)."""
    n = r.shape[0]
    count = 0
    for i in range(n):
        if used[i]:
            count += 1
    a = np.empty(count)
    k = 0
    for i in range(n):
        if used[i]:
            a[k] = abs(r[i])
            k += 1
    sigma = max(mad_gauss * np.median(a), 1e-15)
    for _ in range(iterations):
        lim = inlier_sigmas * sigma
        m = 0
        sw = 0.0
        swr = 0.0
        for i in range(n):
            if used[i] and abs(r[i]) <= lim:
                m += 1
                sw += w[i]
                swr += w[i] * r[i] * r[i]
        if m < min_samples:
            break
        sigma = max(np.sqrt(swr / sw), 1e-15)
    return sigma


@njit(**_JIT_EXACT)
def masked_abs_median(r, mask):
    """``median(|r[mask]|)`` (NaN for an empty mask)."""
    n = r.shape[0]
    count = 0
    for i in range(n):
        if mask[i]:
            count += 1
    if count == 0:
        return np.nan
    a = np.empty(count)
    k = 0
    for i in range(n):
        if mask[i]:
            a[k] = abs(r[i])
            k += 1
    return np.median(a)


@njit(**_JIT)
def depths(x, y, u1, u2, omega, v):
    """Depths (Remark 2) up to the scale of ``v``: ``lambda (u - w x q) x q = v x q`` in
    least squares per point (``flowmotion.core.epipolar.depths_from_flow``), perspective."""
    n = x.shape[0]
    w0, w1, w2 = omega[0], omega[1], omega[2]
    v0, v1, v2 = v[0], v[1], v[2]
    out = np.empty(n)
    for i in range(n):
        qx, qy = x[i], y[i]
        # d = u - w x q, q = (qx, qy, 1), u = (u1, u2, 0)
        d0 = u1[i] - (w1 * 1.0 - w2 * qy)
        d1 = u2[i] - (w2 * qx - w0 * 1.0)
        d2 = 0.0 - (w0 * qy - w1 * qx)
        # lhs = d x q
        l0 = d1 * 1.0 - d2 * qy
        l1 = d2 * qx - d0 * 1.0
        l2 = d0 * qy - d1 * qx
        # rhs = v x q
        h0 = v1 * 1.0 - v2 * qy
        h1 = v2 * qx - v0 * 1.0
        h2 = v0 * qy - v1 * qx
        den = l0 * l0 + l1 * l1 + l2 * l2
        out[i] = (l0 * h0 + l1 * h1 + l2 * h2) / max(den, 1e-300)
    return out


@njit(**_JIT)
def depth_sign_balance(depth, w):
    """``sum w sign(depth)``: which sign of v puts the weighted majority in front (Remark 2)."""
    s = 0.0
    for i in range(depth.shape[0]):
        d = depth[i]
        if d > 0:
            s += w[i]
        elif d < 0:
            s -= w[i]
    return s


@njit(**_JIT)
def behind_fractions(depth):
    """Shares of the depths below and above zero."""
    n = depth.shape[0]
    neg = 0
    pos = 0
    for i in range(n):
        if depth[i] < 0:
            neg += 1
        elif depth[i] > 0:
            pos += 1
    return neg / max(n, 1), pos / max(n, 1)


@njit(**_JIT)
def fit_rotation(x, y, u1, u2, w):
    """Rotation-only flow (scene omega) by weighted least squares, and the residual norms.

    Perspective rotational flow ``u = -xy w1 + (1 + x^2) w2 - y w3``,
    ``v = -(1 + y^2) w1 + xy w2 + x w3`` (``flowmotion.core.egomotion._fit_rotation``).
    Returns ``(omega, residual norms, ok)``.
    """
    n = x.shape[0]
    H = np.zeros((3, 3))
    g = np.zeros(3)
    for i in range(n):
        wi = w[i]
        if wi == 0.0:
            continue
        xi, yi = x[i], y[i]
        xy = xi * yi
        a0, a1, a2 = -xy, 1 + xi * xi, -yi
        b0, b1, b2 = -(1 + yi * yi), xy, xi
        H[0, 0] += wi * (a0 * a0 + b0 * b0)
        H[0, 1] += wi * (a0 * a1 + b0 * b1)
        H[0, 2] += wi * (a0 * a2 + b0 * b2)
        H[1, 1] += wi * (a1 * a1 + b1 * b1)
        H[1, 2] += wi * (a1 * a2 + b1 * b2)
        H[2, 2] += wi * (a2 * a2 + b2 * b2)
        g[0] += wi * (a0 * u1[i] + b0 * u2[i])
        g[1] += wi * (a1 * u1[i] + b1 * u2[i])
        g[2] += wi * (a2 * u1[i] + b2 * u2[i])
    H[1, 0], H[2, 0], H[2, 1] = H[0, 1], H[0, 2], H[1, 2]
    omega, ok = lu_solve(H, g)
    res = np.empty(n)
    if not ok:
        omega[:] = 0.0
    for i in range(n):
        xi, yi = x[i], y[i]
        xy = xi * yi
        pu = -xy * omega[0] + (1 + xi * xi) * omega[1] - yi * omega[2]
        pv = -(1 + yi * yi) * omega[0] + xy * omega[1] + xi * omega[2]
        du, dv = u1[i] - pu, u2[i] - pv
        res[i] = np.sqrt(du * du + dv * dv)
    return omega, res, ok


@njit(**_JIT)
def rotation_residual_norms(x, y, u1, u2, omega):
    """Norms of the flow left after the rotational flow of scene ``omega`` (perspective)."""
    n = x.shape[0]
    res = np.empty(n)
    for i in range(n):
        xi, yi = x[i], y[i]
        xy = xi * yi
        pu = -xy * omega[0] + (1 + xi * xi) * omega[1] - yi * omega[2]
        pv = -(1 + yi * yi) * omega[0] + xy * omega[1] + xi * omega[2]
        du, dv = u1[i] - pu, u2[i] - pv
        res[i] = np.sqrt(du * du + dv * dv)
    return res


@njit(**_JIT)
def global_costs(x, y, u1, u2, w, grid, cauchy_scale):
    """For each direction ``v`` of ``grid`` (K, 3): the omega minimising the weighted cost
    (75) with v fixed (linear in omega: variable projection,
    ``flowmotion.core.epipolar.best_omega_for_directions``) and the Cauchy cost of its
    residuals at scale ``cauchy_scale``. Returns omega (K, 3), cost (K,)."""
    n = x.shape[0]
    kk = grid.shape[0]
    omegas = np.empty((kk, 3))
    costs = np.empty(kk)
    H = np.empty((3, 3))
    g = np.empty(3)
    b = np.empty(n)
    M = np.empty((n, 3))
    inv_c2 = 1.0 / (cauchy_scale * cauchy_scale)
    for k in range(kk):
        v0, v1, v2 = grid[k, 0], grid[k, 1], grid[k, 2]
        H[:, :] = 0.0
        g[:] = 0.0
        for i in range(n):
            xi, yi = x[i], y[i]
            q2 = xi * xi + yi * yi + 1.0
            qv = v0 * xi + v1 * yi + v2
            num0 = v0 * (-u2[i]) + v1 * u1[i] + v2 * (xi * u2[i] - yi * u1[i])
            a = v1 - v2 * yi
            bb = v2 * xi - v0
            d = max(np.sqrt(a * a + bb * bb), 1e-300)
            bi = num0 / d
            m0 = (qv * xi - q2 * v0) / d
            m1 = (qv * yi - q2 * v1) / d
            m2 = (qv - q2 * v2) / d
            b[i] = bi
            M[i, 0], M[i, 1], M[i, 2] = m0, m1, m2
            wi = w[i]
            H[0, 0] += wi * m0 * m0
            H[0, 1] += wi * m0 * m1
            H[0, 2] += wi * m0 * m2
            H[1, 1] += wi * m1 * m1
            H[1, 2] += wi * m1 * m2
            H[2, 2] += wi * m2 * m2
            g[0] += wi * m0 * bi
            g[1] += wi * m1 * bi
            g[2] += wi * m2 * bi
        H[1, 0], H[2, 0], H[2, 1] = H[0, 1], H[0, 2], H[1, 2]
        for a in range(3):
            H[a, a] += 1e-18
        sol, ok = lu_solve(H, g)
        w0, w1, w2 = -sol[0], -sol[1], -sol[2]
        omegas[k, 0], omegas[k, 1], omegas[k, 2] = w0, w1, w2
        cost = 0.0
        for i in range(n):
            ri = b[i] + M[i, 0] * w0 + M[i, 1] * w1 + M[i, 2] * w2
            cost += w[i] * np.log1p(ri * ri * inv_c2)
        costs[k] = cost if ok else np.inf
    return omegas, costs


@njit(**_JIT)
def cauchy_cost(r, w, scale):
    """``sum w log(1 + (r / scale)^2)``."""
    inv = 1.0 / (scale * scale)
    s = 0.0
    for i in range(r.shape[0]):
        s += w[i] * np.log1p(r[i] * r[i] * inv)
    return s


@njit(**_JIT)
def weighted_sum_squares(r, w):
    s = 0.0
    for i in range(r.shape[0]):
        s += w[i] * r[i] * r[i]
    return s


@njit(**_JIT)
def abs_within(r, used, tau):
    """``used & (|r| <= tau)``."""
    n = r.shape[0]
    out = np.empty(n, np.bool_)
    for i in range(n):
        out[i] = used[i] and abs(r[i]) <= tau
    return out


# --------------------------------------------------------------------------- the eight-parameter fit
@njit(**_JIT)
def planar_moments(xi, eta, bu, bv, w, start, stop, out):
    """The 27 weighted moments of samples ``start:stop`` (centred, scaled coordinates): the 15
    monomials ``xi^a eta^b`` of degree <= 4, then u and v times the 6 of degree <= 2
    (``flowmotion.core.planar_fit._moment_features``), summed with weights ``w`` into ``out``."""
    for k in range(27):
        out[k] = 0.0
    for i in range(start, stop):
        wi = w[i]
        if wi == 0.0:
            continue
        x1 = xi[i]
        y1 = eta[i]
        x2, y2 = x1 * x1, y1 * y1
        xy = x1 * y1
        x3, y3 = x2 * x1, y2 * y1
        # degree order of _EXPONENTS: 1 | x, y | x2, xy, y2 | x3, x2y, xy2, y3 | x4, x3y, x2y2, xy3, y4
        m0, m1, m2, m3, m4, m5 = 1.0, x1, y1, x2, xy, y2
        out[0] += wi
        out[1] += wi * m1
        out[2] += wi * m2
        out[3] += wi * m3
        out[4] += wi * m4
        out[5] += wi * m5
        out[6] += wi * x3
        out[7] += wi * x2 * y1
        out[8] += wi * x1 * y2
        out[9] += wi * y3
        out[10] += wi * x2 * x2
        out[11] += wi * x3 * y1
        out[12] += wi * x2 * y2
        out[13] += wi * x1 * y3
        out[14] += wi * y2 * y2
        wu = wi * bu[i]
        wv = wi * bv[i]
        out[15] += wu * m0
        out[16] += wu * m1
        out[17] += wu * m2
        out[18] += wu * m3
        out[19] += wu * m4
        out[20] += wu * m5
        out[21] += wv * m0
        out[22] += wv * m1
        out[23] += wv * m2
        out[24] += wv * m3
        out[25] += wv * m4
        out[26] += wv * m5


@njit(**_JIT)
def planar_normal(moments, normal_map, rhs_map, normal, rhs):
    """The 8x8 normal equations of the eight-parameter flow from the 27 moments."""
    for a in range(8):
        for b in range(8):
            s = 0.0
            row = 8 * a + b
            for k in range(15):
                s += normal_map[row, k] * moments[k]
            normal[a, b] = s
        s = 0.0
        for k in range(12):
            s += rhs_map[a, k] * moments[15 + k]
        rhs[a] = s


@njit(**_JIT)
def planar_residual_norms(xi, eta, bu, bv, theta, start, stop, out):
    """Norms of the flow residual of parameters ``theta`` (8,) at samples ``start:stop``."""
    for i in range(start, stop):
        x1, y1 = xi[i], eta[i]
        pu = theta[0] + theta[2] * x1 + theta[3] * y1 + theta[6] * x1 * x1 + theta[7] * x1 * y1
        pv = theta[1] + theta[4] * x1 + theta[5] * y1 + theta[6] * x1 * y1 + theta[7] * y1 * y1
        du, dv = pu - bu[i], pv - bv[i]
        out[i] = np.sqrt(du * du + dv * dv)


@njit(**_JIT_EXACT)
def _segment_median(values, used, start, stop, buf):
    m = 0
    for i in range(start, stop):
        if used[i]:
            buf[m] = values[i]
            m += 1
    if m == 0:
        return np.nan
    return np.median(buf[:m])


@njit(**_JIT)
def truncated_solve(normal, rhs):
    """Least-squares solve of symmetric normal equations through their eigen-decomposition,
    singular values below ``1e-12`` of the largest dropped (``planar_fit._weighted_solve``)."""
    lam, V = np.linalg.eigh(normal)
    k = lam.shape[0]
    top = np.sqrt(max(lam[k - 1], 0.0))
    proj = V.T @ rhs
    for j in range(k):
        sv = np.sqrt(max(lam[j], 0.0))
        proj[j] = proj[j] / (sv * sv) if sv > top * 1e-12 and sv > 0 else 0.0
    return V @ proj


@njit(**_JIT)
def planar_flow_residuals(x, y, u, v, w, normal_map, rhs_map):
    """Residual norms (N,) of the weighted least-squares eight-parameter flow (centred,
    scaled coordinates, normal equations with a ridge of 1e-12 of their mean diagonal;
    ``flowmotion.core.planar_fit.planar_flow_residuals``) and whether it could be solved."""
    n = x.shape[0]
    wsum = 0.0
    cx = 0.0
    cy = 0.0
    for i in range(n):
        wsum += w[i]
        cx += w[i] * x[i]
        cy += w[i] * y[i]
    res = np.empty(n)
    if not wsum > 0:
        return res, False
    cx /= wsum
    cy /= wsum
    spread = 0.0
    for i in range(n):
        dx, dy = x[i] - cx, y[i] - cy
        spread += w[i] * (dx * dx + dy * dy)
    s = np.sqrt(spread / wsum)
    if s == 0.0:
        s = 1.0
    xi = np.empty(n)
    eta = np.empty(n)
    bu = np.empty(n)
    bv = np.empty(n)
    for i in range(n):
        xi[i] = (x[i] - cx) / s
        eta[i] = (y[i] - cy) / s
        bu[i] = u[i] / s
        bv[i] = v[i] / s
    moments = np.empty(27)
    normal = np.empty((8, 8))
    rhs = np.empty(8)
    planar_moments(xi, eta, bu, bv, w, 0, n, moments)
    planar_normal(moments, normal_map, rhs_map, normal, rhs)
    trace = 0.0
    for k in range(8):
        trace += normal[k, k]
    for k in range(8):
        normal[k, k] += 1e-12 * trace / 8
    theta, ok = lu_solve(normal, rhs)
    if not ok:
        return res, False
    planar_residual_norms(xi, eta, bu, bv, theta, 0, n, res)
    for i in range(n):
        res[i] *= s
    return res, True


@njit(**_JIT)
def planar_irls(xi, eta, bu, bv, scale_of, prior, used, starts, stops, theta, running, active, schedule,
                tol, min_scale, b_max, normal_map, rhs_map, rayleigh_median, min_samples):
    """The IRLS loop of :func:`flowmotion.core.planar_fit.fit_planar_flows`, all groups.

    Samples are sorted by group (``starts``/``stops``); ``theta`` (G, 8) holds the start
    (the weighted least-squares solution) and is updated in place, as are ``running`` and
    ``active``. ``schedule`` lists the M-estimator of each iteration (LOSS_* codes; the
    last one is the fit's own, whose relative parameter change below ``tol`` ends a group).
    ``scale_of`` (N,): each sample's group scale ``s`` (residual norms are in the caller's
    units). Returns the final weights (N,), the iterations per group and a flag per group
    whose robust weights left fewer than ``min_samples`` samples.
    """
    n = xi.shape[0]
    ng = starts.shape[0]
    weights = prior.copy()
    iterations = np.zeros(ng, np.int64)
    starved = np.zeros(ng, np.bool_)
    rnorm = np.empty(n)
    buf = np.empty(n)
    moments = np.empty(27)
    normal = np.empty((8, 8))
    rhs = np.empty(8)
    final = schedule[schedule.shape[0] - 1]
    for step in range(schedule.shape[0]):
        kind = schedule[step]
        any_running = False
        for g in range(ng):
            if running[g]:
                any_running = True
        if not any_running:
            break
        for g in range(ng):
            if not running[g]:
                continue
            start, stop = starts[g], stops[g]
            iterations[g] += 1
            planar_residual_norms(xi, eta, bu, bv, theta[g], start, stop, rnorm)
            for i in range(start, stop):
                rnorm[i] *= scale_of[i]
            med = _segment_median(rnorm, used, start, stop, buf) / rayleigh_median
            sc = med if med > min_scale else min_scale  # NaN -> the floor
            sc = max(sc, 1e-12 * (b_max[g] + 1e-300))
            left = 0
            inv = 1.0 / sc
            for i in range(start, stop):
                z = rnorm[i] * inv
                if kind == LOSS_HUBER:
                    m = 1.0 if z <= HUBER_C else HUBER_C / max(z, 1e-300)
                elif kind == LOSS_CAUCHY:
                    t = z / CAUCHY_C
                    m = 1.0 / (1.0 + t * t)
                else:
                    t = z / TUKEY_C
                    m = (1.0 - t * t) ** 2 if t < 1.0 else 0.0
                weights[i] = prior[i] * m
                if weights[i] > 0:
                    left += 1
            if left < min_samples:
                starved[g] = True
                running[g] = False
                active[g] = False
                continue
            planar_moments(xi, eta, bu, bv, weights, start, stop, moments)
            planar_normal(moments, normal_map, rhs_map, normal, rhs)
            new, ok = lu_solve(normal, rhs)
            if not ok:
                new = truncated_solve(normal, rhs)
            num = 0.0
            den = 0.0
            for k in range(8):
                num += (new[k] - theta[g, k]) ** 2
                den += theta[g, k] ** 2
            change = np.sqrt(num) / max(np.sqrt(den), 1e-300)
            for k in range(8):
                theta[g, k] = new[k]
            if kind == final and change < tol:
                running[g] = False
    return weights, iterations, starved


@njit(**_JIT)
def planar_normals(xi, eta, bu, bv, w, starts, stops, normal_map, rhs_map):
    """Every group's 8x8 normal equations (G, 8, 8) and right-hand sides (G, 8)."""
    ng = starts.shape[0]
    normal = np.zeros((ng, 8, 8))
    rhs = np.zeros((ng, 8))
    moments = np.empty(27)
    for g in range(ng):
        planar_moments(xi, eta, bu, bv, w, starts[g], stops[g], moments)
        planar_normal(moments, normal_map, rhs_map, normal[g], rhs[g])
    return normal, rhs


@njit(**_JIT)
def planar_residuals_all(xi, eta, bu, bv, theta, starts, stops, scale_of):
    """Residual norms (N,) of each group's parameters, in the caller's units."""
    n = xi.shape[0]
    out = np.empty(n)
    for g in range(starts.shape[0]):
        planar_residual_norms(xi, eta, bu, bv, theta[g], starts[g], stops[g], out)
    for i in range(n):
        out[i] *= scale_of[i]
    return out


@njit(**_JIT_EXACT)
def segment_medians(values, used, starts, stops):
    """Median of ``values[used]`` within each segment (NaN where empty)."""
    ng = starts.shape[0]
    out = np.empty(ng)
    buf = np.empty(values.shape[0])
    for g in range(ng):
        out[g] = _segment_median(values, used, starts[g], stops[g], buf)
    return out


# --------------------------------------------------------------------------- the spatial sandwich
@njit(**_JIT)
def spatial_meat(scores, pixels, correlation_px, cell_px):
    """``sum_ij K(|p_i - p_j|) s_i s_j^T`` with a Gaussian kernel of ``correlation_px`` on a
    grid of ``cell_px`` cells (:func:`flowmotion.core.uncertainty.spatial_meat`): scores
    summed per cell, blurred by the separable kernel (zero outside the grid) at the occupied
    cells only, and the cells' outer products summed."""
    n, k = scores.shape
    minx = np.inf
    miny = np.inf
    for i in range(n):
        minx = min(minx, pixels[i, 0])
        miny = min(miny, pixels[i, 1])
    cx = np.empty(n, np.int64)
    cy = np.empty(n, np.int64)
    nx = 0
    ny = 0
    for i in range(n):
        cx[i] = int(np.floor((pixels[i, 0] - minx) / cell_px))
        cy[i] = int(np.floor((pixels[i, 1] - miny) / cell_px))
        nx = max(nx, cx[i] + 1)
        ny = max(ny, cy[i] + 1)
    grid = np.zeros((ny, nx, k))
    occupied = np.zeros((ny, nx), np.bool_)
    cells = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        y, x = cy[i], cx[i]
        if not occupied[y, x]:
            occupied[y, x] = True
            cells[m] = y * nx + x
            m += 1
        for a in range(k):
            grid[y, x, a] += scores[i, a]
    sd = correlation_px / cell_px
    radius = int(np.ceil(3.0 * sd))
    kern = np.empty(2 * radius + 1)
    for d in range(-radius, radius + 1):
        kern[d + radius] = np.exp(-0.5 * (d / sd) ** 2)
    rows = np.zeros((ny, nx, k))  # the horizontal pass, from the occupied cells
    for c in range(m):
        y, x = cells[c] // nx, cells[c] % nx
        for d in range(-radius, radius + 1):
            xx = x + d
            if 0 <= xx < nx:
                f = kern[d + radius]
                for a in range(k):
                    rows[y, xx, a] += f * grid[y, x, a]
    meat = np.zeros((k, k))
    blurred = np.empty(k)
    for c in range(m):  # the vertical pass, at the occupied cells
        y, x = cells[c] // nx, cells[c] % nx
        for a in range(k):
            blurred[a] = 0.0
        for d in range(-radius, radius + 1):
            yy = y + d
            if 0 <= yy < ny:
                f = kern[d + radius]
                for a in range(k):
                    blurred[a] += f * rows[yy, x, a]
        for a in range(k):
            ga = grid[y, x, a]
            for b in range(k):
                meat[a, b] += ga * blurred[b]
    for a in range(k):
        for b in range(a + 1, k):
            mean = 0.5 * (meat[a, b] + meat[b, a])
            meat[a, b] = mean
            meat[b, a] = mean
    return meat


# --------------------------------------------------------------------------- image sampling
@njit(**_JIT)
def bilinear2(field, px, py):
    """``field`` (H, W, 2) float32 at pixel positions (px, py), bilinear, clamped at the
    border (``cv2.remap`` with ``BORDER_REPLICATE``)."""
    h, w = field.shape[0], field.shape[1]
    n = px.shape[0]
    out = np.empty((n, 2))
    for i in range(n):
        x = min(max(px[i], 0.0), w - 1.0)
        y = min(max(py[i], 0.0), h - 1.0)
        x0 = int(np.floor(x))
        y0 = int(np.floor(y))
        x1 = min(x0 + 1, w - 1)
        y1 = min(y0 + 1, h - 1)
        fx = x - x0
        fy = y - y0
        for c in range(2):
            top = field[y0, x0, c] * (1 - fx) + field[y0, x1, c] * fx
            bot = field[y1, x0, c] * (1 - fx) + field[y1, x1, c] * fx
            out[i, c] = top * (1 - fy) + bot * fy
    return out


@njit(**_JIT)
def patch_ncc_median(first, second, px, py, dx, dy, half):
    """Median over samples of the zero-mean normalized correlation of the ``2 half + 1``
    square patch of ``first`` at (px, py) with ``second`` at (px + dx, py + dy), both
    sampled bilinearly with replicated borders (``flowmotion.samples.photometric_agreement``)."""
    h, w = first.shape
    n = px.shape[0]
    side = 2 * half + 1
    m = side * side
    pa = np.empty(m)
    pb = np.empty(m)
    ncc = np.empty(n)
    for i in range(n):
        k = 0
        for oy in range(-half, half + 1):
            for ox in range(-half, half + 1):
                for which in range(2):
                    if which == 0:
                        x = px[i] + ox
                        y = py[i] + oy
                        img = first
                    else:
                        x = px[i] + ox + dx[i]
                        y = py[i] + oy + dy[i]
                        img = second
                    x = min(max(x, 0.0), w - 1.0)
                    y = min(max(y, 0.0), h - 1.0)
                    x0 = int(np.floor(x))
                    y0 = int(np.floor(y))
                    x1 = min(x0 + 1, w - 1)
                    y1 = min(y0 + 1, h - 1)
                    fx = x - x0
                    fy = y - y0
                    val = (img[y0, x0] * (1 - fx) + img[y0, x1] * fx) * (1 - fy) \
                        + (img[y1, x0] * (1 - fx) + img[y1, x1] * fx) * fy
                    if which == 0:
                        pa[k] = val
                    else:
                        pb[k] = val
                k += 1
        ma = 0.0
        mb = 0.0
        for k in range(m):
            ma += pa[k]
            mb += pb[k]
        ma /= m
        mb /= m
        saa = 0.0
        sbb = 0.0
        sab = 0.0
        for k in range(m):
            a = pa[k] - ma
            b = pb[k] - mb
            saa += a * a
            sbb += b * b
            sab += a * b
        den = np.sqrt(saa * sbb)
        ncc[i] = sab / max(den, 1e-12) if den > 0 else 0.0
    return np.median(ncc)
