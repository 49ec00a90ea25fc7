"""How a flow method's errors are correlated, and the calibration of its covariance: the
constants of :mod:`flowmotion.core.uncertainty`'s spatial sandwich (pure Python, so that the
flow methods' registry and the command line's help need no numerics imported)."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

__all__ = ["FlowErrorModel", "INDEPENDENT"]


@dataclass(frozen=True)
class FlowErrorModel:
    """How a flow method's errors are correlated, and the calibration of its covariance.

    Attributes
    ----------
    correlation_px : float
        The Gaussian kernel's standard deviation ``h`` (pixels): at least twice the
        correlation length of the flow's errors. 0: independent samples (the kernel is the
        identity).
    inflation : float
        ``kappa^2``, the factor on the sandwich covariance for the error that spans the
        image (not visible in the residuals). 1: none.
    cell_px : float
        Grid cell of the kernel sum (pixels); samples within one cell count as at distance 0.
    calibrated_on : str
        What the constants were measured on (``""``: not calibrated).
    heading_inflation : float
        A further factor on the heading's block of a (omega, v) covariance (and its square root
        on the cross terms: ``D C D``, ``D = diag(1, 1, 1, h, h, h)^(1/2)``), calibrated as
        ``inflation`` is but on the heading's error (:func:`inflate_heading`).
    """

    correlation_px: float = 0.0
    inflation: float = 1.0
    cell_px: float = 8.0
    calibrated_on: str = ""
    heading_inflation: float = 1.0

    def __post_init__(self):
        for name in ("correlation_px", "inflation", "cell_px", "heading_inflation"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise TypeError(f"FlowErrorModel.{name} must be a number, got {value!r}")
        if not (math.isfinite(self.correlation_px) and self.correlation_px >= 0):
            raise ValueError("correlation_px must be >= 0")
        if not (math.isfinite(self.inflation) and self.inflation > 0):
            raise ValueError("inflation must be positive")
        if not (math.isfinite(self.cell_px) and self.cell_px > 0):
            raise ValueError("cell_px must be positive")
        if not (math.isfinite(self.heading_inflation) and self.heading_inflation > 0):
            raise ValueError("heading_inflation must be positive")

    def to_dict(self) -> dict:
        return {"correlation_px": self.correlation_px, "inflation": self.inflation, "cell_px": self.cell_px,
                "heading_inflation": self.heading_inflation, "calibrated_on": self.calibrated_on}


INDEPENDENT = FlowErrorModel()
