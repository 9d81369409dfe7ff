"""``stream_step_many`` (several conversations in one step, what the service batches) equals
``stream_step`` of each conversation alone: on real dialogues of different lengths that start
at different times, so every batch mixes first utterances, later ones, customers, agents and
an empty utterance; in float64 to 1e-9 and in float32 to 1e-5 with identical decisions."""

from __future__ import annotations

import dataclasses
from typing import Any

import pytest
import torch

from mhch.catalog import DataInfo, build_model
from mhch.data.batching import collate
from mhch.data.schema import Dialogue, Utterance
from mhch.models.base import ModelOutput

TINY_DAMI = {"embedding_dim": 16, "rnn_dim": 8, "dense_dim": 8}
TINY_RSSN = {
    "embedding_dim": 16,
    "rnn_dim": 8,
    "dense_dim": 16,
    "attention_size": 8,
    "heads": 2,
    "ff_dim": 16,
}
MODELS = [
    ("dami", TINY_DAMI, "clothing"),
    ("cem-dami-c", {"backbone": TINY_DAMI}, "clothing"),
    ("rssn", {**TINY_RSSN, "mode": "causal"}, "makeup2"),
    ("cem-rssn-c", {"backbone": {**TINY_RSSN, "mode": "causal"}}, "makeup2"),
    ("cem-rssn-full", {"backbone": {**TINY_RSSN, "mode": "causal"}, "us_length": "slots"}, "makeup2"),
]


def _rows(output: ModelOutput, b: int) -> dict[str, torch.Tensor]:
    """Everything a stream step reports for row b (handoff, user network, attention, user state)."""
    rows = {"handoff": output.handoff_probs[b]}
    for name in ("sentiment_probs", "satisfaction_probs", "pooling_weights"):
        value = getattr(output, name)
        if value is not None:
            rows[name] = value[b]
    rows.update({f"extras.{k}": v[b] for k, v in output.extras.items()})
    return rows


def _conversations(data: Any, slots: int) -> list[list[Utterance]]:
    """Six test dialogues cut to the slot count, one with an empty utterance spliced in."""
    dialogues = [d.utterances[:slots] for d in sorted(data.parts["test"][:30], key=len)[-6:]]
    first = dialogues[0][0]
    features = {k: ([] if isinstance(v, list) else v) for k, v in first.features.items()}
    empty = dataclasses.replace(first, token_ids=[], features=features)
    dialogues[1] = [dialogues[1][0], empty, *dialogues[1][1 : slots - 1]]
    return dialogues


def _run(model: Any, conversations: list[list[Utterance]]) -> tuple[list[list[dict]], list[list[dict]]]:
    """Per conversation and utterance: the rows of stream_step alone, and of stream_step_many
    with conversation c starting at round 2c (so batches mix positions)."""
    truncation = model.truncation
    alone = []
    for c, utterances in enumerate(conversations):
        state, rows = model.init_stream(), []
        for u in utterances:
            output, state = model.stream_step(state, collate([Dialogue(f"c{c}", [u])], truncation))
            rows.append(_rows(output, 0))
        alone.append(rows)
    together: list[list[dict]] = [[] for _ in conversations]
    states = [model.init_stream() for _ in conversations]
    rounds = max(2 * c + len(u) for c, u in enumerate(conversations))
    for r in range(rounds):
        live = [c for c, u in enumerate(conversations) if 0 <= r - 2 * c < len(u)]
        if not live:
            continue
        batch = collate([Dialogue(f"c{c}", [conversations[c][r - 2 * c]]) for c in live], truncation)
        before = [states[c] for c in live]
        output, after = model.stream_step_many(before, batch)
        assert all(new is not old for new, old in zip(after, before, strict=True))
        for b, c in enumerate(live):
            together[c].append(_rows(output, b))
            states[c] = after[b]
    return alone, together


@pytest.mark.parametrize(("name", "params", "dataset"), MODELS)
def test_stream_step_many_equals_each_conversation_alone(
    name: str, params: dict, dataset: str, request: pytest.FixtureRequest
) -> None:
    data = request.getfixturevalue(dataset)  # the session-wide datasets of tests/conftest.py
    first = data.parts["test"][0].utterances[0].features
    info = DataInfo(vocab_size=data.vocab_size, has_term_frequency="tf" in first, has_pos="pos" in first)
    torch.manual_seed(0)
    model, _ = build_model(name, params, info)
    model.eval()
    conversations = _conversations(data, model.truncation.max_utterances)
    with torch.no_grad():
        # float32 to 1e-5: batched products round differently on some CPUs (1.8e-6 seen on an AMD EPYC)
        for dtype, tolerance in ((torch.float64, 1e-9), (torch.float32, 1e-5)):
            model.to(dtype)
            alone, together = _run(model, conversations)
            for c, (a_rows, t_rows) in enumerate(zip(alone, together, strict=True)):
                assert len(a_rows) == len(t_rows) == len(conversations[c])
                for t, (a, b) in enumerate(zip(a_rows, t_rows, strict=True)):
                    assert a.keys() == b.keys()
                    for key in a:
                        assert a[key].dtype == dtype
                        worst = float((a[key] - b[key]).abs().max())
                        assert worst < tolerance, (dtype, c, t, key, worst)
                    assert bool(a["handoff"][0, 1] > 0.5) == bool(b["handoff"][0, 1] > 0.5)


def test_stream_step_many_refuses_mismatched_input(clothing: Any) -> None:
    info = DataInfo(vocab_size=clothing.vocab_size, has_term_frequency=True, has_pos=True)
    model, _ = build_model("dami", TINY_DAMI, info)
    model.eval()
    u = clothing.parts["test"][0].utterances[0]
    batch = collate([Dialogue("a", [u]), Dialogue("b", [u])], model.truncation)
    with pytest.raises(ValueError, match="one utterance per state"):
        model.stream_step_many([model.init_stream()], batch)
