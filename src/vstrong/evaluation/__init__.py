"""Evaluation: streamed pixel metrics (``metrics``), the MPPI collision-rate protocol and
``vstrong evaluate`` (``evaluate``), the HTML report (``report``, ``pictures``) and the
main job ``vstrong demo`` (``demo``). The paper's tables are ``vstrong.experiments``."""

from vstrong.evaluation.metrics import (
    PixelMetricAccumulator,
    PixelMetrics,
    metrics_from_counts,
    pixel_metrics,
)

__all__ = ["PixelMetricAccumulator", "PixelMetrics", "metrics_from_counts", "pixel_metrics"]
