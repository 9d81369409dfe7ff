"""Raw-text dialogues as JSON or JSON Lines, in the schema of the RSSN README.

A dialogue is ``{"sessionID": str?, "score": "1"|"2"|"3", "session": [{"content": str,
"label": 0|1, "round": int, "role": "c2b"|"b2c"|"c"|"b", "senti": 1..5}]}``. A file holds a
JSON list of them or one per line. Files whose records carry the ``"mhch"`` key are mhch's
own JSONL and are read with :mod:`mhch.data.readers.jsonl` instead.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from mhch.data.readers import DatasetError, map_code
from mhch.data.readers.jsonl import FORMAT_KEY, record_to_dialogue
from mhch.data.schema import Dialogue, Handoff, Role, Satisfaction, Sentiment, Utterance

# docs/design/rssn.md D1: the code tests == "b", the README shows "b2c"/"c2b"; accept both spellings.
RAW_ROLES = {"b": Role.AGENT, "b2c": Role.AGENT, "c": Role.CUSTOMER, "c2b": Role.CUSTOMER}
RAW_SENTIMENT = {
    1: Sentiment.NEGATIVE,
    2: Sentiment.NEGATIVE,
    3: Sentiment.NEUTRAL,
    4: Sentiment.POSITIVE,
    5: Sentiment.POSITIVE,
}
RAW_SATISFACTION = {1: Satisfaction.UNSATISFIED, 2: Satisfaction.MET, 3: Satisfaction.WELL_SATISFIED}
RAW_LABELS = {0: Handoff.NORMAL, 1: Handoff.TRANSFERABLE}


def _code(value: Any) -> Any:
    """The raw files write codes as ints or digit strings; compare them as ints."""
    if isinstance(value, str) and value.strip().lstrip("-").isdigit():
        return int(value)
    return value


def raw_record_to_dialogue(record: Any, where: str, default_id: str) -> Dialogue:
    """Parse one RSSN-style raw dialogue. Missing label/senti/score mean "not annotated"."""
    if not isinstance(record, dict):
        raise DatasetError(f"{where}: expected a JSON object, got {type(record).__name__}")
    session = record.get("session")
    if session is None:
        raise DatasetError(f'{where}: no "session" list (not an RSSN raw dialogue)')
    if not isinstance(session, list) or not session:
        raise DatasetError(f'{where}: empty dialogue ("session" has no utterances)')
    dialogue_id = record.get("sessionID", default_id)
    if not isinstance(dialogue_id, str | int) or isinstance(dialogue_id, bool):
        raise DatasetError(f"{where}: sessionID must be a string, got {dialogue_id!r}")
    utterances = []
    for j, turn in enumerate(session):
        at = f"{where}, utterance {j}"
        if not isinstance(turn, dict):
            raise DatasetError(f"{at}: expected a JSON object")
        content = turn.get("content")
        if not isinstance(content, str):
            raise DatasetError(f"{at}: content must be a string, got {content!r}")
        role = turn.get("role")
        if role not in RAW_ROLES:
            raise DatasetError(f"{at}: role must be one of b, b2c, c, c2b, got {role!r}")
        label = turn.get("label")
        senti = turn.get("senti")
        utterances.append(
            Utterance(
                role=RAW_ROLES[role],
                text=content,
                label=None if label is None else map_code(RAW_LABELS, _code(label), "handoff label", at),
                sentiment=None if senti is None else map_code(RAW_SENTIMENT, _code(senti), "senti", at),
            )
        )
    score = record.get("score")
    satisfaction = None if score is None else map_code(RAW_SATISFACTION, _code(score), "score", where)
    return Dialogue(id=str(dialogue_id), utterances=utterances, satisfaction=satisfaction)


FORMAT_RAW = "rssn-json"
FORMAT_MHCH = "mhch-jsonl"


def _to_dialogue(record: Any, where: str, default_id: str, seen: set[str]) -> Dialogue:
    if isinstance(record, dict) and FORMAT_KEY in record:
        seen.add(FORMAT_MHCH)
        return record_to_dialogue(record, where)
    seen.add(FORMAT_RAW)
    return raw_record_to_dialogue(record, where, default_id)


def read_json_dialogues(path: Path) -> list[Dialogue]:
    """Read a JSON list or JSON Lines file of raw RSSN dialogues or mhch records.

    Dialogues without a ``sessionID`` get ``f"{file stem}_{i}"``.
    """
    return read_json_file(path)[0]


def read_json_file(path: Path) -> tuple[list[Dialogue], str]:
    """Like :func:`read_json_dialogues`, also naming the schema found: "mhch-jsonl",
    "rssn-json", or "mixed"."""
    path = Path(path)
    seen: set[str] = set()
    dialogues = _read(path, seen)
    return dialogues, seen.pop() if len(seen) == 1 else "mixed"


def _read(path: Path, seen: set[str]) -> list[Dialogue]:
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise DatasetError(f"{path}: not UTF-8 text ({err})") from None
    stem = path.stem
    stripped = text.lstrip()
    if not stripped:
        raise DatasetError(f"{path}: file is empty")
    if stripped.startswith("["):
        try:
            records = json.loads(text)
        except json.JSONDecodeError as err:
            raise DatasetError(f"{path}:{err.lineno}: invalid JSON ({err.msg})") from None
        if not isinstance(records, list):
            raise DatasetError(f"{path}: expected a JSON list of dialogues")
        return [_to_dialogue(r, f"{path}: dialogue {i}", f"{stem}_{i}", seen) for i, r in enumerate(records)]

    dialogues: list[Dialogue] = []
    lines = text.split("\n")
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as err:
            if not dialogues:
                # Not JSON Lines after all: maybe a single pretty-printed dialogue object.
                try:
                    whole = json.loads(text)
                except json.JSONDecodeError:
                    raise DatasetError(f"{path}:{number}: invalid JSON ({err.msg})") from None
                return [_to_dialogue(whole, f"{path}: dialogue 0", f"{stem}_0", seen)]
            raise DatasetError(f"{path}:{number}: invalid JSON ({err.msg})") from None
        index = len(dialogues)
        where = f"{path}:{number} (dialogue {index})"
        dialogues.append(_to_dialogue(record, where, f"{stem}_{index}", seen))
    return dialogues
