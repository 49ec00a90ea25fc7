"""Compiled kernels of the per-pair hot path (numba ``@njit``, cached on disk).

The estimator (:mod:`flowmotion.core.egomotion`), the batched region fits
(:mod:`flowmotion.core.planar_fit`), Kanatani's closed form (:mod:`flowmotion.core.planar_motion`),
the spatial sandwich (:mod:`flowmotion.core.uncertainty`), the regions' bookkeeping
(:mod:`flowmotion.regions`), the photometric check (:mod:`flowmotion.samples`) and the
focal-length profile of ``--camera auto`` (:mod:`flowmotion.core.self_calibration`) spend their
time in loops over a few thousand flow samples. Written as numpy expressions those loops
cost thousands of small array calls per frame pair, and most of the time was the calls'
dispatch, not their arithmetic; here each loop is one fused pass over the samples.

Every kernel computes what a numpy expression in the calling module computed before (the
formulas are cited there, with the paper's equations); ``tests/test_kernels.py`` compares
each with the numpy code it replaced (``tests/reference/``) on random input. The kernels are
deterministic: sums in a fixed order (no reassociation) and no BLAS or LAPACK calls, so that a
pair gives the same bytes in any process or thread. Conventions are those of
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

import os
import stat
import tempfile

import numpy as np
from numba import njit


def _cache_probe():  # pragma: no cover - never called: numba locates this file's cache with it
    pass


def _ensure_cache_location() -> None:
    """Where numba can cache nothing for this file (the install read-only and no writable
    per-user cache: a service account whose HOME does not exist), every kernel's decoration
    raised "cannot cache function ...: no locator available". Then the cache goes to a
    folder of this user's own in the temporary directory (created private; one that another
    user could write is never used: a fresh private folder instead, compiled anew each run)."""
    from numba.core import config
    from numba.core.caching import FunctionCache

    try:
        FunctionCache(_cache_probe)
        return
    except RuntimeError:
        pass
    uid = os.getuid() if hasattr(os, "getuid") else 0
    folder = os.path.join(tempfile.gettempdir(), f"flowmotion-numba-cache-{uid}")
    try:
        os.makedirs(folder, mode=0o700, exist_ok=True)
        info = os.lstat(folder)
        private = stat.S_ISDIR(info.st_mode) and info.st_uid == uid and not info.st_mode & 0o022
    except OSError:
        private = False
    config.CACHE_DIR = folder if private else tempfile.mkdtemp(prefix="flowmotion-numba-cache-")


def _recompile_unreadable_cache_entries() -> None:
    """A cache file of these kernels cut or emptied (a full disk, a killed write, a copy)
    made every later run fail with ``EOFError: Ran out of input``: numba reads its index and
    data with ``pickle`` and treats only a missing file as absent. Here an unreadable index or
    data file of this module's kernels counts as absent: the kernel is compiled again and the
    entry rewritten."""
    from numba.core.caching import IndexDataCacheFile

    if getattr(IndexDataCacheFile, "_flowmotion_tolerant", False):
        return
    load_index, load = IndexDataCacheFile._load_index, IndexDataCacheFile.load

    def ours(cache_file) -> bool:
        return os.path.basename(getattr(cache_file, "_index_path", "")).startswith(__name__.rpartition(".")[2] + ".")

    def tolerant_load_index(self):
        try:
            return load_index(self)
        except Exception:  # noqa: BLE001 - EOFError, pickle.UnpicklingError...: for our files, absent
            if not ours(self):
                raise
            return {}

    def tolerant_load(self, key):
        try:
            return load(self, key)
        except Exception:  # noqa: BLE001 - a cut or corrupt data file: compile again
            if not ours(self):
                raise
            return None

    IndexDataCacheFile._load_index = tolerant_load_index
    IndexDataCacheFile.load = tolerant_load
    IndexDataCacheFile._flowmotion_tolerant = True


_ensure_cache_location()
_recompile_unreadable_cache_entries()

# No reassociation: LLVM then vectorises sums over samples in an order that depends on the
# arrays' alignment in memory, and the same call gave results that differed in the last
# digits from run to run (measured: 1.6e-13 on a region's flow parameters), so rows would
# depend on --jobs. Contraction into fused multiply-adds is deterministic for the same code.
# No flag that assumes the absence of NaN or infinity (the kernels test for them).
_FAST = {"contract", "nsz"}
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


@njit(**_JIT_EXACT)
def matmul(A, B):
    """``A @ B`` of small matrices by loops: results that do not depend on a BLAS library's
    threads or kernels (numba's ``@`` calls BLAS, whose small products differed between the
    main thread and worker threads in the last digits)."""
    n, k = A.shape
    m = B.shape[1]
    out = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for t in range(k):
                acc += A[i, t] * B[t, j]
            out[i, j] = acc
    return out


@njit(**_JIT_EXACT)
def singular_values_vectors(R):
    """Singular values (descending) and right singular vectors (columns) of a small square
    matrix by one-sided Jacobi rotations (Hestenes; Demmel & Veselic 1992): accurate for
    the small singular values the null vector depends on, and free of LAPACK calls."""
    n = R.shape[0]
    U = R.copy()
    V = np.eye(n)
    for _sweep in range(60):
        rotated = False
        for i in range(n - 1):
            for j in range(i + 1, n):
                alpha = 0.0
                beta = 0.0
                gamma = 0.0
                for k in range(n):
                    alpha += U[k, i] * U[k, i]
                    beta += U[k, j] * U[k, j]
                    gamma += U[k, i] * U[k, j]
                if gamma == 0.0 or abs(gamma) <= 1e-15 * np.sqrt(alpha * beta):
                    continue
                rotated = True
                zeta = (beta - alpha) / (2.0 * gamma)
                t = (1.0 if zeta >= 0 else -1.0) / (abs(zeta) + np.sqrt(1.0 + zeta * zeta))
                c = 1.0 / np.sqrt(1.0 + t * t)
                sn = c * t
                for k in range(n):
                    ui, uj = U[k, i], U[k, j]
                    U[k, i] = c * ui - sn * uj
                    U[k, j] = sn * ui + c * uj
                    vi, vj = V[k, i], V[k, j]
                    V[k, i] = c * vi - sn * vj
                    V[k, j] = sn * vi + c * vj
        if not rotated:
            break
    sv = np.empty(n)
    for j in range(n):
        acc = 0.0
        for k in range(n):
            acc += U[k, j] * U[k, j]
        sv[j] = np.sqrt(acc)
    order = np.argsort(-sv)
    return sv[order], V[:, order]


@njit(**_JIT_EXACT)
def symmetric_eigen(A):
    """Eigenvalues (ascending) and eigenvectors (columns) of a small symmetric matrix:
    Householder tridiagonalisation and the implicit QL algorithm (EISPACK's tred2/tql2, as
    in JAMA), for the 5x5 and 8x8 systems of the fits, where it is as accurate as LAPACK's
    ``syevd``, several times faster than a call into it, and independent of BLAS threads."""
    n = A.shape[0]
    V = A.copy()
    d = np.empty(n)
    e = np.empty(n)
    for j in range(n):
        d[j] = V[n - 1, j]
    for i in range(n - 1, 0, -1):  # tred2: Householder reduction to tridiagonal form
        scale = 0.0
        h = 0.0
        for k in range(i):
            scale += abs(d[k])
        if scale == 0.0:
            e[i] = d[i - 1]
            for j in range(i):
                d[j] = V[i - 1, j]
                V[i, j] = 0.0
                V[j, i] = 0.0
        else:
            for k in range(i):
                d[k] /= scale
                h += d[k] * d[k]
            f = d[i - 1]
            g = np.sqrt(h)
            if f > 0:
                g = -g
            e[i] = scale * g
            h = h - f * g
            d[i - 1] = f - g
            for j in range(i):
                e[j] = 0.0
            for j in range(i):
                f = d[j]
                V[j, i] = f
                g = e[j] + V[j, j] * f
                for k in range(j + 1, i):
                    g += V[k, j] * d[k]
                    e[k] += V[k, j] * f
                e[j] = g
            f = 0.0
            for j in range(i):
                e[j] /= h
                f += e[j] * d[j]
            hh = f / (h + h)
            for j in range(i):
                e[j] -= hh * d[j]
            for j in range(i):
                f = d[j]
                g = e[j]
                for k in range(j, i):
                    V[k, j] -= f * e[k] + g * d[k]
                d[j] = V[i - 1, j]
                V[i, j] = 0.0
        d[i] = h
    for i in range(n - 1):  # accumulate the transformations
        V[n - 1, i] = V[i, i]
        V[i, i] = 1.0
        h = d[i + 1]
        if h != 0.0:
            for k in range(i + 1):
                d[k] = V[k, i + 1] / h
            for j in range(i + 1):
                g = 0.0
                for k in range(i + 1):
                    g += V[k, i + 1] * V[k, j]
                for k in range(i + 1):
                    V[k, j] -= g * d[k]
        for k in range(i + 1):
            V[k, i + 1] = 0.0
    for j in range(n):
        d[j] = V[n - 1, j]
        V[n - 1, j] = 0.0
    V[n - 1, n - 1] = 1.0
    e[0] = 0.0
    for i in range(1, n):  # tql2: the implicit QL iteration on the tridiagonal matrix
        e[i - 1] = e[i]
    e[n - 1] = 0.0
    f = 0.0
    tst1 = 0.0
    eps = 2.0 ** -52
    for l in range(n):
        tst1 = max(tst1, abs(d[l]) + abs(e[l]))
        m = l
        while m < n - 1:
            if abs(e[m]) <= eps * tst1:
                break
            m += 1
        if m > l:
            for _iteration in range(100):
                g = d[l]
                p = (d[l + 1] - g) / (2.0 * e[l])
                r = np.hypot(p, 1.0)
                if p < 0:
                    r = -r
                d[l] = e[l] / (p + r)
                d[l + 1] = e[l] * (p + r)
                dl1 = d[l + 1]
                h = g - d[l]
                for i in range(l + 2, n):
                    d[i] -= h
                f += h
                p = d[m]
                c = 1.0
                c2 = c
                c3 = c
                el1 = e[l + 1]
                sn = 0.0
                s2 = 0.0
                for i in range(m - 1, l - 1, -1):
                    c3 = c2
                    c2 = c
                    s2 = sn
                    g = c * e[i]
                    h = c * p
                    r = np.hypot(p, e[i])
                    e[i + 1] = sn * r
                    sn = e[i] / r
                    c = p / r
                    p = c * d[i] - sn * g
                    d[i + 1] = h + sn * (c * g + sn * d[i])
                    for k in range(n):
                        h = V[k, i + 1]
                        V[k, i + 1] = sn * V[k, i] + c * h
                        V[k, i] = c * V[k, i] - sn * h
                p = -sn * s2 * c3 * el1 * e[l] / dl1
                e[l] = sn * p
                d[l] = c * p
                if not abs(e[l]) > eps * tst1:
                    break
        d[l] = d[l] + f
        e[l] = 0.0
    order = np.argsort(d)
    return d[order], V[:, order]

@njit(**_JIT)
def null_vector_8x9(A, M, e):
    """Unit null vector of an 8 x 9 system into ``e`` (9,) by Gaussian elimination with
    complete pivoting (the free unknown is the column left without a pivot); ``M`` (8, 9)
    is a work buffer. False for a system of rank below 8 (a degenerate minimal sample)."""
    cols = np.arange(9)
    for i in range(8):
        for j in range(9):
            M[i, j] = A[i, j]
    for k in range(8):
        best = 0.0
        pi, pj = k, k
        for i in range(k, 8):
            for j in range(k, 9):
                a = abs(M[i, j])
                if a > best:
                    best, pi, pj = a, i, j
        if best == 0.0:
            return False
        if pi != k:
            for j in range(9):
                M[k, j], M[pi, j] = M[pi, j], M[k, j]
        if pj != k:
            for i in range(8):
                M[i, k], M[i, pj] = M[i, pj], M[i, k]
            cols[k], cols[pj] = cols[pj], cols[k]
        inv = 1.0 / M[k, k]
        for i in range(k + 1, 8):
            f = M[i, k] * inv
            if f != 0.0:
                for j in range(k + 1, 9):
                    M[i, j] -= f * M[k, j]
    z = np.empty(9)  # in pivoted order: the free unknown (position 8) is 1
    z[8] = 1.0
    for k in range(7, -1, -1):
        acc = M[k, 8]
        for j in range(k + 1, 8):
            acc += M[k, j] * z[j]
        z[k] = -acc / M[k, k]
    norm = 0.0
    for j in range(9):
        norm += z[j] * z[j]
    norm = np.sqrt(norm)
    for j in range(9):
        e[cols[j]] = z[j] / norm
    return True

@njit(**_JIT)
def r_factor_t(At):
    """The upper-triangular ``R`` (n, n) of a Householder QR of ``A = At^T`` (m, n), m >= n,
    from its transpose ``At`` (n, m; rows contiguous): the same singular values and right
    singular vectors as ``A`` at the cost of one pass. ``At`` is overwritten."""
    n, m = At.shape
    v = np.empty(m)
    for k in range(n):
        xnorm2 = 0.0
        for i in range(k + 1, m):
            xnorm2 += At[k, i] * At[k, i]
        if xnorm2 == 0.0:
            continue
        alpha = At[k, k]
        beta = -np.sqrt(alpha * alpha + xnorm2)
        if alpha < 0:
            beta = -beta
        tau = (beta - alpha) / beta
        scale = 1.0 / (alpha - beta)
        v[k] = 1.0
        for i in range(k + 1, m):
            v[i] = At[k, i] * scale
        for j in range(k, n):
            d = 0.0
            for i in range(k, m):
                d += v[i] * At[j, i]
            d *= tau
            for i in range(k, m):
                At[j, i] -= d * v[i]
    R = np.zeros((n, n))
    for i in range(n):
        for j in range(i, n):
            R[i, j] = At[j, i]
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
    At = np.empty((9, n))  # the design's columns (eq. 50), weighted
    for i in range(n):
        sw = np.sqrt(w[i])
        xi, yi, a1, a2 = x[i], y[i], u1[i], u2[i]
        At[0, i] = -a2 * sw
        At[1, i] = a1 * sw
        At[2, i] = (a2 * xi - a1 * yi) * sw
        At[3, i] = xi * xi * sw
        At[4, i] = 2 * xi * yi * sw
        At[5, i] = 2 * xi * sw
        At[6, i] = yi * yi * sw
        At[7, i] = 2 * yi * sw
        At[8, i] = sw
    R = r_factor_t(At)
    sv, Vr = singular_values_vectors(R)
    e = Vr[:, 8].copy()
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
def tangent_jacobian(J6, B):
    """The Jacobian (5, n) in (omega, tangent of v) from the one in (omega, v) (6, n): the
    translation rows projected on the tangent basis ``B`` (3, 2) of the unit sphere at v."""
    n = J6.shape[1]
    J = np.empty((5, n))
    for i in range(n):
        J[0, i] = J6[0, i]
        J[1, i] = J6[1, i]
        J[2, i] = J6[2, i]
        J[3, i] = B[0, 0] * J6[3, i] + B[1, 0] * J6[4, i] + B[2, 0] * J6[5, i]
        J[4, i] = B[0, 1] * J6[3, i] + B[1, 1] * J6[4, i] + B[2, 1] * J6[5, i]
    return J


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
    :func:`flowmotion.core.egomotion.refine.refine`.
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
    J = tangent_jacobian(J6, B)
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
    system, eq. 50-53, by :func:`null_vector_8x9`; steps 2-4, eq. 61-66) and scored on the score samples ``xs, ys, us1,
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
    refl = np.empty((8, 9))
    e = np.empty(9)
    V1 = np.empty((3, 3))
    V = np.empty((3, 3))
    U = np.empty((3, 3))
    out = np.empty(6)
    feats = np.empty((9, s))  # u2, u1, x u2 - y u1, x^2, x y, x, y^2, y, x^2 + y^2
    for i in range(s):
        xi, yi = xs[i], ys[i]
        feats[0, i] = us2[i]
        feats[1, i] = us1[i]
        feats[2, i] = xi * us2[i] - yi * us1[i]
        feats[3, i] = xi * xi
        feats[4, i] = xi * yi
        feats[5, i] = xi
        feats[6, i] = yi * yi
        feats[7, i] = yi
        feats[8, i] = xi * xi + yi * yi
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
        if not null_vector_8x9(A, refl, e):
            continue
        ok = motion_from_essential(e, V1, V, U, out)[0]
        if not ok:
            continue
        w0, w1, w2 = out[0], out[1], out[2]
        v0, v1, v2 = out[3], out[4], out[5]
        if not (np.isfinite(w0) and np.isfinite(w1) and np.isfinite(w2)):
            continue
        wv = w0 * v0 + w1 * v1 + w2 * v2
        # num = v.(q x u) + (w.q)(q.v) - |q|^2 (w.v) and den^2 = |P (v x q)|^2 are linear in
        # the score samples' monomials: coefficients per hypothesis, one fused pass.
        c_u2, c_u1, c_c = -v0, v1, v2
        c_xx, c_xy, c_x = w0 * v0 - wv, w0 * v1 + w1 * v0, w0 * v2 + w2 * v0
        c_yy, c_y, c_1 = w1 * v1 - wv, w1 * v2 + w2 * v1, w2 * v2 - wv
        d_1, d_x, d_y, d_r = v0 * v0 + v1 * v1, -2 * v0 * v2, -2 * v1 * v2, v2 * v2
        cost = 0.0
        count = 0
        for i in range(s):
            num = c_u2 * feats[0, i] + c_u1 * feats[1, i] + c_c * feats[2, i] + c_xx * feats[3, i] \
                + c_xy * feats[4, i] + c_x * feats[5, i] + c_yy * feats[6, i] + c_y * feats[7, i] + c_1
            den = d_1 + d_x * feats[5, i] + d_y * feats[7, i] + d_r * feats[8, i]
            r2 = num * num / max(den, 1e-300)
            cost += min(r2, thr2)
            count += r2 < thr2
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
    scales, ``iterations`` times (``flowmotion.core.egomotion.refine.noise_scale``)."""
    n = r.shape[0]
    sigma = max(mad_gauss * masked_abs_median(r, used), 1e-15)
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
    ``v = -(1 + y^2) w1 + xy w2 + x w3`` (``flowmotion.core.egomotion.rays.fit_rotation``).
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
    if not ok:
        omega[:] = 0.0
    return omega, rotation_residual_norms(x, y, u1, u2, omega), ok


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
def masked_rms(r, mask):
    """RMS of ``r[mask]`` (NaN for an empty mask)."""
    s = 0.0
    m = 0
    for i in range(r.shape[0]):
        if mask[i]:
            s += r[i] * r[i]
            m += 1
    return np.sqrt(s / m) if m else np.nan


@njit(**_JIT)
def flow_span(u1, u2, used, quantile):
    """The ``quantile`` (by rank, as ``np.partition`` at ``int(quantile (n - 1))``) of the
    used flows' magnitudes: the outliers' span in the mixture model."""
    n = u1.shape[0]
    mags = np.empty(n)
    m = 0
    for i in range(n):
        if used[i]:
            mags[m] = np.sqrt(u1[i] * u1[i] + u2[i] * u2[i])
            m += 1
    if m == 0:
        return np.nan
    k = int(quantile * (m - 1))
    return np.partition(mags[:m], k)[k]


@njit(**_JIT)
def abs_within(r, used, tau):
    """``used & (|r| <= tau)``."""
    n = r.shape[0]
    out = np.empty(n, np.bool_)
    for i in range(n):
        out[i] = used[i] and abs(r[i]) <= tau
    return out


# --------------------------------------------------------------------------- a general fit's summary
@njit(**_JIT)
def _tangent_covariance(H, B, sigma2):
    """``M (H^-1 sigma2) M^T`` (6, 6) with ``M = diag(I3, B)``: the covariance of (omega, v)
    from a Gauss-Newton matrix in (omega, tangent of v); ``ok`` False where ``H`` is not
    positive definite to 1e-12 of its scale (a direction the flows do not determine)."""
    out = np.full((6, 6), np.nan)
    lam, V = symmetric_eigen(H)
    k = lam.shape[0]
    for j in range(k):
        if not np.isfinite(lam[j]):
            return out, False
    if lam[0] <= 1e-12 * max(lam[k - 1], 1e-300) or not np.isfinite(sigma2):
        return out, False
    C5 = np.zeros((5, 5))
    for a in range(5):
        for b in range(5):
            acc = 0.0
            for j in range(5):
                acc += V[a, j] * V[b, j] / lam[j]
            C5[a, b] = acc * sigma2
    M = np.zeros((6, 5))
    M[0, 0] = M[1, 1] = M[2, 2] = 1.0
    for i in range(3):
        M[3 + i, 3] = B[i, 0]
        M[3 + i, 4] = B[i, 1]
    return matmul(matmul(M, C5), M.T.copy()), True


@njit(**_JIT)
def finish_fit(x, y, u1, u2, w, omega, v, r, J, B, inliers):
    """What a general-model solution reports (``egomotion.refine.finish_fit``): ``v`` with the sign
    that puts the inliers' weighted majority in front (Remark 2), the depths, the noise
    scale ``sqrt(sum w r^2 / sum w * n / (n - 5))`` over the inliers and the covariance
    ``sigma^2 (J W J^T)^-1`` in (omega, v) (``ok`` False: not determined)."""
    n = x.shape[0]
    wi = np.empty(n)
    for i in range(n):
        wi[i] = w[i] if inliers[i] else 0.0
    depth = depths(x, y, u1, u2, omega, v)
    if depth_sign_balance(depth, wi) < 0:
        v = -v
        for i in range(n):
            depth[i] = -depth[i]
    n_in = 0
    sw = 0.0
    swr = 0.0
    for i in range(n):
        if inliers[i]:
            n_in += 1
        sw += wi[i]
        swr += wi[i] * r[i] * r[i]
    sigma = np.sqrt(swr / max(sw, 1e-300) * n_in / max(n_in - 5, 1)) if n_in else np.nan
    H = weighted_normal(J, wi)
    cov, ok = _tangent_covariance(H, B, sigma * sigma)
    return v, depth, sigma, cov, ok


@njit(**_JIT)
def model_statistics(x, y, u1, u2, wi, r, omega, inliers, normal_map, rhs_map):
    """The model tests' sums over the inliers' weights ``wi`` (``egomotion.model_selection.decide_model``):
    the general fit's ``sum w r^2``, the rotation-only fit (scene omega, residual norms,
    ``sum w |res|^2``, solved), the eight-parameter flow's ``sum w |res|^2`` (solved) and the
    median over the inliers of the flow the general fit's rotation ``omega`` leaves
    (its parallax, flow units)."""
    n = x.shape[0]
    rss_general = weighted_sum_squares(r, wi)
    omega_rot, res_rot, rot_ok = fit_rotation(x, y, u1, u2, wi)
    rss_rotation = weighted_sum_squares(res_rot, wi)
    res_pl, pl_ok = planar_flow_residuals(x, y, u1, u2, wi, normal_map, rhs_map)
    rss_planar = weighted_sum_squares(res_pl, wi) if pl_ok else np.nan
    left = rotation_residual_norms(x, y, u1, u2, omega)
    m = 0
    for i in range(n):
        if inliers[i]:
            left[m] = left[i]
            m += 1
    parallax = np.median(left[:m]) if m else 0.0
    return rss_general, omega_rot, res_rot, rss_rotation, rot_ok, rss_planar, pl_ok, parallax


@njit(**_JIT)
def general_pass(x, y, u1, u2, w, used, omega, v, inlier_sigmas, scale_iterations, inlier_floor, iterations, span,
                 min_samples, mad_gauss, normal_map, rhs_map):
    """Phases 3-5 of one derotation pass on all flows (``egomotion.estimate._velocity_estimate``):
    noise scale at the start ``(omega, v)`` and the inlier threshold ``tau``; mixture-weighted
    Levenberg-Marquardt; inliers, orientation, noise and covariance (:func:`finish_fit`);
    and the model tests' statistics (:func:`model_statistics`). ``ok`` False when fewer than
    ``min_samples`` flows agree with the start."""
    r0 = epipolar_residuals(x, y, u1, u2, omega, v)
    sigma = noise_scale(r0, used, w, mad_gauss, inlier_sigmas, scale_iterations, min_samples)
    tau = max(inlier_sigmas * sigma, inlier_floor)
    agree = 0
    for i in range(x.shape[0]):
        if used[i] and abs(r0[i]) <= tau:
            agree += 1
    if agree < min_samples:
        return (False, sigma, tau, omega, v, r0, np.empty((5, 0)), np.empty((3, 2)), used, r0, np.nan,
                np.full((6, 6), np.nan), False, np.nan, (np.nan, np.full(3, np.nan), r0, np.nan, False, np.nan,
                                                         False, np.nan))
    omega, v, r, J, B = refine(x, y, u1, u2, omega, v, w, iterations, LOSS_MIXTURE, sigma, span, 1e-10)
    inliers = abs_within(r, used, tau)
    v, depth, sigma_fit, cov, cov_ok = finish_fit(x, y, u1, u2, w, omega, v, r, J, B, inliers)
    n = x.shape[0]
    wi = np.empty(n)
    for i in range(n):
        wi[i] = w[i] if inliers[i] else 0.0
    stats = model_statistics(x, y, u1, u2, wi, r, omega, inliers, normal_map, rhs_map)
    return (True, sigma, tau, omega, v, r, J, B, inliers, depth, sigma_fit, cov, cov_ok, masked_rms(r, inliers),
            stats)


@njit(**_JIT)
def general_sandwich(x, y, u1, u2, wi, omega, v, px, py, correlation_px, cell_px):
    """The spatial sandwich's parts of a general-motion estimate (scene ``omega, v``) in
    (omega, tangent of v): the bread ``J W J^T`` (5, 5), the meat (5, 5) of the scores
    ``w r J`` at the pixels (px, py), their count, and the tangent basis B (3, 2)."""
    n = x.shape[0]
    r, J6 = residuals_jacobian(x, y, u1, u2, omega, v)
    B = tangent_basis(v)
    J = tangent_jacobian(J6, B)
    H, S = gauss_newton_parts(J, wi, r)
    pixels = np.empty((n, 2))
    counted = 0
    for i in range(n):
        pixels[i, 0] = px[i]
        pixels[i, 1] = py[i]
        nonzero = False
        for a in range(5):
            if S[i, a] != 0.0:
                nonzero = True
        if nonzero:
            counted += 1
    if correlation_px > 0:
        meat = spatial_meat(S, pixels, correlation_px, cell_px)
    else:
        meat = matmul(S.T.copy(), S)
    return H, meat, counted, B


# --------------------------------------------------------------------------- the eight-parameter fit
@njit(**_JIT)
def planar_moments(xi, eta, bu, bv, w, start, stop, out):
    """The 27 weighted moments of samples ``start:stop`` (centred, scaled coordinates): the 15
    monomials ``xi^a eta^b`` of degree <= 4, then u and v times the 6 of degree <= 2
    (``flowmotion.core.planar_fit._moment_features``), summed with weights ``w`` into ``out``
    (in the order of ``_EXPONENTS``: 1 | x, y | x2, xy, y2 | x3, x2y, xy2, y3 | x4 .. y4)."""
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = s9 = s10 = s11 = s12 = s13 = s14 = 0.0
    t0 = t1 = t2 = t3 = t4 = t5 = 0.0
    p0 = p1 = p2 = p3 = p4 = p5 = 0.0
    for i in range(start, stop):
        wi = w[i]
        x1 = xi[i]
        y1 = eta[i]
        x2, y2 = x1 * x1, y1 * y1
        xy = x1 * y1
        wx, wy, wx2, wxy, wy2 = wi * x1, wi * y1, wi * x2, wi * xy, wi * y2
        s0 += wi
        s1 += wx
        s2 += wy
        s3 += wx2
        s4 += wxy
        s5 += wy2
        s6 += wx2 * x1
        s7 += wx2 * y1
        s8 += wxy * y1
        s9 += wy2 * y1
        s10 += wx2 * x2
        s11 += wx2 * xy
        s12 += wx2 * y2
        s13 += wxy * y2
        s14 += wy2 * y2
        a = bu[i]
        c = bv[i]
        t0 += wi * a
        t1 += wx * a
        t2 += wy * a
        t3 += wx2 * a
        t4 += wxy * a
        t5 += wy2 * a
        p0 += wi * c
        p1 += wx * c
        p2 += wy * c
        p3 += wx2 * c
        p4 += wxy * c
        p5 += wy2 * c
    out[0], out[1], out[2], out[3], out[4], out[5], out[6], out[7] = s0, s1, s2, s3, s4, s5, s6, s7
    out[8], out[9], out[10], out[11], out[12], out[13], out[14] = s8, s9, s10, s11, s12, s13, s14
    out[15], out[16], out[17], out[18], out[19], out[20] = t0, t1, t2, t3, t4, t5
    out[21], out[22], out[23], out[24], out[25], out[26] = p0, p1, p2, p3, p4, p5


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


@njit(**_JIT)
def truncated_solve(normal, rhs):
    """Least-squares solve of symmetric normal equations through their eigen-decomposition,
    singular values below ``1e-12`` of the largest dropped (``planar_fit._weighted_solve``)."""
    lam, V = symmetric_eigen(normal)
    k = lam.shape[0]
    top = np.sqrt(max(lam[k - 1], 0.0))
    proj = np.zeros(k)
    for j in range(k):
        for i in range(k):
            proj[j] += V[i, j] * rhs[i]
    for j in range(k):
        sv = np.sqrt(max(lam[j], 0.0))
        proj[j] = proj[j] / (sv * sv) if sv > top * 1e-12 and sv > 0 else 0.0
    out = np.zeros(k)
    for i in range(k):
        for j in range(k):
            out[i] += V[i, j] * proj[j]
    return out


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

PLANAR_OK, PLANAR_TOO_FEW, PLANAR_COINCIDENT, PLANAR_SINGULAR, PLANAR_STARVED, PLANAR_SINGULAR_INLIERS, \
    PLANAR_ILL_CONDITIONED = 0, 1, 2, 3, 4, 5, 6


@njit(**_JIT)
def _planar_spectrum(normal, rhs, truncation):
    """theta (8,), singular values of the weighted design (descending), V (columns, in that
    order) and the truncated inverse singular values, from the normal equations."""
    lam, Va = symmetric_eigen(normal)
    sv = np.empty(8)
    V = np.empty((8, 8))
    for j in range(8):
        sv[j] = np.sqrt(max(lam[7 - j], 0.0))
        for i in range(8):
            V[i, j] = Va[i, 7 - j]
    inv = np.empty(8)
    for j in range(8):
        inv[j] = 1.0 / sv[j] if (sv[j] > sv[0] * truncation and sv[j] > 0) else 0.0
    theta = np.zeros(8)
    for j in range(8):
        proj = 0.0
        for i in range(8):
            proj += V[i, j] * rhs[i]
        proj *= inv[j] * inv[j]
        for i in range(8):
            theta[i] += V[i, j] * proj
    return theta, sv, V, inv


@njit(**_JIT)
def _planar_unscale(cx, cy, s):
    """L (8, 8): the parameters in the caller's coordinates from those fitted in centred,
    scaled ones, ``x = cx + s xi``, ``u = s u~`` (the eight-parameter family is closed
    under this change: ``planar_fit._conditioning_maps``, written out)."""
    L = np.zeros((8, 8))
    L[0, 0], L[0, 2], L[0, 3], L[0, 6], L[0, 7] = s, -cx, -cy, cx * cx / s, cx * cy / s
    L[1, 1], L[1, 4], L[1, 5], L[1, 6], L[1, 7] = s, -cx, -cy, cx * cy / s, cy * cy / s
    L[2, 2], L[2, 6], L[2, 7] = 1.0, -2 * cx / s, -cy / s
    L[3, 3], L[3, 7] = 1.0, -cx / s
    L[4, 4], L[4, 6] = 1.0, -cy / s
    L[5, 5], L[5, 6], L[5, 7] = 1.0, -cx / s, -2 * cy / s
    L[6, 6] = 1.0 / s
    L[7, 7] = 1.0 / s
    return L


@njit(**_JIT)
def _planar_rescale(cx, cy, s):
    """The inverse of :func:`_planar_unscale`: fitted (centred, scaled) parameters from the
    caller's, by the same substitution the other way, ``xi = (x - cx) / s``, ``u~ = u / s``
    (the map of ``x = cx' + s' xi`` with ``cx' = -cx / s``, ``s' = 1 / s``)."""
    return _planar_unscale(-cx / s, -cy / s, 1.0 / s)


@njit(**_JIT)
def planar_fits(x, y, u, v, prior, starts, stops, f, schedule, tol, max_condition, min_scale, normal_map,
                rhs_map, rayleigh_median, min_samples, singular_ratio, truncation):
    """Every group's eight-parameter fit (``flowmotion.core.planar_fit.fit_planar_flows``):
    samples sorted by group (``starts``/``stops``), ``schedule`` the IRLS's M-estimator per
    iteration (LOSS_* codes; empty: weighted least squares). Returns params (G, 8), a
    PLANAR_* code (G,), the initial singular-value ratio (G,; for the messages),
    residual_rms, scale, condition (G,), covariance (G, 8, 8), n_used, n_inliers, iterations
    (G,), and the final weights and inliers (N,)."""
    n = x.shape[0]
    ng = starts.shape[0]
    params = np.full((ng, 8), np.nan)
    code = np.zeros(ng, np.int64)
    condition = np.full(ng, np.inf)
    residual_rms = np.full(ng, np.nan)
    scale_out = np.full(ng, np.nan)
    covariance = np.full((ng, 8, 8), np.nan)
    n_used = np.zeros(ng, np.int64)
    n_inliers = np.zeros(ng, np.int64)
    iterations = np.zeros(ng, np.int64)
    weights = prior.copy()
    inliers = np.zeros(n, np.bool_)
    robust = schedule.shape[0] > 0
    xi = np.empty(n)
    eta = np.empty(n)
    bu = np.empty(n)
    bv = np.empty(n)
    rnorm = np.empty(n)
    buf = np.empty(n)
    moments = np.empty(27)
    normal = np.empty((8, 8))
    rhs = np.empty(8)
    for g in range(ng):
        start, stop = starts[g], stops[g]
        used = 0
        wsum = 0.0
        sx = 0.0
        sy = 0.0
        for i in range(start, stop):
            if prior[i] > 0:
                used += 1
            wsum += prior[i]
            sx += prior[i] * x[i]
            sy += prior[i] * y[i]
        n_used[g] = used
        if used < min_samples:
            code[g] = PLANAR_TOO_FEW
        safe = wsum if wsum > 0 else 1.0
        cx, cy = sx / safe, sy / safe
        spread = 0.0
        for i in range(start, stop):
            dx, dy = x[i] - cx, y[i] - cy
            spread += prior[i] * (dx * dx + dy * dy)
        s = np.sqrt(spread / (2 * safe))
        if code[g] == PLANAR_OK and not s > 1e-12 * f:
            code[g] = PLANAR_COINCIDENT
        if not s > 1e-12 * f:
            s = 1.0
        for i in range(start, stop):
            xi[i] = (x[i] - cx) / s
            eta[i] = (y[i] - cy) / s
            bu[i] = u[i] / s
            bv[i] = v[i] / s
        if code[g] != PLANAR_OK:
            continue
        planar_moments(xi, eta, bu, bv, prior, start, stop, moments)
        planar_normal(moments, normal_map, rhs_map, normal, rhs)
        theta, sv, V, inv = _planar_spectrum(normal, rhs, truncation)
        if sv[7] <= sv[0] * singular_ratio:
            code[g] = PLANAR_SINGULAR
            condition[g] = sv[0] / max(sv[7], 1e-300)
            continue
        if robust:
            b_max = 0.0
            for i in range(start, stop):
                b_max = max(b_max, max(abs(bu[i]), abs(bv[i])) * s)
            final = schedule[schedule.shape[0] - 1]
            for step in range(schedule.shape[0]):
                kind = schedule[step]
                iterations[g] += 1
                planar_residual_norms(xi, eta, bu, bv, theta, start, stop, rnorm)
                m = 0
                for i in range(start, stop):
                    rnorm[i] *= s
                    if prior[i] > 0:
                        buf[m] = rnorm[i]
                        m += 1
                med = np.median(buf[:m]) / rayleigh_median if m else np.nan
                sc = med if med > min_scale else min_scale
                sc = max(sc, 1e-12 * (b_max + 1e-300))
                left = 0
                for i in range(start, stop):
                    z = rnorm[i] / sc
                    if kind == LOSS_HUBER:
                        mw = 1.0 if z <= HUBER_C else HUBER_C / max(z, 1e-300)
                    elif kind == LOSS_CAUCHY:
                        t = z / CAUCHY_C
                        mw = 1.0 / (1.0 + t * t)
                    else:
                        t = z / TUKEY_C
                        mw = (1.0 - t * t) ** 2 if t < 1.0 else 0.0
                    weights[i] = prior[i] * mw
                    if weights[i] > 0:
                        left += 1
                if left < min_samples:
                    code[g] = PLANAR_STARVED
                    break
                planar_moments(xi, eta, bu, bv, weights, start, stop, moments)
                planar_normal(moments, normal_map, rhs_map, normal, rhs)
                new, ok = lu_solve(normal, rhs)
                if not ok:
                    new = truncated_solve(normal, rhs)
                num = 0.0
                den = 0.0
                for k in range(8):
                    num += (new[k] - theta[k]) ** 2
                    den += theta[k] ** 2
                change = np.sqrt(num) / max(np.sqrt(den), 1e-300)
                for k in range(8):
                    theta[k] = new[k]
                if kind == final and change < tol:
                    break
            if code[g] != PLANAR_OK:
                for i in range(start, stop):
                    weights[i] = prior[i]
                iterations[g] = 0
                continue
            planar_moments(xi, eta, bu, bv, weights, start, stop, moments)
            planar_normal(moments, normal_map, rhs_map, normal, rhs)
            _, sv, V, inv = _planar_spectrum(normal, rhs, truncation)
            if sv[7] <= sv[0] * singular_ratio:
                code[g] = PLANAR_SINGULAR_INLIERS
                for i in range(start, stop):
                    weights[i] = prior[i]
                iterations[g] = 0
                continue
        L = _planar_unscale(cx, cy, s)
        for a in range(8):
            acc = 0.0
            for b in range(8):
                acc += L[a, b] * theta[b]
            params[g, a] = acc
        planar_residual_norms(xi, eta, bu, bv, theta, start, stop, rnorm)
        for i in range(start, stop):
            rnorm[i] *= s
        if robust:
            m = 0
            for i in range(start, stop):
                if prior[i] > 0:
                    buf[m] = rnorm[i]
                    m += 1
            med = np.median(buf[:m]) if m else np.nan
            if not np.isfinite(med):
                med = 0.0
            sc = max(med / rayleigh_median, min_scale)
            for _ in range(3):  # the median is biased upwards by the outliers: the RMS within 3 sigma
                cnt = 0
                ms = 0.0
                for i in range(start, stop):
                    if prior[i] > 0 and rnorm[i] <= 3.0 * sc:
                        cnt += 1
                        ms += rnorm[i] * rnorm[i]
                if cnt < min_samples:
                    break
                sc = max(np.sqrt(ms / cnt / 2.0), min_scale)
            for i in range(start, stop):
                inliers[i] = prior[i] > 0 and rnorm[i] <= 3.0 * sc
        else:
            dof = max(2 * used - 8, 1)
            wr = 0.0
            for i in range(start, stop):
                wr += prior[i] * rnorm[i] * rnorm[i]
            sc = np.sqrt(wr / safe * used / dof)
            for i in range(start, stop):
                inliers[i] = prior[i] > 0
        cnt = 0
        ss = 0.0
        for i in range(start, stop):
            if inliers[i]:
                cnt += 1
                ss += rnorm[i] * rnorm[i]
        n_inliers[g] = cnt
        residual_rms[g] = np.sqrt(ss / cnt) if cnt > 0 else np.nan
        scale_out[g] = sc
        # covariance of theta~ (units of u / s), then of the parameters
        ct = np.zeros((8, 8))
        fac = (sc / s) ** 2
        for a in range(8):
            for b in range(8):
                acc = 0.0
                for j in range(8):
                    acc += V[a, j] * inv[j] * inv[j] * V[b, j]
                ct[a, b] = acc * fac
        covariance[g] = matmul(matmul(L, ct), L.T.copy())
        # conditioning in the caller's units (equilibrated columns): s^2 L^-T (G~^T W G~) L^-1
        planar_moments(xi, eta, bu, bv, weights, start, stop, moments)
        planar_normal(moments, normal_map, rhs_map, normal, rhs)
        Linv = _planar_rescale(cx, cy, s)
        gram = matmul(matmul(Linv.T.copy(), normal), Linv) * (s * s)
        norms = np.empty(8)
        for a in range(8):
            norms[a] = np.sqrt(max(gram[a, a], 0.0))
            if not norms[a] > 0:
                norms[a] = 1.0
        for a in range(8):
            for b in range(8):
                gram[a, b] = gram[a, b] / norms[a] / norms[b]
        ev = symmetric_eigen(0.5 * (gram + gram.T))[0]
        condition[g] = np.sqrt(max(ev[7], 0.0) / max(ev[0], 1e-300))
        if condition[g] > max_condition:
            code[g] = PLANAR_ILL_CONDITIONED
    for g in range(ng):
        if code[g] != PLANAR_OK and code[g] != PLANAR_ILL_CONDITIONED:
            n_inliers[g] = 0
            for i in range(starts[g], stops[g]):
                inliers[i] = False
    return (params, code, condition, residual_rms, scale_out, covariance, n_used, n_inliers, iterations, weights,
            inliers)


# --------------------------------------------------------------------------- regions
@njit(**_JIT)
def region_membership(px, py, bounds):
    """(sample, region) index pairs of every sample inside every region's pixel bounds
    ``[x0, x1) x [y0, y1)`` (``bounds`` (R, 4)): a sample in overlapping regions counts in
    each; samples in order, regions in order."""
    n = px.shape[0]
    nr = bounds.shape[0]
    count = 0
    for i in range(n):
        for k in range(nr):
            if bounds[k, 0] <= px[i] < bounds[k, 2] and bounds[k, 1] <= py[i] < bounds[k, 3]:
                count += 1
    samples = np.empty(count, np.int64)
    regions = np.empty(count, np.int64)
    m = 0
    for i in range(n):
        for k in range(nr):
            if bounds[k, 0] <= px[i] < bounds[k, 2] and bounds[k, 1] <= py[i] < bounds[k, 3]:
                samples[m] = i
                regions[m] = k
                m += 1
    return samples, regions


@njit(**_JIT)
def kanatani_parts(params, f):
    """Vector part a (R, 3), tensor part B (R, 3, 3) and the five invariants (R, 5)
    ``(a.a, tr B^2, tr B^3, a.B.a, a.B^2.a)`` of planar flows ``params`` (R, 8)
    (:func:`flowmotion.core.planar_flow.vector_part`, ``tensor_part``, ``flow_invariants``)."""
    nr = params.shape[0]
    vec = np.empty((nr, 3))
    ten = np.empty((nr, 3, 3))
    inv = np.empty((nr, 5))
    C = np.empty((3, 3))
    for k in range(nr):
        u0, v0, A, Bp, Cp, D, E, F = (params[k, 0], params[k, 1], params[k, 2], params[k, 3], params[k, 4],
                                      params[k, 5], params[k, 6], params[k, 7])
        C[0, 0], C[0, 1], C[0, 2] = (2 * A - D) / 3, Bp, u0 / f
        C[1, 0], C[1, 1], C[1, 2] = Cp, (2 * D - A) / 3, v0 / f
        C[2, 0], C[2, 1], C[2, 2] = -f * E, -f * F, -(A + D) / 3
        a = np.empty(3)
        a[0] = 0.5 * (C[2, 1] - C[1, 2])
        a[1] = 0.5 * (C[0, 2] - C[2, 0])
        a[2] = 0.5 * (C[1, 0] - C[0, 1])
        B = 0.5 * (C + C.T)
        B2 = matmul(B, B)
        Ba = np.zeros(3)
        B2a = np.zeros(3)
        for i in range(3):
            for j in range(3):
                Ba[i] += B[i, j] * a[j]
                B2a[i] += B2[i, j] * a[j]
        vec[k] = a
        ten[k] = B
        inv[k, 0] = a[0] * a[0] + a[1] * a[1] + a[2] * a[2]
        inv[k, 1] = B2[0, 0] + B2[1, 1] + B2[2, 2]
        B3 = matmul(B2, B)
        inv[k, 2] = B3[0, 0] + B3[1, 1] + B3[2, 2]
        inv[k, 3] = a[0] * Ba[0] + a[1] * Ba[1] + a[2] * Ba[2]
        inv[k, 4] = a[0] * B2a[0] + a[1] * B2a[1] + a[2] * B2a[2]
    return vec, ten, inv


# --------------------------------------------------------------------------- Kanatani's closed form
PLANAR_MOTION_OK, PLANAR_MOTION_ZERO_TENSOR, PLANAR_MOTION_REPEATED, PLANAR_MOTION_COINCIDENT, \
    PLANAR_MOTION_AT_INFINITY = 0, 1, 2, 3, 4


@njit(**_JIT_EXACT)
def planar_motion(params, f, rtol):
    """The interpretations (plane, motion) of a planar flow, Kanatani's Appendix H as
    corrected in :func:`flowmotion.core.planar_motion.planar_motion_from_flow` (which wraps
    this and documents the maths). Returns a PLANAR_MOTION_* code, whether the cubic (H.3)
    had complex roots, the number of solutions, the solutions (2, 8): ``p, q, a/r, b/r, c/r,
    w1, w2, w3``, and the cubic's roots (ascending)."""
    u0, v0, A, Bp, Cp, D, E, F = params[0], params[1], params[2], params[3], params[4], params[5], params[6], params[7]
    C = np.empty((3, 3))  # flow_matrix
    C[0, 0], C[0, 1], C[0, 2] = (2 * A - D) / 3, Bp, u0 / f
    C[1, 0], C[1, 1], C[1, 2] = Cp, (2 * D - A) / 3, v0 / f
    C[2, 0], C[2, 1], C[2, 2] = -f * E, -f * F, -(A + D) / 3
    a0 = 0.5 * (C[2, 1] - C[1, 2])
    a1 = 0.5 * (C[0, 2] - C[2, 0])
    a2 = 0.5 * (C[1, 0] - C[0, 1])
    B = 0.5 * (C + C.T)
    bb = 0.0
    for i in range(3):
        for j in range(3):
            bb += B[i, j] * B[i, j]
    scale = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + bb)
    b_norm = np.sqrt(bb)
    sols = np.full((2, 8), np.nan)
    roots_out = np.zeros(3)
    tx, ty = B[2, 0] + a1, B[2, 1] - a0
    if scale == 0.0 or b_norm <= rtol * max(scale, 1e-300):
        sols[0, 2], sols[0, 3], sols[0, 4] = a1, -a0, 0.0
        sols[0, 5], sols[0, 6], sols[0, 7] = a0, a1, a2
        return PLANAR_MOTION_ZERO_TENSOR, False, 1, sols, roots_out
    T = B[2, 2]
    S = complex(B[0, 0] - B[1, 1], 2 * B[0, 1])
    L = complex(B[2, 0], B[2, 1])
    abs_s2 = S.real * S.real + S.imag * S.imag
    abs_l2 = L.real * L.real + L.imag * L.imag
    coeffs = np.array([1.0 + 0j, -3.0 * T + 0j, 0.25 * (9 * T * T - abs_s2 - 4 * abs_l2) + 0j,
                       0.5 * ((L * L * np.conj(S)).real + 3 * T * abs_l2) + 0j])  # complex: roots may be
    croots = np.roots(coeffs)
    complex_roots = False
    for k in range(3):
        if abs(croots[k].imag) > 1e-6 * b_norm:
            complex_roots = True
    re = np.sort(croots.real)
    for k in range(3):
        roots_out[k] = re[k]
    alpha = re[1]
    status = PLANAR_MOTION_OK
    if min(re[1] - re[0], re[2] - re[1]) <= 1e-6 * b_norm:
        status = PLANAR_MOTION_REPEATED
    root = np.sqrt(L * L - alpha * S + 0j)
    count = 0
    for k in range(2):
        sgn = 1.0 if k == 0 else -1.0
        num = L + sgn * root
        den = L - sgn * root
        if abs(den) >= abs(num) and abs(den) > 0:
            P = -S / den
        elif alpha != 0.0:
            P = -num / alpha
        else:
            continue
        if not (np.isfinite(P.real) and np.isfinite(P.imag)) or abs(P) > 1e12:
            continue
        W = -1j * den
        Z = W + 1j * L
        sols[count, 0], sols[count, 1] = P.real, P.imag
        sols[count, 2], sols[count, 3], sols[count, 4] = tx, ty, alpha
        sols[count, 5], sols[count, 6], sols[count, 7] = Z.real + a0, Z.imag + a1, 0.5 * (P * np.conj(W)).real + a2
        count += 1
    if abs(root) <= 1e-7 * b_norm and count == 2:
        count = 1
        sols[1, :] = np.nan
        status = PLANAR_MOTION_COINCIDENT
    elif count == 1:
        status = PLANAR_MOTION_AT_INFINITY
    return status, complex_roots, count, sols, roots_out


@njit(**_JIT_EXACT)
def planar_candidates(x, y, params):
    """Kanatani's solutions of ``params`` as camera motion (``egomotion.planar._planar_candidates``):
    per solution the share of the points (x, y) that it puts in front of the camera, camera
    omega (3,), unit v (3,), ``|V| / r`` and the plane's gradient (p, q), most consistent
    first (a stable order). Returns the count, those arrays and the
    PLANAR_MOTION_* code."""
    status, _, count, sols, _ = planar_motion(params, 1.0, 1e-9)
    consistent = np.zeros(2)
    omegas = np.full((2, 3), np.nan)
    vs = np.full((2, 3), np.nan)
    norms = np.full(2, np.nan)
    gradients = np.full((2, 2), np.nan)
    if status == PLANAR_MOTION_ZERO_TENSOR or count == 0:
        return 0, consistent, omegas, vs, norms, gradients, status
    n = x.shape[0]
    for k in range(count):
        p, q = sols[k, 0], sols[k, 1]
        r0, r1, r2 = sols[k, 5], sols[k, 6], sols[k, 7]
        vr0, vr1, vr2 = -sols[k, 2] + r1, -sols[k, 3] - r0, -sols[k, 4]
        total = 0.0
        for i in range(n):
            g = 1.0 - p * x[i] - q * y[i]
            total += 1.0 if g > 0 else (-1.0 if g < 0 else 0.0)
        sign = 1.0 if total > 0 else (-1.0 if total < 0 else 1.0)
        agree = 0
        for i in range(n):
            g = 1.0 - p * x[i] - q * y[i]
            gs = 1.0 if g > 0 else (-1.0 if g < 0 else 0.0)
            if gs == sign:
                agree += 1
        consistent[k] = agree / n if n else np.nan
        omegas[k, 0], omegas[k, 1], omegas[k, 2] = -r0, -r1, -r2
        vc0, vc1, vc2 = sign * vr0, sign * vr1, sign * vr2
        norm = np.sqrt(vc0 * vc0 + vc1 * vc1 + vc2 * vc2)
        norms[k] = norm
        if norm > 0:
            vs[k, 0], vs[k, 1], vs[k, 2] = vc0 / norm, vc1 / norm, vc2 / norm
        gradients[k, 0], gradients[k, 1] = p, q
    if count == 2 and consistent[1] > consistent[0]:  # most consistent first (stable)
        for j in range(3):
            omegas[0, j], omegas[1, j] = omegas[1, j], omegas[0, j]
            vs[0, j], vs[1, j] = vs[1, j], vs[0, j]
        for j in range(2):
            gradients[0, j], gradients[1, j] = gradients[1, j], gradients[0, j]
        consistent[0], consistent[1] = consistent[1], consistent[0]
        norms[0], norms[1] = norms[1], norms[0]
    return count, consistent, omegas, vs, norms, gradients, status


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
                    val = (float(img[y0, x0]) * (1 - fx) + float(img[y0, x1]) * fx) * (1 - fy) \
                        + (float(img[y1, x0]) * (1 - fx) + float(img[y1, x1]) * fx) * fy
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


@njit(**_JIT_EXACT)
def node_gradients(image, xi, yi):
    """3x3 Sobel gradient magnitude (float32) of a gray ``image`` at integer pixels
    ``(xi, yi)``, neighbours clamped to the image (``flowmotion.samples.Sampler.textured``:
    what ``cv2.Sobel`` with ``BORDER_REFLECT_101`` gives inside the image). For uint8 images
    the differences are of integers, exact in any order, and the magnitude is float32 as
    numpy's ``np.hypot`` of float32 differences gives it."""
    h, w = image.shape
    n = xi.shape[0]
    out = np.empty(n, np.float32)
    for i in range(n):
        x = xi[i]
        y = yi[i]
        x0 = min(max(x - 1, 0), w - 1)
        x1 = min(max(x + 1, 0), w - 1)
        y0 = min(max(y - 1, 0), h - 1)
        y1 = min(max(y + 1, 0), h - 1)
        gx = (float(image[y0, x1]) - float(image[y0, x0])) + 2.0 * (float(image[y, x1]) - float(image[y, x0])) \
            + (float(image[y1, x1]) - float(image[y1, x0]))
        gy = (float(image[y1, x0]) - float(image[y0, x0])) + 2.0 * (float(image[y1, x]) - float(image[y0, x])) \
            + (float(image[y1, x1]) - float(image[y0, x1]))
        out[i] = np.hypot(np.float32(gx), np.float32(gy))
    return out


@njit(**_JIT_EXACT)
def dense_candidates(field, grid_x, grid_y, texture, valid, use_valid):
    """The grid nodes whose dense flow can be a sample (``flowmotion.samples.Sampler.dense``):
    textured, a finite flow, an end point inside the (warped) second frame and, with
    ``use_valid``, on a pixel of ``valid`` (the nearest, as ``np.rint``). Returns the nodes'
    indices (ascending) and their end points ``(k, 2)``, pixels."""
    h, w = field.shape[0], field.shape[1]
    n = grid_x.shape[0]
    idx = np.empty(n, np.int64)
    end = np.empty((n, 2))
    k = 0
    for i in range(n):
        if not texture[i]:
            continue
        gx = grid_x[i]
        gy = grid_y[i]
        ex = float(gx) + float(field[gy, gx, 0])
        ey = float(gy) + float(field[gy, gx, 1])
        if not (ex >= 0.0 and ex <= w - 1.0 and ey >= 0.0 and ey <= h - 1.0):  # NaN fails too
            continue
        if use_valid:
            r = min(max(int(np.rint(ey)), 0), h - 1)
            c = min(max(int(np.rint(ex)), 0), w - 1)
            if not valid[r, c]:
                continue
        idx[k] = i
        end[k, 0] = ex
        end[k, 1] = ey
        k += 1
    return idx[:k].copy(), end[:k].copy()


# --------------------------------------------------------------------------- scale: depths per cell
# flowmotion.core.scale's cells, exactly (bit for bit) as its numpy code computed them: the same
# logarithms, the medians of the same sorted values, and numpy's own summation order for the
# cells' mean parallax (tests/reference/scale_numpy.py; tests/test_kernels.py).
@njit(**_JIT_EXACT)
def _pairwise_sum(a, lo, n):
    """numpy's pairwise sum of ``a[lo:lo + n]`` (numpy/_core/src/umath/loops_utils.h.src:
    sequential below 8 values, eight accumulators up to 128, halves above)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    if n <= 128:
        r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
        r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
        i = 8
        while i < n - (n % 8):
            r0 += a[lo + i]
            r1 += a[lo + i + 1]
            r2 += a[lo + i + 2]
            r3 += a[lo + i + 3]
            r4 += a[lo + i + 4]
            r5 += a[lo + i + 5]
            r6 += a[lo + i + 6]
            r7 += a[lo + i + 7]
            i += 8
        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while i < n:
            res += a[lo + i]
            i += 1
        return res
    half = n // 2
    half -= half % 8
    return _pairwise_sum(a, lo, half) + _pairwise_sum(a, lo + half, n - half)


@njit(**_JIT_EXACT)
def segment_sum(a, lo, n):
    """``np.add.reduceat``'s sum of the segment ``a[lo:lo + n]`` (n >= 1): its first value plus
    the pairwise sum of the others."""
    return a[lo] + _pairwise_sum(a, lo + 1, n - 1)


@njit(**_JIT_EXACT)
def median_of(values):
    """``np.median`` of a non-empty 1-D array (the mean of the two middle values for an even count)."""
    s = np.sort(values)
    n = len(s)
    if n % 2:
        return s[n // 2]
    return (s[n // 2 - 1] + s[n // 2]) / 2


@njit(**_JIT_EXACT)
def cell_log_medians(px, py, values, parallax, cell_px, columns):
    """:func:`flowmotion.core.scale.cell_log_medians`: per square cell of side ``cell_px``
    (``columns`` across) that holds a finite positive value at a finite non-negative position,
    the median of ``log(values)``, the count and the mean ``parallax``; cells in increasing
    index ``row * columns + column``. Values sorted by cell, then value, ties in input order
    (``np.lexsort``'s order), by a counting sort and an insertion sort of each cell's few."""
    n = len(values)
    cell = np.empty(n, np.int64)
    logs = np.empty(n)
    par = np.empty(n)
    m = 0
    for i in range(n):
        v, x, y = values[i], px[i], py[i]
        if not (np.isfinite(v) and v > 0 and np.isfinite(x) and np.isfinite(y) and x >= 0 and y >= 0):
            continue
        col = int(x // cell_px)
        if col >= columns:
            continue
        cell[m] = int(y // cell_px) * columns + col
        logs[m] = np.log(v)
        par[m] = parallax[i]
        m += 1
    n_cells = 0
    for i in range(m):
        n_cells = max(n_cells, cell[i] + 1)
    start = np.zeros(n_cells + 1, np.int64)
    for i in range(m):
        start[cell[i] + 1] += 1
    for c in range(n_cells):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(m, np.int64)
    for i in range(m):
        order[fill[cell[i]]] = i
        fill[cell[i]] += 1
    cells = np.empty(m, np.int32)
    medians = np.empty(m, np.float32)
    counts = np.empty(m, np.int32)
    mean_parallax = np.empty(m, np.float32)
    sorted_logs = np.empty(m)
    sorted_parallax = np.empty(m)
    g = 0
    for c in range(n_cells):
        lo, hi = start[c], start[c + 1]
        count = hi - lo
        if count == 0:
            continue
        for a in range(lo + 1, hi):
            key = order[a]
            b = a - 1
            while b >= lo and logs[order[b]] > logs[key]:
                order[b + 1] = order[b]
                b -= 1
            order[b + 1] = key
        for a in range(lo, hi):
            sorted_logs[a] = logs[order[a]]
            sorted_parallax[a] = par[order[a]]
        cells[g] = c
        medians[g] = (sorted_logs[lo + (count - 1) // 2] + sorted_logs[lo + count // 2]) / 2
        counts[g] = count
        mean_parallax[g] = segment_sum(sorted_parallax, lo, count) / count
        g += 1
    return cells[:g], medians[:g], counts[:g], mean_parallax[:g]


@njit(**_JIT_EXACT)
def structure_cells(points, ends, depth1, depth2, parallax, focal, min_parallax, usable, width, height, cell_px,
                    columns):
    """The cells of :func:`flowmotion.core.scale.pair_structure`: samples kept (a depth,
    ``parallax * focal >= min_parallax``, ``usable``, both ends inside the ``width`` x
    ``height`` image), the log inverse depths of the first frame's cells (at ``points``) and
    the second's (at ``ends``), which samples were kept, how many, their median parallax
    (pixels) and median inverse depth (NaN without any)."""
    n = len(depth1)
    keep = np.zeros(n, np.bool_)
    inverse1 = np.full(n, np.nan)
    inverse2 = np.full(n, np.nan)
    parallax_px = np.empty(n)
    used = 0
    for i in range(n):
        parallax_px[i] = parallax[i] * focal
        x0, y0, x1, y1 = points[i, 0], points[i, 1], ends[i, 0], ends[i, 1]
        inside = (np.isfinite(x0) and np.isfinite(y0) and x0 >= 0 and y0 >= 0 and x0 < width and y0 < height
                  and np.isfinite(x1) and np.isfinite(y1) and x1 >= 0 and y1 >= 0 and x1 < width and y1 < height)
        if inside and usable[i] and np.isfinite(depth1[i]) and parallax_px[i] >= min_parallax:
            keep[i] = True
            inverse1[i] = 1.0 / depth1[i]
            inverse2[i] = 1.0 / depth2[i]
            used += 1
    first = cell_log_medians(points[:, 0].copy(), points[:, 1].copy(), inverse1, parallax_px, cell_px, columns)
    second = cell_log_medians(ends[:, 0].copy(), ends[:, 1].copy(), inverse2, parallax_px, cell_px, columns)
    kept_parallax = np.empty(used)
    kept_inverse = np.empty(used)
    j = 0
    for i in range(n):
        if keep[i]:
            kept_parallax[j] = parallax_px[i]
            kept_inverse[j] = inverse1[i]
            j += 1
    median_parallax = median_of(kept_parallax) if used else np.nan
    median_inverse = median_of(kept_inverse) if used else np.nan
    return first, second, keep, used, median_parallax, median_inverse


# --------------------------------------------------------------------------- self-calibration
# flowmotion.core.self_calibration.refine_pair_motions (the numpy reference) as one loop per fit:
# a focal-length profile re-fits every pair's motion at dozens of focal lengths, a few thousand
# small Levenberg-Marquardt problems per clip (measured: 4.0 s in numpy against 0.3 s here on
# TartanAir's 13 pairs). The same residual, forward-difference Jacobian, damping schedule and
# stopping rule; tests/test_self_calibration.py compares the two. A fit stops when a step gains
# less than _RAY_COST_TOL, after _RAY_MAX_REJECTED rejected steps in a row, or at its iterations.
_RAY_COST_TOL = 1e-6
_RAY_MAX_REJECTED = 4
@njit(**_JIT)
def _ray_residuals(rot, trans, f, first, second, n, out, rotation_only):
    """The ray residuals of one fit into ``out`` (n, 2) (see ``ray_residuals``); with
    ``rotation_only`` the whole distance from the point at infinity."""
    R = rotation_matrix(rot)
    tz = trans[2]
    bx = f * trans[0]
    by = f * trans[1]
    for j in range(n):
        x = first[j, 0] / f
        y = first[j, 1] / f
        ax = R[0, 0] * x + R[0, 1] * y + R[0, 2]
        ay = R[1, 0] * x + R[1, 1] * y + R[1, 2]
        az = max(R[2, 0] * x + R[2, 1] * y + R[2, 2], 1e-9)
        px = f * ax / az
        py = f * ay / az
        ux = bx - px * tz
        uy = by - py * tz
        length = max(np.sqrt(ux * ux + uy * uy), 1e-300)
        ux /= length
        uy /= length
        dx = second[j, 0] - px
        dy = second[j, 1] - py
        if rotation_only:
            out[j, 0] = dx
            out[j, 1] = dy
        else:
            out[j, 0] = dx * uy - dy * ux
            out[j, 1] = min(dx * ux + dy * uy, 0.0)


@njit(**_JIT)
def _ray_cost(res, n, scale):
    total = 0.0
    for j in range(n):
        total += np.log1p((res[j, 0] * res[j, 0] + res[j, 1] * res[j, 1]) / (scale * scale))
    return total


@njit(**_JIT)
def _unit3_inplace(v):
    length = max(np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]), 1e-300)
    v[0] /= length
    v[1] /= length
    v[2] /= length


@njit(**_JIT)
def _ray_refine_one(rot, trans, f, first, second, n, scale, iterations, res, trial, columns, rotation_only):
    """One fit, in place on ``rot`` (3,) and ``trans`` (3,); returns its cost."""
    step = 1e-6
    _unit3_inplace(trans)
    _ray_residuals(rot, trans, f, first, second, n, res, rotation_only)
    cost = _ray_cost(res, n, scale)
    damping = 1e-3
    rejected = 0
    e1 = np.empty(3)
    e2 = np.empty(3)
    rv = np.empty(3)
    tv = np.empty(3)
    H = np.empty((5, 5))
    g = np.empty(5)
    delta = np.empty(5)
    for _ in range(iterations):
        B = tangent_basis(trans)  # the two directions across the translation
        for i in range(3):
            e1[i] = B[i, 0]
            e2[i] = B[i, 1]
        for c in range(5):
            for i in range(3):
                rv[i] = rot[i]
                tv[i] = trans[i]
            if c < 3:
                rv[c] += step
            else:
                d = e1 if c == 3 else e2
                for i in range(3):
                    tv[i] = trans[i] + step * d[i]
                _unit3_inplace(tv)
            _ray_residuals(rv, tv, f, first, second, n, trial, rotation_only)
            for j in range(n):
                columns[c, j, 0] = (trial[j, 0] - res[j, 0]) / step
                columns[c, j, 1] = (trial[j, 1] - res[j, 1]) / step
        for a in range(5):
            g[a] = 0.0
            for b in range(5):
                H[a, b] = 0.0
        for j in range(n):
            w = 1.0 / (1.0 + (res[j, 0] * res[j, 0] + res[j, 1] * res[j, 1]) / (scale * scale))
            for k in range(2):
                r = res[j, k]
                for a in range(5):
                    ja = columns[a, j, k] * w
                    g[a] += ja * r
                    for b in range(a + 1):
                        H[a, b] += ja * columns[b, j, k]
        for a in range(5):
            for b in range(a):
                H[b, a] = H[a, b]
        if rotation_only:  # the translation is not a parameter
            for a in range(3, 5):
                g[a] = 0.0
                for b in range(5):
                    H[a, b] = 0.0
                    H[b, a] = 0.0
                H[a, a] = 1.0
        for a in range(5):
            H[a, a] += damping * (H[a, a] + 1e-9)
        solution, ok = lu_solve(H, g)
        if ok:
            for i in range(5):
                delta[i] = -solution[i]
            for i in range(3):
                rv[i] = rot[i] + delta[i]
                tv[i] = trans[i] + delta[3] * e1[i] + delta[4] * e2[i]
            _unit3_inplace(tv)
            _ray_residuals(rv, tv, f, first, second, n, trial, rotation_only)
            new_cost = _ray_cost(trial, n, scale)
        else:
            new_cost = np.inf
        if new_cost < cost:
            for i in range(3):
                rot[i] = rv[i]
                trans[i] = tv[i]
            for j in range(n):
                res[j, 0] = trial[j, 0]
                res[j, 1] = trial[j, 1]
            converged = cost - new_cost < _RAY_COST_TOL
            cost = new_cost
            damping = max(damping / 3.0, 1e-9)
            rejected = 0
            if converged:
                break
        else:
            damping = min(damping * 4.0, 1e9)
            rejected += 1
        if damping > 1e6 or rejected >= _RAY_MAX_REJECTED:
            break
    return cost


@njit(**_JIT)
def ray_refine(rotation, translation, focal, first, second, counts, noise, rotation_only, pair_index, iterations):
    """Fits ``b = 0..B-1``: pair ``pair_index[b]``'s points (``first``, ``second`` (P, N, 2),
    the first ``counts[p]`` real; ``rotation_only[p]``: the pair's model has no translation) at
    focal length ``focal[b]`` from the motion ``rotation[b]``, ``translation[b]`` (B, 3). Returns the refined rotation (B, 3), unit translation (B, 3) and
    cost (B,)."""
    B = rotation.shape[0]
    N = first.shape[1]
    rot_out = rotation.copy()
    trans_out = translation.copy()
    cost = np.empty(B)
    res = np.empty((N, 2))
    trial = np.empty((N, 2))
    columns = np.empty((5, N, 2))
    for b in range(B):
        p = pair_index[b]
        cost[b] = _ray_refine_one(rot_out[b], trans_out[b], focal[b], first[p], second[p], counts[p], noise[p],
                                  iterations, res, trial, columns, rotation_only[p])
    return rot_out, trans_out, cost


def compiled_before() -> "bool | None":
    """Whether this machine's cache holds the kernels of a default measurement for this
    source (False: the next measurement compiles them, one to two minutes on two cores; None:
    unknown). Read from numba's cache index of a few kernels every measurement calls."""
    try:
        return all(bool(kernel._cache._cache_file._load_index())
                   for kernel in (refine, general_pass, planar_fits, node_gradients, dense_candidates))
    except Exception:  # noqa: BLE001 - numba's cache internals moved: say nothing
        return None
