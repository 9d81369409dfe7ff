"""A tiny stand-in backbone for CEM tests: per-utterance heads, so it is causal by design
(``causal=False`` mixes in the dialogue mean to leak the future), with an optional user
network (local sentiment, pooled satisfaction) and streaming."""

from __future__ import annotations

from types import SimpleNamespace

import torch
from torch import nn

from mhch.data.batching import Batch, collate
from mhch.data.schema import Dialogue, Handoff, Role, Satisfaction, Sentiment, Utterance
from mhch.models.base import LossTerms, MHCHModel, ModelOutput, masked_softmax


class FakeBackbone(MHCHModel):
    def __init__(
        self, vocab: int = 20, dim: int = 4, causal: bool = True, user_network: bool = True, slots: int = 10
    ) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.config = SimpleNamespace(slots=slots)
        self.is_causal = causal
        self.embedding = nn.Embedding(vocab, dim, padding_idx=0)
        self.handoff = nn.Linear(dim, 2)
        self.sentiment = nn.Linear(dim, 3) if user_network else None
        self.pool = nn.Linear(3, 1) if user_network else None

    def _vectors(self, batch: Batch) -> torch.Tensor:
        summed = self.embedding(batch.token_ids).sum(dim=1)
        return summed / batch.token_lengths.clamp(min=1)[:, None].to(summed.dtype)

    def _grid(self, batch: Batch) -> torch.Tensor:
        flat = self._vectors(batch)
        grid = flat.new_zeros(*batch.mask.shape, flat.shape[-1])
        grid[batch.mask] = flat
        if not self.is_causal:
            mean = grid.sum(dim=1, keepdim=True) / batch.dialogue_lengths[:, None, None]
            grid = grid + mean
        return grid

    def forward(self, batch: Batch) -> ModelOutput:
        grid = self._grid(batch)
        handoff = torch.softmax(self.handoff(grid), dim=-1)
        if self.sentiment is None:
            return ModelOutput(handoff_probs=handoff)
        sentiment = torch.softmax(self.sentiment(grid), dim=-1)
        # Like RSSN: over customers only; a dialogue without customers pools uniformly.
        weights = masked_softmax(self.pool(sentiment).squeeze(-1), batch.mask & batch.is_customer)
        satisfaction = (weights[..., None] * sentiment).sum(dim=1)
        return ModelOutput(handoff, sentiment, satisfaction, weights)

    def loss(self, output: ModelOutput, batch: Batch) -> LossTerms:  # pragma: no cover - unused
        raise AssertionError("CEM must not call the backbone's loss")

    def init_stream(self) -> int:
        return 0

    def stream_step(self, state: int, utterance: Batch) -> tuple[ModelOutput, int]:
        vector = self._vectors(utterance)[None]  # [1, 1, dim]
        handoff = torch.softmax(self.handoff(vector), dim=-1)
        sentiment = torch.softmax(self.sentiment(vector), dim=-1) if self.sentiment is not None else None
        return ModelOutput(handoff_probs=handoff, sentiment_probs=sentiment), state + 1


def utterance(role: str, tokens: list[int], label: int | None = 0, sentiment: int | None = 1) -> Utterance:
    return Utterance(
        role=Role.CUSTOMER if role == "c" else Role.AGENT,
        token_ids=tokens,
        label=None if label is None else Handoff(label),
        sentiment=None if sentiment is None else Sentiment(sentiment),
    )


def dialogue(name: str, spec: list[tuple[str, list[int], int]], satisfaction: int | None = 1) -> Dialogue:
    utts = [utterance(role, tokens, label) for role, tokens, label in spec]
    return Dialogue(name, utts, None if satisfaction is None else Satisfaction(satisfaction))


def sample_dialogues() -> list[Dialogue]:
    """Three dialogues of different lengths, both roles, both labels, one unlabelled satisfaction."""
    return [
        dialogue(
            "a", [("c", [1, 2], 0), ("a", [3], 0), ("c", [4, 5, 6], 1), ("a", [7], 0), ("c", [8], 1)], 0
        ),
        dialogue("b", [("c", [9, 10], 0), ("a", [11, 12], 0), ("c", [13], 0)], 2),
        dialogue("c", [("a", [14], 0), ("c", [15, 16], 1), ("c", [17], 1), ("a", [18, 19], 0)], None),
    ]


def sample_batch() -> Batch:
    return collate(sample_dialogues())
