"""mhch's own JSON Lines format: one dialogue per line, enums written by name.

``{"mhch": 1 (optional), "id": ..., "satisfaction": "met"|null, "utterances": [{"role": "customer",
"token_ids": [...]|null, "text": ...|null, "label": "transferable"|null,
"sentiment": "neutral"|null, "features": {...}}]}``. Reading a file written here gives
dialogues equal (``==``) to the ones written. The JSON Schema of a record is
:func:`mhch.data.format_schema.mhch_schema` (``mhch data schema``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Iterator
from enum import Enum
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from mhch.atomic import atomic_path
from mhch.data.readers import DatasetError
from mhch.data.schema import (
    FEATURE_POS,
    FEATURE_RAW_LENGTH,
    FEATURE_SENTIMENT_SCORE,
    FEATURE_TERM_FREQUENCY,
    Dialogue,
    Handoff,
    Role,
    Satisfaction,
    Sentiment,
    Utterance,
)

FORMAT_VERSION = 1
FORMAT_KEY = "mhch"
FORMAT_NAME = 'mhch format (a record with "utterances")'

_E = TypeVar("_E", bound=Enum)
_T = TypeVar("_T")


def _json(value: Any) -> str:
    """A value as the file spells it (true, null, "x"), for error messages about JSON records."""
    try:
        return json.dumps(value, ensure_ascii=False)
    except (TypeError, ValueError):
        return repr(value)


def _name(value: Enum | None) -> str | None:
    return None if value is None else value.name.lower()


def _enum(cls: type[_E], value: Any, field: str, where: str) -> _E | None:
    if value is None:
        return None
    if not isinstance(value, str) or value.upper() not in cls.__members__:
        allowed = ", ".join(m.lower() for m in cls.__members__)
        raise DatasetError(f"{where}: {field} must be one of {allowed} or null, got {_json(value)}")
    return cls.__members__[value.upper()]


def dialogue_to_record(d: Dialogue) -> dict:
    """The JSON-ready record of one dialogue."""
    return {
        FORMAT_KEY: FORMAT_VERSION,
        "id": d.id,
        "satisfaction": _name(d.satisfaction),
        "utterances": [
            {
                "role": u.role.value,
                "token_ids": None if u.token_ids is None else [int(t) for t in u.token_ids],
                "text": u.text,
                "label": _name(u.label),
                "sentiment": _name(u.sentiment),
                "features": u.features,
            }
            for u in d.utterances
        ],
    }


def _role(value: Any, where: str) -> Role:
    try:  # read case-insensitively, as the enums are ("Customer" from a spreadsheet)
        return Role(value.lower() if isinstance(value, str) else value)
    except ValueError:
        allowed = " or ".join(_json(r.value) for r in Role)
        raise DatasetError(f"{where}: role must be {allowed}, got {_json(value)}") from None


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _is_count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _feature_problems(features: dict[str, Any], token_ids: list[int] | None, at: str) -> list[str]:
    """The features models read must hold what the batcher puts into tensors: a value of the
    wrong type fails here naming the record, not inside a batch (or, worse, is skipped)."""
    problems = []
    per_token = {FEATURE_TERM_FREQUENCY: (_is_number, "finite numbers"), FEATURE_POS: (_is_count, "tag ids")}
    for name, (valid, what) in per_token.items():
        if name not in features:
            continue
        value = features[name]
        if not isinstance(value, list) or not all(valid(v) for v in value):
            problems.append(f"{at}: features.{name} must be a list of {what}, got {value!r:.80}")
        elif token_ids is not None and len(value) != len(token_ids):
            problems.append(f"{at}: features.{name} has {len(value)} entries for {len(token_ids)} token ids")
        elif name == FEATURE_TERM_FREQUENCY and not all(0 <= v <= 1 for v in value):
            # the range the service accepts (and the published corpora hold): scaled frequencies
            problems.append(
                f"{at}: features.{name} must hold scaled term frequencies in [0, 1], got {value!r:.80}"
            )
    score: Any = features.get(FEATURE_SENTIMENT_SCORE)
    if FEATURE_SENTIMENT_SCORE in features and not (_is_number(score) and 0 <= score <= 1):
        problems.append(
            f"{at}: features.{FEATURE_SENTIMENT_SCORE} must be a finite number in [0, 1], got {score!r:.80}"
        )
    length = features.get(FEATURE_RAW_LENGTH)
    if FEATURE_RAW_LENGTH in features and not _is_count(length):
        problems.append(
            f"{at}: features.{FEATURE_RAW_LENGTH} must be a non-negative integer, got {length!r:.80}"
        )
    return problems


class _Problems:
    """Collects every problem of one record (``mhch data validate`` lists them all); parsing
    goes on past a bad field so that the next one is checked too."""

    def __init__(self) -> None:
        self.messages: list[str] = []

    def add(self, message: str) -> None:
        self.messages.append(message)

    def value(self, parse: Callable[[], _T]) -> _T | None:
        try:
            return parse()
        except DatasetError as err:
            self.messages.append(str(err))
            return None


def _parse_utterance(u: Any, at: str, problems: _Problems) -> Utterance | None:
    if not isinstance(u, dict):
        problems.add(f"{at}: expected a JSON object, got {type(u).__name__}")
        return None
    before = len(problems.messages)
    token_ids = u.get("token_ids")
    if token_ids is not None and (
        not isinstance(token_ids, list)
        or not all(isinstance(t, int) and not isinstance(t, bool) and t >= 0 for t in token_ids)
    ):
        problems.add(f"{at}: token_ids must be a list of non-negative integers or null")
        token_ids = None
    text = u.get("text")
    if text is not None and not isinstance(text, str):
        problems.add(f"{at}: text must be a string or null")
    elif text is None and u.get("token_ids") is None:
        problems.add(f"{at}: needs text (a string) or token_ids (a list of integers)")
    features = u.get("features", {})
    if not isinstance(features, dict):
        problems.add(f"{at}: features must be an object")
        features = {}
    for message in _feature_problems(features, token_ids, at):
        problems.add(message)
    if "role" not in u:
        problems.add(f"{at}: no role (must be {' or '.join(repr(r.value) for r in Role)})")
        role = None
    else:
        role = problems.value(lambda: _role(u.get("role"), at))
    label = problems.value(lambda: _enum(Handoff, u.get("label"), "label", at))
    sentiment = problems.value(lambda: _enum(Sentiment, u.get("sentiment"), "sentiment", at))
    if len(problems.messages) > before or role is None:
        return None
    return Utterance(
        role=role, token_ids=token_ids, text=text, label=label, sentiment=sentiment, features=features
    )


def parse_record(record: Any, where: str) -> tuple[Dialogue | None, list[str]]:
    """(the dialogue, or None if the record has problems; every problem) of one mhch record."""
    problems = _Problems()
    if not isinstance(record, dict):
        return None, [f"{where}: expected a JSON object, got {type(record).__name__}"]
    if FORMAT_KEY in record and record[FORMAT_KEY] != FORMAT_VERSION:
        problems.add(
            f'{where}: "{FORMAT_KEY}" is the format version and must be {FORMAT_VERSION} (or left out), '
            f"got {_json(record[FORMAT_KEY])}"
        )
    dialogue_id = record.get("id")
    if "id" not in record:
        problems.add(f'{where}: no "id" (every dialogue needs a string id, e.g. "id": "chat-0001")')
    elif not isinstance(dialogue_id, str):
        problems.add(f"{where}: id must be a string, got {_json(dialogue_id)}")
    raw_utterances = record.get("utterances")
    utterances: list[Utterance | None] = []
    if raw_utterances is None and "session" in record:
        problems.add(
            f'{where}: no "utterances" list; the record has "session", so it looks like an RSSN raw '
            "dialogue, not an mhch one"
        )
    elif not isinstance(raw_utterances, list) or not raw_utterances:
        problems.add(
            f'{where}: dialogue {dialogue_id!r} has no utterances (needs a non-empty "utterances" list)'
        )
    else:
        utterances = [
            _parse_utterance(u, f"{where}: utterance {i}", problems) for i, u in enumerate(raw_utterances)
        ]
    satisfaction = problems.value(
        lambda: _enum(Satisfaction, record.get("satisfaction"), "satisfaction", where)
    )
    if problems.messages:
        return None, problems.messages
    assert isinstance(dialogue_id, str) and all(u is not None for u in utterances)
    return Dialogue(id=dialogue_id, utterances=utterances, satisfaction=satisfaction), []  # type: ignore[arg-type]


def record_problems(record: Any, where: str) -> list[str]:
    """Every problem of one mhch record, each message starting with ``where`` and naming the
    field (``[]`` when the record reads)."""
    return parse_record(record, where)[1]


def first_problem_error(problems: list[str], format_name: str) -> DatasetError:
    """The error a reader raises for a bad record: its first problem, how many more there are,
    and the format the record was read as."""
    more = len(problems) - 1
    extra = f" (and {more} more problem{'s' if more > 1 else ''} in this record)" if more else ""
    return DatasetError(
        f"{problems[0]}{extra} [read as {format_name}; `mhch data validate FILE` lists every problem, "
        "`mhch data schema` describes the format]"
    )


def record_to_dialogue(record: Any, where: str) -> Dialogue:
    """Parse one record; ``where`` ("file:line") prefixes every error message. The
    ``"mhch": 1`` marker is optional: a record with ``utterances`` is an mhch record."""
    dialogue, problems = parse_record(record, where)
    if dialogue is None:
        raise first_problem_error(problems, FORMAT_NAME)
    return dialogue


def _plain(value: Any) -> Any:
    """json.dumps fallback: numpy scalars and arrays become plain numbers and lists."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"feature value of type {type(value).__name__} is not JSON serialisable")


def write_jsonl(dialogues: Iterable[Dialogue], path: Path) -> int:
    """Stream dialogues to ``path`` atomically (a temp file beside it, then rename); returns
    the count. Nothing is left behind if ``dialogues`` raises part-way."""
    count = 0
    with atomic_path(path) as tmp, tmp.open("w", encoding="utf-8") as f:
        for d in dialogues:
            f.write(json.dumps(dialogue_to_record(d), ensure_ascii=False, default=_plain))
            f.write("\n")
            count += 1
    return count


def iter_jsonl(path: Path) -> Iterator[Dialogue]:
    """Yield the dialogues of an mhch JSONL file one at a time; blank lines are skipped."""
    path = Path(path)
    with path.open(encoding="utf-8-sig") as f:  # -sig: a byte-order mark is no part of line 1
        for number, line in enumerate(f, start=1):
            if not line.strip():
                continue
            where = f"{path}:{number}"
            try:
                record = json.loads(line)
            except json.JSONDecodeError as err:
                raise DatasetError(f"{where}: invalid JSON ({err.msg})") from None
            yield record_to_dialogue(record, where)


def read_jsonl(path: Path) -> list[Dialogue]:
    return list(iter_jsonl(path))
