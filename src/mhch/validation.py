"""Pydantic's validation errors as the one-line messages mhch shows (a CLI error, an HTTP 422).

Pydantic words a validator's own ``ValueError`` as "Value error, <message>"; the message is
ours and complete, so it is shown without the prefix. Every place that turns a
:class:`pydantic.ValidationError` into text goes through here, so they read alike.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterable, Mapping
from typing import Any

# What pydantic puts before the message of an error a validator raised.
_VALIDATOR_PREFIXES = ("Value error, ", "Assertion failed, ")


def error_message(error: Mapping[str, Any]) -> str:
    """One error's message: a validator's own words as it wrote them, pydantic's otherwise."""
    message = str(error.get("msg", "invalid"))
    for prefix in _VALIDATOR_PREFIXES:
        if message.startswith(prefix):
            return message[len(prefix) :]
    return message


def error_location(error: Mapping[str, Any], skip: Collection[str] = ()) -> str:
    """Where an error is, as dotted keys ("overrides.epochs", "utterances.0.text")."""
    return ".".join(str(part) for part in error.get("loc", ()) if part not in skip)


def describe_errors(
    errors: Iterable[Mapping[str, Any]],
    *,
    unnamed: str | None = None,
    describe: Callable[[Mapping[str, Any]], str | None] | None = None,
) -> str:
    """Every error as "where: message", joined by "; ". An error of the whole value (no
    location) is named ``unnamed``, or shown as its message alone when that is None.
    ``describe`` may word an error itself (None: the default wording)."""
    parts = []
    for error in errors:
        special = describe(error) if describe is not None else None
        if special is not None:
            parts.append(special)
            continue
        where = error_location(error) or unnamed
        parts.append(f"{where}: {error_message(error)}" if where else error_message(error))
    return "; ".join(parts)
