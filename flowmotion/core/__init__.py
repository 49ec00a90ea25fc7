"""Pure numerical core of flowmotion: no files, no I/O, numpy in and out.

Names are imported on first use (``flowmotion.core.estimate_egomotion``, ...): importing one
module of the core (``flowmotion.core.flow_error``) does not import the others.
"""

from __future__ import annotations

import importlib

# name -> module of the core that defines it
_LAZY = {
    **dict.fromkeys((
        "exp_so3", "hat", "log_so3", "vee"
    ), ".lie"),
    **dict.fromkeys((
        "PlanarFit", "PlanarFits", "PlanarFitOptions", "fit_planar_flow", "fit_planar_flows"
    ), ".planar_fit"),
    **dict.fromkeys((
        "FlowDecomposition", "PlanarFlow", "derotate_planar_flow", "equivalent_flows", "flow_decomposition",
        "flow_invariants", "flow_matrix", "flow_orientation", "infinitesimal_generators",
        "planar_flow_field", "planar_flow_from_matrix", "planar_flow_from_motion", "rotate_planar_flow",
        "rotation_flow", "rotation_representation", "tensor_part", "vector_part"
    ), ".planar_flow"),
    **dict.fromkeys((
        "PlanarMotion", "PlanarMotionSolutions", "planar_motion_from_flow"
    ), ".planar_motion"),
    **dict.fromkeys((
        "RotationSolutions", "rotation_between"
    ), ".planar_rotation"),
    **dict.fromkeys((
        "DEFAULT_FOCAL_PX", "Egomotion", "EstimatorConfig", "PlaneGeometry", "Status", "egomotion_linear",
        "egomotion_vehicle", "estimate_egomotion"
    ), ".egomotion"),
    **dict.fromkeys((
        "egomotion_heeger_jepson", "egomotion_opencv"
    ), ".baselines"),
    **dict.fromkeys((
        "FixedLagSmoother", "fit_noise", "smooth_heading", "smooth_omega"
    ), ".smoothing"),
    **dict.fromkeys((
        "sandwich_covariance", "spatial_meat"
    ), ".uncertainty"),
    **dict.fromkeys(("FlowErrorModel", "INDEPENDENT"), ".flow_error"),
    **dict.fromkeys(("StatusPolicy", "DEFAULT_POLICY"), ".status_policy"),
}
__all__ = sorted(_LAZY)


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'flowmotion.core' has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
