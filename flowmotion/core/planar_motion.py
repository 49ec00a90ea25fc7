"""Closed-form 3-D recovery of a moving plane from its flow (Kanatani 1988, Appendix H).

Motion here is the **plane's motion relative to the camera** (scene motion), about the
reference point ``(0, 0, r)`` where the plane ``Z = p X + q Y + r`` meets the optical
axis; translation is known only divided by the depth ``r``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._checks import check_focal
from .planar_flow import ParamsLike, PlanarFlow, params_array, planar_flow_from_motion, tensor_part, vector_part

__all__ = ["PlanarMotion", "PlanarMotionSolutions", "planar_motion_from_flow"]


@dataclass(frozen=True)
class PlanarMotion:
    """One interpretation of a planar flow.

    Attributes
    ----------
    p, q : float
        Plane gradient: the plane is ``Z = p X + q Y + r``.
    translation : ndarray (3,)
        ``(a/r, b/r, c/r)``: translation velocity of the reference point divided by
        its depth, 1/s (scene relative to camera).
    rotation : ndarray (3,)
        ``(w1, w2, w3)``: rotation velocity of the plane about the reference point,
        rad/s (scene relative to camera).
    """

    p: float
    q: float
    translation: np.ndarray
    rotation: np.ndarray

    @property
    def normal(self) -> np.ndarray:
        """Unit normal of the plane, ``(-p, -q, 1) / |.|``, pointing away from the camera."""
        n = np.array([-self.p, -self.q, 1.0])
        return n / np.linalg.norm(n)

    def flow(self, f: float = 1.0) -> PlanarFlow:
        """The planar flow this interpretation produces (eq. 3.2 with r = 1)."""
        return planar_flow_from_motion(self.p, self.q, 1.0, self.translation, self.rotation, f)


class PlanarMotionSolutions(list):
    """List of :class:`PlanarMotion` (normally two), with ``.status`` and ``.message``.

    ``status``: ``"ok"`` (two distinct solutions); ``"coincident"`` (one solution: the
    translation is along the plane normal, the square root in (H.4) vanishes);
    ``"one_at_infinity"`` (``c/r = 0``: the second solution has an infinite gradient
    and is dropped); ``"repeated_root"`` (the middle root of (H.3) is double; both
    solutions are returned but are sensitive to noise); ``"zero_tensor"`` (the
    tensor part vanishes: the flow is a rotation about the lens centre, the plane
    cannot be recovered; one solution with ``p = q = NaN``, zero depth rate).
    ``cubic_roots`` are the three roots of (H.3), ascending.
    """

    def __init__(self, solutions, status: str, message: str, cubic_roots):
        super().__init__(solutions)
        self.status = status
        self.message = message
        self.cubic_roots = np.asarray(cubic_roots)

    def __repr__(self) -> str:
        return f"PlanarMotionSolutions(status={self.status!r}, n={len(self)}, {list.__repr__(self)})"


def planar_motion_from_flow(params: ParamsLike, f: float = 1.0, rtol: float = 1e-9) -> PlanarMotionSolutions:
    """The two interpretations (plane, motion) of a planar flow: Kanatani's Appendix H.

    Parameters
    ----------
    params : PlanarFlow or array_like (8,)
        Flow parameters in the units of ``f``, per second (or per frame: the motion
        then comes out per frame).
    f : float
    rtol : float
        Relative tolerance (to the flow's scale) for degenerate cases.

    Returns
    -------
    PlanarMotionSolutions
        Two :class:`PlanarMotion` when the flow is generic; see its ``status``.

    Notes
    -----
    With ``a`` (4.5) and ``B`` (4.6)::

        T = b33,  S = (b11 - b22) + 2i b12,  L = b31 + i b32                       (H.1)
        a/r = Re L + a2,  b/r = Im L - a1,  c/r = alpha                            (H.2)
        X^3 - 3T X^2 + (9T^2 - |S|^2 - 4|L|^2) X / 4
            + (Re[L^2 S*] + 3T |L|^2) / 2 = 0,   alpha = its middle root           (H.3)
        P = -(L + s sqrt(L^2 - alpha S)) / alpha,  W = -i (L - s sqrt(L^2 - alpha S)),  s = +-1
        p = Re P, q = Im P,  w1 = Re[W + iL] + a1,  w2 = Im[W + iL] + a2,
        w3 = Re[P W*] / 2 + a3.                                                    (H.6)

    The transcription's (H.4) lacks the leading minus signs of ``P`` and ``W`` (the
    transcribed form returns ``(-p, -q)`` and wrong ``w1, w2``); the form above was
    established numerically against (3.2) and finite differences of the projection
    (tests/test_planar_motion.py). ``P`` is evaluated as ``-S / (L - s sqrt(.))`` when
    that is better conditioned (the two forms are equal since their product is
    ``alpha S``). The ``+ a`` terms are the vector-part shift (7.5), (7.6).

    Examples
    --------
    >>> import numpy as np
    >>> from flowmotion import planar_flow_from_motion, planar_motion_from_flow
    >>> flow = planar_flow_from_motion(0.2, -0.1, 3.0, [0.3, 0.1, -0.6], [0.05, -0.02, 0.1])
    >>> sols = planar_motion_from_flow(flow)
    >>> sols.status, any(np.isclose(s.p, 0.2) and np.isclose(s.q, -0.1) for s in sols)
    ('ok', True)
    """
    f = check_focal(f)
    p_arr = params_array(params)
    if p_arr.shape != (8,):
        raise ValueError(f"planar_motion_from_flow takes one flow of shape (8,), got {p_arr.shape}")
    if not np.all(np.isfinite(p_arr)):
        raise ValueError("flow parameters must be finite")
    from . import kernels

    status, complex_roots, count, sols, roots = kernels.planar_motion(np.ascontiguousarray(p_arr, dtype=np.float64),
                                                                      float(f), float(rtol))
    solutions = [PlanarMotion(float(row[0]), float(row[1]), row[2:5].copy(), row[5:8].copy()) for row in sols[:count]]
    if status == kernels.PLANAR_MOTION_ZERO_TENSOR:
        return PlanarMotionSolutions(solutions, "zero_tensor",
                                     "tensor part is zero: the flow is a rotation about the lens centre; "
                                     "the plane's orientation and depth rate are unobservable", [0.0, 0.0, 0.0])
    # The cubic has three real roots for every exact planar flow; complex ones mean the
    # parameters are not those of a plane (noise): the real parts are used, and said.
    message = "cubic (H.3) has complex roots: flow inconsistent with a rigid plane; real parts used" \
        if complex_roots else ""
    if status == kernels.PLANAR_MOTION_REPEATED:
        message = message or "middle root of (H.3) is repeated: the two solutions are noise-sensitive"
    elif status == kernels.PLANAR_MOTION_COINCIDENT:
        message = "translation is along the plane normal: the two interpretations coincide"
    elif status == kernels.PLANAR_MOTION_AT_INFINITY:
        message = "c/r = 0: the second interpretation has an infinite gradient and is dropped"
    names = {kernels.PLANAR_MOTION_OK: "ok", kernels.PLANAR_MOTION_REPEATED: "repeated_root",
             kernels.PLANAR_MOTION_COINCIDENT: "coincident", kernels.PLANAR_MOTION_AT_INFINITY: "one_at_infinity"}
    return PlanarMotionSolutions(solutions, names[status], message, roots)
