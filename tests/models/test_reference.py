"""The padded reference models: same weights and state_dict keys as the production ones, built
without disturbing the caller's random stream, and only for DAMI and RSSN. (The packed == padded
output checks live in test_dami.py, test_rssn.py and test_encoders.py, next to their fixtures.)"""

from __future__ import annotations

import pytest
import torch

from mhch.catalog import DataInfo, build_model
from mhch.models.reference import PaddedDAMI, PaddedRSSN, padded_twin

TINY = {
    "dami": {"embedding_dim": 4, "rnn_dim": 4, "dense_dim": 4},
    "rssn": {"embedding_dim": 4, "rnn_dim": 4, "dense_dim": 4, "attention_size": 4, "heads": 2, "ff_dim": 4},
}


@pytest.mark.parametrize(("name", "cls"), [("dami", PaddedDAMI), ("rssn", PaddedRSSN)])
def test_padded_twin_has_the_same_weights_mode_and_random_stream(name: str, cls: type) -> None:
    torch.manual_seed(0)
    model, _ = build_model(name, TINY[name], DataInfo(vocab_size=9))
    model.eval()
    state = torch.random.get_rng_state()
    twin = padded_twin(model)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert type(twin) is cls and not twin.training
    assert list(twin.state_dict()) == list(model.state_dict())
    assert all(
        torch.equal(a, b)
        for a, b in zip(twin.state_dict().values(), model.state_dict().values(), strict=True)
    )


def test_padded_twin_refuses_models_without_a_reference() -> None:
    model, _ = build_model("logreg", {}, DataInfo(vocab_size=9))
    with pytest.raises(TypeError, match="no padded reference for LogisticRegression"):
        padded_twin(model)
