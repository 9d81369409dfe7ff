"""Turn raw-text dialogues into model input: token ids, sentiment and DAMI features.

Training: :func:`prepare_text_split` tokenises every part of a split, builds the vocabulary
and the term-frequency table on the training part only, and fills each utterance.
Prediction: :func:`apply_text` (whole dialogues) and :func:`prepare_utterance` (one live
utterance) reuse a saved vocabulary; both go through the same per-utterance code, so a
streamed utterance gets exactly the input the batch path would give it.

Options (``RunConfig.text``, ``mhch train --text key=value``) are the fields of
:class:`TextOptions`; :func:`text_options_help` lists them with their defaults.

Language. Tokens: with ``language=auto`` each utterance is tokenised by its own script (CJK
-> jieba, else the English rule; see :mod:`mhch.text.tokenize`). Sentiment and POS follow the
*corpus* language, fixed once from the training split and saved with the vocabulary
(``corpus_language``), so prediction and live chats use the same path:
  zh  SnowNLP sentiment; jieba POS tags (DAMI's POS one-hot, the jieba tag set).
  en  VADER sentiment; no POS feature: no tagger for the jieba tag set DAMI's one-hot uses
      exists for English (jieba only tags English words eng/m/x), so DAMI runs without it
      (the run's meta.json records ``has_pos: false``).
``language=zh`` / ``en`` force the corpus language (and the tokeniser); ``auto`` picks zh
when at least half of the training split's text utterances contain a CJK ideograph.
Vocabularies saved before the corpus language existed take the zh path, which is what
they were built with. Utterances that already carry token ids are left as they are.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
from collections.abc import Collection, Iterable, Mapping, Sequence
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
from mhch.text.sentiment import (
    SNOWNLP_THRESHOLDS,
    VADER_THRESHOLDS,
    SentimentThresholds,
    sentiment_from_probability,
    snownlp_probability,
    vader_probability,
)
from mhch.text.tokenize import detect_language, tokenize, tokenize_with_pos
from mhch.text.vocab import Vocabulary
from mhch.validation import describe_errors, error_location

FeatureName = Literal["tf", "pos", "sentiment_score"]
ALL_FEATURES: tuple[FeatureName, ...] = ("tf", "pos", "sentiment_score")

SplitT = TypeVar("SplitT")


CorpusLanguage = Literal["zh", "en"]
CORPUS_LANGUAGE_KEY = "corpus_language"  # saved in the vocabulary's text options, not a user option
LEGACY_CORPUS_LANGUAGE: CorpusLanguage = "zh"  # vocabularies from before it was saved
CHINESE_SHARE = 0.5  # language=auto: zh when at least this share of training utterances has CJK


class TextOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    language: Literal["auto", "zh", "en"] = Field(
        default="auto",
        description="auto, zh or en. zh: jieba tokens, jieba POS, SnowNLP sentiment. en: English "
        "tokens, VADER sentiment, no POS feature. auto: each utterance tokenised by its script; "
        "sentiment and POS as zh if at least half the training utterances contain CJK, else as en",
    )
    lowercase: bool = Field(default=True, description="lower-case tokens")
    min_count: int = Field(default=2, ge=1, description="drop tokens seen fewer times in the training split")
    max_size: int = Field(
        default=50000, ge=2, description="vocabulary size, the pad and unknown ids included"
    )
    sentiment_negative_below: float | None = Field(
        default=None,
        ge=0.0,
        le=1.0,
        description="an unlabelled utterance scoring below this is negative; default 0.4 for "
        "SnowNLP (zh), 0.475 for VADER (en: compound -0.05)",
    )
    sentiment_positive_above: float | None = Field(
        default=None,
        ge=0.0,
        le=1.0,
        description="an unlabelled utterance scoring above this is positive; default 0.6 for "
        "SnowNLP (zh), 0.525 for VADER (en: compound +0.05)",
    )
    features: list[FeatureName] = Field(
        default_factory=lambda: list(ALL_FEATURES),
        description='DAMI features to compute, a JSON list from "tf", "pos", "sentiment_score"; '
        'default all three ("pos" is dropped for en); [] skips POS tagging and sentiment scoring '
        "where labels exist",
    )

    @model_validator(mode="after")
    def _check_thresholds(self) -> TextOptions:
        low, high = self.sentiment_negative_below, self.sentiment_positive_above
        if low is not None and high is not None and low > high:
            raise ValueError("sentiment_negative_below must not exceed sentiment_positive_above")
        return self

    def thresholds(self, corpus: CorpusLanguage = LEGACY_CORPUS_LANGUAGE) -> SentimentThresholds:
        default = VADER_THRESHOLDS if corpus == "en" else SNOWNLP_THRESHOLDS
        low, high = self.sentiment_negative_below, self.sentiment_positive_above
        try:
            return SentimentThresholds(
                default.negative_below if low is None else low,
                default.positive_above if high is None else high,
            )
        except ValueError as err:
            raise ValueError(f"invalid text options: {err}") from None


def _default_text(name: str, info: Any) -> str:
    if info.default_factory is not None:
        return json.dumps(info.default_factory())
    if info.default is None:
        return "by language"
    return json.dumps(info.default) if not isinstance(info.default, str) else info.default


def text_options_help() -> str:
    """One line per ``--text`` key: its meaning and default (for ``mhch train --help``)."""
    return "\n".join(
        f"{name} (default {_default_text(name, info)}): {info.description}"
        for name, info in TextOptions.model_fields.items()
    )


def parse_text_options(options: TextOptions | dict[str, Any] | None) -> TextOptions:
    if isinstance(options, TextOptions):
        return options
    try:
        return TextOptions.model_validate(options or {})
    except ValidationError as err:
        problems = describe_errors(err.errors(), unnamed="text", describe=_misspelt_key)
        raise ValueError(f"invalid text options: {problems}") from None


def _misspelt_key(error: Mapping[str, Any]) -> str | None:
    """An unknown key's error, with the key meant where one is close (None: any other error)."""
    if error["type"] != "extra_forbidden":
        return None
    where = error_location(error) or "text"
    close = difflib.get_close_matches(where, list(TextOptions.model_fields), n=1)
    hint = f"did you mean {close[0]!r}?" if close else f"the keys are {', '.join(TextOptions.model_fields)}"
    return f"{where}: no such text option ({hint})"


@dataclasses.dataclass(frozen=True)
class _Path:
    """The options together with what follows from the corpus language."""

    options: TextOptions
    corpus: CorpusLanguage
    features: tuple[FeatureName, ...]
    thresholds: SentimentThresholds
    # False for live prediction: no one reads a live utterance's sentiment label, and scoring it
    # (SnowNLP, VADER) would cost more than the model step for a model without sentiment_score
    label_sentiment: bool = True


def _path(options: TextOptions, corpus: CorpusLanguage) -> _Path:
    features = tuple(f for f in options.features if not (f == "pos" and corpus == "en"))
    return _Path(options, corpus, features, options.thresholds(corpus))


def chinese_share(texts: Iterable[str]) -> float | None:
    """The share of non-blank texts that hold a CJK ideograph (None without any text)."""
    texts = [t for t in texts if t.strip()]
    return sum(detect_language(t) == "zh" for t in texts) / len(texts) if texts else None


def corpus_language(texts: Iterable[str], language: str) -> CorpusLanguage:
    """The language whose sentiment scorer and POS path a corpus gets (see the module docstring)."""
    if language in ("zh", "en"):
        return language  # type: ignore[return-value]
    share = chinese_share(texts)
    return "zh" if share is not None and share >= CHINESE_SHARE else "en"


def _saved_path(vocab: Vocabulary, text_options: TextOptions | dict[str, Any] | None) -> _Path:
    saved = dict(vocab.text_options)
    corpus = saved.pop(CORPUS_LANGUAGE_KEY, LEGACY_CORPUS_LANGUAGE)
    if corpus not in ("zh", "en"):
        raise ValueError(f"the vocabulary's {CORPUS_LANGUAGE_KEY} must be 'zh' or 'en', got {corpus!r}")
    return _path(parse_text_options(saved if text_options is None else text_options), corpus)


@dataclasses.dataclass
class _Tokenised:
    tokens: list[str]
    tags: list[str] | None


def _tokenise(text: str, path: _Path) -> _Tokenised:
    if "pos" in path.features:
        tokens, tags = tokenize_with_pos(text, path.options.language, path.options.lowercase)
        return _Tokenised(tokens, tags)
    return _Tokenised(tokenize(text, path.options.language, path.options.lowercase), None)


def _score(text: str, path: _Path) -> float:
    if path.corpus == "en":
        return vader_probability(text)
    return snownlp_probability(text, path.options.language)


def _fill(utterance: Utterance, tokenised: _Tokenised, vocab: Vocabulary, path: _Path) -> Utterance:
    text = utterance.text or ""
    features = dict(utterance.features)
    probability: float | None = None
    if "sentiment_score" in path.features or (utterance.sentiment is None and path.label_sentiment):
        probability = _score(text, path)
    if "tf" in path.features:
        if vocab.term_frequency is None:
            raise ValueError("the vocabulary has no term-frequency table, but the 'tf' feature is enabled")
        features[FEATURE_TERM_FREQUENCY] = vocab.term_frequency.scaled(tokenised.tokens)
    if "pos" in path.features and tokenised.tags is not None:
        features[FEATURE_POS] = pos_ids(tokenised.tags)
    if "sentiment_score" in path.features:
        features[FEATURE_SENTIMENT_SCORE] = probability
    sentiment = utterance.sentiment
    if sentiment is None and probability is not None and path.label_sentiment:
        sentiment = sentiment_from_probability(probability, path.thresholds)
    return dataclasses.replace(
        utterance, token_ids=vocab.encode(tokenised.tokens), sentiment=sentiment, features=features
    )


def _needs_text(utterance: Utterance, dialogue_id: str, index: int) -> bool:
    if utterance.token_ids is not None:
        return False
    if utterance.text is None:
        raise ValueError(f"dialogue {dialogue_id!r}, utterance {index}: neither text nor token ids")
    return True


def _tokenise_dialogues(dialogues: Sequence[Dialogue], path: _Path) -> list[list[_Tokenised | None]]:
    return [
        [
            _tokenise(u.text or "", path) if _needs_text(u, d.id, i) else None
            for i, u in enumerate(d.utterances)
        ]
        for d in dialogues
    ]


def _fill_dialogues(
    dialogues: Sequence[Dialogue],
    tokenised: list[list[_Tokenised | None]],
    vocab: Vocabulary,
    path: _Path,
) -> list[Dialogue]:
    out = []
    for d, toks in zip(dialogues, tokenised, strict=True):
        utterances = [
            u if t is None else _fill(u, t, vocab, path) for u, t in zip(d.utterances, toks, strict=True)
        ]
        out.append(dataclasses.replace(d, utterances=utterances))
    return out


def build_vocabulary(
    train_tokens: Iterable[Sequence[str]], options: TextOptions, corpus: CorpusLanguage | None = None
) -> Vocabulary:
    """The vocabulary (and term-frequency table) of the training tokens; the saved text
    options carry the resolved thresholds and, when given, the corpus language."""
    lists = [list(t) for t in train_tokens]
    table = TermFrequencyTable.fit(lists) if "tf" in options.features else None
    saved = options.model_dump()
    if corpus is not None:
        thresholds = options.thresholds(corpus)
        saved.update(
            sentiment_negative_below=thresholds.negative_below,
            sentiment_positive_above=thresholds.positive_above,
        )
        saved["features"] = list(_path(options, corpus).features)  # what was computed: no pos for en
        saved[CORPUS_LANGUAGE_KEY] = corpus
    return Vocabulary.build(lists, options.min_count, options.max_size, table, saved)


def prepare_text_split(
    split: SplitT, text_options: TextOptions | dict[str, Any] | None
) -> tuple[SplitT, Vocabulary]:
    """Tokenise a ``Split`` (dataclass with train / validation / test dialogue lists) and
    return a copy with token ids, sentiment and features filled, plus the vocabulary built
    on ``split.train``. Inputs are not modified."""
    options = parse_text_options(text_options)
    parts = {name: getattr(split, name) for name in ("train", "validation", "test")}
    train_texts = [u.text for d in parts["train"] for u in d.utterances if u.token_ids is None and u.text]
    path = _path(options, corpus_language(train_texts, options.language))
    tokenised = {name: _tokenise_dialogues(dialogues, path) for name, dialogues in parts.items()}
    train_tokens = [t.tokens for d in tokenised["train"] for t in d if t is not None]
    if not train_tokens:
        raise ValueError("the training split has no raw-text utterances to build a vocabulary from")
    vocab = build_vocabulary(train_tokens, options, path.corpus)
    filled = {name: _fill_dialogues(parts[name], tokenised[name], vocab, path) for name in parts}
    return dataclasses.replace(split, **filled), vocab  # type: ignore[type-var]


def apply_text(
    dialogues: Sequence[Dialogue],
    vocab: Vocabulary,
    text_options: TextOptions | dict[str, Any] | None = None,
    *,
    features: Collection[str] | None = None,
    sentiment_labels: bool = True,
) -> list[Dialogue]:
    """Prepare new dialogues with a saved vocabulary (options default to the vocabulary's own;
    the corpus language is always the vocabulary's). ``features`` / ``sentiment_labels`` narrow
    the work as for :func:`prepare_utterance`."""
    path = _narrowed(_saved_path(vocab, text_options), features, sentiment_labels)
    return _fill_dialogues(dialogues, _tokenise_dialogues(dialogues, path), vocab, path)


def _narrowed(path: _Path, features: Collection[str] | None, sentiment_labels: bool) -> _Path:
    if features is None and sentiment_labels:
        return path
    kept = tuple(f for f in path.features if features is None or f in features)
    return dataclasses.replace(path, features=kept, label_sentiment=sentiment_labels)


def prepare_utterance(
    utterance: Utterance,
    vocab: Vocabulary,
    text_options: TextOptions | dict[str, Any] | None = None,
    *,
    features: Collection[str] | None = None,
    sentiment_labels: bool = True,
) -> Utterance:
    """One live utterance; the same result :func:`apply_text` gives it inside a dialogue.

    For a live model the service narrows the work to what the model reads: ``features`` keeps
    only those of the saved features (None: all), and ``sentiment_labels=False`` leaves the
    label unset instead of scoring the text for it. The features computed are still exactly
    the batch path's, so the model's input is unchanged."""
    path = _narrowed(_saved_path(vocab, text_options), features, sentiment_labels)
    if not _needs_text(utterance, "live", 0):
        return utterance
    return _fill(utterance, _tokenise(utterance.text or "", path), vocab, path)
