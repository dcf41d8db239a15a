"""Evaluation: pixel metrics (more to come: collision-rate protocol, experiments, reports)."""

from vstrong.evaluation.metrics import (
    PixelMetricAccumulator,
    PixelMetrics,
    metrics_from_counts,
    pixel_metrics,
)

__all__ = ["PixelMetricAccumulator", "PixelMetrics", "metrics_from_counts", "pixel_metrics"]
