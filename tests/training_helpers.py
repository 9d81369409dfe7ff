"""Tiny hand-built dialogues for the trainer tests (a uniquely named module: several test
folders have a conftest.py, so importing helpers from "conftest" would be ambiguous)."""

from __future__ import annotations

import random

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
                # tf encodes (dialogue, utterance, slot) so a test can tell whose row it is.
                features = {
                    "tf": [round(i + t / 100 + k / 10000, 6) for k in range(len(tokens))],
                    "sentiment_score": float(1000 + i + t / 100),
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
