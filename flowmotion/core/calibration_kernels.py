"""Compiled kernel of the focal-length search (numba ``@njit``, cached on disk).

:func:`ray_refine` is :func:`flowmotion.core.self_calibration.refine_pair_motions` (the
reference, in numpy) as one loop per fit: a focal-length profile re-fits every pair's motion at
dozens of focal lengths, a few thousand small Levenberg-Marquardt problems per clip, and the
numpy form spends most of its time in array dispatch (measured: 4.0 s against 0.3 s on
TartanAir's 13 pairs). The kernel follows the reference step for step (the same residual, the
same forward-difference Jacobian, damping schedule and stopping rule); ``tests/test_self_calibration.py``
compares the two.

Self-contained on purpose (no helper from another file): numba's on-disk cache tracks the source
file of a compiled function, not the files of what it inlines (see :mod:`flowmotion.core.kernels`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .kernels import _JIT

__all__ = ["ray_refine"]


@njit(**_JIT)
def _rotation(w0, w1, w2, R):
    """``R = exp(hat(w))`` as :func:`flowmotion.core.lie.exp_so3` computes it."""
    t2 = w0 * w0 + w1 * w1 + w2 * w2
    theta = np.sqrt(t2)
    if theta < 1e-4:
        a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
    else:
        a = np.sin(theta) / theta
        b = (1.0 - np.cos(theta)) / t2
    # K = hat(w); R = I + a K + b K^2, K^2 = w w^T - |w|^2 I
    R[0, 0] = 1.0 + b * (w0 * w0 - t2)
    R[0, 1] = -a * w2 + b * w0 * w1
    R[0, 2] = a * w1 + b * w0 * w2
    R[1, 0] = a * w2 + b * w1 * w0
    R[1, 1] = 1.0 + b * (w1 * w1 - t2)
    R[1, 2] = -a * w0 + b * w1 * w2
    R[2, 0] = -a * w1 + b * w2 * w0
    R[2, 1] = a * w0 + b * w2 * w1
    R[2, 2] = 1.0 + b * (w2 * w2 - t2)


@njit(**_JIT)
def _residuals(rot, trans, f, first, second, n, R, out, rotation_only):
    """The ray residuals of one fit into ``out`` (n, 2) (see ``ray_residuals``); with
    ``rotation_only`` the whole distance from the point at infinity."""
    _rotation(rot[0], rot[1], rot[2], R)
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
def _cost(res, n, scale):
    total = 0.0
    for j in range(n):
        total += np.log1p((res[j, 0] * res[j, 0] + res[j, 1] * res[j, 1]) / (scale * scale))
    return total


@njit(**_JIT)
def _unit3(v):
    length = max(np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]), 1e-300)
    v[0] /= length
    v[1] /= length
    v[2] /= length


@njit(**_JIT)
def _solve5(A, g, delta):
    """``delta = -A^-1 g`` by Cholesky (A symmetric positive definite after damping); False
    when a pivot is not positive."""
    L = np.zeros((5, 5))
    for i in range(5):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 0.0:
                    return False
                L[i, i] = np.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    z = np.zeros(5)
    for i in range(5):
        s = -g[i]
        for k in range(i):
            s -= L[i, k] * z[k]
        z[i] = s / L[i, i]
    for i in range(4, -1, -1):
        s = z[i]
        for k in range(i + 1, 5):
            s -= L[k, i] * delta[k]
        delta[i] = s / L[i, i]
    return True


@njit(**_JIT)
def _refine_one(rot, trans, f, first, second, n, scale, iterations, R, res, trial, columns, rotation_only):
    """One fit, in place on ``rot`` (3,) and ``trans`` (3,); returns its cost."""
    step = 1e-6
    _unit3(trans)
    _residuals(rot, trans, f, first, second, n, R, res, rotation_only)
    cost = _cost(res, n, scale)
    damping = 1e-3
    e1 = np.empty(3)
    e2 = np.empty(3)
    rv = np.empty(3)
    tv = np.empty(3)
    H = np.empty((5, 5))
    g = np.empty(5)
    delta = np.empty(5)
    for _ in range(iterations):
        # tangent basis across the translation (as _tangent_basis)
        if abs(trans[0]) < 0.9:
            hx, hy, hz = 1.0, 0.0, 0.0
        else:
            hx, hy, hz = 0.0, 1.0, 0.0
        e1[0] = trans[1] * hz - trans[2] * hy
        e1[1] = trans[2] * hx - trans[0] * hz
        e1[2] = trans[0] * hy - trans[1] * hx
        _unit3(e1)
        e2[0] = trans[1] * e1[2] - trans[2] * e1[1]
        e2[1] = trans[2] * e1[0] - trans[0] * e1[2]
        e2[2] = trans[0] * e1[1] - trans[1] * e1[0]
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
                _unit3(tv)
            _residuals(rv, tv, f, first, second, n, R, trial, rotation_only)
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
        ok = _solve5(H, g, delta)
        if ok:
            for i in range(3):
                rv[i] = rot[i] + delta[i]
                tv[i] = trans[i] + delta[3] * e1[i] + delta[4] * e2[i]
            _unit3(tv)
            _residuals(rv, tv, f, first, second, n, R, trial, rotation_only)
            new_cost = _cost(trial, n, scale)
        else:
            new_cost = np.inf
        if new_cost < cost:
            for i in range(3):
                rot[i] = rv[i]
                trans[i] = tv[i]
            for j in range(n):
                res[j, 0] = trial[j, 0]
                res[j, 1] = trial[j, 1]
            cost = new_cost
            damping = max(damping / 3.0, 1e-9)
        else:
            damping = min(damping * 4.0, 1e9)
        if damping > 1e6:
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
    R = np.empty((3, 3))
    res = np.empty((N, 2))
    trial = np.empty((N, 2))
    columns = np.empty((5, N, 2))
    for b in range(B):
        p = pair_index[b]
        cost[b] = _refine_one(rot_out[b], trans_out[b], focal[b], first[p], second[p], counts[p], noise[p],
                              iterations, R, res, trial, columns, rotation_only[p])
    return rot_out, trans_out, cost
