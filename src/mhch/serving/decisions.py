"""One handoff decision per utterance, read off a model's output; shared by the streaming
predictor and the offline (batch and file) paths so that both report the same thing."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from mhch.data.schema import Role
from mhch.models.base import ModelOutput


@dataclass(frozen=True)
class UtteranceDecision:
    index: int
    role: Role
    probability: float  # p(transferable)
    transfer: bool  # probability > threshold
    threshold: float
    user_state: list[float] | None = None  # CEM models: extras["user_state"] at this utterance

    def is_finite(self) -> bool:
        """Whether the probability and user state are numbers (NaN or inf: diverged weights)."""
        return all(math.isfinite(v) for v in (self.probability, *(self.user_state or [])))

    def to_dict(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "role": self.role.value,
            "transfer_probability": self.probability,
            "transfer": self.transfer,
            "threshold": self.threshold,
            "user_state": self.user_state,
        }


def decisions_from_output(
    output: ModelOutput, b: int, n: int, roles: Sequence[Role], threshold: float, first_index: int = 0
) -> list[UtteranceDecision]:
    """Decisions for the first ``n`` utterances of row ``b`` of ``output``, numbered from
    ``first_index`` (a streamed utterance is row 0, position 0 of a one-utterance batch)."""
    probs = output.transfer_probability[b, :n].detach().double().cpu().tolist()
    user_state = output.extras.get("user_state")
    states = None if user_state is None else user_state[b, :n].detach().double().cpu().tolist()
    return [
        UtteranceDecision(
            index=first_index + t,
            role=roles[t],
            probability=p,
            transfer=p > threshold,
            threshold=threshold,
            user_state=None if states is None else [float(v) for v in states[t]],
        )
        for t, p in enumerate(probs)
    ]


def decisions_at_last(
    output: ModelOutput, rows: int, t: int, roles: Sequence[Role], threshold: float, indices: Sequence[int]
) -> list[UtteranceDecision]:
    """The decision at position ``t`` of each of the first ``rows`` rows of ``output``, row b
    numbered ``indices[b]``: the windowed decisions of docs/design/general.md D1, where row b is
    a window and ``t`` its last position."""
    probs = output.transfer_probability[:rows, t].detach().double().cpu().tolist()
    user_state = output.extras.get("user_state")
    states = None if user_state is None else user_state[:rows, t].detach().double().cpu().tolist()
    return [
        UtteranceDecision(
            index=indices[b],
            role=roles[b],
            probability=p,
            transfer=p > threshold,
            threshold=threshold,
            user_state=None if states is None else [float(v) for v in states[b]],
        )
        for b, p in enumerate(probs)
    ]
