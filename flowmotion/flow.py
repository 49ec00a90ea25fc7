"""Optical flow between two gray frames (OpenCV): a registry of methods, name -> factory.

A *dense* method returns a flow field ``(H, W, 2)`` float32 (pixels from the first frame
to the second); a *sparse* one tracks corners and returns ``(points, end points, ok)``.
What is drawn from them, and how each sample is weighted, is the sampler's business
(:mod:`flowmotion.samples`), as scikit-image separates a solver from the driver around it.

A method instance holds OpenCV state: create one per thread (:func:`create_flow`).
Register your own with :func:`register_flow_method`.

Examples
--------
>>> import numpy as np
>>> from flowmotion.flow import FLOW_METHODS, create_flow
>>> "dis-medium" in FLOW_METHODS and FLOW_METHODS["dis-medium"].kind
'dense'
>>> rng = np.random.default_rng(0)
>>> a = (rng.random((64, 64)) * 255).astype(np.uint8)
>>> field = create_flow("dis-fast")(a, np.roll(a, 2, axis=1))
>>> field.shape, bool(abs(np.median(field[16:48, 16:48, 0]) - 2.0) < 0.5)
((64, 64, 2), True)
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Optional

from .core.flow_error import FlowErrorModel
from .errors import OptionsError

__all__ = ["FlowMethod", "FLOW_METHODS", "DEFAULT_FLOW", "register_flow_method", "added_flow_method", "install_flow_method",
           "create_flow", "flow_error_model",
           "stretch_contrast",
           "MIN_FLOW_SIZE"]

DEFAULT_FLOW = "dis-medium"
# The covariance's error model of DIS medium (the default flow), measured against ground
# truth on the synth scenes by benchmarks/calibration.py (docs/calibration.md).
DIS_MEDIUM_ERROR_MODEL = FlowErrorModel(correlation_px=32.0, inflation=4.1, heading_inflation=1.7,
                                        calibrated_on="synth scenes at 320x240, benchmarks/calibration.py")
# Flow methods not calibrated: DIS medium's model, and summary.json says it is not theirs.
UNCALIBRATED_ERROR_MODEL = replace(DIS_MEDIUM_ERROR_MODEL, calibrated_on="")
MIN_FLOW_SIZE = 32  # frames smaller than this (either side) are refused: DIS needs a few patches per level


@dataclass(frozen=True)
class FlowMethod:
    """A registered flow method.

    Attributes
    ----------
    name : str
    kind : {"dense", "sparse"}
    factory : callable
        ``factory()`` returns the method: dense ``f(prev, curr) -> (H, W, 2) float32``;
        sparse ``f(prev, curr, max_points) -> (p0 (N, 2), p1 (N, 2), ok (N,))``.
    description : str
    error_model : FlowErrorModel or None
        The correlation length of the method's errors and the calibration of the covariance
        (:mod:`flowmotion.core.uncertainty`), measured by ``benchmarks/calibration.py``; None:
        not calibrated (the pipeline then uses :data:`UNCALIBRATED_ERROR_MODEL` and says so).
    """

    name: str
    kind: str
    factory: Callable[[], Callable]
    description: str
    error_model: Optional[FlowErrorModel] = None


FLOW_METHODS: dict[str, FlowMethod] = {}


def register_flow_method(name: str, kind: str, factory: Callable[[], Callable], description: str = "",
                         error_model: Optional[FlowErrorModel] = None) -> None:
    """Add (or replace) a flow method under ``name`` (``kind``: ``"dense"`` or ``"sparse"``;
    ``factory()`` returns the method, see :class:`FlowMethod`). A run's summary.json names a
    method registered after import (``registered``), so one that replaces a built-in
    name is not mistaken for it."""
    if not isinstance(name, str) or not name.strip():
        raise TypeError(f"name must be a non-empty string, got {name!r}")
    if kind not in ("dense", "sparse"):
        raise ValueError(f"kind must be 'dense' or 'sparse', got {kind!r}")
    if not callable(factory):
        raise TypeError(f"factory must be a callable that returns the flow method, got {factory!r}")
    if error_model is not None and not isinstance(error_model, FlowErrorModel):
        raise TypeError(f"error_model must be a flowmotion.FlowErrorModel or None, got {type(error_model).__name__}")
    FLOW_METHODS[name] = FlowMethod(name, kind, factory, description, error_model)


def added_flow_method(name: str) -> Optional[FlowMethod]:
    """The registry's entry ``name`` when it was registered after flowmotion was imported (a
    new method, or one that replaces a built-in): what a worker process, which imports
    flowmotion afresh, does not have. None for a built-in method (or an unknown name)."""
    method = FLOW_METHODS.get(name)
    return None if method is None or _BUILT_IN.get(name) is method else method


def install_flow_method(method: FlowMethod) -> None:
    """Put ``method`` (from :func:`added_flow_method` in another process) into this process's
    registry under its name."""
    if not isinstance(method, FlowMethod):
        raise TypeError(f"method must be a FlowMethod, got {type(method).__name__}")
    if FLOW_METHODS.get(method.name) is not method:
        FLOW_METHODS[method.name] = method


def flow_error_model(name: str) -> FlowErrorModel:
    """The error model the pipeline's covariance uses for flow method ``name`` (a method
    without a calibrated model: dis-medium's constants, ``UNCALIBRATED_ERROR_MODEL``).

    Raises
    ------
    OptionsError
        ``name`` is not a flow method (a misspelt name silently got the uncalibrated model).
    """
    if not isinstance(name, str) or name not in FLOW_METHODS:
        raise OptionsError(f"unknown flow method {name!r}; choose from {', '.join(FLOW_METHODS)}")
    model = FLOW_METHODS[name].error_model
    return UNCALIBRATED_ERROR_MODEL if model is None else model


def create_flow(name: str) -> Callable:
    """A new instance of the flow method ``name`` (one per thread: OpenCV objects hold state)."""
    try:
        return FLOW_METHODS[name].factory()
    except KeyError:
        raise OptionsError(f"unknown flow method {name!r}; choose from {', '.join(FLOW_METHODS)}") from None


def stretch_contrast(prev, curr, min_range: float = 96.0, prev_levels: Optional[tuple] = None):
    """Stretch the gray levels of a frame pair whose range is small (dark or flat footage).

    One gain and offset for both frames, from the 0.5 and 99.5 percentiles of ``prev``
    (``prev_levels`` when the caller has them: :func:`grey_statistics`), so brightness
    constancy between them is kept; frames already using ``min_range`` gray levels are
    returned unchanged. With a large gain the amplified sensor noise is smoothed
    (Gaussian, sigma 1 px).
    """
    import cv2

    lo, hi = prev_levels if prev_levels is not None else _percentiles_u8(prev, (0.5, 99.5))
    if hi - lo >= min_range:
        return prev, curr
    gain = 255.0 / max(hi - lo, 1.0)

    def apply(img):
        out = cv2.convertScaleAbs(img, alpha=gain, beta=-lo * gain)
        return cv2.GaussianBlur(out, (0, 0), 1.0) if gain > 4 else out

    return apply(prev), apply(curr)


def grey_statistics(image) -> tuple:
    """``(saturated share, 0.5 percentile, 99.5 percentile)`` of a grey frame from one
    histogram: the share of its pixels at 255 and the range its texture spans (what
    :func:`stretch_contrast` and ``flowmotion.track``'s evidence rules read)."""
    import numpy as np

    if image.dtype != np.uint8:
        lo, hi = np.percentile(image, (0.5, 99.5))
        return float(np.count_nonzero(image >= 255)) / max(image.size, 1), float(lo), float(hi)
    import cv2

    hist = cv2.calcHist([image], [0], None, [256], [0, 256]).ravel()
    lo, hi = _percentiles_from_histogram(hist, image.size, (0.5, 99.5))
    return float(hist[255]) / max(image.size, 1), float(lo), float(hi)


def _percentiles_u8(image, q) -> list:
    """``np.percentile(image, q)`` (linear interpolation) of a uint8 image from its histogram."""
    import numpy as np

    if image.dtype != np.uint8:
        return list(np.percentile(image, q))
    import cv2

    return _percentiles_from_histogram(cv2.calcHist([image], [0], None, [256], [0, 256]).ravel(), image.size, q)


def _percentiles_from_histogram(hist, n: int, q) -> list:
    import numpy as np

    cum = np.cumsum(hist)
    out = []
    for p in q:
        rank = p / 100.0 * (n - 1)
        lo_rank, frac = int(np.floor(rank)), rank - np.floor(rank)
        value_at = [int(np.searchsorted(cum, k, side="right")) for k in (lo_rank, min(lo_rank + 1, n - 1))]
        out.append(value_at[0] + frac * (value_at[1] - value_at[0]))
    return out


# --------------------------------------------------------------------------- dense methods
def _dis(preset_name: str, finest_scale=None):
    def factory():
        import cv2

        preset = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
                  "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}[preset_name]
        dis = cv2.DISOpticalFlow_create(preset)
        if finest_scale is not None:
            dis.setFinestScale(finest_scale)
        return lambda a, b: dis.calc(a, b, None)
    return factory


def _farneback():
    import cv2

    return lambda a, b: cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 5, 21, 5, 7, 1.5, 0)


def _optflow(creator: str):
    def factory():
        import cv2

        algo = getattr(cv2.optflow, creator)()
        return lambda a, b: algo.calc(a, b, None)
    return factory


def _rlof():
    import cv2

    def rlof(a, b):
        return cv2.optflow.calcOpticalFlowDenseRLOF(cv2.cvtColor(a, cv2.COLOR_GRAY2BGR),
                                                    cv2.cvtColor(b, cv2.COLOR_GRAY2BGR), None)
    return rlof


# --------------------------------------------------------------------------- sparse methods
LK_WINDOW = (21, 21)
LK_LEVELS = 4


def _lk_tracker(detector: str):
    def factory():
        import cv2
        import numpy as np

        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
        fast = cv2.FastFeatureDetector_create(threshold=12, nonmaxSuppression=True) if detector == "fast" else None

        def track(prev, curr, max_points):
            if fast is not None:
                kps = sorted(fast.detect(prev, None), key=lambda k: -k.response)[:max_points]
                p0 = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 1, 2)
            else:
                p0 = cv2.goodFeaturesToTrack(prev, maxCorners=max_points, qualityLevel=0.005, minDistance=5,
                                             blockSize=7)
            if p0 is None or len(p0) == 0:
                empty = np.zeros((0, 2), np.float32)
                return empty, empty, np.zeros(0, bool)
            p0 = p0.astype(np.float32).reshape(-1, 1, 2)
            p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, curr, p0, None, winSize=LK_WINDOW, maxLevel=LK_LEVELS,
                                                 criteria=crit)
            return p0.reshape(-1, 2), p1.reshape(-1, 2), st.ravel() == 1
        return track
    return factory


for _name, _preset in (("dis-ultrafast", "ultrafast"), ("dis-fast", "fast")):
    register_flow_method(_name, "dense", _dis(_preset), f"DIS, OpenCV's {_preset} preset")
register_flow_method("dis-medium", "dense", _dis("medium"), "DIS, OpenCV's medium preset",
                     error_model=DIS_MEDIUM_ERROR_MODEL)
register_flow_method("dis-fine", "dense", _dis("medium", finest_scale=0),
                     "DIS medium preset down to full resolution (finest scale 0): about half the omega error "
                     "on textured scenes at 1.5-2x the time (docs/flow_methods.md)")
register_flow_method("farneback", "dense", _farneback, "Farneback polynomial expansion, 5 levels")
register_flow_method("tvl1", "dense", _optflow("DualTVL1OpticalFlow_create"), "TV-L1 (slow)")
register_flow_method("deepflow", "dense", _optflow("createOptFlow_DeepFlow"), "DeepFlow (slow)")
register_flow_method("pcaflow", "dense", _optflow("createOptFlow_PCAFlow"), "PCAFlow")
register_flow_method("rlof", "dense", _rlof, "dense robust local optical flow")
register_flow_method("lk", "sparse", _lk_tracker("gftt"), "Shi-Tomasi corners + pyramidal Lucas-Kanade")
register_flow_method("lk-fast", "sparse", _lk_tracker("fast"), "FAST corners + pyramidal Lucas-Kanade")
_BUILT_IN = dict(FLOW_METHODS)  # the methods every process has once flowmotion.flow is imported
