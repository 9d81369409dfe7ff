"""DAMI's per-token features for raw text: scaled term frequency and POS tag ids.

Term frequency (docs/design/dami.md §1.2): a token's raw TF is its count in the corpus; the
original fit a min-max scaler on each of the 50 token *slots* over [utterances, 50] arrays
that include padding zeros, so the minimum is 0 and the scaled value is count / (largest
count seen in that slot). Here the counts and the per-slot maxima come from the training
split only and are frozen with the vocabulary, so validation, test and live utterances are
scaled exactly like training ones (the original refit per split, which a live service cannot do).
Unseen tokens count 1, as in the original. Values are clipped to 1 (a token can be more
frequent than anything the training split put in that slot). Positions past the last slot
use the last slot's scale; slots no training utterance reached use the largest slot scale.

POS: jieba tag names mapped with the clothing vocabulary's ``pos2id`` (docs/data.md §3.3),
so raw-text DAMI runs use the same 52 ids as the shipped pickles; unknown tags are 0.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence
from typing import Any

TF_SLOTS = 50  # DAMI's token slots per utterance

# pos2id of clothing/vocab.pkl, in id order (docs/data.md §3.3): pad 0, x 1, eng 2, ...
POS_TAGS: tuple[str, ...] = (
    "pad", "x", "eng", "n", "p", "uj", "y", "v", "r", "c", "d", "ul", "mq", "m", "zg", "a",
    "nr", "t", "uz", "f", "e", "ns", "l", "an", "q", "s", "i", "vn", "j", "df", "u", "nrfg",
    "tg", "h", "nz", "b", "ng", "k", "o", "nt", "ad", "vg", "ud", "ug", "uv", "z", "nrt", "ag",
    "yg", "vd", "g", "rz",
)  # fmt: skip
POS2ID: dict[str, int] = {tag: i for i, tag in enumerate(POS_TAGS)}
UNKNOWN_POS_ID = 0


def pos_ids(tags: Sequence[str]) -> list[int]:
    return [POS2ID.get(tag, UNKNOWN_POS_ID) for tag in tags]


class TermFrequencyTable:
    """Training-split token counts plus the per-slot scale; see the module docstring."""

    def __init__(self, counts: dict[str, int], slot_max: Sequence[float]) -> None:
        if not slot_max or any(m <= 0 for m in slot_max):
            raise ValueError("term-frequency slot maxima must be a non-empty list of positive numbers")
        self.counts = dict(counts)
        self.slot_max = [float(m) for m in slot_max]

    @classmethod
    def fit(cls, token_lists: Iterable[Sequence[str]], slots: int = TF_SLOTS) -> TermFrequencyTable:
        lists = [list(tokens) for tokens in token_lists]
        counts = Counter(token for tokens in lists for token in tokens)
        slot_max = [0.0] * slots
        for tokens in lists:
            for slot, token in enumerate(tokens[:slots]):
                slot_max[slot] = max(slot_max[slot], float(counts[token]))
        fallback = max(slot_max) if any(slot_max) else 1.0
        return cls(dict(counts), [m if m > 0 else fallback for m in slot_max])

    def count(self, token: str) -> int:
        return self.counts.get(token, 1)

    def scaled(self, tokens: Sequence[str]) -> list[float]:
        last = len(self.slot_max) - 1
        return [min(1.0, self.count(t) / self.slot_max[min(i, last)]) for i, t in enumerate(tokens)]

    def to_dict(self) -> dict[str, Any]:
        return {"counts": self.counts, "slot_max": self.slot_max}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TermFrequencyTable:
        try:
            counts = {str(k): int(v) for k, v in data["counts"].items()}
            slot_max = [float(v) for v in data["slot_max"]]
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise ValueError(f"malformed term-frequency table: {err}") from None
        return cls(counts, slot_max)
