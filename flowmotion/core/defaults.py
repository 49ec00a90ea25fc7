"""The estimator's defaults that the run's settings share (:mod:`flowmotion.config` reads
them, so each is written once; the status rules' thresholds are
:class:`flowmotion.core.status_policy.StatusPolicy`'s). No imports: the command line's help
reads this module."""

THRESHOLD_PX = 2.0  # RANSAC inlier threshold, pixels per frame
FLOW_PRECISION_PX = 0.05  # the model tests' noise floor, pixels per frame
