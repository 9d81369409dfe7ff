"""Validation-based selection of the epoch whose weights a run keeps.

Selection follows docs/design/dami.md D11 (the RSSN trainer does the same): the best value
starts at 0, a later epoch replaces it only when strictly greater, and if no epoch ever
beats 0 the last epoch is selected.
"""

from __future__ import annotations

from typing import Any

import torch

SELECTION_START = 0.0  # docs/design/dami.md D11: the originals' best-so-far starts at 0


# Prefixes of the validation metrics that exist only where the data carry those labels.
LABELLED_METRICS = {"satisfaction_": "dialogue satisfaction", "sentiment_": "utterance sentiment"}


def labels_to_select_on(selection_metric: str) -> list[str]:
    """The auxiliary labels the validation data must carry for ``selection_metric`` to exist."""
    keys = [key.strip() for key in selection_metric.split("+")]
    return [what for prefix, what in LABELLED_METRICS.items() if any(k.startswith(prefix) for k in keys)]


def selection_value(metrics: dict[str, float], selection_metric: str) -> float:
    """The metric (or '+'-joined sum of metrics) an epoch is selected by."""
    total = 0.0
    for key in selection_metric.split("+"):
        key = key.strip()
        if key not in metrics:
            raise ValueError(
                f"selection metric {key!r} is not among the validation metrics "
                f"({', '.join(sorted(metrics))}); does the validation data carry its labels?"
            )
        total += float(metrics[key])
    return total


class Selection:
    """Best epoch so far and a copy of its weights (kept in the checkpoint too, so the
    selected weights survive a kill at any point)."""

    def __init__(self) -> None:
        self.value = SELECTION_START
        self.epoch: int | None = None
        self.state: dict[str, torch.Tensor] | None = None

    def offer(self, epoch: int, value: float, model: torch.nn.Module, is_last: bool) -> bool:
        """Strictly better than the best so far; or the docs/design/dami.md D11 fallback: the last epoch when
        nothing ever beat the start value."""
        if value > self.value or (self.epoch is None and is_last):
            self.value, self.epoch = value, epoch
            self.state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            return True
        return False

    def to_checkpoint(self) -> dict[str, Any]:
        return {"best_value": self.value, "best_epoch": self.epoch, "best_state": self.state}

    @classmethod
    def from_checkpoint(cls, payload: dict[str, Any]) -> Selection:
        selection = cls()
        selection.value = float(payload["best_value"])
        selection.epoch = None if payload["best_epoch"] is None else int(payload["best_epoch"])
        selection.state = payload["best_state"]
        return selection
