"""Local (per-utterance) sentiment for raw text: from labels where present, else a scorer.

Every scorer gives a score in [0, 1] (0.5 = neutral), used both as DAMI's sentiment feature
and, with two thresholds, for the three classes of unlabelled utterances:

    p < negative_below             -> negative
    negative_below <= p <= positive_above -> neutral
    p > positive_above             -> positive

Chinese corpora: SnowNLP's ``sentiments``, a naive-Bayes probability that Chinese text is
positive; thresholds 0.4 / 0.6 (the project's design notes). SnowNLP is trained on Chinese
reviews only, so non-Chinese (or empty) utterances in a Chinese corpus get the neutral 0.5.

English corpora: VADER (vaderSentiment). Its ``compound`` score lies in [-1, 1] and is
mapped linearly, p = (compound + 1) / 2, so 0 (no sentiment words) is 0.5. The thresholds
0.475 / 0.525 are VADER's own cut-offs, compound <= -0.05 negative and >= 0.05 positive
(here strictly below / above, as for SnowNLP).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from mhch.data.schema import Sentiment
from mhch.text.tokenize import Language, resolve_language

NEUTRAL_PROBABILITY = 0.5
VADER_NEUTRAL_BAND = 0.05  # |compound| < 0.05 is neutral (the VADER authors' cut-off)

_snownlp: Any = None
_vader: Any = None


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


SNOWNLP_THRESHOLDS = SentimentThresholds(0.4, 0.6)
VADER_THRESHOLDS = SentimentThresholds(
    (1.0 - VADER_NEUTRAL_BAND) / 2, (1.0 + VADER_NEUTRAL_BAND) / 2
)  # compound -0.05 / +0.05 mapped into [0, 1]


def vader_compound_to_probability(compound: float) -> float:
    """VADER's compound score in [-1, 1] mapped linearly into the [0, 1] range of the features."""
    return min(1.0, max(0.0, (float(compound) + 1.0) / 2.0))


def vader_probability(text: str) -> float:
    """Sentiment of English text from VADER, in [0, 1]; 0.5 for empty text."""
    global _vader
    if not text.strip():
        return NEUTRAL_PROBABILITY
    if _vader is None:
        from vaderSentiment.vaderSentiment import SentimentIntensityAnalyzer  # type: ignore[import-untyped]

        _vader = SentimentIntensityAnalyzer()
    return vader_compound_to_probability(_vader.polarity_scores(text)["compound"])


def sentiment_from_probability(probability: float, thresholds: SentimentThresholds) -> Sentiment:
    if probability < thresholds.negative_below:
        return Sentiment.NEGATIVE
    if probability > thresholds.positive_above:
        return Sentiment.POSITIVE
    return Sentiment.NEUTRAL
