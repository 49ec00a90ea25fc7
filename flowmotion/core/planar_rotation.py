"""Reconstruction of a camera rotation from two equivalent planar flows (Kanatani, Section VI)."""

from __future__ import annotations

import numpy as np

from ._checks import check_focal
from .lie import exp_so3
from .planar_flow import ParamsLike, flow_scale, equivalent_flows, params_array, tensor_part, vector_part

__all__ = ["RotationSolutions", "rotation_between"]


class RotationSolutions(list):
    """List of candidate rotations (3x3 arrays), best first, with what is known about them.

    Attributes
    ----------
    kind : str
        ``"unique"``: one rotation; ``"two"``: two rotations fit equally (``a`` is
        perpendicular to the single principal axis of a tensor with a double principal
        value); ``"four"``: the vector part vanishes, so the four right-handed principal
        frames cannot be told apart; ``"family"``: a one-parameter family (``a``
        parallel to that axis, or the tensor part zero): every ``exp(t hat(axis)) @ R0``
        fits, ``R0`` is returned as representative; ``"any"``: both parts vanish.
    axis : ndarray (3,) or None
        For ``"family"``: the unit axis, in the first camera, of the free rotation.
    residuals : ndarray
        ``|rotate(p1, R) - p2|`` in the invariant (a, B) norm, relative to the flow's scale.
    equivalent : bool
        Whether the two flows passed :func:`equivalent_flows` at the given tolerance.
    """

    def __init__(self, rotations, kind: str, residuals, equivalent: bool, axis=None):
        super().__init__(rotations)
        self.kind = kind
        self.residuals = np.asarray(residuals, dtype=float)
        self.equivalent = bool(equivalent)
        self.axis = axis

    def __repr__(self) -> str:
        return (f"RotationSolutions(kind={self.kind!r}, n={len(self)}, equivalent={self.equivalent}, "
                f"residuals={np.array2string(self.residuals, precision=3)})")


def _right_handed(V: np.ndarray) -> np.ndarray:
    return V * np.array([1.0, 1.0, np.sign(np.linalg.det(V)) or 1.0])


def _minimal_rotation(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Smallest rotation R with R @ src parallel to dst (unit vectors)."""
    axis = np.cross(src, dst)
    s = np.linalg.norm(axis)
    c = float(np.clip(src @ dst, -1.0, 1.0))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.eye(3)[np.argmin(np.abs(src))]
        perp = np.cross(src, perp)
        return exp_so3(np.pi * perp / np.linalg.norm(perp))
    return exp_so3(axis / s * np.arctan2(s, c))


def _frame_from_axis_and_vector(e1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Eq. (6.2): right-handed frame (columns) e1, e1 x a / |e1 x a|, e1 x e2."""
    e2 = np.cross(e1, a)
    e2 /= np.linalg.norm(e2)
    return np.stack([e1, e2, np.cross(e1, e2)], axis=1)


def rotation_between(params1: ParamsLike, params2: ParamsLike, f: float = 1.0,
                     rtol: float = 1e-6) -> RotationSolutions:
    """Every camera rotation ``R`` with ``rotate_planar_flow(params1, R) ~ params2``.

    Kanatani Section VI. ``R`` follows Proposition 1: the second camera is the first
    rotated by ``R`` about the lens centre, point coordinates in it are ``R^T X``. Then
    ``a2 = R^T a1`` and ``B2 = R^T B1 R``.

    Parameters
    ----------
    params1, params2 : PlanarFlow or array_like (8,)
        Flows of one moving plane seen from the two cameras.
    f : float
        Focal length of the parameters' units.
    rtol : float
        Relative tolerance (to the flow's scale) for repeated principal values, for
        ``a`` perpendicular/parallel to a principal axis, and for equivalence.

    Returns
    -------
    RotationSolutions
        Rotations best first, with ``.kind``, ``.axis``, ``.residuals``, ``.equivalent``.

    Notes
    -----
    With ``B1 = V1 L V1^T`` and ``B2 = V2 L V2^T`` (principal values ascending) the
    rotations are ``R = V1 D V2^T`` for the four sign matrices ``D`` that make
    ``det R = +1``; the vector part selects one. (Kanatani writes the inverse,
    ``R2 R1^T``, because he maps the second camera to the first; eq. 6.1.)
    For a double principal value the single axis ``e1`` and ``a`` define the frame
    (6.2) in each camera and ``R = F1 F2^T``.

    Examples
    --------
    >>> import numpy as np
    >>> from flowmotion import PlanarFlow, rotate_planar_flow, rotation_between
    >>> from flowmotion.core.lie import exp_so3
    >>> p1 = PlanarFlow(0.3, -0.1, 0.2, 0.05, -0.4, 0.1, 0.3, 0.2)
    >>> R = exp_so3([0.1, -0.2, 0.3])
    >>> sols = rotation_between(p1, rotate_planar_flow(p1, R))
    >>> sols.kind, bool(np.allclose(sols[0], R))
    ('unique', True)
    """
    f = check_focal(f)
    p1, p2 = params_array(params1), params_array(params2)
    if p1.shape != (8,) or p2.shape != (8,):
        raise ValueError("rotation_between takes two single flows of shape (8,)")
    a1, a2 = vector_part(p1, f), vector_part(p2, f)
    B1, B2 = tensor_part(p1, f), tensor_part(p2, f)
    scale = float(max(flow_scale(p1, f), flow_scale(p2, f)))
    equivalent = bool(equivalent_flows(p1, p2, f, rtol=max(rtol, 1e-12)))
    if scale == 0.0:
        return RotationSolutions([np.eye(3)], "any", [0.0], equivalent)

    def residual(R: np.ndarray) -> float:
        da = R.T @ a1 - a2
        dB = R.T @ B1 @ R - B2
        return float(np.sqrt(da @ da + np.sum(dB * dB)) / scale)

    def finish(rotations, kind, axis=None) -> RotationSolutions:
        res = np.array([residual(R) for R in rotations])
        order = np.argsort(res, kind="stable")
        return RotationSolutions([rotations[i] for i in order], kind, res[order], equivalent, axis)

    a_small = np.linalg.norm(a1) <= rtol * scale
    lam1, V1 = np.linalg.eigh(B1)
    lam2, V2 = np.linalg.eigh(B2)
    lam = 0.5 * (lam1 + lam2)
    gaps = np.diff(lam)
    tol = rtol * scale * 10
    if np.all(np.abs(lam) <= tol):  # B = 0 (traceless and "proportional to I")
        if a_small:
            return RotationSolutions([np.eye(3)], "any", [0.0], equivalent)
        axis = a1 / np.linalg.norm(a1)
        R0 = _minimal_rotation(a2 / np.linalg.norm(a2), axis)
        return finish([R0], "family", axis)

    if np.all(gaps > tol):
        V1r, V2r = _right_handed(V1), _right_handed(V2)
        signs = [np.diag(d) for d in ([1, 1, 1], [-1, -1, 1], [-1, 1, -1], [1, -1, -1])]
        rotations = [V1r @ D @ V2r.T for D in signs]
        return finish(rotations, "four" if a_small else "unique")

    # Double principal value: e1 is the axis of the single one.
    single = 0 if gaps[1] <= tol else 2
    e1_1, e1_2 = V1[:, single], V2[:, single]
    if a_small:
        # The tensor alone fixes e1 up to sign; rotation about it is free.
        R0 = _minimal_rotation(e1_2, e1_1)
        return finish([R0], "family", e1_1)
    n1, n2 = np.linalg.norm(a1), np.linalg.norm(a2)
    cos1 = (a1 @ e1_1) / n1
    if np.linalg.norm(np.cross(e1_1, a1)) <= rtol * 10 * n1:  # a parallel to e1
        axis = a1 / n1
        R0 = _minimal_rotation(a2 / n2, axis)
        return finish([R0], "family", axis)
    e1_1 = e1_1 * (np.sign(cos1) or 1.0)
    e1_2 = e1_2 * (np.sign(a2 @ e1_2) or 1.0)
    F1 = _frame_from_axis_and_vector(e1_1, a1)
    F2 = _frame_from_axis_and_vector(e1_2, a2)
    if abs(cos1) <= rtol * 10:  # a perpendicular to e1: the sign of e1 is free
        F2b = _frame_from_axis_and_vector(-e1_2, a2)
        return finish([F1 @ F2.T, F1 @ F2b.T], "two")
    return finish([F1 @ F2.T], "unique")
