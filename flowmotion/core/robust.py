"""M-estimator weights and robust scale, for IRLS fits (pure numpy).

Weights are functions of standardized residuals ``z = |r| / scale``; the tuning
constants are the usual 95 %-efficiency values for Gaussian noise (Holland & Welsch 1977;
Huber 1981): Huber 1.345, Cauchy 2.385, Tukey's biweight 4.685.
"""

from __future__ import annotations

import numpy as np

__all__ = ["M_ESTIMATORS", "m_estimator_weights", "robust_scale_2d"]

M_ESTIMATORS = {"huber": 1.345, "cauchy": 2.385, "tukey": 4.685}

# Median of the Rayleigh distribution (norm of an isotropic 2-D Gaussian of unit
# per-axis sigma): sqrt(2 ln 2).
RAYLEIGH_MEDIAN = float(np.sqrt(2.0 * np.log(2.0)))
MAD_GAUSS = 1.482602218505602  # 1 / Phi^-1(3/4)


def m_estimator_weights(z, kind: str, c: float | None = None) -> np.ndarray:
    """IRLS weights ``w(z) = psi(z) / z`` of an M-estimator.

    Parameters
    ----------
    z : array_like
        Standardized residual magnitudes (residual / scale), >= 0.
    kind : {"huber", "cauchy", "tukey"}
    c : float, optional
        Tuning constant in units of the scale; default from :data:`M_ESTIMATORS`.

    Returns
    -------
    ndarray, same shape as ``z``, values in [0, 1].
    """
    if kind not in M_ESTIMATORS:
        raise ValueError(f"unknown M-estimator {kind!r}; choose one of {sorted(M_ESTIMATORS)}")
    c = M_ESTIMATORS[kind] if c is None else float(c)
    z = np.abs(np.asarray(z, dtype=float))
    if kind == "huber":
        return np.where(z <= c, 1.0, c / np.maximum(z, 1e-300))
    if kind == "cauchy":
        return 1.0 / (1.0 + (z / c) ** 2)
    t = z / c
    return np.where(t < 1.0, (1.0 - t * t) ** 2, 0.0)


def robust_scale_2d(residual_norms, weights=None) -> float:
    """Per-axis noise sigma from the norms of 2-D residuals: ``median |r| / sqrt(2 ln 2)``.

    For isotropic Gaussian 2-D residuals of per-axis sigma s, ``|r|`` is Rayleigh with
    median ``s sqrt(2 ln 2)``; this is the 2-D analogue of the MAD. Samples with zero
    weight are ignored.
    """
    r = np.asarray(residual_norms, dtype=float)
    if weights is not None:
        r = r[np.asarray(weights) > 0]
    if r.size == 0:
        return float("nan")
    return float(np.median(r) / RAYLEIGH_MEDIAN)
