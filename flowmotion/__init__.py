"""flowmotion: camera motion from optical flow.

Kanatani's planar-flow algebra (vector and tensor parts, invariants, camera-rotation
transformation, closed-form planar motion) and the Ma-Kosecka-Sastry differential
epipolar estimators. Conventions: docs/conventions.md.
"""

from . import core
from .core import *  # noqa: F401,F403

__version__ = "0.1.0"

from .pipeline import RunOptions, RunResult, run  # noqa: E402  (needs __version__)

__all__ = list(core.__all__) + ["RunOptions", "RunResult", "run"]
