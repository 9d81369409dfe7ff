"""Handoff decisions for live conversations (streaming) and for whole dialogues (batch).

:class:`HandoffPredictor` keeps one model state per conversation and feeds each new
utterance to the model's ``stream_step`` alone, so a causal model does constant work per
utterance instead of re-encoding the dialogue. Only causal models can stream; a faithful
(future-leaking) model is refused when the predictor is built.

Conversation state is bounded: at most ``max_conversations`` are kept (the least recently
active one is dropped to make room), a conversation idle for ``idle_seconds`` is dropped,
and a conversation takes at most ``max_utterances`` utterances (never more than the
model's own utterance limit, e.g. RSSN's 50 slots).

:func:`predict_dialogues` is the offline path (any model, causal or not); for a causal model
its outputs equal the streamed ones utterance by utterance.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from mhch.data.batching import Truncation, collate, iterate_batches
from mhch.data.schema import (
    FEATURE_POS,
    FEATURE_SENTIMENT_SCORE,
    FEATURE_TERM_FREQUENCY,
    Dialogue,
    Role,
    Utterance,
)
from mhch.models.base import MHCHModel, ModelOutput

DEFAULT_MAX_UTTERANCES = 1000  # per conversation, for models without their own limit


class PredictorError(ValueError):
    """Base of the predictor's input and state errors (each maps to one HTTP status)."""


class NotServableError(PredictorError):
    """The model cannot make live decisions (not causal, or no streaming support)."""


class UnknownConversationError(PredictorError):
    """No state for this conversation id (never seen, deleted, evicted or expired)."""


class ConversationLimitError(PredictorError):
    """The conversation (or dialogue) already holds as many utterances as allowed."""


class InvalidUtteranceError(PredictorError):
    """The utterance cannot be given to this model (wrong kind of input, bad ids, ...)."""


@dataclass(frozen=True)
class UtteranceDecision:
    index: int
    role: Role
    probability: float  # p(transferable)
    transfer: bool  # probability > threshold
    threshold: float
    user_state: list[float] | None = None  # CEM models: extras["user_state"] at this utterance

    def to_dict(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "role": self.role.value,
            "transfer_probability": self.probability,
            "transfer": self.transfer,
            "threshold": self.threshold,
            "user_state": self.user_state,
        }


@dataclass(frozen=True)
class ConversationSnapshot:
    conversation_id: str
    decisions: list[UtteranceDecision]
    idle_seconds: float


@dataclass
class _Conversation:
    state: Any
    last_seen: float
    decisions: list[UtteranceDecision] = field(default_factory=list)


@dataclass
class PredictorStats:
    evicted: int = 0  # dropped to make room (LRU)
    expired: int = 0  # dropped after idle_seconds
    utterances: int = 0  # streamed utterances scored


def _decisions_from_output(
    output: ModelOutput, b: int, n: int, roles: Sequence[Role], threshold: float, first_index: int = 0
) -> list[UtteranceDecision]:
    probs = output.transfer_probability[b, :n].detach().double().cpu().tolist()
    user_state = output.extras.get("user_state")
    states = None if user_state is None else user_state[b, :n].detach().double().cpu().tolist()
    return [
        UtteranceDecision(
            index=first_index + t,
            role=roles[t],
            probability=p,
            transfer=p > threshold,
            threshold=threshold,
            user_state=None if states is None else [float(v) for v in states[t]],
        )
        for t, p in enumerate(probs)
    ]


def predict_dialogues(
    model: MHCHModel,
    dialogues: Sequence[Dialogue],
    truncation: Truncation,
    threshold: float,
    batch_size: int = 32,
) -> list[list[UtteranceDecision]]:
    """Batch decisions per dialogue, for the utterances the model sees (a dialogue longer
    than ``truncation.max_utterances`` is scored on its first utterances only)."""
    out: list[list[UtteranceDecision]] = []
    if not dialogues:
        return out
    model.eval()
    with torch.no_grad():
        start = 0
        for batch in iterate_batches(dialogues, batch_size, truncation):
            output = model(batch)
            for b, n in enumerate(batch.dialogue_lengths.tolist()):
                roles = [u.role for u in dialogues[start + b].utterances[:n]]
                out.append(_decisions_from_output(output, b, n, roles, threshold))
            start += batch.batch_size
    return out


def _model_setting(run: Any, name: str) -> Any:
    """A model hyperparameter such as ``mode`` or ``preset``, looked up in the model's config
    and, for wrappers like CEM, in its backbone's parameters."""
    config = getattr(run, "model_config", None)
    value = getattr(config, name, None)
    if value is None:
        value = run.config.model_params.get(name)
    if value is None:
        backbone = getattr(config, "backbone", None) or run.config.model_params.get("backbone") or {}
        value = backbone.get(name) if isinstance(backbone, dict) else None
    return value


class HandoffPredictor:
    """Streaming handoff decisions for many conversations; thread-safe (one lock)."""

    def __init__(
        self,
        run: Any,
        threshold: float | None = None,
        max_conversations: int = 10000,
        idle_seconds: float = 3600.0,
        max_utterances: int | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``run``: a run directory or a ``mhch.training.rundir.LoadedRun``. ``threshold``
        overrides the run's own (RUN/threshold.json, else the config's)."""
        if isinstance(run, str | Path):
            from mhch.training.rundir import load_run

            run = load_run(Path(run))
        if max_conversations < 1:
            raise ValueError(f"max_conversations must be >= 1, got {max_conversations}")
        if not idle_seconds > 0:
            raise ValueError(f"idle_seconds must be > 0, got {idle_seconds}")
        if max_utterances is not None and max_utterances < 1:
            raise ValueError(f"max_utterances must be >= 1, got {max_utterances}")
        self.run = run
        self.model: MHCHModel = run.model
        self.model_name: str = run.config.model
        self.mode = _model_setting(run, "mode")
        self.preset = _model_setting(run, "preset")
        self._check_servable()
        self.model.eval()
        self.threshold = float(run.threshold if threshold is None else threshold)
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold must be in [0, 1], got {self.threshold}")
        self.truncation: Truncation = run.truncation
        self.vocab = run.vocab
        self.vocab_size = int(run.data_info.vocab_size)
        self.max_conversations = max_conversations
        self.idle_seconds = float(idle_seconds)
        model_limit = self.truncation.max_utterances
        limit = max_utterances or model_limit or DEFAULT_MAX_UTTERANCES
        self.max_utterances = min(limit, model_limit) if model_limit else limit
        self._required = [
            name
            for name, flag in (
                (FEATURE_TERM_FREQUENCY, run.data_info.has_term_frequency),
                (FEATURE_POS, run.data_info.has_pos),
                (FEATURE_SENTIMENT_SCORE, run.data_info.has_sentiment_score),
            )
            if flag
        ]
        self._clock = clock
        self._lock = threading.RLock()
        self._conversations: OrderedDict[str, _Conversation] = OrderedDict()
        self.stats = PredictorStats()

    def _check_servable(self) -> None:
        mode = f" (mode {self.mode!r})" if self.mode else ""
        if not getattr(self.model, "is_causal", False):
            raise NotServableError(
                f"model {self.model_name!r}{mode} is not causal: its decision at utterance t uses "
                "utterances after t, which do not exist yet in a live chat. Train it with "
                "--param mode=causal (where the model has one) to serve it."
            )
        try:
            self.model.init_stream()
        except (NotImplementedError, AttributeError) as err:
            raise NotServableError(
                f"model {self.model_name!r}{mode} has no streaming support: {err}"
            ) from None

    def warm_up(self) -> None:
        """Load lazy resources (jieba dictionaries, SnowNLP models, torch kernels) now, so
        the first live request is not the slow one. Keeps no state."""
        if self.vocab is not None:
            utterances = [self.make_utterance(Role.CUSTOMER, text=t) for t in ("你好，在吗", "hello")]
        else:
            neutral = {FEATURE_TERM_FREQUENCY: [0.0], FEATURE_POS: [0], FEATURE_SENTIMENT_SCORE: 0.5}
            features = {name: neutral[name] for name in self._required}
            utterances = [self.make_utterance(Role.CUSTOMER, token_ids=[1], features=features)]
        with self._lock, torch.no_grad():
            state = self.model.init_stream()
            for utterance in utterances:
                _, state = self.model.stream_step(
                    state, collate([Dialogue("warm-up", [utterance])], self.truncation)
                )

    # ---- input -------------------------------------------------------------------------------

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
            if text is None:
                raise InvalidUtteranceError("this model was trained on raw text: send 'text'")
            if token_ids is not None or features:
                raise InvalidUtteranceError(
                    "this model was trained on raw text: send 'text' only (token ids and features "
                    "are computed from it)"
                )
            from mhch.text.prepare import prepare_utterance

            return prepare_utterance(Utterance(role=role, text=text), self.vocab)
        if token_ids is None:
            raise InvalidUtteranceError(
                "this model was trained on token ids and has no vocabulary for text: send 'token_ids'"
            )
        ids = [int(i) for i in token_ids]
        bad = [i for i in ids if not 0 <= i < self.vocab_size]
        if bad:
            raise InvalidUtteranceError(
                f"token id {bad[0]} is outside the model's vocabulary of {self.vocab_size} ids"
            )
        return Utterance(role=role, token_ids=ids, text=text, features=self._check_features(ids, features))

    def _check_features(self, ids: list[int], features: Mapping[str, Any] | None) -> dict[str, Any]:
        features = dict(features or {})
        missing = [name for name in self._required if name not in features]
        if missing:
            raise InvalidUtteranceError(
                f"this model needs the per-utterance features {', '.join(self._required)}; "
                f"missing: {', '.join(missing)}"
            )
        for name in (FEATURE_TERM_FREQUENCY, FEATURE_POS):
            if name in features:
                values = features[name]
                if not isinstance(values, list) or len(values) != len(ids):
                    raise InvalidUtteranceError(
                        f"feature {name!r} must be a list with one value per token id"
                    )
                if not all(isinstance(v, int | float) and math.isfinite(v) for v in values):
                    raise InvalidUtteranceError(f"feature {name!r} must hold finite numbers")
        if FEATURE_POS in features:
            limit = int(self.run.data_info.pos_vocab_size)
            if not all(float(v).is_integer() and 0 <= v < limit for v in features[FEATURE_POS]):
                raise InvalidUtteranceError(f"feature 'pos' must hold integer tag ids in 0..{limit - 1}")
        if FEATURE_SENTIMENT_SCORE in features:
            score = features[FEATURE_SENTIMENT_SCORE]
            if not isinstance(score, int | float) or not math.isfinite(score):
                raise InvalidUtteranceError("feature 'sentiment_score' must be a finite number")
        return features

    # ---- streaming ---------------------------------------------------------------------------

    def _expire(self, now: float) -> None:
        # The dict is kept in order of last activity, so expired entries are at the front.
        while self._conversations:
            oldest_id, oldest = next(iter(self._conversations.items()))
            if now - oldest.last_seen < self.idle_seconds:
                break
            del self._conversations[oldest_id]
            self.stats.expired += 1

    def add_utterance(
        self,
        conversation_id: str,
        role: Role | str,
        text: str | None = None,
        token_ids: Sequence[int] | None = None,
        features: Mapping[str, Any] | None = None,
    ) -> UtteranceDecision:
        """Score the next utterance of a conversation (created on its first utterance)."""
        with self._lock:
            now = self._clock()
            self._expire(now)
            conversation = self._conversations.get(conversation_id)
            index = 0 if conversation is None else len(conversation.decisions)
            if index >= self.max_utterances:
                raise ConversationLimitError(
                    f"conversation {conversation_id!r} already has {index} utterances, the most this "
                    f"service keeps for model {self.model_name!r}"
                )
            utterance = self.make_utterance(role, text, token_ids, features)
            state = self.model.init_stream() if conversation is None else conversation.state
            batch = collate([Dialogue(conversation_id, [utterance])], self.truncation)
            with torch.no_grad():
                try:
                    output, state = self.model.stream_step(state, batch)
                except NotImplementedError as err:
                    raise NotServableError(f"model {self.model_name!r} cannot stream: {err}") from None
            decision = _decisions_from_output(output, 0, 1, [utterance.role], self.threshold, index)[0]
            if conversation is None:
                while len(self._conversations) >= self.max_conversations:
                    self._conversations.popitem(last=False)
                    self.stats.evicted += 1
                conversation = _Conversation(state=state, last_seen=now)
                self._conversations[conversation_id] = conversation
            conversation.state = state
            conversation.last_seen = now
            conversation.decisions.append(decision)
            self._conversations.move_to_end(conversation_id)
            self.stats.utterances += 1
            return decision

    def get(self, conversation_id: str) -> ConversationSnapshot:
        with self._lock:
            now = self._clock()
            self._expire(now)
            conversation = self._conversations.get(conversation_id)
            if conversation is None:
                raise UnknownConversationError(
                    f"no conversation {conversation_id!r} (never seen, or expired)"
                )
            return ConversationSnapshot(
                conversation_id, list(conversation.decisions), now - conversation.last_seen
            )

    def delete(self, conversation_id: str) -> None:
        with self._lock:
            self._expire(self._clock())
            if self._conversations.pop(conversation_id, None) is None:
                raise UnknownConversationError(
                    f"no conversation {conversation_id!r} (never seen, or expired)"
                )

    def conversation_count(self) -> int:
        with self._lock:
            self._expire(self._clock())
            return len(self._conversations)

    # ---- whole dialogues ---------------------------------------------------------------------

    def score_dialogue(self, utterances: Sequence[Mapping[str, Any]]) -> list[UtteranceDecision]:
        """Decisions for every utterance of one dialogue in one batch pass (no state kept).
        Each item has ``role`` and ``text`` or ``token_ids`` (and optional ``features``)."""
        if not utterances:
            raise InvalidUtteranceError("a dialogue needs at least one utterance")
        if len(utterances) > self.max_utterances:
            raise ConversationLimitError(
                f"the dialogue has {len(utterances)} utterances; model {self.model_name!r} is served for "
                f"at most {self.max_utterances}"
            )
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
        with self._lock:
            return predict_dialogues(
                self.model, [Dialogue("dialogue", prepared)], self.truncation, self.threshold
            )[0]

    def describe(self) -> dict[str, Any]:
        return {
            "model": self.model_name,
            "mode": self.mode,
            "preset": self.preset,
            "causal": bool(getattr(self.model, "is_causal", False)),
            "threshold": self.threshold,
            "raw_text": self.vocab is not None,
            "vocab_size": self.vocab_size,
            "required_features": list(self._required),
            "max_utterances": self.max_utterances,
            "max_conversations": self.max_conversations,
            "idle_seconds": self.idle_seconds,
            "truncation": {
                "max_utterances": self.truncation.max_utterances,
                "max_tokens": self.truncation.max_tokens,
            },
        }


# ---- files ------------------------------------------------------------------------------------


def predict_file(
    run: Any, input_path: Path, out_path: Path, threshold: float | None = None, batch_size: int = 32
) -> tuple[int, int]:
    """``mhch predict``: read dialogues (raw RSSN JSON/JSONL or mhch JSONL), write one JSON
    line per utterance atomically. Utterances past the model's utterance limit get
    ``"scored": false`` and null outputs. Returns (rows written, rows scored)."""
    from mhch.data.registry import load_dataset

    if isinstance(run, str | Path):
        from mhch.training.rundir import load_run

        run = load_run(Path(run))
    threshold = float(run.threshold if threshold is None else threshold)
    dialogues = list(load_dataset(Path(input_path)).parts["all"])
    if run.vocab is not None:
        from mhch.text.prepare import apply_text

        dialogues = apply_text(dialogues, run.vocab)
    elif any(u.token_ids is None for d in dialogues for u in d.utterances):
        raise ValueError(
            f"{input_path}: has utterances without token ids, but run {run.config.model!r} was trained on "
            "token ids (no vocabulary to tokenise text with)"
        )
    decisions = predict_dialogues(run.model, dialogues, run.truncation, threshold, batch_size)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out_path.name}.", suffix=".tmp", dir=out_path.parent)
    rows = scored = 0
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            for dialogue, scored_part in zip(dialogues, decisions, strict=True):
                for i, utterance in enumerate(dialogue.utterances):
                    row: dict[str, Any] = {"dialogue_id": dialogue.id, "scored": i < len(scored_part)}
                    if i < len(scored_part):
                        row.update(scored_part[i].to_dict())
                        scored += 1
                    else:
                        row.update(
                            index=i, role=utterance.role.value, transfer_probability=None, transfer=None,
                            threshold=threshold, user_state=None,
                        )  # fmt: skip
                    row["label"] = None if utterance.label is None else utterance.label.name.lower()
                    handle.write(json.dumps(row, ensure_ascii=False) + "\n")
                    rows += 1
        os.replace(tmp, out_path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return rows, scored
