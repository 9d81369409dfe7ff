"""Dialogue data: one typed model, readers for every public format, splits, batching."""

from mhch.data.schema import (
    Dialogue,
    Handoff,
    Role,
    Satisfaction,
    Sentiment,
    Utterance,
)

__all__ = ["Dialogue", "Handoff", "Role", "Satisfaction", "Sentiment", "Utterance"]
