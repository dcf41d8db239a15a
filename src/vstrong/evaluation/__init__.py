"""Evaluation: streamed pixel metrics and calibration (``metrics``), the MPPI
collision-rate protocol and ``vstrong evaluate`` (``evaluate``), the HTML report
(``report``, ``pictures``) and the main job ``vstrong demo`` (``demo``). The paper's tables
are ``vstrong.experiments``."""

from vstrong.evaluation.metrics import (
    CalibrationAccumulator,
    CalibrationMetrics,
    ClassCost,
    PixelMetricAccumulator,
    PixelMetrics,
    calibration_metrics,
    expected_calibration_error,
    metrics_from_counts,
    pixel_metrics,
    reliability_bins,
)

__all__ = [
    "CalibrationAccumulator",
    "CalibrationMetrics",
    "ClassCost",
    "PixelMetricAccumulator",
    "PixelMetrics",
    "calibration_metrics",
    "expected_calibration_error",
    "metrics_from_counts",
    "pixel_metrics",
    "reliability_bins",
]
