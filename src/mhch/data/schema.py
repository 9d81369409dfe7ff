"""The one dialogue representation every reader produces and every model consumes.

Readers map each format's integer codes to these named values once; nothing downstream
sees raw codes. The integer values of the enums are mhch's own and are what tensors carry.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum, StrEnum
from typing import Any


class Role(StrEnum):
    CUSTOMER = "customer"
    AGENT = "agent"


class Handoff(IntEnum):
    NORMAL = 0
    TRANSFERABLE = 1


class Sentiment(IntEnum):
    NEGATIVE = 0
    NEUTRAL = 1
    POSITIVE = 2


class Satisfaction(IntEnum):
    UNSATISFIED = 0
    MET = 1
    WELL_SATISFIED = 2


# Names of the optional per-utterance features some formats carry.
FEATURE_TERM_FREQUENCY = "tf"  # DAMI: per-token scaled term frequency in [0, 1]
FEATURE_POS = "pos"  # DAMI: per-token POS tag ids (jieba tag set, 0 = pad/unknown)
FEATURE_SENTIMENT_SCORE = "sentiment_score"  # DAMI: one scalar per utterance (SnowNLP-derived)
FEATURE_RAW_LENGTH = "raw_length"  # token count before the format's storage cut


@dataclass
class Utterance:
    """One turn. ``token_ids`` hold only real tokens (no padding); ``features`` map a
    feature name to a per-token list (aligned with ``token_ids``) or a per-utterance scalar."""

    role: Role
    token_ids: list[int] | None = None
    text: str | None = None
    label: Handoff | None = None
    sentiment: Sentiment | None = None
    features: dict[str, Any] = field(default_factory=dict)

    @property
    def is_customer(self) -> bool:
        return self.role is Role.CUSTOMER


@dataclass
class Dialogue:
    id: str
    utterances: list[Utterance]
    satisfaction: Satisfaction | None = None

    def __len__(self) -> int:
        return len(self.utterances)

    @property
    def labels(self) -> list[int | None]:
        return [None if u.label is None else int(u.label) for u in self.utterances]

    @property
    def has_labels(self) -> bool:
        return all(u.label is not None for u in self.utterances)
