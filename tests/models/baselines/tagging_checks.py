"""The checks every baseline test file runs on its own models, written once: probabilities of
the right shape in train and eval mode, a few Adam steps lower the loss, causal outputs ignore
later utterances bit for bit, faithful ones see them and refuse to stream, streaming equals the
offline forward, bad batches get clear errors, and a real batch forwards, scores and streams.
Each takes the model (and ``auxiliary`` for the multi-task models' dialogues, tagging_data.py)
and asserts; what a family checks beyond these stays in its own file."""

from __future__ import annotations

import random
import re
from collections.abc import Callable, Sequence
from typing import Any

import pytest
import torch
from causality import ROUNDING, assert_prefix_unchanged
from tagging_data import VOCAB, changed_after, dialogues, utterance

from mhch.catalog import DataInfo, build_model
from mhch.data.batching import Batch, collate
from mhch.data.schema import Dialogue, Satisfaction
from mhch.models.base import MHCHModel, ModelOutput


def batch_of(model: MHCHModel, ds: list[Dialogue]) -> Batch:
    return collate(ds, model.truncation)


def training_of(spec: Any) -> tuple[float, float, int, int, str]:
    """A registry spec's optimiser settings and selection metric, to compare with the paper's."""
    t = spec.training
    return (t.lr, t.weight_decay, t.epochs, t.batch_size, t.selection_metric)


def handoff_outputs(model: MHCHModel, batch: Batch) -> tuple[ModelOutput, ModelOutput]:
    """(train-mode, eval-mode) outputs, each with finite handoff probabilities [B, T, 2] summing
    to one."""
    outputs = []
    for train in (True, False):
        model.train(train)
        out = model(batch)
        assert out.handoff_probs.shape == (*batch.mask.shape, 2)
        assert torch.isfinite(out.handoff_probs).all()
        assert torch.allclose(out.handoff_probs.sum(-1), torch.ones(batch.mask.shape), atol=1e-6)
        outputs.append(out)
    return outputs[0], outputs[1]


def train_briefly(
    model: MHCHModel, batch: Batch, measure: Callable[[ModelOutput], Sequence[float]], steps: int = 30
) -> tuple[Sequence[float], Sequence[float]]:
    """``measure`` of the eval-mode output before and after ``steps`` Adam steps (lr 2e-2) on the
    model's own loss; the caller says how far it must fall."""

    def measured() -> Sequence[float]:
        model.eval()
        with torch.no_grad():
            return measure(model(batch))

    before = measured()
    optimiser = torch.optim.Adam(model.parameters(), lr=2e-2)
    model.train()
    for _ in range(steps):
        optimiser.zero_grad()
        model.loss(model(batch), batch).total.backward()
        optimiser.step()
    return before, measured()


def check_causal(
    model: MHCHModel, *, auxiliary: bool = False, outputs: Sequence[str] = ("handoff_probs",)
) -> None:
    """Each per-utterance output in ``outputs`` at 0..t is unchanged when the utterances after t
    change: bit-identical when only their tokens and roles change (same shapes), equal to float
    rounding when their lengths and number change too (tests/causality.py)."""
    model.eval()
    with torch.no_grad():
        for seed in range(2):
            ds = dialogues(10 + seed, count=4, min_len=3, max_len=8, auxiliary=auxiliary)
            out = model(batch_of(model, ds))
            for t in (0, 1, 2):
                for same_shapes in (True, False):
                    changed = changed_after(
                        ds, t, seed=100 + 10 * seed + t, auxiliary=auxiliary, same_shapes=same_shapes
                    )
                    new = model(batch_of(model, changed))
                    for name in outputs:
                        assert_prefix_unchanged(
                            getattr(new, name), getattr(out, name), t, name, same_shapes=same_shapes
                        )


def first_output_change(model: MHCHModel, *, auxiliary: bool = False) -> float:
    """How far the handoff output at utterance 0 moves when every later utterance changes."""
    model.eval()
    ds = dialogues(10, count=4, min_len=3, max_len=8, auxiliary=auxiliary)
    with torch.no_grad():
        out = model(batch_of(model, ds))
        new = model(batch_of(model, changed_after(ds, 0, seed=100, auxiliary=auxiliary)))
    return float((new.handoff_probs[:, :1] - out.handoff_probs[:, :1]).abs().max())


def check_faithful_sees_later_and_refuses_to_stream(model: Any, *, auxiliary: bool = False) -> None:
    assert first_output_change(model, auxiliary=auxiliary) > ROUNDING  # a leak is no rounding
    with pytest.raises(NotImplementedError, match="faithful mode is not causal; train with mode=causal"):
        model.init_stream()


# the step, its position, the dialogue's index in the offline batch, the state before the step,
# the dialogue and the offline output: what a family checks on each step beyond the handoff output
StepCheck = Callable[[ModelOutput, int, int, Any, Dialogue, ModelOutput], None]


def check_streaming_equals_offline(
    model: Any, *, auxiliary: bool = False, step_check: StepCheck | None = None
) -> None:
    """Every utterance streamed alone from the state of the earlier ones scores as the offline
    forward (an empty-utterance dialogue and one past the 12 slots included); the old state is
    left as it was; a conversation at the slot count and a batch of two are refused."""
    model.eval()
    ds = dialogues(20, count=3, min_len=1, max_len=9, auxiliary=auxiliary) + [
        Dialogue(
            "empty",
            [utterance(random.Random(1), 0, auxiliary=auxiliary)] * 2,
            satisfaction=Satisfaction.MET if auxiliary else None,
        ),
        Dialogue("long", [utterance(random.Random(2), auxiliary=auxiliary) for _ in range(13)]),  # > 12 slots
    ]
    with torch.no_grad():
        offline = model(batch_of(model, ds))
        for b, d in enumerate(ds):
            state = model.init_stream()
            for t, u in enumerate(d.utterances[: model.config.slots]):
                before = state
                step, state = model.stream_step(state, collate([Dialogue("x", [u])], model.truncation))
                assert before.position == t  # the old state is left as it was
                assert step.handoff_probs.shape == (1, 1, 2)
                assert torch.allclose(
                    step.handoff_probs[0, 0], offline.handoff_probs[b, t], atol=1e-5, rtol=0
                )
                if step_check is not None:
                    step_check(step, t, b, before, d, offline)
            if d.id == "long":
                with pytest.raises(ValueError, match=f"reached {re.escape(model.name)}'s 12 utterance slots"):
                    model.stream_step(state, collate([Dialogue("x", [d.utterances[12]])], model.truncation))
    with pytest.raises(ValueError, match="one utterance"):
        model.stream_step(model.init_stream(), batch_of(model, ds[:2]))


def check_bad_batches(model: Any, bad_id: int = VOCAB + 4) -> None:
    """A batch not collated with the model's truncation, and a token id outside the
    vocabulary, get errors that say what is wrong and where."""
    model.eval()
    rng = random.Random(9)
    long = Dialogue("long", [utterance(rng, 2) for _ in range(13)])
    name = re.escape(model.name)
    with pytest.raises(ValueError, match=f"13 utterances .* {name} keeps 12 x 10; collate with"):
        model(collate([long]))
    model(collate([long], model.truncation))
    bad = dialogues(1, count=2, min_len=2, max_len=2)
    bad[1].utterances[1].token_ids = [3, bad_id]
    with pytest.raises(ValueError, match=f"dialogue 'd1', utterance 1: token id {bad_id} outside"):
        model(batch_of(model, bad))


def check_real_batches(
    data: Any, models: Sequence[tuple[str, dict]], **labels: bool
) -> list[tuple[Any, ModelOutput, Batch]]:
    """Each (name, params) built (seed 0) for a loaded dataset (``labels``: DataInfo's has_*
    flags) and checked on six of its dialogues (its eval part's, or its first part's) by
    :func:`check_real_batch`; returns (model, output, batch) for each."""
    info = DataInfo(vocab_size=data.vocab_size, embeddings=data.embeddings, **labels)
    ds = data.parts["eval"][:6] if "eval" in data.parts else next(iter(data.parts.values()))[:6]
    checked = []
    for name, params in models:
        torch.manual_seed(0)
        model, _ = build_model(name, params, info)
        checked.append((model, *check_real_batch(model, ds)))
    return checked


def check_real_batch(model: Any, ds: list[Dialogue]) -> tuple[ModelOutput, Batch]:
    """A real batch forwards to finite probabilities with a loss in (0, 5); a causal model
    streams the first dialogue's first five utterances as offline. Returns (output, batch)."""
    model.eval()
    batch = collate(ds, model.truncation)
    with torch.no_grad():
        out = model(batch)
        assert torch.isfinite(out.handoff_probs).all()
        assert 0.0 < float(model.loss(out, batch).total) < 5.0
        if model.is_causal:
            state = model.init_stream()
            for t, u in enumerate(ds[0].utterances[:5]):
                step, state = model.stream_step(state, collate([Dialogue("x", [u])], model.truncation))
                assert torch.allclose(step.handoff_probs[0, 0], out.handoff_probs[0, t], atol=1e-5)
    return out, batch
