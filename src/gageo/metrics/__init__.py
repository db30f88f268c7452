"""Evaluation metrics of GAGeo: exact per-sample official values (``functional``), the torchmetrics
``GeoLocMetrics`` that accumulates them overall and per group, and ``ResultsTable`` (``results``)."""

from gageo.metrics.functional import per_sample_metrics, summarize_samples
from gageo.metrics.geoloc import METRIC_NAMES, GeoLocMetrics
from gageo.metrics.results import ResultsTable

__all__ = ["GeoLocMetrics", "METRIC_NAMES", "ResultsTable", "per_sample_metrics", "summarize_samples"]
