"""User state (US): the user network's local sentiment turned into a per-utterance state.

Modes (docs/design/cem.md §4, D2):
  paper          US_t = sum_{k<=t} beta_{t,k} s_k with beta_{t,k} = exp(k/L) / sum_{j<=t} exp(j/L)
                 over the kept utterances j <= t: a causal, slightly recency-weighted running mean.
  paper_literal  beta_t = softmax([1/L, ..., t/L, 0, ..., 0]) over the kept utterances, as printed:
                 future utterances keep logit 0, so US_t sees the whole dialogue (not causal).
  score          US_t = S, the pooled dialogue satisfaction, for every t (the pre-release code).
  code_final     US_t = w_t * s_t with w the satisfaction pooling weights (the code at HEAD); agent
                 turns get no state and are forced to "normal".

"Kept" utterances are the valid ones (``us_roles="all"``) or the valid customer ones
(``us_roles="customer"``). Positions k count from 1 over the whole dialogue, agents included.
L is the dialogue length (``us_length="dialogue"``) or the backbone's slot count ("slots");
only the latter makes US_t independent of utterances after t.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mhch.data.batching import Batch
from mhch.models.base import ModelOutput


class MissingUserNetworkError(ValueError):
    """The backbone lacks an output the chosen user-state mode reads."""


@dataclass
class UserState:
    """values [B, T, 3] (negative, neutral, positive); has_state [B, T] marks utterances whose
    state is defined (others keep the backbone's distribution); force_normal [B, T] marks
    utterances the adjustment must predict "normal" (code_final agent turns)."""

    values: torch.Tensor
    has_state: torch.Tensor
    force_normal: torch.Tensor


def time_weight_lengths(batch: Batch, length_mode: str, slots: int | None) -> torch.Tensor:
    """L of beta's exp(k/L) per dialogue, [B] float."""
    if length_mode == "dialogue":
        return batch.dialogue_lengths.to(torch.float32)
    if slots is None:
        raise ValueError("us_length='slots' needs the backbone's slot count (set us_slots)")
    if batch.max_dialogue_length > slots:
        raise ValueError(
            f"batch has dialogues of {batch.max_dialogue_length} utterances but the user state "
            f"uses {slots} slots; collate with the model's truncation"
        )
    return torch.full((batch.batch_size,), float(slots))


def kept_utterances(batch: Batch, roles: str) -> torch.Tensor:
    """[B, T] bool: the utterances whose local sentiment feeds the user state."""
    return batch.mask & batch.is_customer if roles == "customer" else batch.mask.clone()


def time_weight(position: torch.Tensor, length: torch.Tensor) -> torch.Tensor:
    """exp(k/L) for 1-based positions k; k <= L keeps it in (1, e], so no overflow."""
    return torch.exp(position / length)


def compute_user_state(
    output: ModelOutput, batch: Batch, mode: str, roles: str, length_mode: str, slots: int | None
) -> UserState:
    """The user state of every utterance of the batch from the backbone's output."""
    mask = batch.mask
    no_force = torch.zeros_like(mask)
    if mode == "score":
        if output.satisfaction_probs is None:
            raise MissingUserNetworkError(
                "us_mode='score' needs the backbone's pooled satisfaction (ModelOutput."
                "satisfaction_probs), but the backbone returned None"
            )
        values = output.satisfaction_probs[:, None, :].expand(-1, mask.shape[1], -1)
        return UserState(values=values, has_state=mask.clone(), force_normal=no_force)

    sentiment = _sentiment(output, mode)
    if mode == "code_final":
        if output.pooling_weights is None:
            raise MissingUserNetworkError(
                "us_mode='code_final' needs the backbone's satisfaction pooling weights "
                "(ModelOutput.pooling_weights), but the backbone returned None"
            )
        customer = mask & batch.is_customer
        weights = torch.where(customer, output.pooling_weights, torch.zeros_like(output.pooling_weights))
        values = weights[..., None] * torch.where(customer[..., None], sentiment, torch.zeros_like(sentiment))
        return UserState(values=values, has_state=mask.clone(), force_normal=mask & ~batch.is_customer)

    kept = kept_utterances(batch, roles)
    lengths = time_weight_lengths(batch, length_mode, slots).to(sentiment.device)
    positions = torch.arange(1, mask.shape[1] + 1, device=sentiment.device, dtype=sentiment.dtype)
    weights = time_weight(positions[None, :], lengths[:, None].to(sentiment.dtype))
    weights = torch.where(kept, weights, torch.zeros_like(weights))
    # Rows outside the mask are arbitrary (maybe NaN): zero them before any product.
    clean = torch.where(kept[..., None], sentiment, torch.zeros_like(sentiment))
    if mode == "paper":
        numerator = torch.cumsum(weights[..., None] * clean, dim=1)
        denominator = torch.cumsum(weights, dim=1)
    elif mode == "paper_literal":
        numerator, denominator = _literal_sums(weights, kept, clean)
    else:
        raise ValueError(f"unknown us_mode {mode!r}")
    has_state = mask & (denominator > 0)
    safe = torch.where(has_state, denominator, torch.ones_like(denominator))
    values = torch.where(has_state[..., None], numerator / safe[..., None], torch.zeros_like(numerator))
    return UserState(values=values, has_state=has_state, force_normal=no_force)


def _sentiment(output: ModelOutput, mode: str) -> torch.Tensor:
    if output.sentiment_probs is None:
        raise MissingUserNetworkError(
            f"us_mode={mode!r} needs the local sentiment of a user network (ModelOutput.sentiment_probs), "
            "but the backbone returned None; a backbone without a user network (e.g. DAMI) supports "
            "only the cost variant 'c'"
        )
    return output.sentiment_probs


def _literal_sums(
    weights: torch.Tensor, kept: torch.Tensor, sentiment: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The paper's beta read literally: kept k <= t weigh exp(k/L), kept k > t weigh exp(0) = 1."""
    t = weights.shape[1]
    past = torch.ones(t, t, dtype=torch.bool, device=weights.device).tril()  # [t, k]: k <= t
    future_weight = kept.to(weights.dtype)
    beta = torch.where(past[None], weights[:, None, :], future_weight[:, None, :])  # [B, t, k]
    return beta @ sentiment, beta.sum(dim=-1)


@dataclass(frozen=True)
class RunningUserState:
    """Streaming form of ``us_mode="paper"`` with a fixed L (``us_length="slots"``): the
    running weighted sum over the utterances seen so far, so no earlier sentiment is kept."""

    slots: int
    roles: str
    position: int = 0
    numerator: torch.Tensor | None = None  # [3]
    denominator: float = 0.0

    def step(self, sentiment: torch.Tensor, is_customer: bool) -> tuple[RunningUserState, torch.Tensor, bool]:
        """Add one utterance's local sentiment [3]; returns (new state, US_t [3], has_state)."""
        position = self.position + 1
        if position > self.slots:
            raise ValueError(f"conversation exceeds the {self.slots} slots the user state was trained with")
        numerator = torch.zeros_like(sentiment) if self.numerator is None else self.numerator
        denominator = torch.tensor(self.denominator, dtype=sentiment.dtype)
        if self.roles == "all" or is_customer:
            weight = time_weight(
                torch.tensor(float(position), dtype=sentiment.dtype),
                torch.tensor(float(self.slots), dtype=sentiment.dtype),
            )
            numerator = numerator + weight * sentiment
            denominator = denominator + weight
        has_state = bool(denominator > 0)
        value = numerator / denominator if has_state else torch.zeros_like(sentiment)
        new = RunningUserState(self.slots, self.roles, position, numerator, float(denominator))
        return new, value, has_state
