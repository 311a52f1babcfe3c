"""Compare CoM estimators: metrics, comparisons on logs, and the Monte-Carlo bench."""

from __future__ import annotations

from cubelog.compare.compare import Comparison, compare, parse_estimators
from cubelog.compare.metrics import METRIC_KEYS, agreement, estimator_metrics

__all__ = [
    "METRIC_KEYS",
    "Comparison",
    "agreement",
    "compare",
    "estimator_metrics",
    "parse_estimators",
]
