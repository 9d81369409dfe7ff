"""Turn raw-text dialogues into model input: token ids, sentiment and DAMI features.

Training: :func:`prepare_text_split` tokenises every part of a split, builds the vocabulary
and the term-frequency table on the training part only, and fills each utterance.
Prediction: :func:`apply_text` (whole dialogues) and :func:`prepare_utterance` (one live
utterance) reuse a saved vocabulary; both go through the same per-utterance code, so a
streamed utterance gets exactly the input the batch path would give it.

Options (``RunConfig.text``), all optional:
  language       "auto" (per utterance: CJK -> jieba, else the English rule), "zh" or "en"
  lowercase      lower-case tokens (default true)
  min_count      drop tokens seen fewer times in the training split (default 2)
  max_size       total vocabulary size including pad and unk (default 50000)
  sentiment_negative_below / sentiment_positive_above   SnowNLP thresholds (0.4 / 0.6)
  features       which DAMI features to compute: subset of ["tf", "pos", "sentiment_score"]
                 (default all three; [] skips jieba.posseg and SnowNLP where labels exist)
Utterances that already carry token ids are left as they are.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from typing import Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from mhch.data.schema import (
    FEATURE_POS,
    FEATURE_SENTIMENT_SCORE,
    FEATURE_TERM_FREQUENCY,
    Dialogue,
    Utterance,
)
from mhch.text.features import TermFrequencyTable, pos_ids
from mhch.text.sentiment import SentimentThresholds, sentiment_from_probability, snownlp_probability
from mhch.text.tokenize import tokenize, tokenize_with_pos
from mhch.text.vocab import Vocabulary

FeatureName = Literal["tf", "pos", "sentiment_score"]
ALL_FEATURES: tuple[FeatureName, ...] = ("tf", "pos", "sentiment_score")

SplitT = TypeVar("SplitT")


class TextOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")

    language: Literal["auto", "zh", "en"] = "auto"
    lowercase: bool = True
    min_count: int = Field(default=2, ge=1)
    max_size: int = Field(default=50000, ge=2)
    sentiment_negative_below: float = Field(default=0.4, ge=0.0, le=1.0)
    sentiment_positive_above: float = Field(default=0.6, ge=0.0, le=1.0)
    features: list[FeatureName] = Field(default_factory=lambda: list(ALL_FEATURES))

    @model_validator(mode="after")
    def _check_thresholds(self) -> TextOptions:
        if self.sentiment_negative_below > self.sentiment_positive_above:
            raise ValueError("sentiment_negative_below must not exceed sentiment_positive_above")
        return self

    @property
    def thresholds(self) -> SentimentThresholds:
        return SentimentThresholds(self.sentiment_negative_below, self.sentiment_positive_above)


def parse_text_options(options: TextOptions | dict[str, Any] | None) -> TextOptions:
    if isinstance(options, TextOptions):
        return options
    try:
        return TextOptions.model_validate(options or {})
    except ValidationError as err:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'text'}: {e['msg']}" for e in err.errors())
        raise ValueError(f"invalid text options: {problems}") from None


@dataclasses.dataclass
class _Tokenised:
    tokens: list[str]
    tags: list[str] | None


def _tokenise(text: str, options: TextOptions) -> _Tokenised:
    if "pos" in options.features:
        tokens, tags = tokenize_with_pos(text, options.language, options.lowercase)
        return _Tokenised(tokens, tags)
    return _Tokenised(tokenize(text, options.language, options.lowercase), None)


def _fill(utterance: Utterance, tokenised: _Tokenised, vocab: Vocabulary, options: TextOptions) -> Utterance:
    text = utterance.text or ""
    features = dict(utterance.features)
    probability: float | None = None
    if "sentiment_score" in options.features or utterance.sentiment is None:
        probability = snownlp_probability(text, options.language)
    if "tf" in options.features:
        if vocab.term_frequency is None:
            raise ValueError("the vocabulary has no term-frequency table, but the 'tf' feature is enabled")
        features[FEATURE_TERM_FREQUENCY] = vocab.term_frequency.scaled(tokenised.tokens)
    if "pos" in options.features and tokenised.tags is not None:
        features[FEATURE_POS] = pos_ids(tokenised.tags)
    if "sentiment_score" in options.features:
        features[FEATURE_SENTIMENT_SCORE] = probability
    sentiment = utterance.sentiment
    if sentiment is None and probability is not None:
        sentiment = sentiment_from_probability(probability, options.thresholds)
    return dataclasses.replace(
        utterance, token_ids=vocab.encode(tokenised.tokens), sentiment=sentiment, features=features
    )


def _needs_text(utterance: Utterance, dialogue_id: str, index: int) -> bool:
    if utterance.token_ids is not None:
        return False
    if utterance.text is None:
        raise ValueError(f"dialogue {dialogue_id!r}, utterance {index}: neither text nor token ids")
    return True


def _tokenise_dialogues(dialogues: Sequence[Dialogue], options: TextOptions) -> list[list[_Tokenised | None]]:
    return [
        [
            _tokenise(u.text or "", options) if _needs_text(u, d.id, i) else None
            for i, u in enumerate(d.utterances)
        ]
        for d in dialogues
    ]


def _fill_dialogues(
    dialogues: Sequence[Dialogue],
    tokenised: list[list[_Tokenised | None]],
    vocab: Vocabulary,
    options: TextOptions,
) -> list[Dialogue]:
    out = []
    for d, toks in zip(dialogues, tokenised, strict=True):
        utterances = [
            u if t is None else _fill(u, t, vocab, options) for u, t in zip(d.utterances, toks, strict=True)
        ]
        out.append(dataclasses.replace(d, utterances=utterances))
    return out


def build_vocabulary(train_tokens: Iterable[Sequence[str]], options: TextOptions) -> Vocabulary:
    lists = [list(t) for t in train_tokens]
    table = TermFrequencyTable.fit(lists) if "tf" in options.features else None
    return Vocabulary.build(lists, options.min_count, options.max_size, table, options.model_dump())


def prepare_text_split(
    split: SplitT, text_options: TextOptions | dict[str, Any] | None
) -> tuple[SplitT, Vocabulary]:
    """Tokenise a ``Split`` (dataclass with train / validation / test dialogue lists) and
    return a copy with token ids, sentiment and features filled, plus the vocabulary built
    on ``split.train``. Inputs are not modified."""
    options = parse_text_options(text_options)
    parts = {name: getattr(split, name) for name in ("train", "validation", "test")}
    tokenised = {name: _tokenise_dialogues(dialogues, options) for name, dialogues in parts.items()}
    train_tokens = [t.tokens for d in tokenised["train"] for t in d if t is not None]
    if not train_tokens:
        raise ValueError("the training split has no raw-text utterances to build a vocabulary from")
    vocab = build_vocabulary(train_tokens, options)
    filled = {name: _fill_dialogues(parts[name], tokenised[name], vocab, options) for name in parts}
    return dataclasses.replace(split, **filled), vocab  # type: ignore[type-var]


def apply_text(
    dialogues: Sequence[Dialogue],
    vocab: Vocabulary,
    text_options: TextOptions | dict[str, Any] | None = None,
) -> list[Dialogue]:
    """Prepare new dialogues with a saved vocabulary (options default to the vocabulary's own)."""
    options = parse_text_options(vocab.text_options if text_options is None else text_options)
    return _fill_dialogues(dialogues, _tokenise_dialogues(dialogues, options), vocab, options)


def prepare_utterance(
    utterance: Utterance,
    vocab: Vocabulary,
    text_options: TextOptions | dict[str, Any] | None = None,
) -> Utterance:
    """One live utterance; the same result :func:`apply_text` gives it inside a dialogue."""
    options = parse_text_options(vocab.text_options if text_options is None else text_options)
    if not _needs_text(utterance, "live", 0):
        return utterance
    return _fill(utterance, _tokenise(utterance.text or "", options), vocab, options)
