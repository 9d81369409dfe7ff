"""The live conversation store: one model state and the decisions so far per conversation.

The store is bounded: at most ``max_conversations`` are kept (the least recently active one
is dropped to make room) and a conversation idle for ``idle_seconds`` is dropped. It keeps
its entries in order of last activity, so both the LRU victim and the expired entries are at
the front.

The store has no lock of its own: :class:`mhch.serving.predictor.HandoffPredictor` holds its
lock around every call, because a model step and the store update must happen as one step.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from mhch.serving.decisions import UtteranceDecision
from mhch.serving.errors import UnknownConversationError


@dataclass(frozen=True)
class ConversationSnapshot:
    conversation_id: str
    decisions: list[UtteranceDecision]
    idle_seconds: float


@dataclass
class LiveConversation:
    state: Any  # the model's stream state after the last utterance
    last_seen: float
    decisions: list[UtteranceDecision] = field(default_factory=list)


@dataclass
class PredictorStats:
    evicted: int = 0  # dropped to make room (LRU)
    expired: int = 0  # dropped after idle_seconds
    utterances: int = 0  # streamed utterances scored


class ConversationStore:
    """Conversation id -> :class:`LiveConversation`, with LRU eviction and idle expiry."""

    def __init__(self, max_conversations: int, idle_seconds: float, clock: Callable[[], float]) -> None:
        self.max_conversations = max_conversations
        self.idle_seconds = idle_seconds
        self.stats = PredictorStats()
        self._clock = clock
        self._conversations: OrderedDict[str, LiveConversation] = OrderedDict()

    def _expire(self) -> float:
        """Drop the conversations idle for ``idle_seconds``; returns the time it used."""
        now = self._clock()
        while self._conversations:
            oldest_id, oldest = next(iter(self._conversations.items()))
            if now - oldest.last_seen < self.idle_seconds:
                break
            del self._conversations[oldest_id]
            self.stats.expired += 1
        return now

    def lookup(self, conversation_id: str) -> tuple[float, LiveConversation | None]:
        """The time now and the live conversation (None for a new one), after expiry."""
        now = self._expire()
        return now, self._conversations.get(conversation_id)

    def record(
        self,
        conversation_id: str,
        conversation: LiveConversation | None,
        state: Any,
        decision: UtteranceDecision,
        now: float,
    ) -> None:
        """Store the state and decision after one streamed utterance; ``conversation`` is what
        :meth:`lookup` returned (None: create it, evicting the least recently active if full)."""
        if conversation is None:
            while len(self._conversations) >= self.max_conversations:
                self._conversations.popitem(last=False)
                self.stats.evicted += 1
            conversation = LiveConversation(state=state, last_seen=now)
            self._conversations[conversation_id] = conversation
        conversation.state = state
        conversation.last_seen = now
        conversation.decisions.append(decision)
        self._conversations.move_to_end(conversation_id)
        self.stats.utterances += 1

    def snapshot(self, conversation_id: str) -> ConversationSnapshot:
        now = self._expire()
        conversation = self._conversations.get(conversation_id)
        if conversation is None:
            raise UnknownConversationError(f"no conversation {conversation_id!r} (never seen, or expired)")
        return ConversationSnapshot(
            conversation_id, list(conversation.decisions), now - conversation.last_seen
        )

    def delete(self, conversation_id: str) -> None:
        self._expire()
        if self._conversations.pop(conversation_id, None) is None:
            raise UnknownConversationError(f"no conversation {conversation_id!r} (never seen, or expired)")

    def count(self) -> int:
        self._expire()
        return len(self._conversations)
