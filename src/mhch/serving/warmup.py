"""Warming a streaming model's kernels for every utterance length before live traffic.

The CPU LSTM kernel (oneDNN) builds and caches a compiled primitive per input shape, and a
live utterance's shape is its token count. The first utterance of each length therefore costs
about twice a warm one (1 ms more at 64 tokens, measured in docs/serving.md), and since long
utterances are rare, those first calls are most of a fresh service's p99. Streaming one
utterance of every length 1..max_tokens at start-up, for both roles (the models attend with a
role's own branch), moves that cost out of the requests. It takes a fraction of a second and
leaves no state behind: each warm-up conversation is thrown away.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Any

import torch

from mhch.data.batching import Truncation, collate
from mhch.data.schema import (
    FEATURE_POS,
    FEATURE_SENTIMENT_SCORE,
    FEATURE_TERM_FREQUENCY,
    Dialogue,
    Role,
    Utterance,
)
from mhch.models.base import StreamingModel

# Token lengths warmed when a model has no token limit of its own.
DEFAULT_LONGEST = 64
UNKNOWN_TOKEN = 1  # every vocabulary has ids 0 (padding) and 1 (unknown)


def neutral_features(names: Collection[str], length: int) -> dict[str, Any]:
    """Feature values in their training range for an utterance of ``length`` tokens."""
    per_token: dict[str, Any] = {FEATURE_TERM_FREQUENCY: [0.0] * length, FEATURE_POS: [0] * length}
    neutral = {**per_token, FEATURE_SENTIMENT_SCORE: 0.5}
    return {name: neutral[name] for name in names if name in neutral}


def warm_up_utterances(truncation: Truncation, features: Collection[str]) -> list[Utterance]:
    """One utterance of every token length 1..max_tokens, customer and agent in turn."""
    longest = truncation.max_tokens or DEFAULT_LONGEST
    return [
        Utterance(
            role=Role.CUSTOMER if length % 2 else Role.AGENT,
            token_ids=[UNKNOWN_TOKEN] * length,
            features=neutral_features(features, length),
        )
        for length in range(1, longest + 1)
    ]


def warm_stream_kernels(model: StreamingModel, truncation: Truncation, features: Collection[str]) -> int:
    """Stream :func:`warm_up_utterances` through ``model`` (in its current mode, no grad),
    starting a new conversation whenever one reaches the model's slot count. Returns the
    number of steps run."""
    utterances = warm_up_utterances(truncation, features)
    slots = truncation.max_utterances or len(utterances)
    with torch.no_grad():
        for start in range(0, len(utterances), slots):
            state = model.init_stream()
            for utterance in utterances[start : start + slots]:
                _, state = model.stream_step(state, collate([Dialogue("warm-up", [utterance])], truncation))
    return len(utterances)
