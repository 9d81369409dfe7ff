"""Tiny random dialogues for the baseline tests: random roles, token ids and labels (with
``auxiliary``, also utterance sentiment and dialogue satisfaction, for the multi-task models), and
the later-utterances rewrite the causality tests use. Every random draw comes from the seed, so a
test sees the same dialogues on every run; the checks on them are in tagging_checks.py."""

from __future__ import annotations

import random
from dataclasses import replace

from mhch.data.schema import Dialogue, Handoff, Role, Satisfaction, Sentiment, Utterance

VOCAB = 40


def utterance(
    rng: random.Random, length: int | None = None, role: Role | None = None, *, auxiliary: bool = False
) -> Utterance:
    n = rng.randint(0, 9) if length is None else length
    return Utterance(
        role=role or rng.choice([Role.CUSTOMER, Role.AGENT]),
        token_ids=[rng.randint(1, VOCAB - 1) for _ in range(n)],
        label=Handoff(rng.randint(0, 1)),
        sentiment=Sentiment(rng.randint(0, 2)) if auxiliary else None,
    )


def dialogues(
    seed: int, count: int = 4, min_len: int = 1, max_len: int = 9, *, auxiliary: bool = False
) -> list[Dialogue]:
    rng = random.Random(seed)
    return [
        Dialogue(
            f"d{i}",
            [utterance(rng, auxiliary=auxiliary) for _ in range(rng.randint(min_len, max_len))],
            satisfaction=Satisfaction(rng.randint(0, 2)) if auxiliary else None,
        )
        for i in range(count)
    ]


def with_an_empty_dialogue(*, auxiliary: bool = False) -> list[Dialogue]:
    """Four random dialogues and one of three empty utterances, for the shape tests."""
    empty = [utterance(random.Random(0), 0, auxiliary=auxiliary) for _ in range(3)]
    return dialogues(1, auxiliary=auxiliary) + [Dialogue("empty", empty)]


def changed_after(
    ds: list[Dialogue], t: int, seed: int, *, auxiliary: bool = False, same_shapes: bool = False
) -> list[Dialogue]:
    """Utterances 0..t kept; later ones replaced (other tokens, roles, lengths), more appended.
    ``same_shapes``: later ones get other token ids and roles at their own lengths, nothing is
    appended, so the batch keeps its shapes (tests/causality.py says why that matters)."""
    rng = random.Random(seed)
    out = []
    for d in ds:
        if same_shapes:
            later = [utterance(rng, len(u.token_ids), auxiliary=auxiliary) for u in d.utterances[t + 1 :]]
            extra = []
        else:
            later = [utterance(rng, auxiliary=auxiliary) for _ in d.utterances[t + 1 :]]
            extra = [utterance(rng, rng.randint(0, 9), auxiliary=auxiliary) for _ in range(rng.randint(1, 3))]
        out.append(replace(d, utterances=list(d.utterances[: t + 1]) + later + extra))
    return out
