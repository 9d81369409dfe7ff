"""mhch's own JSON Lines format: one dialogue per line, enums written by name.

``{"mhch": 1, "id": ..., "satisfaction": "met"|null, "utterances": [{"role": "customer",
"token_ids": [...]|null, "text": ...|null, "label": "transferable"|null,
"sentiment": "neutral"|null, "features": {...}}]}``. Reading a file written here gives
dialogues equal (``==``) to the ones written.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator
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

_E = TypeVar("_E", bound=Enum)


def _name(value: Enum | None) -> str | None:
    return None if value is None else value.name.lower()


def _enum(cls: type[_E], value: Any, field: str, where: str) -> _E | None:
    if value is None:
        return None
    if not isinstance(value, str) or value.upper() not in cls.__members__:
        allowed = ", ".join(m.lower() for m in cls.__members__)
        raise DatasetError(f"{where}: {field} must be one of {allowed} or null, got {value!r}")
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
    try:
        return Role(value)
    except ValueError:
        raise DatasetError(f"{where}: role must be 'customer' or 'agent', got {value!r}") from None


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _is_count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _check_features(features: dict[str, Any], token_ids: list[int] | None, at: str) -> None:
    """The features models read must hold what the batcher puts into tensors: a value of the
    wrong type fails here naming the record, not inside a batch (or, worse, is skipped)."""
    per_token = {FEATURE_TERM_FREQUENCY: (_is_number, "finite numbers"), FEATURE_POS: (_is_count, "tag ids")}
    for name, (valid, what) in per_token.items():
        if name not in features:
            continue
        value = features[name]
        if not isinstance(value, list) or not all(valid(v) for v in value):
            raise DatasetError(f"{at}: features.{name} must be a list of {what}, got {value!r:.80}")
        if token_ids is not None and len(value) != len(token_ids):
            raise DatasetError(
                f"{at}: features.{name} has {len(value)} entries for {len(token_ids)} token ids"
            )
    score = features.get(FEATURE_SENTIMENT_SCORE)
    if FEATURE_SENTIMENT_SCORE in features and not _is_number(score):
        raise DatasetError(
            f"{at}: features.{FEATURE_SENTIMENT_SCORE} must be a finite number, got {score!r:.80}"
        )
    length = features.get(FEATURE_RAW_LENGTH)
    if FEATURE_RAW_LENGTH in features and not _is_count(length):
        raise DatasetError(
            f"{at}: features.{FEATURE_RAW_LENGTH} must be a non-negative integer, got {length!r:.80}"
        )


def record_to_dialogue(record: dict, where: str) -> Dialogue:
    """Parse one record; ``where`` ("file:line") prefixes every error message."""
    if not isinstance(record, dict):
        raise DatasetError(f"{where}: expected a JSON object, got {type(record).__name__}")
    if record.get(FORMAT_KEY) != FORMAT_VERSION:
        raise DatasetError(f'{where}: not an mhch record (needs "{FORMAT_KEY}": {FORMAT_VERSION})')
    dialogue_id = record.get("id")
    if not isinstance(dialogue_id, str):
        raise DatasetError(f"{where}: id must be a string, got {dialogue_id!r}")
    raw_utterances = record.get("utterances")
    if not isinstance(raw_utterances, list) or not raw_utterances:
        raise DatasetError(f"{where}: dialogue {dialogue_id!r} has no utterances")
    utterances = []
    for i, u in enumerate(raw_utterances):
        at = f"{where}: utterance {i}"
        if not isinstance(u, dict):
            raise DatasetError(f"{at}: expected a JSON object")
        token_ids = u.get("token_ids")
        if token_ids is not None and (
            not isinstance(token_ids, list)
            or not all(isinstance(t, int) and not isinstance(t, bool) and t >= 0 for t in token_ids)
        ):
            raise DatasetError(f"{at}: token_ids must be a list of non-negative integers or null")
        text = u.get("text")
        if text is not None and not isinstance(text, str):
            raise DatasetError(f"{at}: text must be a string or null")
        features = u.get("features", {})
        if not isinstance(features, dict):
            raise DatasetError(f"{at}: features must be an object")
        _check_features(features, token_ids, at)
        utterances.append(
            Utterance(
                role=_role(u.get("role"), at),
                token_ids=token_ids,
                text=text,
                label=_enum(Handoff, u.get("label"), "label", at),
                sentiment=_enum(Sentiment, u.get("sentiment"), "sentiment", at),
                features=features,
            )
        )
    satisfaction = _enum(Satisfaction, record.get("satisfaction"), "satisfaction", where)
    return Dialogue(id=dialogue_id, utterances=utterances, satisfaction=satisfaction)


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
    with path.open(encoding="utf-8") as f:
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
