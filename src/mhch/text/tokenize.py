"""Tokenisers for raw utterance text.

Chinese: ``jieba.lcut`` (default accurate mode, as RSSN and DAMI used), whitespace-only
pieces dropped, tokens lower-cased (both originals lower-cased their vocabularies).

English: a simple, documented rule instead of a model. The text is lower-cased; a token is
either a run of letters/digits, optionally joined by internal apostrophes ("don't",
"customer's"), or any single other non-space character (punctuation and symbols each
become their own token). Example: "Hi, I can't log-in!" -> ["hi", ",", "i", "can't",
"log", "-", "in", "!"].

``language="auto"`` decides per utterance: text containing any CJK ideograph is Chinese,
anything else English. Deciding per utterance keeps streaming and batch tokenisation
identical, since each utterance is tokenised on its own either way.
"""

from __future__ import annotations

import logging
import re
from typing import Any, Literal

Language = Literal["auto", "zh", "en"]

_CJK = re.compile(r"[\u3400-\u4dbf\u4e00-\u9fff\uf900-\ufaff]")
_ENGLISH_TOKEN = re.compile(r"[^\W_]+(?:['\u2019][^\W_]+)*|[^\w\s]|_")

_jieba_ready = False


def _jieba() -> Any:
    """Import jieba on first use with its start-up chatter silenced."""
    global _jieba_ready
    import jieba

    if not _jieba_ready:
        jieba.setLogLevel(logging.WARNING)
        _jieba_ready = True
    return jieba


def detect_language(text: str) -> Literal["zh", "en"]:
    return "zh" if _CJK.search(text) else "en"


def resolve_language(text: str, language: Language) -> Literal["zh", "en"]:
    if language == "auto":
        return detect_language(text)
    if language not in ("zh", "en"):
        raise ValueError(f"unknown language {language!r}; use 'auto', 'zh' or 'en'")
    return language


def tokenize_english(text: str, lowercase: bool = True) -> list[str]:
    return _ENGLISH_TOKEN.findall(text.lower() if lowercase else text)


def _jieba_spans(text: str) -> list[tuple[int, str]]:
    """(start offset, token) for every non-whitespace jieba token, offsets into ``text``."""
    spans = []
    position = 0
    for token in _jieba().lcut(text):
        start = text.find(token, position)
        if start < 0:  # jieba returns pieces of the input in order; guard anyway
            start = position
        position = start + len(token)
        if token.strip():
            spans.append((start, token))
    return spans


def tokenize_chinese(text: str, lowercase: bool = True) -> list[str]:
    return [t.lower() if lowercase else t for _, t in _jieba_spans(text)]


def tokenize(text: str, language: Language = "auto", lowercase: bool = True) -> list[str]:
    """Tokens of one utterance (see the module docstring for the rules)."""
    if resolve_language(text, language) == "zh":
        return tokenize_chinese(text, lowercase)
    return tokenize_english(text, lowercase)


def _english_tag(token: str) -> str:
    # The tags jieba.posseg gives such tokens inside Chinese text: numbers m, words eng, rest x.
    if token.isdigit():
        return "m"
    if any(ch.isalnum() for ch in token):
        return "eng"
    return "x"


def tokenize_with_pos(
    text: str, language: Language = "auto", lowercase: bool = True
) -> tuple[list[str], list[str]]:
    """Tokens exactly as :func:`tokenize` gives them, plus one jieba POS tag per token.

    The originals ran ``jieba.cut`` and ``jieba.posseg.cut`` separately, so the two sequences
    disagreed in length for ~15% of utterances (docs/design/dami.md §1.2). Here each
    ``jieba.lcut`` token takes the posseg tag of the posseg word covering its first
    character, so tags are always aligned with tokens. English tokens get jieba's tags for
    such tokens (eng / m / x).
    """
    if resolve_language(text, language) == "en":
        tokens = tokenize_english(text, lowercase)
        return tokens, [_english_tag(t) for t in tokens]
    import jieba.posseg

    _jieba()
    char_tags = ["x"] * len(text)
    position = 0
    for pair in jieba.posseg.lcut(text):
        start = text.find(pair.word, position)
        if start < 0:
            start = position
        position = start + len(pair.word)
        char_tags[start:position] = [pair.flag] * len(pair.word)
    spans = _jieba_spans(text)
    tokens = [t.lower() if lowercase else t for _, t in spans]
    return tokens, [char_tags[start] for start, _ in spans]
