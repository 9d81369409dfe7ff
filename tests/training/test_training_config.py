"""RunConfig: resolution from the model's training defaults, validation."""

from __future__ import annotations

import pytest

from mhch.training.config import RunConfig


def test_config_resolution_fills_only_missing_fields() -> None:
    config = RunConfig(model="logreg", data="x.jsonl", lr=0.5).resolved()
    assert (config.lr, config.weight_decay, config.epochs, config.batch_size) == (0.5, 1e-5, 20, 32)
    with pytest.raises(ValueError, match="batch_size must be >= 1"):
        RunConfig(model="logreg", data="x", batch_size=0)
    with pytest.raises(ValueError, match="extra"):
        RunConfig(model="logreg", data="x", epoch=3)  # type: ignore[call-arg]
