"""Tokenisers: the documented English rule, jieba for Chinese, POS tags aligned with tokens."""

from __future__ import annotations

import pytest

from mhch.text.features import POS2ID, pos_ids
from mhch.text.tokenize import detect_language, tokenize, tokenize_with_pos


def test_english_rule_splits_punctuation_and_keeps_contractions() -> None:
    assert tokenize("Hi, I can't log-in!") == ["hi", ",", "i", "can't", "log", "-", "in", "!"]
    assert tokenize("Order #123  is LATE", language="en") == ["order", "#", "123", "is", "late"]
    assert tokenize("   ") == []


def test_chinese_uses_jieba_and_drops_whitespace() -> None:
    assert tokenize("我买的衣服什么时候发货？") == ["我", "买", "的", "衣服", "什么", "时候", "发货", "？"]
    # Mixed text with CJK goes to jieba; the spaces jieba returns as tokens are dropped, case folded.
    assert tokenize("你好 Hello World") == ["你好", "hello", "world"]
    assert tokenize("你好 Hello", lowercase=False) == ["你好", "Hello"]


def test_language_detection_and_forcing() -> None:
    assert detect_language("转人工") == "zh"
    assert detect_language("human please") == "en"
    # Forced English keeps a CJK run as one "word" token instead of segmenting it.
    assert tokenize("我要转人工", language="en") == ["我要转人工"]
    with pytest.raises(ValueError, match="unknown language"):
        tokenize("x", language="fr")  # type: ignore[arg-type]


def test_pos_tags_follow_the_clothing_pos2id_order() -> None:
    tokens, tags = tokenize_with_pos("我买的衣服")
    assert tokens == ["我", "买", "的", "衣服"]
    assert tags == ["r", "v", "uj", "n"]
    assert pos_ids(tags) == [8, 7, 5, 3]  # docs/data.md §3.3: r 8, v 7, uj 5, n 3
    assert pos_ids(["pad", "rz", "no-such-tag"]) == [0, 51, 0]
    assert len(POS2ID) == 52


def test_pos_tags_stay_aligned_where_posseg_segments_differently() -> None:
    # jieba.lcut gives "我要" but posseg splits it into 我/r 要/v: the token takes the tag of its
    # first character, so the tag list never drifts from the token list (the original's 15%).
    text = "我要转人工，你们机器人根本没用"
    tokens, tags = tokenize_with_pos(text)
    assert tokens == tokenize(text)
    assert tokens[:3] == ["我要", "转", "人工"]
    assert tags[:3] == ["r", "v", "n"]
    assert len(tags) == len(tokens)


def test_english_pos_uses_jiebas_tags_for_latin_tokens() -> None:
    tokens, tags = tokenize_with_pos("order 123 !")
    assert tokens == ["order", "123", "!"]
    assert pos_ids(tags) == [2, 13, 1]  # eng 2, m 13, x 1
