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

Long conversations: up to the model's slot count N (DAMI 30, RSSN 50) each utterance is one
stream step; from utterance N+1 on, the decision is the model's output at the last position
of the last N utterances run alone (docs/design/general.md D1, the rule the offline path
follows too), so a conversation keeps its last N prepared utterances. A conversation takes at
most ``max_utterances`` utterances (default 1000): a memory guard, not the model's slot count.

Batching and locking: preparing input (tokenising, SnowNLP, checking values) is done by the
caller before the utterance is queued, optionally under a hard time budget
(mhch.serving.budget), so one slow text never holds up other conversations' model steps. The
queued utterances are scored by one model thread (mhch.serving.stepper): those of concurrent
conversations that arrive while a step runs go into the next step together, through the
model's ``stream_step_many`` where it has one (row b equals ``stream_step`` of conversation b
alone up to float rounding, tested per model), each conversation at most once per step and
in the order its utterances were submitted. Every utterance gets its own answer: a bad one
fails alone. The conversation store has its own short lock, so counting conversations
(``/health``) never waits on a model; the model lock is held for lookup, model step and
recording, and by ``/score`` and deletions.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import torch

from mhch.data.batching import Truncation, collate
from mhch.data.schema import (
    Dialogue,
    Role,
    Utterance,
)
from mhch.models.base import BatchStreamingModel, MHCHModel, StreamingModel, is_batch_streaming, is_streaming
from mhch.serving.batch import encode_each, predict_dialogues, predict_file, window_output, window_size
from mhch.serving.budget import BudgetExceeded, run_within
from mhch.serving.conversations import (
    ConversationSnapshot,
    ConversationStore,
    DroppedConversation,
    LiveConversation,
    PredictorStats,
    describe_drop,
)
from mhch.serving.decisions import UtteranceDecision, decisions_at_last
from mhch.serving.errors import (
    BudgetError,
    ConversationGoneError,
    ConversationLimitError,
    InvalidUtteranceError,
    ModelOutputError,
    NotServableError,
    PredictorError,
    UnknownConversationError,
)
from mhch.serving.inputs import UtteranceChecker
from mhch.serving.stepper import DEFAULT_BATCH_WAIT_MS, DEFAULT_MAX_BATCH, Stepper
from mhch.serving.stepper import Job as _Job
from mhch.serving.warmup import UNKNOWN_TOKEN, neutral_features, warm_stream_kernels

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

# Per conversation: bounds a conversation's memory (its decisions); not tied to the model's slot
# count, past which decisions are windowed (docs/design/general.md D1).
DEFAULT_MAX_UTTERANCES = 1000
T = TypeVar("T")


@dataclass(frozen=True)
class StreamedDecision(UtteranceDecision):
    """A streamed utterance's decision, plus what happened to an earlier conversation of the
    same id if this utterance started it again: ``"evicted"`` or ``"expired"`` (else None)."""

    restarted: str | None = None
    restart_detail: str | None = None


@dataclass(frozen=True)
class _WindowEncodings:
    """The state of a conversation past the slot count: its window's utterance encodings
    (``MHCHModel.encode_utterances``), so that each later window encodes only its new utterance."""

    rows: torch.Tensor  # [N, d], the last N utterances in order


@dataclass(frozen=True)
class _Row:
    """A queued utterance once its conversation is looked up and the request checked."""

    job: _Job
    now: float
    conversation: LiveConversation | None
    dropped: DroppedConversation | None
    index: int
    recent: tuple[Utterance, ...]  # the conversation's kept utterances and this one
    windowed: bool  # index >= N: scored on a window (docs/design/general.md D1)


_Step = Callable[[list[_Row]], list[tuple[UtteranceDecision, Any]]]  # a group of rows -> (decision, state)


def _check_finite(decisions: Sequence[UtteranceDecision], model_name: str) -> None:
    """A non-finite probability or user state is a failed request, never a 200 answer."""
    for d in decisions:
        if not d.is_finite():
            raise ModelOutputError(
                f"model {model_name!r} gave a non-finite output for utterance {d.index} "
                f"(transfer probability {d.probability}); nothing was recorded"
            )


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
        max_batch: int = DEFAULT_MAX_BATCH,
        batch_wait_ms: float = DEFAULT_BATCH_WAIT_MS,
        limit_hint: str = "the most this service keeps per conversation (--max-utterances {n})",
    ) -> None:
        """``run``: a run directory or a ``mhch.training.rundir.LoadedRun``. ``threshold``
        overrides the run's own (RUN/threshold.json, else the config's). ``max_batch``: the most
        concurrent conversations' utterances scored in one model step (1: one at a time);
        ``batch_wait_ms``: how long a step that is not full waits for more (0: none).
        ``limit_hint``: what a conversation that reaches ``max_utterances`` is told of it (``{n}``
        the limit): the service's option, or the Python API's argument."""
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
        self._batched: BatchStreamingModel | None = self.model if is_batch_streaming(self.model) else None
        self.model.eval()
        self.threshold = float(run.threshold if threshold is None else threshold)
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold must be in [0, 1], got {self.threshold}")
        self.truncation: Truncation = self.model.truncation  # how every batch for this model is collated
        self._inputs = UtteranceChecker(run.vocab, run.data_info, self.model.input_features())
        self.vocab = self._inputs.vocab
        self.vocab_size = self._inputs.vocab_size
        self.max_utterances = max_utterances or DEFAULT_MAX_UTTERANCES
        self._limit_hint = limit_hint
        # N of docs/design/general.md D1 (None: the model has no slot count, nothing to window).
        self.window: int | None = window_size(self.model, self.truncation)
        self._without_encodings = False  # set once the model says it has no utterance encodings
        self._warm = False  # warm_up() done: lazy text resources are loaded
        self._lock = threading.RLock()  # the model lock: model steps and their store updates
        self._conversations = ConversationStore(max_conversations, float(idle_seconds), clock)
        self.stats: PredictorStats = self._conversations.stats
        self._stepper = Stepper(self._run_jobs, max_batch, batch_wait_ms / 1000.0)

    @property
    def max_batch(self) -> int:
        return self._stepper.max_batch

    @property
    def batch_wait_ms(self) -> float:
        return self._stepper.wait_seconds * 1000.0

    @property
    def model_steps(self) -> int:
        """Model steps run for streamed utterances so far."""
        return self._stepper.steps

    @property
    def mean_batch(self) -> float | None:
        """Utterances per model step so far (None before the first)."""
        steps = self._stepper.steps
        return self._stepper.jobs / steps if steps else None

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
                "mode=causal (where the model has one: `--param mode=causal`, or "
                'model_params={"mode": "causal"} from Python) to serve it.'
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
        """Load lazy resources (jieba dictionaries, SnowNLP models, torch kernels for every
        utterance length: mhch.serving.warmup) now, so the first live request is not the slow
        one. Keeps no state."""
        if self.vocab is not None:
            utterances = [self.make_utterance(Role.CUSTOMER, text=t) for t in ("你好，在吗", "hello")]
        else:
            features = neutral_features(self._inputs.required, 1)
            utterances = [self.make_utterance(Role.CUSTOMER, token_ids=[UNKNOWN_TOKEN], features=features)]
        self._warm = True
        with self._lock, torch.no_grad():
            state = self._stream.init_stream()
            for utterance in utterances:
                _, state = self._stream.stream_step(
                    state, collate([Dialogue("warm-up", [utterance])], self.truncation)
                )
            if self._batched is not None:  # the batched step's kernels too
                pair = collate([Dialogue(f"warm-up-{i}", utterances[:1]) for i in range(2)], self.truncation)
                self._batched.stream_step_many([self._stream.init_stream()] * 2, pair)
            # every utterance length once: the LSTM kernel compiles a primitive per length
            warm_stream_kernels(self._stream, self.truncation, self._inputs.required)

    def make_utterance(
        self,
        role: Role | str,
        text: str | None = None,
        token_ids: Sequence[int] | None = None,
        features: Mapping[str, Any] | None = None,
    ) -> Utterance:
        """Check one input utterance against what the model was trained on and prepare it."""
        return self._inputs.make_utterance(role, text, token_ids, features)

    def _prepare(self, work: Callable[[], T], budget_seconds: float | None) -> T:
        """Input preparation, outside the model lock; stopped after ``budget_seconds``."""
        if budget_seconds is None:
            return work()
        if not self._warm:  # loading jieba/SnowNLP takes seconds: not on a request's budget
            self.warm_up()
        try:
            return run_within(budget_seconds, work)[0]
        except BudgetExceeded:
            raise BudgetError(
                f"preparing the text of this request took more than {budget_seconds:g} s, the "
                "service's limit; send shorter or fewer utterances"
            ) from None

    # ---- streaming ---------------------------------------------------------------------------

    def add_utterance(
        self,
        conversation_id: str,
        role: Role | str,
        text: str | None = None,
        token_ids: Sequence[int] | None = None,
        features: Mapping[str, Any] | None = None,
        expected_index: int | None = None,
        budget_seconds: float | None = None,
    ) -> StreamedDecision:
        """Score the next utterance of a conversation (created on its first utterance).

        ``expected_index``: the index the caller believes this utterance gets; if the service
        holds a different number of utterances for the conversation (evicted, expired, server
        restarted), nothing happens and :class:`ConversationGoneError` says why.
        A bad utterance or a non-finite model output leaves the conversation as it was.
        ``budget_seconds`` bounds the preparation of ``text`` (token ids need no budget)."""
        utterance = self.prepare(role, text, token_ids, features, budget_seconds)
        return self.submit(conversation_id, utterance, expected_index).result()

    def prepare(
        self,
        role: Role | str,
        text: str | None = None,
        token_ids: Sequence[int] | None = None,
        features: Mapping[str, Any] | None = None,
        budget_seconds: float | None = None,
    ) -> Utterance:
        """:meth:`make_utterance`, stopped after ``budget_seconds`` (:class:`BudgetError`)
        when there is text to prepare (token ids need no budget)."""
        if text is None:
            return self.make_utterance(role, text, token_ids, features)
        return self._prepare(lambda: self.make_utterance(role, text, token_ids, features), budget_seconds)

    def submit(
        self, conversation_id: str, utterance: Utterance, expected_index: int | None = None
    ) -> Future[StreamedDecision]:
        """Queue a prepared utterance (:meth:`make_utterance`) of a conversation for the next
        model step; the future holds its decision or the error for this utterance alone.
        Utterances of one conversation are scored in the order they were submitted."""
        future: Future[StreamedDecision] = Future()
        self._stepper.submit(_Job(conversation_id, utterance, expected_index, future))
        return future

    def _run_jobs(self, jobs: list[_Job]) -> None:
        """One model step for ``jobs`` (distinct conversations, each once): the stepper's work.
        Every job's future gets its own decision or error; one job's failure is no other's."""
        done: list[tuple[_Job, StreamedDecision | BaseException]] = []
        with self._lock:
            rows: list[_Row] = []
            for job in jobs:
                try:
                    rows.append(self._begin(job))
                except Exception as err:
                    done.append((job, err))
            windowed = [r for r in rows if r.windowed]
            streamed = [r for r in rows if not r.windowed]
            for group, step in ((windowed, self._windowed_steps), (streamed, self._stream_steps)):
                for row, result in zip(group, self._steps(step, group), strict=True):
                    done.append((row.job, self._finish(row, result)))
        for job, answer in done:
            if isinstance(answer, BaseException):
                job.future.set_exception(answer)
            else:
                job.future.set_result(answer)

    @staticmethod
    def _steps(step: _Step, rows: list[_Row]) -> list[tuple[UtteranceDecision, Any] | BaseException]:
        """``step(rows)``; if that fails, each row alone, so that a failure stays with its row."""
        if not rows:
            return []
        results: list[tuple[UtteranceDecision, Any] | BaseException] = []
        try:
            results.extend(step(rows))
            return results
        except Exception as err:
            if len(rows) == 1:
                return [err]
        for row in rows:
            try:
                results.extend(step([row]))
            except Exception as err:
                results.append(err)
        return results

    def _begin(self, job: _Job) -> _Row:
        """Look the conversation up and check the job against it (nothing is recorded)."""
        cid = job.conversation_id
        now, conversation, dropped = self._conversations.lookup(cid)
        index = 0 if conversation is None else len(conversation.decisions)
        if job.expected_index is not None and job.expected_index != index:
            why = (
                describe_drop(self._conversations, dropped)
                if dropped is not None and conversation is None
                else "the service does not know it (never seen, deleted, or the server restarted)"
                if conversation is None
                else "the service holds a different history"
            )
            if conversation is None:  # the service has nothing: resending from the start works
                advice = "send the conversation again from its first utterance (expected_index 0)"
            elif job.expected_index > index:
                advice = (
                    f"send its utterances from index {index} on, or DELETE the conversation and send it "
                    "again from the start"
                )
            else:  # the client is behind (a retry that already landed, or another writer)
                advice = (
                    f"the utterance at index {job.expected_index} is already here (a retried request?): "
                    f"GET the conversation, continue at expected_index {index}, or DELETE it to start again"
                )
            raise ConversationGoneError(
                f"conversation {cid!r} has {index} utterances here, but this utterance "
                f"expects index {job.expected_index}: {why}. Nothing was recorded; {advice}"
            )
        if index >= self.max_utterances:
            raise ConversationLimitError(
                f"conversation {cid!r} already has {index} utterances, "
                + self._limit_hint.format(n=self.max_utterances)
            )
        recent = (*(() if conversation is None else conversation.recent), job.utterance)
        windowed = self.window is not None and index >= self.window
        return _Row(job, now, conversation, dropped, index, recent, windowed)

    def _windowed_steps(self, rows: list[_Row]) -> list[tuple[UtteranceDecision, Any]]:
        """Rows at index >= N (0-based): the model's output at the last position of each row's
        last N utterances run alone as a fresh dialogue (docs/design/general.md D1), by the
        offline path's own function, all windows in one forward. The stream state is not
        needed any more (None)."""
        assert self.window is not None
        windows = [r.recent[-self.window :] for r in rows]
        with torch.no_grad():
            encoded = self._window_encodings(rows, windows)
            output = window_output(self.model, windows, self.truncation, encoded)
        roles = [r.job.utterance.role for r in rows]
        decisions = decisions_at_last(
            output, len(rows), self.window - 1, roles, self.threshold, [r.index for r in rows]
        )
        states = [None] * len(rows) if encoded is None else [_WindowEncodings(e) for e in encoded]
        return list(zip(decisions, states, strict=True))

    def _window_encodings(
        self, rows: list[_Row], windows: list[tuple[Utterance, ...]]
    ) -> list[torch.Tensor] | None:
        """Each window's utterance encodings ([N, d]; None for a model without them): the
        conversation's kept ones and the new utterance's, or the whole window's where none are
        kept, all encoded in one call."""
        if self._without_encodings:
            return None
        kept = [self._kept_encodings(r) for r in rows]
        todo = [
            list(w) if k is None else [r.job.utterance] for r, k, w in zip(rows, kept, windows, strict=True)
        ]
        fresh = encode_each(self.model, [u for part in todo for u in part], self.truncation)
        if fresh is None:
            self._without_encodings = True  # the model has none: no more encoding attempts
            return None
        encoded = []
        for k, part in zip(kept, fresh.split([len(p) for p in todo]), strict=True):
            encoded.append(part if k is None else torch.cat([k, part]))
        return encoded

    def _kept_encodings(self, row: _Row) -> torch.Tensor | None:
        """The encodings of the row's window but its new utterance ([N - 1, d]) where the
        conversation holds them: its last window's, or at its first step past N its stream
        state's (``MHCHModel.stream_encodings``, when that has all N)."""
        state = None if row.conversation is None else row.conversation.state
        if isinstance(state, _WindowEncodings):
            return state.rows[1:]
        streamed = None if state is None else self.model.stream_encodings(state)
        return None if streamed is None or streamed.shape[0] != self.window else streamed[1:]

    def _stream_steps(self, rows: list[_Row]) -> list[tuple[UtteranceDecision, Any]]:
        """Rows within the slots: one ``stream_step_many`` over all of them where the model has
        it, else (and for a single row) ``stream_step``."""
        states = [
            self._stream.init_stream() if r.conversation is None else r.conversation.state for r in rows
        ]
        batch = collate([Dialogue(r.job.conversation_id, [r.job.utterance]) for r in rows], self.truncation)
        with torch.no_grad():
            if len(rows) > 1 and self._batched is not None:
                output, new_states = self._batched.stream_step_many(states, batch)
            elif len(rows) > 1:  # a model without a batched step: one row at a time
                return [result for row in rows for result in self._stream_steps([row])]
            else:
                try:
                    output, state = self._stream.stream_step(states[0], batch)
                except NotImplementedError as err:
                    raise NotServableError(f"model {self.model_name!r} cannot stream: {err}") from None
                new_states = [state]
        roles = [r.job.utterance.role for r in rows]
        decisions = decisions_at_last(output, len(rows), 0, roles, self.threshold, [r.index for r in rows])
        return list(zip(decisions, new_states, strict=True))

    def _finish(
        self, row: _Row, result: tuple[UtteranceDecision, Any] | BaseException
    ) -> StreamedDecision | BaseException:
        """Record a row's decision and new state, or pass its error on."""
        if isinstance(result, BaseException):
            return result
        decision, state = result
        try:
            _check_finite([decision], self.model_name)  # before recording: the old state stays
        except ModelOutputError as err:
            return err
        cid = row.job.conversation_id
        keep = () if self.window is None else row.recent[-self.window :]  # what D1's windows need
        self._conversations.record(cid, row.conversation, state, decision, row.now, keep)
        if row.dropped is None or row.conversation is not None:
            return StreamedDecision(**vars(decision))
        return StreamedDecision(
            **vars(decision),
            restarted=row.dropped.reason,
            restart_detail=f"an earlier conversation {cid!r} is gone: "
            f"{describe_drop(self._conversations, row.dropped)}; this utterance started it again at index 0",
        )

    def get(self, conversation_id: str) -> ConversationSnapshot:
        return self._conversations.snapshot(conversation_id)

    def delete(self, conversation_id: str) -> None:
        with self._lock:  # not while a step of this conversation is running
            self._conversations.delete(conversation_id)

    def conversation_count(self) -> int:
        """Never waits on a model step (the store has its own short lock)."""
        return self._conversations.count()

    # ---- whole dialogues ---------------------------------------------------------------------

    def score_dialogue(
        self, utterances: Sequence[Mapping[str, Any]], budget_seconds: float | None = None
    ) -> list[UtteranceDecision]:
        """Decisions for every utterance of one dialogue in one batch pass (no state kept).
        Each item has ``role`` and ``text`` or ``token_ids`` (and optional ``features``)."""
        if not utterances:
            raise InvalidUtteranceError("a dialogue needs at least one utterance")
        if len(utterances) > self.max_utterances:
            raise ConversationLimitError(
                f"the dialogue has {len(utterances)} utterances; this service takes at most "
                f"{self.max_utterances} per conversation (--max-utterances)"
            )
        prepared = self._prepare(lambda: self._inputs.make_dialogue(utterances), budget_seconds)
        with self._lock:
            decisions = predict_dialogues(
                self.model, [Dialogue("dialogue", prepared)], self.truncation, self.threshold
            )[0]
        _check_finite(decisions, self.model_name)
        return decisions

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
            "window": self.window,  # decisions past it are windowed (docs/design/general.md D1)
            "max_conversations": self.max_conversations,
            "idle_seconds": self.idle_seconds,
            "max_batch": self.max_batch,
            "batch_wait_ms": self.batch_wait_ms,
            "truncation": {
                "max_utterances": self.truncation.max_utterances,
                "max_tokens": self.truncation.max_tokens,
            },
        }
