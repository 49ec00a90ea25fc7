"""Camera angular velocity and translation direction from optical flow.

Public estimators return :class:`Egomotion` with **camera** motion in camera axes
(docs/conventions.md): ``omega`` is what a rigidly mounted gyroscope reads, ``v`` the
unit direction of the camera's own translation. Ma, Kosecka and Sastry's (omega, v) are
the scene's motion relative to the camera, the negatives of ours; the maths below
(:mod:`flowmotion.core.epipolar`) uses theirs and converts once, in :func:`from_scene_motion`.

Inputs everywhere: ``x`` (N, 2) normalized image points (or (N, 3) unit bearings with
``projection="spherical"``) and ``u`` flow at those points in the same units per unit
time. With ``dt`` given, ``x + u * dt`` is taken as the position in the next frame (a
finite displacement) and the estimators correct for the rotation's second-order terms.

References
----------
Y. Ma, J. Kosecka, S. Sastry, "Linear Differential Algorithm for Motion Recovery: A
Geometric Approach", IJCV 36(1), 2000.
K. Kanatani, "Transformation of Optical Flow by Camera Rotation", IEEE PAMI 10(2), 1988
(the planar model).

The package, by concept (each module's functions are internal to it; the names below are
the public surface):

- :mod:`.types` - :class:`Status`, :class:`Egomotion`, :class:`PlaneGeometry`, :class:`EstimatorConfig`;
- :mod:`.rays` - rays and flows as the cost (75) evaluates them, the rotational flow model;
- :mod:`.linear` - the linear algorithm and its vehicle variant;
- :mod:`.ransac` - start states (RANSAC, the global search over directions);
- :mod:`.refine` - robust Levenberg-Marquardt, its scale and covariance;
- :mod:`.basins` - the cost's separate minima and the points behind the camera;
- :mod:`.model_selection` - rotation, planar or general (phase 5);
- :mod:`.planar` - Kanatani's closed form for planar flow;
- :mod:`.covariance` - the flow's error model applied to the solutions;
- :mod:`.estimate` - :func:`estimate_egomotion`, the orchestrator.
"""

from .estimate import estimate_egomotion
from .linear import egomotion_linear, egomotion_vehicle, orient_by_depth
from .types import (DEFAULT_CONFIG, DEFAULT_FOCAL_PX, OMEGA_STATUSES, STATUSES, Egomotion, EstimatorConfig,
                    PlaneGeometry, Status, egomotion_failure, from_scene_motion, omega_sigma_px)

__all__ = [
    "Egomotion",
    "EstimatorConfig",
    "PlaneGeometry",
    "Status",
    "STATUSES",
    "OMEGA_STATUSES",
    "DEFAULT_CONFIG",
    "DEFAULT_FOCAL_PX",
    "egomotion_failure",
    "egomotion_linear",
    "egomotion_vehicle",
    "estimate_egomotion",
    "from_scene_motion",
    "orient_by_depth",
    "omega_sigma_px",
]
