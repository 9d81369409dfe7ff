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


@pytest.mark.parametrize("value", [True, "3", 3.0])
def test_counts_are_integers_not_booleans_strings_or_floats(value: object) -> None:
    """Lax validation made JSON/TOML `true` one epoch and "3" three; a count is an integer."""
    for field in ("epochs", "seed", "fold", "batch_size", "word2vec_epochs"):
        with pytest.raises(ValueError, match=rf"{field}\n.*valid integer"):
            RunConfig(model="rssn", data="makeup2", **{field: value})


def test_a_numpy_integer_is_a_count() -> None:
    import numpy as np

    config = RunConfig(model="rssn", data="makeup2", seed=np.int64(3), epochs=np.int32(2))
    assert (config.seed, config.epochs) == (3, 2) and type(config.seed) is int


@pytest.mark.parametrize("field", ["lr", "weight_decay", "threshold"])
@pytest.mark.parametrize("value", [float("inf"), float("nan")])
def test_a_setting_is_a_finite_number(field: str, value: float) -> None:
    """JSON has no inf or NaN: a config.json would hold null and the run would refuse itself."""
    with pytest.raises(ValueError, match="finite number"):
        RunConfig(model="logreg", data="synth", **{field: value})


def test_a_model_parameter_is_a_finite_number() -> None:
    from mhch.models.rssn import RSSNConfig

    with pytest.raises(ValueError, match="eta_s\n.*finite number"):
        RSSNConfig(eta_s=float("inf"))
