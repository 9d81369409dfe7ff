"""Local (per-utterance) sentiment for raw text: from labels where present, else SnowNLP.

SnowNLP's ``sentiments`` is a naive-Bayes probability that Chinese text is positive. It is
mapped to the three classes with two thresholds (defaults from the project's design notes):

    p < negative_below (0.4)            -> negative
    negative_below <= p <= positive_above (0.6) -> neutral
    p > positive_above                  -> positive

SnowNLP is trained on Chinese reviews only, so English (or empty) text gets the neutral
probability 0.5 and therefore the neutral class; English corpora should carry labels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from mhch.data.schema import Sentiment
from mhch.text.tokenize import Language, resolve_language

NEUTRAL_PROBABILITY = 0.5

_snownlp: Any = None


@dataclass(frozen=True)
class SentimentThresholds:
    negative_below: float = 0.4
    positive_above: float = 0.6

    def __post_init__(self) -> None:
        if not 0.0 <= self.negative_below <= self.positive_above <= 1.0:
            raise ValueError(
                "sentiment thresholds need 0 <= negative_below <= positive_above <= 1, got "
                f"negative_below={self.negative_below}, positive_above={self.positive_above}"
            )


def snownlp_probability(text: str, language: Language = "auto") -> float:
    """P(positive) from SnowNLP for Chinese text; 0.5 for empty or English text."""
    global _snownlp
    if not text.strip() or resolve_language(text, language) == "en":
        return NEUTRAL_PROBABILITY
    if _snownlp is None:
        from snownlp import SnowNLP

        _snownlp = SnowNLP
    return float(_snownlp(text).sentiments)


def sentiment_from_probability(probability: float, thresholds: SentimentThresholds) -> Sentiment:
    if probability < thresholds.negative_below:
        return Sentiment.NEGATIVE
    if probability > thresholds.positive_above:
        return Sentiment.POSITIVE
    return Sentiment.NEUTRAL
