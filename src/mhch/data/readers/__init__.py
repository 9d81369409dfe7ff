"""Readers for every public MHCH format; each maps its integer codes to mhch's enums once."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from enum import Enum
from pathlib import Path
from typing import Any, TypeVar

from mhch.data.safe_pickle import UnsafePickleError, load_pickles

_E = TypeVar("_E", bound=Enum)


class DatasetError(ValueError):
    """A dataset file is malformed; the message names the file, the record and the problem."""


def map_code(codes: dict[Any, _E], value: Any, what: str, where: str) -> _E:
    """Translate one raw code of a format into mhch's enum, or fail naming the record."""
    try:
        if isinstance(value, bool):  # True == 1 as a dict key, but it is not a code
            raise KeyError(value)
        return codes[value]
    except (KeyError, TypeError):
        allowed = ", ".join(repr(k) for k in codes)
        raise DatasetError(
            f"{where}: {what} code {value!r} out of range (expected one of {allowed})"
        ) from None


def check_length(values: Sequence[Any] | Any, expected: int, what: str, where: str) -> None:
    """Per-utterance fields must have one entry per utterance."""
    try:
        actual = len(values)
    except TypeError:
        raise DatasetError(f"{where}: {what} is not a sequence ({type(values).__name__})") from None
    if actual != expected:
        raise DatasetError(f"{where}: {what} has {actual} entries but the dialogue has {expected} utterances")


def int_list(values: Any, what: str, where: str) -> list[int]:
    """A per-utterance field of unchecked pickled data as plain ints, or a DatasetError naming it."""
    try:
        return [int(v) for v in values]
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: {what} must be a list of integers") from None


@contextmanager
def record_guard(where: str) -> Iterator[None]:
    """Turn a stray type/shape error while parsing one record into a DatasetError naming it."""
    try:
        yield
    except DatasetError:
        raise
    except (TypeError, ValueError, IndexError, KeyError, AttributeError) as err:
        raise DatasetError(f"{where}: malformed record ({type(err).__name__}: {err})") from None


__all__ = ["DatasetError", "check_length", "int_list", "map_code", "record_guard"]


def load_split_pickles(path: Path | str, count: int) -> list[Any]:
    """The ``count`` consecutive pickles of one split file, through the restricted unpickler.
    Refused globals stay ``UnsafePickleError``; any other problem becomes a ``DatasetError``.
    The objects are unchecked (hence ``Any``): readers index them inside ``record_guard``,
    which turns a wrong shape or type into a ``DatasetError``."""
    try:
        return load_pickles(path, count)
    except UnsafePickleError:
        raise
    except ValueError as err:
        raise DatasetError(str(err)) from None
