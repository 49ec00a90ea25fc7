"""flowmotion: camera motion from optical flow.

Kanatani's planar-flow algebra (vector and tensor parts, invariants, camera-rotation
transformation, closed-form planar motion) and the Ma-Kosecka-Sastry differential
epipolar estimators. Conventions: docs/conventions.md.

Names are imported on first use (``flowmotion.run``, ``flowmotion.estimate_egomotion``,
...), so ``import flowmotion`` and the command line start fast.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# name -> module that defines it
_LAZY = {
    "RunOptions": ".pipeline", "RunResult": ".pipeline", "run": ".pipeline", "measure_video": ".pipeline",
    "measure_pair": ".measure", "MeasureSettings": ".measure", "PairMeasurement": ".measure",
    "Tracker": ".track", "TrackedPair": ".track",
    "FlowmotionError": ".errors", "OptionsError": ".errors", "InputError": ".errors", "OutputError": ".errors",
}
_CORE = (
    "DEFAULT_FOCAL_PX", "Egomotion", "EstimatorConfig", "FlowDecomposition", "PlanarFit", "PlanarFitOptions", "PlanarFits", "PlanarFlow",
    "PlanarMotion", "PlanarMotionSolutions", "PlaneGeometry", "RotationSolutions", "Status", "derotate_planar_flow",
    "egomotion_heeger_jepson", "egomotion_linear", "egomotion_opencv", "egomotion_vehicle", "equivalent_flows",
    "estimate_egomotion", "exp_so3", "fit_planar_flow", "fit_planar_flows", "flow_decomposition", "flow_invariants",
    "flow_matrix", "flow_orientation", "hat", "infinitesimal_generators", "log_so3", "planar_flow_field",
    "planar_flow_from_matrix", "planar_flow_from_motion", "planar_motion_from_flow", "rotate_planar_flow",
    "rotation_between", "rotation_flow", "rotation_representation", "tensor_part", "vector_part", "vee",
    "FixedLagSmoother", "fit_noise", "smooth_heading", "smooth_omega", "FlowErrorModel", "StatusPolicy",
    "DEFAULT_POLICY",
)
_LAZY.update({name: ".core" for name in _CORE})
__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name == "core":
        return importlib.import_module(".core", __name__)
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'flowmotion' has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
