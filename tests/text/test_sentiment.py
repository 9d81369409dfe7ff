"""SnowNLP sentiment and the documented thresholds."""

from __future__ import annotations

import pytest

from mhch.data.schema import Sentiment
from mhch.text.sentiment import SentimentThresholds, sentiment_from_probability, snownlp_probability


def test_default_thresholds_are_neg_below_0_4_pos_above_0_6() -> None:
    t = SentimentThresholds()
    assert sentiment_from_probability(0.399, t) is Sentiment.NEGATIVE
    assert sentiment_from_probability(0.4, t) is Sentiment.NEUTRAL
    assert sentiment_from_probability(0.6, t) is Sentiment.NEUTRAL
    assert sentiment_from_probability(0.601, t) is Sentiment.POSITIVE


def test_thresholds_are_configurable_and_checked() -> None:
    wide = SentimentThresholds(negative_below=0.1, positive_above=0.9)
    assert sentiment_from_probability(0.2, wide) is Sentiment.NEUTRAL
    assert sentiment_from_probability(0.05, wide) is Sentiment.NEGATIVE
    with pytest.raises(ValueError, match="negative_below <= positive_above"):
        SentimentThresholds(negative_below=0.7, positive_above=0.3)


def test_snownlp_scores_chinese_and_leaves_english_neutral() -> None:
    assert snownlp_probability("质量太差了，差评") < 0.4
    assert snownlp_probability("非常喜欢，质量很好") > 0.6
    assert snownlp_probability("terrible, awful service") == 0.5
    assert snownlp_probability("") == 0.5


def test_vader_scores_english_in_the_features_range() -> None:
    from mhch.text.sentiment import VADER_THRESHOLDS, vader_compound_to_probability, vader_probability

    assert [vader_compound_to_probability(c) for c in (-1.0, 0.0, 1.0)] == [0.0, 0.5, 1.0]
    assert vader_probability("This is useless, I want a human!") < VADER_THRESHOLDS.negative_below
    assert vader_probability("thanks, that was a great help") > VADER_THRESHOLDS.positive_above
    assert vader_probability("my order 123") == 0.5
    assert vader_probability("   ") == 0.5
    assert (VADER_THRESHOLDS.negative_below, VADER_THRESHOLDS.positive_above) == (0.475, 0.525)
