"""The handoff term L_h of CEM: plain masked NLL (paper) or the code's sqrt-weighted NLL
(docs/design/cem.md D6)."""

from __future__ import annotations

import torch

from mhch.data.batching import Batch
from mhch.models.base import LOG_EPS, dialogue_mean, handoff_nll, transfer_weighted

SQRT_FLOOR = 1e-12  # docs/design/cem.md D6: sqrt(clamp(x, 1e-12)); sqrt at 0 gives 0 * inf = NaN in backward


def safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    return torch.sqrt(x.clamp(min=SQRT_FLOOR))


def sqrt_weighted_nll(
    probs: torch.Tensor, batch: Batch, transfer_weight: float | None = None
) -> torch.Tensor:
    """The code's loss (docs/design/cem.md §5.2), weights not detached:
    l_t = -[y0 * sqrt(1 - p~1) * log(p~0 + 1e-9) + y1 * sqrt(p~0) * log(p~1 + 1e-9)],
    averaged per dialogue over labelled utterances, then over dialogues."""
    scored = batch.mask & (batch.labels >= 0)
    p_normal, p_transfer = probs[..., 0], probs[..., 1]
    is_transfer = batch.labels == 1
    normal_term = safe_sqrt(1.0 - p_transfer) * torch.log(p_normal + LOG_EPS)
    transfer_term = safe_sqrt(p_normal) * torch.log(p_transfer + LOG_EPS)
    per_utterance = -torch.where(is_transfer, transfer_term, normal_term)
    # Padded rows are arbitrary; keep them out of the sum even if they are not finite.
    per_utterance = torch.where(scored, per_utterance, torch.zeros_like(per_utterance))
    return dialogue_mean(transfer_weighted(per_utterance, batch, transfer_weight), scored)


def handoff_loss(
    probs: torch.Tensor, batch: Batch, kind: str, transfer_weight: float | None = None
) -> torch.Tensor:
    """``transfer_weight``: RunConfig.handoff_class_weight (None: the paper's loss)."""
    if kind == "nll":
        return handoff_nll(probs, batch, transfer_weight)
    if kind == "sqrt_weighted":
        return sqrt_weighted_nll(probs, batch, transfer_weight)
    raise ValueError(f"unknown handoff_loss {kind!r}; expected 'nll' or 'sqrt_weighted'")
