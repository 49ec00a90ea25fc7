"""A flow method and an estimator a user registers, defined at the top level of an importable
module (so that they pickle by reference into --jobs N and Dask worker processes)."""

import cv2

from flowmotion.core.egomotion import egomotion_linear

FLOW_NAME = "farneback-coarse-example"
ESTIMATOR_NAME = "linear-example"


def coarse_farneback():
    def flow(a, b):  # grey uint8 frames -> (H, W, 2) float32 displacement, pixels
        return cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 3, 21, 3, 5, 1.1, 0)
    return flow


def fine_farneback():
    def flow(a, b):
        return cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 3, 9, 3, 5, 1.1, 0)
    return flow


def linear_unweighted(x, u, dt, weights, focal_px, settings, seed, start=None):
    return egomotion_linear(x, u)


def register():
    from flowmotion.flow import register_flow_method
    from flowmotion.measure import register_estimator

    register_flow_method(FLOW_NAME, "dense", coarse_farneback, "Farneback, 21 px windows")
    register_estimator(ESTIMATOR_NAME, linear_unweighted)
