"""The predictor's input and state errors; the HTTP app maps each class to one status code."""

from __future__ import annotations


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


class BudgetError(PredictorError):
    """Preparing the request's text took longer than the service's time budget."""


class ModelOutputError(PredictorError):
    """The model gave a non-finite probability or user state; nothing was recorded."""


class ConversationGoneError(PredictorError):
    """The client expected a conversation the service no longer holds (``expected_index``)."""
