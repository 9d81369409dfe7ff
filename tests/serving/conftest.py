"""Session fixtures of the serving tests: trained tiny runs (see serving_helpers)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from serving_helpers import FIXTURE, TRUNCATION, TinyCausalModel, TinyRun, make_loaded_run, train_tiny_dami

from mhch.data.batching import iterate_batches
from mhch.data.registry import load_dataset
from mhch.data.splits import make_split
from mhch.models.registry import DataInfo
from mhch.text import prepare_text_split
from mhch.training.config import RunConfig


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> TinyRun:
    torch.set_num_threads(1)
    raw_split = make_split(load_dataset(FIXTURE), fold=0, n_folds=3)
    split, vocab = prepare_text_split(raw_split, {"min_count": 1})
    torch.manual_seed(0)
    model = TinyCausalModel(len(vocab))
    optimiser = torch.optim.Adam(model.parameters(), lr=0.05)
    for _ in range(15):  # a few steps, so the probabilities are not all alike
        for batch in iterate_batches(split.train, 4, TRUNCATION):
            optimiser.zero_grad()
            model.loss(model(batch), batch).total.backward()
            optimiser.step()
    model.eval()
    info = DataInfo(vocab_size=len(vocab), has_term_frequency=True, has_pos=True, has_sentiment_score=True)
    run = make_loaded_run(model, vocab, info, tmp_path_factory.mktemp("tiny-run"))
    return TinyRun(run=run, split=split, raw_split=raw_split)


@pytest.fixture(scope="session")
def dami_causal_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.set_num_threads(1)
    return train_tiny_dami(tmp_path_factory.mktemp("dami-causal") / "run", "causal")


@pytest.fixture(scope="session")
def cem_causal_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One epoch of a tiny causal CEM-RSSN(U) (user state over fixed slots) on the fixture."""
    from mhch.training.trainer import train_run

    torch.set_num_threads(1)
    backbone = {
        "embedding_dim": 8,
        "rnn_dim": 8,
        "dense_dim": 8,
        "attention_size": 8,
        "heads": 2,
        "ff_dim": 8,
    }
    config = RunConfig(
        model="cem-rssn-u",
        data=str(FIXTURE),
        epochs=1,
        n_folds=3,
        text={"min_count": 1},
        model_params={"us_length": "slots", "backbone": {**backbone, "mode": "causal"}},
    )
    run_dir = tmp_path_factory.mktemp("cem") / "run"
    train_run(config, run_dir, progress=False)
    return run_dir
