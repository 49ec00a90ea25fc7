"""Pure numerical core of flowmotion: no files, no I/O, numpy in and out."""

from .lie import exp_so3, hat, log_so3, vee
from .planar_fit import PlanarFit, PlanarFits, fit_planar_flow, fit_planar_flows
from .planar_flow import (
    FlowDecomposition,
    PlanarFlow,
    derotate_planar_flow,
    equivalent_flows,
    flow_decomposition,
    flow_invariants,
    flow_matrix,
    flow_orientation,
    infinitesimal_generators,
    planar_flow_field,
    planar_flow_from_matrix,
    planar_flow_from_motion,
    rotate_planar_flow,
    rotation_flow,
    rotation_representation,
    tensor_part,
    vector_part,
)
from .planar_motion import PlanarMotion, PlanarMotionSolutions, planar_motion_from_flow
from .planar_rotation import RotationSolutions, rotation_between

__all__ = [
    "FlowDecomposition",
    "PlanarFit",
    "PlanarFits",
    "PlanarFlow",
    "PlanarMotion",
    "PlanarMotionSolutions",
    "RotationSolutions",
    "derotate_planar_flow",
    "equivalent_flows",
    "exp_so3",
    "fit_planar_flow",
    "fit_planar_flows",
    "flow_decomposition",
    "flow_invariants",
    "flow_matrix",
    "flow_orientation",
    "hat",
    "infinitesimal_generators",
    "log_so3",
    "planar_flow_field",
    "planar_flow_from_matrix",
    "planar_flow_from_motion",
    "planar_motion_from_flow",
    "rotate_planar_flow",
    "rotation_between",
    "rotation_flow",
    "rotation_representation",
    "tensor_part",
    "vector_part",
    "vee",
]

from .egomotion import (
    DEFAULT_FOCAL_PX,
    Egomotion,
    EstimatorConfig,
    PlaneGeometry,
    Status,
    egomotion_linear,
    egomotion_vehicle,
    estimate_egomotion,
)

__all__ += ["DEFAULT_FOCAL_PX", "Egomotion", "EstimatorConfig", "PlaneGeometry", "Status", "egomotion_linear",
            "egomotion_vehicle", "estimate_egomotion"]

from .baselines import egomotion_heeger_jepson, egomotion_opencv

__all__ += ["egomotion_heeger_jepson", "egomotion_opencv"]

from .smoothing import FixedLagSmoother, fit_noise, smooth_heading, smooth_omega

__all__ += ["FixedLagSmoother", "fit_noise", "smooth_heading", "smooth_omega"]

from .uncertainty import INDEPENDENT, FlowErrorModel, sandwich_covariance, spatial_meat

__all__ += ["INDEPENDENT", "FlowErrorModel", "sandwich_covariance", "spatial_meat"]
