"""Tiny hand-built dialogues for the trainer tests, and the trainer patches several of them use
(a uniquely named module: several test folders have a conftest.py, so importing helpers from
"conftest" would be ambiguous)."""

from __future__ import annotations

import random
from collections.abc import Callable
from typing import Any

import pytest

from mhch.data.schema import Dialogue, Handoff, Role, Sentiment, Utterance

SIGNAL_TOKEN = 21  # utterances holding it are transferable: a logistic regression can learn that


def make_dialogues(n: int, seed: int, dami_features: bool = False) -> list[Dialogue]:
    rng = random.Random(seed)
    dialogues = []
    for i in range(n):
        utterances = []
        for t in range(rng.randint(2, 6)):
            transferable = rng.random() < 0.3
            tokens = [rng.randint(2, 20) for _ in range(rng.randint(1, 5))]
            if transferable:
                tokens.append(SIGNAL_TOKEN)
            features = {}
            if dami_features:
                # tf encodes (dialogue, utterance, slot) so a test can tell whose row it is, in
                # [0, 1] as a dialogue file must hold it (n < 1000)
                features = {
                    "tf": [round((i + t / 100 + k / 10000) / 1000, 9) for k in range(len(tokens))],
                    "sentiment_score": float(0.5 + (i + t / 100) / 2000),
                }
            utterances.append(
                Utterance(
                    role=Role.CUSTOMER if t % 2 == 0 else Role.AGENT,
                    token_ids=tokens,
                    label=Handoff.TRANSFERABLE if transferable else Handoff.NORMAL,
                    sentiment=Sentiment.NEUTRAL,
                    features=features,
                )
            )
        dialogues.append(Dialogue(id=f"d{i}", utterances=utterances))
    return dialogues


def record_trained_ids(monkeypatch: pytest.MonkeyPatch) -> list[list[str]]:
    """Patch the trainer's batch iterator to record the dialogue ids of each pass it makes;
    returns the record, one list a pass."""
    import mhch.training.trainer as trainer

    trained: list[list[str]] = []
    real_iterate = trainer.iterate_batches

    def recording_iterate(dialogues, batch_size, truncation, order=None):  # type: ignore[no-untyped-def]
        trained.append([d.id for d in dialogues])
        return real_iterate(dialogues, batch_size, truncation, order=order)

    monkeypatch.setattr(trainer, "iterate_batches", recording_iterate)
    return trained


def interrupt_evaluation(monkeypatch: pytest.MonkeyPatch, at_call: int) -> Callable[[], None]:
    """Patch the trainer's evaluate to raise KeyboardInterrupt on its ``at_call``-th call (the
    validation of epoch ``at_call``); returns the function that puts the real one back."""
    import mhch.training.trainer as trainer

    calls = {"n": 0}
    real_evaluate = trainer.evaluate

    def interrupting_evaluate(*args: Any, **kwargs: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == at_call:
            raise KeyboardInterrupt
        return real_evaluate(*args, **kwargs)

    monkeypatch.setattr(trainer, "evaluate", interrupting_evaluate)
    return lambda: monkeypatch.setattr(trainer, "evaluate", real_evaluate)
