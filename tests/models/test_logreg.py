"""The logreg baseline, against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from mhch.catalog import DataInfo, build_model, get_spec
from mhch.data.batching import collate
from mhch.data.schema import Dialogue, Handoff, Role, Sentiment, Utterance
from mhch.models.logreg import LogisticRegression


def _utt(role: Role, tokens: list[int], label: int | None = None, sentiment: int | None = None) -> Utterance:
    return Utterance(
        role=role,
        token_ids=tokens,
        label=None if label is None else Handoff(label),
        sentiment=None if sentiment is None else Sentiment(sentiment),
    )


def _sigmoid(z: float) -> float:
    return 1.0 / (1.0 + math.exp(-z))


def _hand_weighted_logreg() -> LogisticRegression:
    model = LogisticRegression(vocab_size=6)
    with torch.no_grad():
        model.token_weights.weight.copy_(torch.tensor([[5.0], [0.1], [0.2], [-0.3], [1.0], [2.0]]))
        model.role_weight.fill_(0.5)
        model.bias.fill_(-1.0)
    return model.eval()


def test_logreg_probabilities_are_hand_computed() -> None:
    model = _hand_weighted_logreg()
    d1 = Dialogue("a", [_utt(Role.CUSTOMER, [4, 4, 2]), _utt(Role.AGENT, [3])])
    d2 = Dialogue("b", [_utt(Role.AGENT, [])])
    out = model(collate([d1, d2]))
    assert out.handoff_probs.shape == (2, 2, 2)
    p = out.transfer_probability
    # token 4 counted twice (1.0 + 1.0) + token 2 (0.2) + customer 0.5 + bias -1 = 1.7;
    # the pad id 0 (weight 5.0) never counts.
    assert p[0, 0].item() == pytest.approx(_sigmoid(1.7), abs=1e-6)
    assert p[0, 1].item() == pytest.approx(_sigmoid(-0.3 - 1.0), abs=1e-6)  # agent: no role weight
    assert p[1, 0].item() == pytest.approx(_sigmoid(-1.0), abs=1e-6)  # empty utterance: bias only
    assert torch.allclose(out.handoff_probs.sum(-1)[0], torch.ones(2))


def test_logreg_registry_defaults_and_role_switch() -> None:
    spec = get_spec("logreg")
    assert (spec.training.lr, spec.training.weight_decay, spec.training.epochs) == (1e-2, 1e-5, 20)
    assert (spec.training.batch_size, spec.training.selection_metric) == (32, "f1")
    model, config = build_model("logreg", {"use_role": False}, DataInfo(vocab_size=10))
    assert model.is_causal and not config.use_role
    with pytest.raises(ValueError, match="use_rol"):
        build_model("logreg", {"use_rol": False}, DataInfo(vocab_size=10))


def test_logreg_rejects_token_ids_outside_its_vocabulary() -> None:
    model = LogisticRegression(vocab_size=4)
    with pytest.raises(ValueError, match="outside the vocabulary of 4"):
        model(collate([Dialogue("x", [_utt(Role.AGENT, [7])])]))


def test_logreg_streaming_equals_offline() -> None:
    model = _hand_weighted_logreg()
    d = Dialogue("s", [_utt(Role.CUSTOMER, [1, 2]), _utt(Role.AGENT, [5]), _utt(Role.CUSTOMER, [3, 3])])
    offline = model(collate([d])).transfer_probability[0]
    state = model.init_stream()
    for t, u in enumerate(d.utterances):
        out, state = model.stream_step(state, collate([Dialogue("x", [u])]))
        assert out.transfer_probability.shape == (1, 1)
        assert out.transfer_probability[0, 0].item() == pytest.approx(offline[t].item(), abs=1e-7)
