"""Kanatani's eight-parameter planar flow, its vector and tensor parts, invariants and
its transformation under camera rotation.

Conventions (docs/conventions.md): right-handed camera frame, OpenCV axes (x right,
y down, z forward); image plane ``Z = f``; image coordinates ``x = f X / Z``,
``y = f Y / Z`` measured from the principal point. With ``f = 1`` these are
normalized coordinates; with ``f`` = focal length in pixels they are pixels. Flow is
image velocity (units of x per second). Motion parameters are the **scene's motion
relative to the camera**, as in Kanatani's paper, unless a name says ``camera``.

Every flow of a moving plane is the perspective image of a linear vector field
``dX/dt = M X`` (Kanatani 1988, eq. 3.1-3.2; this module's Notes). The traceless part
of ``M`` (in coordinates where ``m = (x, y, f)``) is the matrix ``C`` of Proposition 3,
``C = hat(a) + B`` with ``a`` the vector part (4.5) and ``B`` the tensor part (4.6).
A camera rotation ``R`` (point coordinates in the new camera ``R^T X``) maps
``M -> R^T M R``: that single fact gives Lemma 4 and Proposition 3 exactly, for
finite rotations.

References
----------
K. Kanatani, "Transformation of Optical Flow by Camera Rotation", IEEE PAMI 10(2), 1988.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Union

import numpy as np

from ._checks import as_float_array, check_focal, check_last_dims, check_rotation
from .lie import hat

__all__ = [
    "PlanarFlow",
    "planar_flow_field",
    "flow_scale",
    "planar_flow_from_motion",
    "flow_matrix",
    "planar_flow_from_matrix",
    "vector_part",
    "tensor_part",
    "FlowDecomposition",
    "flow_decomposition",
    "flow_invariants",
    "flow_orientation",
    "equivalent_flows",
    "rotate_planar_flow",
    "rotation_representation",
    "infinitesimal_generators",
    "rotation_flow",
    "derotate_planar_flow",
]

PARAM_NAMES = ("u0", "v0", "A", "B", "C", "D", "E", "F")


@dataclass(frozen=True)
class PlanarFlow:
    """The eight flow parameters of Kanatani's eq. (3.1).

    ``u = u0 + A x + B y + (E x + F y) x``, ``v = v0 + C x + D y + (E x + F y) y``.

    Each field is a float or an array; all fields broadcast to one shape, so one
    ``PlanarFlow`` can hold many regions (``.shape``). Units for focal length ``f``:
    ``u0, v0`` in image units per second, ``A..D`` in 1/s, ``E, F`` in 1/(image unit * s).

    Examples
    --------
    >>> import numpy as np
    >>> flow = PlanarFlow.from_array(np.arange(16.0).reshape(2, 8))
    >>> flow.shape, float(flow[1].as_array()[0])
    ((2,), 8.0)
    """

    u0: Union[float, np.ndarray]
    v0: Union[float, np.ndarray]
    A: Union[float, np.ndarray]
    B: Union[float, np.ndarray]
    C: Union[float, np.ndarray]
    D: Union[float, np.ndarray]
    E: Union[float, np.ndarray]
    F: Union[float, np.ndarray]

    @classmethod
    def from_array(cls, array) -> "PlanarFlow":
        """Build from an array (..., 8) in the order u0, v0, A, B, C, D, E, F."""
        array = check_last_dims(as_float_array(array, "array"), (8,), "array")
        if array.ndim == 1:
            return cls(*(float(v) for v in array))
        return cls(*(array[..., k] for k in range(8)))

    def as_array(self) -> np.ndarray:
        """Parameters as an array (..., 8) in the order u0, v0, A, B, C, D, E, F."""
        values = np.broadcast_arrays(*(np.asarray(getattr(self, n), dtype=float) for n in PARAM_NAMES))
        return np.stack(values, axis=-1)

    @property
    def shape(self) -> tuple[int, ...]:
        """Batch shape (``()`` for a single flow)."""
        return self.as_array().shape[:-1]

    def __getitem__(self, index) -> "PlanarFlow":
        return PlanarFlow.from_array(self.as_array()[index])

    def __len__(self) -> int:
        shape = self.shape
        if not shape:
            raise TypeError("a single PlanarFlow has no len()")
        return shape[0]

    def __add__(self, other: "PlanarFlow") -> "PlanarFlow":
        return PlanarFlow.from_array(self.as_array() + params_array(other))

    def __sub__(self, other: "PlanarFlow") -> "PlanarFlow":
        return PlanarFlow.from_array(self.as_array() - params_array(other))

    def to_dict(self) -> dict:
        """Field name -> value (floats or lists)."""
        return {f.name: np.asarray(getattr(self, f.name)).tolist() for f in fields(self)}


ParamsLike = Union[PlanarFlow, np.ndarray, list, tuple]


def params_array(params: ParamsLike) -> np.ndarray:
    """Return flow parameters as a float array (..., 8)."""
    if isinstance(params, PlanarFlow):
        return params.as_array()
    return check_last_dims(as_float_array(params, "params"), (8,), "params")


def planar_flow_field(params: ParamsLike, x, y, f: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Evaluate the planar flow (Kanatani eq. 3.1) at image points.

    Parameters
    ----------
    params : PlanarFlow or array_like (..., 8)
        Flow parameters; a batch broadcasts against ``x`` and ``y`` after adding
        trailing axes is the caller's choice (``params`` shape (...,) must broadcast
        with ``x``'s shape).
    x, y : array_like
        Image coordinates relative to the principal point, in the units of ``f``.
    f : float
        Focal length in the units of ``x`` (1 for normalized coordinates).

    Returns
    -------
    u, v : ndarray
        Image velocity, units of ``x`` per second.
    """
    check_focal(f)
    p = params_array(params)
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    u0, v0, A, B, C, D, E, F = (p[..., k] for k in range(8))
    quadratic = E * x + F * y
    return u0 + A * x + B * y + quadratic * x, v0 + C * x + D * y + quadratic * y


def planar_flow_from_motion(p, q, r, translation, rotation, f: float = 1.0) -> PlanarFlow:
    """Flow parameters of a moving plane, Kanatani's Proposition 2, eq. (3.2).

    The plane ``Z = p X + q Y + r`` moves **relative to the camera** with
    translation velocity ``(a, b, c)`` at its reference point ``(0, 0, r)`` and
    rotation velocity ``(w1, w2, w3)`` about that point (scene motion, rad/s, camera
    axes). For a static plane seen by a moving camera, pass the negated camera
    motion re-expressed about ``(0, 0, r)`` (docs/conventions.md).

    Parameters
    ----------
    p, q : float or ndarray
        Plane gradient (dimensionless).
    r : float or ndarray
        Depth of the plane on the optical axis (scene units, > 0 in front).
    translation : array_like (..., 3)
        ``(a, b, c)`` in scene units per second.
    rotation : array_like (..., 3)
        ``(w1, w2, w3)`` in rad/s.
    f : float
        Focal length in the image units wanted for the result.

    Returns
    -------
    PlanarFlow

    Notes
    -----
    Verified against finite differences of the projected motion (tests/test_planar_flow.py);
    the transcription of (3.2) is correct::

        u0 = f a / r,                     v0 = f b / r,
        A = p w2 - (p a + c) / r,         B = q w2 - w3 - q a / r,
        C = -p w1 + w3 - p b / r,         D = -q w1 - (q b + c) / r,
        E = (w2 + p c / r) / f,           F = (-w1 + q c / r) / f.
    """
    f = check_focal(f)
    p, q, r = (np.asarray(v, dtype=float) for v in (p, q, r))
    t = check_last_dims(as_float_array(translation, "translation"), (3,), "translation")
    w = check_last_dims(as_float_array(rotation, "rotation"), (3,), "rotation")
    a, b, c = t[..., 0], t[..., 1], t[..., 2]
    w1, w2, w3 = w[..., 0], w[..., 1], w[..., 2]
    if np.any(np.asarray(r) == 0):
        raise ValueError("r (depth of the plane on the optical axis) must be non-zero")
    values = [
        f * a / r,
        f * b / r,
        p * w2 - (p * a + c) / r,
        q * w2 - w3 - q * a / r,
        -p * w1 + w3 - p * b / r,
        -q * w1 - (q * b + c) / r,
        (w2 + p * c / r) / f,
        (-w1 + q * c / r) / f,
    ]
    return PlanarFlow.from_array(np.stack(np.broadcast_arrays(*values), axis=-1))


def flow_matrix(params: ParamsLike, f: float = 1.0) -> np.ndarray:
    """The traceless 3x3 matrix ``C = hat(a) + B`` of a planar flow (Proposition 3, corrected).

    ``C`` is the traceless part of the linear vector field ``dX/dt = M X`` whose
    image is the flow, in coordinates where image points are ``(x/f, y/f, 1)``.
    It transforms as a tensor, ``C' = R^T C R``, under camera rotation.

    Parameters
    ----------
    params : PlanarFlow or array_like (..., 8)
    f : float

    Returns
    -------
    ndarray (..., 3, 3)

    Notes
    -----
    The transcription of eq. (4.9) swaps ``c23`` and ``c32``; the consistent form
    (from (F.2) with (4.5), (4.6), and from the projection itself) is::

        c11 = (2A - D)/3,  c12 = B,          c13 = u0/f,
        c21 = C,           c22 = (2D - A)/3, c23 = v0/f,
        c31 = -f E,        c32 = -f F,       c33 = -(A + D)/3.
    """
    f = check_focal(f)
    p = params_array(params)
    u0, v0, A, B, C, D, E, F = (p[..., k] for k in range(8))
    out = np.empty(p.shape[:-1] + (3, 3))
    out[..., 0, 0] = (2 * A - D) / 3
    out[..., 0, 1] = B
    out[..., 0, 2] = u0 / f
    out[..., 1, 0] = C
    out[..., 1, 1] = (2 * D - A) / 3
    out[..., 1, 2] = v0 / f
    out[..., 2, 0] = -f * E
    out[..., 2, 1] = -f * F
    out[..., 2, 2] = -(A + D) / 3
    return out


def planar_flow_from_matrix(matrix, f: float = 1.0) -> PlanarFlow:
    """Flow parameters of the vector field ``dX/dt = M X`` (eq. 4.11, corrected).

    ``M`` need not be traceless: adding a multiple of the identity does not change the
    image flow. Inverse of :func:`flow_matrix` up to that multiple.

    Parameters
    ----------
    matrix : array_like (..., 3, 3)
        In coordinates where image points are ``(x/f, y/f, 1)``, units 1/s.
    f : float

    Returns
    -------
    PlanarFlow
        ``u0 = f m13, v0 = f m23, A = m11 - m33, B = m12, C = m21, D = m22 - m33,
        E = -m31/f, F = -m32/f``.
    """
    f = check_focal(f)
    M = check_last_dims(as_float_array(matrix, "matrix"), (3, 3), "matrix")
    values = [
        f * M[..., 0, 2],
        f * M[..., 1, 2],
        M[..., 0, 0] - M[..., 2, 2],
        M[..., 0, 1],
        M[..., 1, 0],
        M[..., 1, 1] - M[..., 2, 2],
        -M[..., 2, 0] / f,
        -M[..., 2, 1] / f,
    ]
    return PlanarFlow.from_array(np.stack(values, axis=-1))


def vector_part(params: ParamsLike, f: float = 1.0) -> np.ndarray:
    """Kanatani's vector part ``a`` (eq. 4.5), shape (..., 3), in rad/s.

    ``a1 = -(v0/f + f F)/2``, ``a2 = (u0/f + f E)/2``, ``a3 = (C - B)/2``.
    It transforms as ``a' = R^T a`` (4.7). The vector-part flow is the flow of the
    scene orbiting the lens centre with angular velocity ``a`` (scene motion), i.e.
    of a camera rotating with angular velocity ``-a``. Independent of ``f``'s unit.
    """
    C = flow_matrix(params, f)
    return 0.5 * np.stack(
        [C[..., 2, 1] - C[..., 1, 2], C[..., 0, 2] - C[..., 2, 0], C[..., 1, 0] - C[..., 0, 1]], axis=-1
    )


def tensor_part(params: ParamsLike, f: float = 1.0) -> np.ndarray:
    """Kanatani's tensor part ``B`` (eq. 4.6): traceless symmetric (..., 3, 3), in 1/s.

    ``b11 = (2A - D)/3, b22 = (2D - A)/3, b33 = -(A + D)/3, b12 = (B + C)/2,
    b23 = (v0/f - f F)/2, b31 = (u0/f - f E)/2``; transforms as ``B' = R^T B R`` (4.8).
    """
    C = flow_matrix(params, f)
    return 0.5 * (C + np.swapaxes(C, -1, -2))


@dataclass(frozen=True)
class FlowDecomposition:
    """Vector-part flow (eq. 7.2) and tensor-part flow (eq. 7.3); they add up to the flow."""

    u_vector: np.ndarray
    v_vector: np.ndarray
    u_tensor: np.ndarray
    v_tensor: np.ndarray
    vector_params: PlanarFlow
    tensor_params: PlanarFlow


def flow_decomposition(params: ParamsLike, x, y, f: float = 1.0) -> FlowDecomposition:
    """Split a planar flow into its vector part (7.2) and tensor part (7.3) at points ``(x, y)``.

    The vector part carries no structure information (it is a rotation about the lens
    centre); 3-D recovery uses the tensor part alone (Kanatani, Section VII).
    """
    C = flow_matrix(params, f)
    sym = 0.5 * (C + np.swapaxes(C, -1, -2))
    vector_params = planar_flow_from_matrix(C - sym, f)
    tensor_params = planar_flow_from_matrix(sym, f)
    ua, va = planar_flow_field(vector_params, x, y, f)
    ub, vb = planar_flow_field(tensor_params, x, y, f)
    return FlowDecomposition(ua, va, ub, vb, vector_params, tensor_params)


def flow_invariants(params: ParamsLike, f: float = 1.0) -> np.ndarray:
    """The five rotation invariants of eq. (5.6): ``(a.a, tr B^2, tr B^3, a.B.a, a.B^2.a)``.

    Shape (..., 5); units s^-2, s^-2, s^-3, s^-3, s^-4.

    Notes
    -----
    These five are invariant under all orthogonal transforms, reflections included.
    Under proper rotations there is one more, sign-carrying invariant,
    ``det[a, B a, B^2 a]`` (:func:`flow_orientation`), whose square is a polynomial in
    the five: Proposition 4's "if and only if" needs it too (docs/kanatani.md).
    """
    a = vector_part(params, f)
    Bt = tensor_part(params, f)
    B2 = Bt @ Bt
    Ba = np.einsum("...ij,...j->...i", Bt, a)
    B2a = np.einsum("...ij,...j->...i", B2, a)
    return np.stack(
        [
            np.einsum("...i,...i->...", a, a),
            np.trace(B2, axis1=-2, axis2=-1),
            np.trace(B2 @ Bt, axis1=-2, axis2=-1),
            np.einsum("...i,...i->...", a, Ba),
            np.einsum("...i,...i->...", a, B2a),
        ],
        axis=-1,
    )


def flow_orientation(params: ParamsLike, f: float = 1.0) -> np.ndarray:
    """The pseudo-scalar invariant ``det[a, B a, B^2 a]`` (..., ) in s^-6.

    Invariant under rotations, sign-flipped by reflections; zero when ``a`` lies in a
    principal plane of ``B`` or ``B`` has a repeated principal value.
    """
    a = vector_part(params, f)
    Bt = tensor_part(params, f)
    Ba = np.einsum("...ij,...j->...i", Bt, a)
    B2a = np.einsum("...ij,...j->...i", Bt, Ba)
    return np.linalg.det(np.stack([a, Ba, B2a], axis=-1))


def flow_scale(params: ParamsLike, f: float = 1.0) -> np.ndarray:
    """``sqrt(|a|^2 + tr B^2)``: a rotation-invariant magnitude of planar flows (1/s).

    Parameters
    ----------
    params : PlanarFlow or array_like (..., 8)
    f : float
        Focal length in the units of the parameters.

    Returns
    -------
    ndarray (...,)
    """
    a = vector_part(params, f)
    Bt = tensor_part(params, f)
    return np.sqrt(np.einsum("...i,...i->...", a, a) + np.einsum("...ij,...ij->...", Bt, Bt))


def equivalent_flows(params1: ParamsLike, params2: ParamsLike, f: float = 1.0,
                     rtol: float = 1e-6) -> np.ndarray | bool:
    """Whether two planar flows are views of the same moving plane from rotated cameras.

    Proposition 4 with a tolerance (footnote 6): the invariants (5.6), each divided by
    the flow's scale ``s = sqrt(|a|^2 + tr B^2)`` to its degree, agree within ``rtol``;
    and the orientation invariant :func:`flow_orientation` has the same sign where it
    is significant. Without that last test a mirror image of the flow would pass.

    Parameters
    ----------
    params1, params2 : PlanarFlow or array_like (..., 8)
    f : float
    rtol : float
        Tolerance relative to the flow scale (dimensionless). Use roughly the relative
        noise of the flow parameters for measured flows.

    Returns
    -------
    bool or ndarray of bool
    """
    s = np.maximum(flow_scale(params1, f), flow_scale(params2, f))
    s = np.where(s > 0, s, 1.0)[..., None]
    degrees = np.array([2, 2, 3, 3, 4])
    i1 = flow_invariants(params1, f) / s ** degrees
    i2 = flow_invariants(params2, f) / s ** degrees
    same = np.all(np.abs(i1 - i2) <= rtol, axis=-1)
    o1 = flow_orientation(params1, f) / s[..., 0] ** 6
    o2 = flow_orientation(params2, f) / s[..., 0] ** 6
    mirror = (np.abs(o1) > 10 * rtol) & (np.abs(o2) > 10 * rtol) & (np.sign(o1) != np.sign(o2))
    result = same & ~mirror
    return bool(result) if np.ndim(result) == 0 else result


def rotate_planar_flow(params: ParamsLike, R, f: float = 1.0) -> PlanarFlow:
    """The flow parameters the same moving plane produces in a camera rotated by ``R``.

    ``R`` as in Kanatani's Proposition 1: a point's coordinates in the rotated camera
    are ``R^T X``. Exact for finite rotations: ``C' = R^T C R`` with ``C`` from
    :func:`flow_matrix` (Proposition 3 with eq. 4.9/4.11 corrected), equivalently
    ``a' = R^T a`` and ``B' = R^T B R`` (Lemma 4).

    Parameters
    ----------
    params : PlanarFlow or array_like (..., 8)
    R : array_like (..., 3, 3)
        Broadcasts against the batch of ``params``.
    f : float

    Returns
    -------
    PlanarFlow
    """
    R = check_rotation(R)
    C = flow_matrix(params, f)
    return planar_flow_from_matrix(np.swapaxes(R, -1, -2) @ C @ R, f)


def rotation_representation(R, f: float = 1.0) -> np.ndarray:
    """The 8x8 matrix ``T(R)`` of Lemma 2: ``rotate_planar_flow(p, R) = T(R) @ p``.

    It is a representation with ``T(R1) T(R2) = T(R2 R1)`` (4.3). Shape (..., 8, 8).
    """
    R = check_rotation(R)[..., None, :, :]
    C = flow_matrix(np.eye(8), f)  # (8, 3, 3): the matrix of each basis vector
    images = planar_flow_from_matrix(np.swapaxes(R, -1, -2) @ C @ R, f).as_array()
    return np.swapaxes(images, -1, -2)  # column j is T(R) e_j


def infinitesimal_generators(f: float = 1.0) -> np.ndarray:
    """Generators ``A_k`` (3, 8, 8) of ``T``: ``T(exp(t hat(e_k))) = I + t A_k + O(t^2)``.

    Derived from ``d/dt R^T C R = C hat(e_k) - hat(e_k) C``; Kanatani's (4.1)/(E.12)
    in the parameter basis. They satisfy ``[A2, A3] = -A1`` (cyclic) and the Casimir
    operator ``-(A1^2 + A2^2 + A3^2)`` has eigenvalues 2 (x3) and 6 (x5).
    """
    f = check_focal(f)
    gens = np.empty((3, 8, 8))
    basis = np.eye(8)
    C = flow_matrix(basis, f)
    for k in range(3):
        K = hat(np.eye(3)[k])
        gens[k] = planar_flow_from_matrix(C @ K - K @ C, f).as_array().T
    return gens


def rotation_flow(camera_angular_velocity, f: float = 1.0) -> PlanarFlow:
    """Planar-flow parameters of a camera rotating with ``camera_angular_velocity`` (rad/s).

    Eq. (7.4) for a static scene; the result is a pure vector part,
    ``a = -camera_angular_velocity`` (the scene's rotation relative to the camera).
    The camera's angular velocity is what a gyroscope on it reads, in camera axes.
    """
    w = check_last_dims(as_float_array(camera_angular_velocity, "camera_angular_velocity"), (3,),
                        "camera_angular_velocity")
    return planar_flow_from_matrix(-hat(w), f)


def derotate_planar_flow(params: ParamsLike, camera_angular_velocity, f: float = 1.0) -> PlanarFlow:
    """Remove a known camera rotation rate from planar-flow parameters (end of Section VII).

    Subtracts the rotational flow (7.4). Only the vector part changes
    (``a -> a + camera_angular_velocity``); the tensor part is untouched.

    Parameters
    ----------
    params : PlanarFlow or array_like (..., 8)
    camera_angular_velocity : array_like (..., 3)
        The camera's own angular velocity in camera axes, rad/s (a gyroscope reading).
    f : float
    """
    return PlanarFlow.from_array(params_array(params) - rotation_flow(camera_angular_velocity, f).as_array())
