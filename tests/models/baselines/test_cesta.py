"""CESTa: shapes, training lowers the loss, config errors name the field, the individual context
by hand, causality of mode=causal bit for bit, the faithful default sees later utterances and
refuses to stream, streaming equals offline."""

from __future__ import annotations

import random
from typing import Any

import pytest
import torch
from pydantic import ValidationError
from tagging_checks import (
    batch_of,
    check_causal,
    check_faithful_sees_later_and_refuses_to_stream,
    check_real_batches,
    check_streaming_equals_offline,
    handoff_outputs,
    train_briefly,
    training_of,
)
from tagging_data import VOCAB, dialogues, utterance, with_an_empty_dialogue

from mhch.catalog import DataInfo, build_model, get_spec
from mhch.data.batching import Truncation, collate
from mhch.data.schema import Dialogue, Role
from mhch.models.base import ModelOutput, handoff_nll, is_streaming
from mhch.models.baselines.blocks import slot_mask
from mhch.models.baselines.cesta import CESTa, party_order

torch.set_num_threads(1)

TINY = {
    "embedding_dim": 8,
    "rnn_dim": 4,
    "transformer_dim": 6,
    "heads": 2,
    "feedforward_dim": 7,
    "context_dim": 4,
    "individual_dim": 3,
    "slots": 12,
    "token_slots": 10,
}
MODES = ["faithful", "causal"]


def tiny(mode: str = "faithful", seed: int = 0, **overrides: object) -> CESTa:
    torch.manual_seed(seed)
    model, _ = build_model("cesta", {**TINY, "mode": mode, **overrides}, DataInfo(vocab_size=VOCAB))
    assert isinstance(model, CESTa)
    return model


@pytest.mark.parametrize("mode", MODES)
def test_shapes_probabilities_and_contract(mode: str) -> None:
    model = tiny(mode)
    assert model.is_causal == (mode == "causal") and is_streaming(model)
    assert model.truncation == Truncation(max_utterances=12, max_tokens=10)
    assert model.describe() == {"mode": mode, "pooling": "last", "crf": True}
    batch = batch_of(model, with_an_empty_dialogue())
    trained, evaluated = handoff_outputs(model, batch)
    assert "viterbi" not in trained.extras and ("viterbi" in evaluated.extras) == (mode == "faithful")
    if mode == "faithful":
        viterbi = evaluated.extras["viterbi"]
        assert viterbi.shape == batch.mask.shape and set(viterbi.unique().tolist()) <= {0, 1}


@pytest.mark.parametrize("mode", MODES)
def test_a_few_adam_steps_lower_the_loss(mode: str) -> None:
    model = tiny(mode, seed=7, dropout=0.0)
    batch = batch_of(model, dialogues(30, count=6, min_len=2, max_len=8))

    def losses(out: ModelOutput) -> tuple[float, float]:
        return float(handoff_nll(out.handoff_probs, batch)), float(model.loss(out, batch).total)

    before, after = train_briefly(model, batch, losses)
    assert after[0] < 0.6 * before[0] and after[1] < 0.6 * before[1], (before, after)


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"transformer_dim": 7, "heads": 2}, "transformer_dim"),  # not divisible
        ({"heads": 0}, "heads"),
        ({"transformer_layers": 0}, "transformer_layers"),
        ({"mode": "online"}, "mode"),
        ({"context_dim": -1}, "context_dim"),
        ({"global_dim": 4}, "global_dim"),  # a DialogueRNN setting, not CESTa's
    ],
)
def test_config_errors_name_the_field(params: dict, field: str) -> None:
    with pytest.raises(ValidationError, match=field):
        build_model("cesta", params, DataInfo(vocab_size=VOCAB))


def test_party_order() -> None:
    party = torch.tensor([[1, 0, 1, 1, 0], [0, 0, 0, 0, 0]])
    valid = slot_mask(torch.tensor([4, 2]), 5)
    index, count = party_order(party, valid, 1)
    assert index.tolist() == [[0, 2, 3, 1, 4], [0, 1, 2, 3, 4]] and count.tolist() == [3, 0]
    index, count = party_order(party, valid, 0)
    assert index[0, :1].tolist() == [1] and index[1, :2].tolist() == [0, 1] and count.tolist() == [1, 2]


@pytest.mark.parametrize("mode", MODES)
def test_the_individual_context_reads_each_partys_own_utterances(mode: str) -> None:
    model = tiny(mode, seed=2).eval()
    rng = random.Random(3)
    roles = [Role.CUSTOMER, Role.AGENT, Role.CUSTOMER, Role.CUSTOMER, Role.AGENT]
    d = Dialogue("d", [utterance(rng, rng.randint(1, 6), role) for role in roles])
    only_agents = Dialogue("a", [utterance(rng, 3, Role.AGENT) for _ in range(2)])
    batch = collate([d, only_agents], model.truncation)
    with torch.no_grad():
        grid = model._utterance_grid(batch)
        valid = slot_mask(batch.dialogue_lengths, model.config.slots)
        party = torch.zeros(valid.shape, dtype=torch.long)
        party[:, : batch.max_dialogue_length] = batch.is_customer.long()
        individual = model._individual(grid, party, valid)
        for b, dialogue in enumerate([d, only_agents]):
            for role in (Role.CUSTOMER, Role.AGENT):
                where = [t for t, u in enumerate(dialogue.utterances) if u.role == role]
                if not where:
                    continue
                alone = model.individual(grid[b : b + 1, where], torch.tensor([len(where)]))[0]
                assert torch.allclose(individual[b, where], alone, atol=1e-6)
        assert torch.equal(individual[1, 2:], torch.zeros_like(individual[1, 2:]))  # padding


def test_causal_outputs_ignore_later_utterances() -> None:
    check_causal(tiny("causal", seed=4))


def test_faithful_outputs_see_later_utterances_and_refuse_to_stream() -> None:
    check_faithful_sees_later_and_refuses_to_stream(tiny("faithful", seed=4))


def test_streaming_equals_offline() -> None:
    def old_state_kept(
        step: ModelOutput, t: int, b: int, before: Any, d: Dialogue, offline: ModelOutput
    ) -> None:
        assert before.layer_inputs[0].shape[1] == t

    check_streaming_equals_offline(tiny("causal", seed=6), step_check=old_state_kept)


def test_registry_defaults_and_the_crf_refuses_a_class_weight() -> None:
    assert training_of(get_spec("cesta")) == (7.5e-3, 1e-4, 30, 128, "f1")
    model, config = build_model("cesta", {}, DataInfo(vocab_size=VOCAB))
    assert config.mode == "faithful" and not model.is_causal  # type: ignore[attr-defined]
    assert model.truncation == Truncation(max_utterances=50, max_tokens=64)
    small = tiny()
    batch = collate(dialogues(3, count=2), small.truncation)
    small.handoff_class_weight = 3.0
    with pytest.raises(ValueError, match="CESTa scores whole label sequences"):
        small.loss(small(batch), batch)


@pytest.mark.parametrize("dataset", ["clothing", "makeup2"])
def test_real_batches_forward_stream_and_loss(dataset: str, request: pytest.FixtureRequest) -> None:
    check_real_batches(request.getfixturevalue(dataset), [("cesta", {"mode": mode}) for mode in MODES])
