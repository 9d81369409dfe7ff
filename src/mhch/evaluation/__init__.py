"""Evaluation: the field's metrics (``metrics``) and model-on-dialogues evaluation."""

from mhch.evaluation.metrics import (
    auc,
    binary_scores,
    gt_t,
    handoff_metrics,
    invalid_cost,
    macro_f1,
    macro_f1_dami,
    satisfaction_metrics,
    sentiment_metrics,
)

__all__ = [
    "auc",
    "binary_scores",
    "gt_t",
    "handoff_metrics",
    "invalid_cost",
    "macro_f1",
    "macro_f1_dami",
    "satisfaction_metrics",
    "sentiment_metrics",
]
