"""Handoff decisions for live conversations: :class:`HandoffPredictor`.

The predictor keeps one model state per conversation and feeds each new utterance to the
model's ``stream_step`` alone, so a causal model does constant work per utterance instead of
re-encoding the dialogue. Only causal :class:`~mhch.models.base.StreamingModel` models can be
served; any other model is refused when the predictor is built.

Where the pieces live:
  mhch.serving.conversations  the live store (per-conversation state, LRU eviction, idle expiry)
  mhch.serving.inputs         checking and preparing request utterances
  mhch.serving.batch          whole dialogues offline (predict_dialogues) and `mhch predict`
                              files (predict_file), for any model, causal or not
  mhch.serving.decisions      UtteranceDecision, what every path returns per utterance
  mhch.serving.errors         the errors, one HTTP status each

A conversation takes at most ``max_utterances`` utterances (never more than the model's own
utterance limit, e.g. RSSN's 50 slots).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from mhch.data.batching import Truncation, collate
from mhch.data.schema import (
    FEATURE_POS,
    FEATURE_SENTIMENT_SCORE,
    FEATURE_TERM_FREQUENCY,
    Dialogue,
    Role,
    Utterance,
)
from mhch.models.base import MHCHModel, StreamingModel, is_streaming
from mhch.serving.batch import predict_dialogues, predict_file
from mhch.serving.conversations import ConversationSnapshot, ConversationStore, PredictorStats
from mhch.serving.decisions import UtteranceDecision, decisions_from_output
from mhch.serving.errors import (
    ConversationLimitError,
    InvalidUtteranceError,
    NotServableError,
    PredictorError,
    UnknownConversationError,
)
from mhch.serving.inputs import UtteranceChecker

if TYPE_CHECKING:
    from mhch.training.rundir import LoadedRun

# Names that callers import from here (this module held all of them before the split).
__all__ = [
    "DEFAULT_MAX_UTTERANCES",
    "ConversationLimitError",
    "ConversationSnapshot",
    "HandoffPredictor",
    "InvalidUtteranceError",
    "NotServableError",
    "PredictorError",
    "PredictorStats",
    "UnknownConversationError",
    "UtteranceDecision",
    "predict_dialogues",
    "predict_file",
]

DEFAULT_MAX_UTTERANCES = 1000  # per conversation, for models without their own limit


class HandoffPredictor:
    """Streaming handoff decisions for many conversations; thread-safe (one lock)."""

    def __init__(
        self,
        run: LoadedRun | str | Path,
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
        described = self.model.describe()
        self.mode: str | None = described["mode"]
        self.preset: str | None = described.get("preset")  # CEM models only
        self._stream: StreamingModel = self._check_servable()  # self.model, typed as streaming
        self.model.eval()
        self.threshold = float(run.threshold if threshold is None else threshold)
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold must be in [0, 1], got {self.threshold}")
        self.truncation: Truncation = self.model.truncation  # how every batch for this model is collated
        self._inputs = UtteranceChecker(run.vocab, run.data_info)
        self.vocab = self._inputs.vocab
        self.vocab_size = self._inputs.vocab_size
        model_limit = self.truncation.max_utterances
        limit = max_utterances or model_limit or DEFAULT_MAX_UTTERANCES
        self.max_utterances = min(limit, model_limit) if model_limit else limit
        self._lock = threading.RLock()
        self._conversations = ConversationStore(max_conversations, float(idle_seconds), clock)
        self.stats: PredictorStats = self._conversations.stats

    @property
    def max_conversations(self) -> int:
        return self._conversations.max_conversations

    @property
    def idle_seconds(self) -> float:
        return self._conversations.idle_seconds

    def _check_servable(self) -> StreamingModel:
        """The model as a StreamingModel, or NotServableError saying why it cannot be served live."""
        mode = f" (mode {self.mode!r})" if self.mode else ""
        if not self.model.is_causal:
            raise NotServableError(
                f"model {self.model_name!r}{mode} is not causal: its decision at utterance t uses "
                "utterances after t, which do not exist yet in a live chat. Train it with "
                "--param mode=causal (where the model has one) to serve it."
            )
        if not is_streaming(self.model):
            raise NotServableError(
                f"model {self.model_name!r}{mode} has no streaming support: "
                f"{type(self.model).__name__} does not implement init_stream / stream_step"
            )
        try:  # a streaming model may still refuse this configuration
            self.model.init_stream()
        except NotImplementedError as err:
            raise NotServableError(
                f"model {self.model_name!r}{mode} has no streaming support: {err}"
            ) from None
        return self.model

    def warm_up(self) -> None:
        """Load lazy resources (jieba dictionaries, SnowNLP models, torch kernels) now, so
        the first live request is not the slow one. Keeps no state."""
        if self.vocab is not None:
            utterances = [self.make_utterance(Role.CUSTOMER, text=t) for t in ("你好，在吗", "hello")]
        else:
            neutral = {FEATURE_TERM_FREQUENCY: [0.0], FEATURE_POS: [0], FEATURE_SENTIMENT_SCORE: 0.5}
            features = {name: neutral[name] for name in self._inputs.required}
            utterances = [self.make_utterance(Role.CUSTOMER, token_ids=[1], features=features)]
        with self._lock, torch.no_grad():
            state = self._stream.init_stream()
            for utterance in utterances:
                _, state = self._stream.stream_step(
                    state, collate([Dialogue("warm-up", [utterance])], self.truncation)
                )

    def make_utterance(
        self,
        role: Role | str,
        text: str | None = None,
        token_ids: Sequence[int] | None = None,
        features: Mapping[str, Any] | None = None,
    ) -> Utterance:
        """Check one input utterance against what the model was trained on and prepare it."""
        return self._inputs.make_utterance(role, text, token_ids, features)

    # ---- streaming ---------------------------------------------------------------------------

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
            now, conversation = self._conversations.lookup(conversation_id)
            index = 0 if conversation is None else len(conversation.decisions)
            if index >= self.max_utterances:
                raise ConversationLimitError(
                    f"conversation {conversation_id!r} already has {index} utterances, the most this "
                    f"service keeps for model {self.model_name!r}"
                )
            # Checked before any state changes: a bad utterance leaves the conversation as it was.
            utterance = self.make_utterance(role, text, token_ids, features)
            state = self._stream.init_stream() if conversation is None else conversation.state
            batch = collate([Dialogue(conversation_id, [utterance])], self.truncation)
            with torch.no_grad():
                try:
                    output, state = self._stream.stream_step(state, batch)
                except NotImplementedError as err:
                    raise NotServableError(f"model {self.model_name!r} cannot stream: {err}") from None
            decision = decisions_from_output(output, 0, 1, [utterance.role], self.threshold, index)[0]
            self._conversations.record(conversation_id, conversation, state, decision, now)
            return decision

    def get(self, conversation_id: str) -> ConversationSnapshot:
        with self._lock:
            return self._conversations.snapshot(conversation_id)

    def delete(self, conversation_id: str) -> None:
        with self._lock:
            self._conversations.delete(conversation_id)

    def conversation_count(self) -> int:
        with self._lock:
            return self._conversations.count()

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
        prepared = self._inputs.make_dialogue(utterances)
        with self._lock:
            return predict_dialogues(
                self.model, [Dialogue("dialogue", prepared)], self.truncation, self.threshold
            )[0]

    def describe(self) -> dict[str, Any]:
        return {
            "model": self.model_name,
            "mode": self.mode,
            "preset": self.preset,
            "causal": bool(self.model.is_causal),
            "threshold": self.threshold,
            "raw_text": self.vocab is not None,
            "vocab_size": self.vocab_size,
            "required_features": list(self._inputs.required),
            "max_utterances": self.max_utterances,
            "max_conversations": self.max_conversations,
            "idle_seconds": self.idle_seconds,
            "truncation": {
                "max_utterances": self.truncation.max_utterances,
                "max_tokens": self.truncation.max_tokens,
            },
        }
