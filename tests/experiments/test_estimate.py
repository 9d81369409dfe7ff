"""The dry run's cost model: a masked-LM model's pretraining phase is counted."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from mhch.experiments.estimate import calibrate, run_seconds
from mhch.training.config import RunConfig
from mhch.training.data import prepare_data
from mhch.training.pretraining import mlm_corpus

TINY_BERT = {"hidden_dim": 8, "layers": 1, "heads": 2, "ff_dim": 16, "mlm_epochs": 2, "mlm_batch_size": 16}


def test_the_masked_lm_phase_is_timed_and_added_once_per_run(tiny_jsonl: Path) -> None:
    config = RunConfig(model="bert", data=str(tiny_jsonl), epochs=1, model_params=TINY_BERT)
    cost, sizes = calibrate(config)
    data = prepare_data(config.resolved())
    corpus = mlm_corpus(data.pretraining_dialogues, 50)
    assert cost.pretraining_steps == 2 * math.ceil(len(corpus) / 16)
    assert cost.pretraining_seconds > 0
    _, _, seconds = run_seconds(config, cost, sizes)
    _, _, without = run_seconds(config, type(cost)(cost.step_seconds, cost.eval_dialogue_seconds), sizes)
    assert seconds - without == pytest.approx(cost.pretraining_seconds)


def test_a_model_without_pretraining_costs_none(tiny_jsonl: Path) -> None:
    config = RunConfig(model="logreg", data=str(tiny_jsonl), epochs=1)
    cost, _ = calibrate(config)
    assert (cost.pretraining_seconds, cost.pretraining_steps) == (0.0, 0)


def test_like_for_like_baselines_cost_as_their_backbone() -> None:
    from mhch.experiments.estimate import family

    assert family("rssn-cem-backbone") == "rssn" and family("dami-cem-backbone") == "dami"
    assert family("cem-rssn-full") == "rssn" and family("han") == "han"
