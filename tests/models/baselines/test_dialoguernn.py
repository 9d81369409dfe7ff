"""DialogueRNN: shapes, training lowers the loss, config errors name the field, the recurrence by
hand (party states of speaker and listener), causality of the default mode bit for bit, the
faithful BiDialogueRNN+Att sees later utterances and refuses to stream, streaming equals offline."""

from __future__ import annotations

import random
from typing import Any

import pytest
import torch
from pydantic import ValidationError
from tagging_checks import (
    batch_of,
    check_bad_batches,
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
from mhch.models.baselines.dialoguernn import DialogueRNN, reverse_each

torch.set_num_threads(1)

TINY = {
    "embedding_dim": 8,
    "rnn_dim": 4,
    "global_dim": 5,
    "party_dim": 6,
    "emotion_dim": 4,
    "hidden_dim": 7,
    "slots": 12,
    "token_slots": 10,
}
MODES = ["causal", "faithful"]


def tiny(mode: str = "causal", seed: int = 0, **overrides: object) -> DialogueRNN:
    torch.manual_seed(seed)
    model, _ = build_model("dialoguernn", {**TINY, "mode": mode, **overrides}, DataInfo(vocab_size=VOCAB))
    assert isinstance(model, DialogueRNN)
    return model


@pytest.mark.parametrize("mode", MODES)
def test_shapes_probabilities_and_contract(mode: str) -> None:
    model = tiny(mode)
    assert model.is_causal == (mode == "causal") and is_streaming(model)
    assert model.truncation == Truncation(max_utterances=12, max_tokens=10)
    assert model.describe()["mode"] == mode
    batch = batch_of(model, with_an_empty_dialogue())
    _, out = handoff_outputs(model, batch)
    if mode == "faithful":
        beta = out.extras["emotion_attention"]
        assert beta.shape == (batch.batch_size, batch.max_dialogue_length, batch.max_dialogue_length)
        assert float(beta.detach()[~batch.mask[:, None, :].expand_as(beta)].abs().max()) == 0.0  # no padding


@pytest.mark.parametrize("mode", MODES)
def test_a_few_adam_steps_lower_the_loss(mode: str) -> None:
    model = tiny(mode, seed=7, dropout=0.0)
    batch = batch_of(model, dialogues(30, count=6, min_len=2, max_len=8))
    before, after = train_briefly(model, batch, lambda out: [float(handoff_nll(out.handoff_probs, batch))])
    assert after[0] < 0.6 * before[0], (before, after)


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"global_dim": 0}, "global_dim"),
        ({"party_dim": -2}, "party_dim"),
        ({"mode": "bidirectional"}, "mode"),
        ({"pooling": "sum"}, "pooling"),
        ({"dropout": 1.0}, "dropout"),
        ({"dialogue_dim": 4}, "dialogue_dim"),  # not a DialogueRNN setting
    ],
)
def test_config_errors_name_the_field(params: dict, field: str) -> None:
    with pytest.raises(ValidationError, match=field):
        build_model("dialoguernn", params, DataInfo(vocab_size=VOCAB))


def test_the_recurrence_by_hand_keeps_the_listeners_state() -> None:
    """The paper's equations one utterance at a time, per party, against the batched loop."""
    model = tiny("causal", seed=3).eval()
    rng = random.Random(5)
    roles = [Role.CUSTOMER, Role.CUSTOMER, Role.AGENT, Role.CUSTOMER, Role.AGENT, Role.AGENT]
    d = Dialogue("d", [utterance(rng, rng.randint(1, 6), role) for role in roles])
    short = Dialogue("short", [utterance(rng, 3, Role.AGENT)])  # padding beside it for 5 steps
    batch = collate([d, short], model.truncation)
    cell = model.forward_rnn
    with torch.no_grad():
        out = model(batch).handoff_probs
        u = model._utterance_grid(collate([d], model.truncation))[0]
        g_hist: list[torch.Tensor] = []
        q = {Role.CUSTOMER: torch.zeros(1, 6), Role.AGENT: torch.zeros(1, 6)}
        e = torch.zeros(1, 4)
        for t, role in enumerate(roles):
            x = u[t : t + 1]
            g_prev = g_hist[-1] if g_hist else torch.zeros(1, 5)
            g = cell.global_cell(torch.cat([x, q[role]], -1), g_prev)
            if g_hist:
                history = torch.cat(g_hist)  # [t, D_g]
                alpha = torch.softmax(history @ cell.attention(x)[0], dim=0)
                c = (alpha @ history)[None]
            else:
                c = torch.zeros(1, 5)
            listener = Role.AGENT if role == Role.CUSTOMER else Role.CUSTOMER
            before = q[listener].clone()
            q[role] = cell.party_cell(torch.cat([x, c], -1), q[role])
            assert torch.equal(q[listener], before)
            e = cell.emotion_cell(q[role], e)
            g_hist.append(g)
            p = torch.softmax(model.output(torch.relu(model.hidden(e))), -1)
            assert torch.allclose(out[0, t], p[0], atol=1e-6), t
        alone = model(collate([short], model.truncation)).handoff_probs
        assert torch.allclose(out[1, :1], alone[0], atol=1e-6)


def test_reverse_each_reverses_real_rows_only() -> None:
    x = torch.arange(8).view(2, 4)
    assert reverse_each(x, torch.tensor([3, 1])).tolist() == [[2, 1, 0, 3], [4, 5, 6, 7]]
    y = torch.arange(16).view(2, 4, 2)
    assert torch.equal(reverse_each(reverse_each(y, torch.tensor([4, 2])), torch.tensor([4, 2])), y)


def test_causal_outputs_ignore_later_utterances() -> None:
    check_causal(tiny("causal", seed=4))


def test_faithful_outputs_see_later_utterances_and_refuse_to_stream() -> None:
    check_faithful_sees_later_and_refuses_to_stream(tiny("faithful", seed=4))


def test_streaming_equals_offline() -> None:
    def old_state_kept(
        step: ModelOutput, t: int, b: int, before: Any, d: Dialogue, offline: ModelOutput
    ) -> None:
        assert before.states.history.shape[1] == t

    check_streaming_equals_offline(tiny("causal", seed=6), step_check=old_state_kept)


def test_registry_defaults_and_bad_batches() -> None:
    assert training_of(get_spec("dialoguernn")) == (7.5e-3, 1e-4, 30, 128, "f1")
    model, config = build_model("dialoguernn", {}, DataInfo(vocab_size=VOCAB))
    assert config.mode == "causal" and model.is_causal  # type: ignore[attr-defined]
    assert model.truncation == Truncation(max_utterances=50, max_tokens=64)
    check_bad_batches(tiny())


@pytest.mark.parametrize("dataset", ["clothing", "makeup2"])
def test_real_batches_forward_stream_and_loss(dataset: str, request: pytest.FixtureRequest) -> None:
    check_real_batches(request.getfixturevalue(dataset), [("dialoguernn", {"mode": mode}) for mode in MODES])
