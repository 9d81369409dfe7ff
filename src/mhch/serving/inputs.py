"""Checking live input against what a run was trained on, and preparing it for the model.

A raw-text run (one with a vocabulary) takes ``text`` only and computes token ids and
features itself; a token-id run takes ``token_ids`` inside its vocabulary plus every
per-utterance feature it was trained with, and nothing else. Values are checked, not only
types: ids are integers (never booleans) inside the vocabulary, ``tf`` and ``sentiment_score``
are finite numbers in [0, 1] (the range every training input had: scaled term frequencies and
SnowNLP probabilities, see mhch.data.schema), ``pos`` ids are tag ids the model has rows for.
A feature the model was not trained with is refused, the same way on every path, so that
streaming and ``/score`` always see the same input. Anything else is an
:class:`InvalidUtteranceError` that says what to send instead.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from typing import TYPE_CHECKING, Any

from mhch.data.schema import FEATURE_POS, FEATURE_SENTIMENT_SCORE, FEATURE_TERM_FREQUENCY, Role, Utterance
from mhch.models.registry import DataInfo
from mhch.serving.errors import InvalidUtteranceError

if TYPE_CHECKING:
    from mhch.text.vocab import Vocabulary


def required_features(data_info: DataInfo) -> list[str]:
    """The per-utterance features a token-id run was trained with, in a fixed order."""
    return [
        name
        for name, flag in (
            (FEATURE_TERM_FREQUENCY, data_info.has_term_frequency),
            (FEATURE_POS, data_info.has_pos),
            (FEATURE_SENTIMENT_SCORE, data_info.has_sentiment_score),
        )
        if flag
    ]


class UtteranceChecker:
    """Turns one request utterance into a model-ready :class:`Utterance`, or refuses it."""

    def __init__(
        self, vocab: Vocabulary | None, data_info: DataInfo, model_features: Collection[str] | None = None
    ) -> None:
        """``model_features``: the features the model reads (``MHCHModel.input_features``); of
        those the run was trained with, only these are required. None: all of them."""
        self.vocab = vocab
        self.vocab_size = int(data_info.vocab_size)
        self.pos_vocab_size = int(data_info.pos_vocab_size)
        self.trained = required_features(data_info)  # accepted (checked, passed on)
        self.required = [f for f in self.trained if model_features is None or f in model_features]

    def make_utterance(
        self,
        role: Role | str,
        text: str | None = None,
        token_ids: Sequence[int] | None = None,
        features: Mapping[str, Any] | None = None,
    ) -> Utterance:
        """Check one input utterance against what the model was trained on and prepare it."""
        try:
            role = Role(role)
        except ValueError:
            raise InvalidUtteranceError(f"role must be 'customer' or 'agent', got {role!r}") from None
        if self.vocab is not None:
            self.check_text(text, token_ids, features)
            # Imported here: raw-text support (jieba, SnowNLP) is only loaded for raw-text runs.
            from mhch.text.prepare import prepare_utterance

            # only the features the model reads, and no sentiment label (nothing live reads it):
            # a model without sentiment_score skips SnowNLP / VADER, one without pos jieba's tagger
            return prepare_utterance(
                Utterance(role=role, text=text), self.vocab, features=self.required, sentiment_labels=False
            )
        if token_ids is None:
            raise InvalidUtteranceError(
                "this model was trained on token ids and has no vocabulary for text: send 'token_ids'"
            )
        if isinstance(token_ids, str | bytes) or not isinstance(token_ids, Sequence):
            raise InvalidUtteranceError("'token_ids' must be a list of integer token ids")
        not_ids = [i for i in token_ids if not _is_int(i)]
        if not_ids:
            raise InvalidUtteranceError(f"token ids must be integers, got {not_ids[0]!r}")
        ids = [int(i) for i in token_ids]
        bad = [i for i in ids if not 0 <= i < self.vocab_size]
        if bad:
            raise InvalidUtteranceError(
                f"token id {bad[0]} is outside the model's vocabulary of {self.vocab_size} ids"
            )
        return Utterance(role=role, token_ids=ids, text=text, features=self._check_features(ids, features))

    def check_text(self, text: Any, token_ids: Any = None, features: Mapping[str, Any] | None = None) -> None:
        """Refuse what a raw-text model cannot take: no text, or token ids / features beside it
        (ids of another vocabulary would be read as this one's)."""
        if text is None:
            raise InvalidUtteranceError("this model was trained on raw text: send 'text'")
        if not isinstance(text, str):
            raise InvalidUtteranceError(f"'text' must be a string, got {type(text).__name__}")
        if token_ids is not None or features:
            raise InvalidUtteranceError(
                "this model was trained on raw text: send 'text' only (token ids and features "
                "are computed from it)"
            )

    def make_dialogue(self, utterances: Sequence[Mapping[str, Any]]) -> list[Utterance]:
        """:meth:`make_utterance` for each item (``role`` and ``text`` or ``token_ids``, optional
        ``features``); an error names the position of the utterance it is about."""
        prepared = []
        for i, item in enumerate(utterances):
            try:
                prepared.append(
                    self.make_utterance(
                        item["role"], item.get("text"), item.get("token_ids"), item.get("features")
                    )
                )
            except InvalidUtteranceError as err:
                raise InvalidUtteranceError(f"utterance {i}: {err}") from None
            except KeyError:
                raise InvalidUtteranceError(f"utterance {i}: no 'role'") from None
        return prepared

    def _check_features(self, ids: list[int], features: Mapping[str, Any] | None) -> dict[str, Any]:
        if features is not None and not isinstance(features, Mapping):
            raise InvalidUtteranceError("'features' must be an object of feature name -> values")
        features = dict(features or {})
        extra = sorted(set(features) - set(self.trained))
        if extra:
            trained = ", ".join(self.trained) or "none"
            raise InvalidUtteranceError(
                f"this model was not trained with the feature(s) {', '.join(map(repr, extra))} "
                f"(it was trained with: {trained}); leave them out"
            )
        missing = [name for name in self.required if name not in features]
        if missing:
            raise InvalidUtteranceError(
                f"this model needs the per-utterance features {', '.join(self.required)}; "
                f"missing: {', '.join(missing)}"
            )
        for name in (FEATURE_TERM_FREQUENCY, FEATURE_POS):
            if name in features:
                values = features[name]
                if not isinstance(values, list) or len(values) != len(ids):
                    raise InvalidUtteranceError(
                        f"feature {name!r} must be a list with one value per token id"
                    )
                if not all(_is_number(v) and math.isfinite(v) for v in values):
                    raise InvalidUtteranceError(f"feature {name!r} must hold finite numbers")
        if FEATURE_TERM_FREQUENCY in features:
            features[FEATURE_TERM_FREQUENCY] = [float(v) for v in features[FEATURE_TERM_FREQUENCY]]
            if not all(0.0 <= v <= 1.0 for v in features[FEATURE_TERM_FREQUENCY]):
                raise InvalidUtteranceError(
                    "feature 'tf' must hold scaled term frequencies in [0, 1] (the range it was trained on)"
                )
        if FEATURE_POS in features:
            limit = self.pos_vocab_size
            if not all(float(v).is_integer() and 0 <= v < limit for v in features[FEATURE_POS]):
                raise InvalidUtteranceError(f"feature 'pos' must hold integer tag ids in 0..{limit - 1}")
            features[FEATURE_POS] = [int(v) for v in features[FEATURE_POS]]
        if FEATURE_SENTIMENT_SCORE in features:
            score = features[FEATURE_SENTIMENT_SCORE]
            if not _is_number(score) or not math.isfinite(score) or not 0.0 <= score <= 1.0:
                raise InvalidUtteranceError(
                    "feature 'sentiment_score' must be a finite number in [0, 1] (a SnowNLP probability)"
                )
            features[FEATURE_SENTIMENT_SCORE] = float(score)
        return features


def _is_int(value: Any) -> bool:
    # bool is an int subclass in Python: true must not pass as id 1.
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)
