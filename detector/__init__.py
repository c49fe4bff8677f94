"""The calibrated detection pipeline: features, matching, self-calibration, comparison, reports."""
