"""Raw-text dialogues as JSON or JSON Lines, in the schema of the RSSN README.

A dialogue is ``{"sessionID": str?, "score": "1"|"2"|"3", "session": [{"content": str,
"label": 0|1, "round": int, "role": "c2b"|"b2c"|"c"|"b", "senti": 1..5}]}``. A file holds a
JSON list of them or one per line. Records with the ``"mhch"`` marker or an ``utterances``
list are mhch's own format and are read with :mod:`mhch.data.readers.jsonl` instead; the
JSON Schema of both is in :mod:`mhch.data.format_schema`.
"""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Any, TypeVar

from mhch.data.readers import DatasetError, map_code
from mhch.data.readers.jsonl import FORMAT_KEY, first_problem_error, parse_record, record_to_dialogue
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

_E = TypeVar("_E", bound=Enum)


def _code(value: Any) -> Any:
    """The raw files write codes as ints or digit strings; compare them as ints."""
    if isinstance(value, str) and value.strip().lstrip("-").isdigit():
        return int(value)
    return value


def _raw_record(record: Any, where: str, default_id: str) -> tuple[Dialogue | None, list[str]]:
    """Parse one RSSN-style raw dialogue, collecting every problem. Missing label/senti/score
    mean "not annotated"."""
    if not isinstance(record, dict):
        return None, [f"{where}: expected a JSON object, got {type(record).__name__}"]
    problems: list[str] = []

    def code(codes: dict[Any, _E], value: Any, what: str, at: str) -> _E | None:
        if value is None:
            return None
        try:
            return map_code(codes, _code(value), what, at)
        except DatasetError as err:
            problems.append(str(err))
            return None

    session = record.get("session")
    if session is None:
        problems.append(f'{where}: no "session" list (not an RSSN raw dialogue)')
    elif not isinstance(session, list) or not session:
        problems.append(f'{where}: empty dialogue ("session" has no utterances)')
    dialogue_id = record.get("sessionID", default_id)
    if not isinstance(dialogue_id, str | int) or isinstance(dialogue_id, bool):
        problems.append(f"{where}: sessionID must be a string, got {dialogue_id!r}")
    utterances = []
    for j, turn in enumerate(session if isinstance(session, list) else []):
        at = f"{where}, utterance {j}"
        if not isinstance(turn, dict):
            problems.append(f"{at}: expected a JSON object, got {type(turn).__name__}")
            continue
        content = turn.get("content")
        if not isinstance(content, str):
            problems.append(f"{at}: content must be a string, got {content!r}")
        role = turn.get("role")
        if not isinstance(role, str) or role not in RAW_ROLES:
            problems.append(f"{at}: role must be one of {', '.join(RAW_ROLES)}, got {role!r}")
        label = code(RAW_LABELS, turn.get("label"), "handoff label", at)
        sentiment = code(RAW_SENTIMENT, turn.get("senti"), "senti", at)
        if not problems:
            utterances.append(
                Utterance(role=RAW_ROLES[str(role)], text=str(content), label=label, sentiment=sentiment)
            )
    satisfaction = code(RAW_SATISFACTION, record.get("score"), "score", where)
    if problems:
        return None, problems
    return Dialogue(id=str(dialogue_id), utterances=utterances, satisfaction=satisfaction), []


def raw_record_to_dialogue(record: Any, where: str, default_id: str) -> Dialogue:
    """Parse one RSSN-style raw dialogue. Missing label/senti/score mean "not annotated"."""
    dialogue, problems = _raw_record(record, where, default_id)
    if dialogue is None:
        raise first_problem_error(problems, FORMAT_RAW_NAME)
    return dialogue


FORMAT_RAW = "rssn-json"
FORMAT_MHCH = "mhch-jsonl"
FORMAT_RAW_NAME = 'RSSN raw format (a record with "session")'


def record_format(record: Any) -> str | None:
    """Which format one record is written in: mhch's (the optional ``"mhch"`` marker, or an
    ``utterances`` list), RSSN's raw schema (a ``session`` list), or None (neither)."""
    if not isinstance(record, dict):
        return None
    if FORMAT_KEY in record or "utterances" in record:
        return FORMAT_MHCH
    if "session" in record:
        return FORMAT_RAW
    return None


def neither_format_message(record: Any, where: str) -> str:
    if not isinstance(record, dict):
        return f"{where}: expected a JSON object (one dialogue), got {type(record).__name__}"
    keys = ", ".join(repr(k) for k in list(record)[:8]) or "none"
    return (
        f'{where}: not a dialogue in a format mhch reads: an mhch dialogue needs an "utterances" list, '
        f'an RSSN raw dialogue a "session" list (keys found: {keys}); `mhch data schema` describes both'
    )


def parse_record_any(
    record: Any, where: str, default_id: str
) -> tuple[str | None, Dialogue | None, list[str]]:
    """(format, the dialogue or None, every problem) of one record of a JSON/JSONL dialogue file."""
    found = record_format(record)
    if found == FORMAT_MHCH:
        return found, *parse_record(record, where)
    if found == FORMAT_RAW:
        return found, *_raw_record(record, where, default_id)
    return None, None, [neither_format_message(record, where)]


def record_problems_any(record: Any, where: str, default_id: str) -> tuple[str | None, list[str]]:
    """(format, every problem) of one record of a JSON/JSONL dialogue file."""
    found, _, problems = parse_record_any(record, where, default_id)
    return found, problems


def _to_dialogue(record: Any, where: str, default_id: str, seen: set[str]) -> Dialogue:
    found = record_format(record)
    if found is None:
        raise DatasetError(neither_format_message(record, where))
    seen.add(found)
    if found == FORMAT_MHCH:
        return record_to_dialogue(record, where)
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


def read_dialogue_text(path: Path) -> str:
    """A dialogue file's text: UTF-8, with any byte-order mark (Excel, Windows editors) dropped."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except IsADirectoryError:
        raise DatasetError(f"{path}: is a directory, not a dialogue file") from None
    except UnicodeDecodeError as err:
        line = err.object[: err.start].count(b"\n") + 1
        raise DatasetError(
            f"{path}:{line}: not UTF-8 text (byte {err.object[err.start]:#04x} at offset {err.start}); "
            "save the file as UTF-8"
        ) from None
    if not text.strip():
        raise DatasetError(f"{path}: file is empty")
    return text


def not_json_hint(text: str) -> str:
    """What to tell a user whose file is not JSON at all (a spreadsheet export, mostly)."""
    first = text.lstrip().split("\n", 1)[0]
    if first[:1] not in "{[" and ("," in first or "\t" in first):
        kind = "tab-separated (TSV)" if "\t" in first else "comma-separated (CSV)"
        return (
            f"; the file looks {kind}, but mhch reads JSON Lines (one dialogue object per line) or a JSON "
            "list: `mhch data schema` shows the format"
        )
    return ""


def concatenated_records(text: str) -> int:
    """How many JSON values the text holds one after another where it is not JSON Lines: several
    dialogues pretty-printed (what `jq .` writes), or some sharing a line; 0 for anything else,
    one value or a file that is valid JSON Lines included. Called only where reading as JSON
    Lines already failed, so a well-formed file never pays for the scan."""
    decoder, at, count, across_lines = json.JSONDecoder(), 0, 0, False
    while True:
        while at < len(text) and text[at].isspace():
            at += 1
        if at == len(text):
            return count if count >= 2 and across_lines else 0
        try:
            _value, end = decoder.raw_decode(text, at)
        except json.JSONDecodeError:
            return 0
        next_newline = text.find("\n", end)
        rest_of_line = text[end : len(text) if next_newline < 0 else next_newline]
        across_lines |= "\n" in text[at:end] or bool(rest_of_line.strip())
        at, count = end, count + 1


def concatenated_error(path: Path, count: int) -> str:
    return (
        f"{path}: {count} JSON records, not one per line; JSON Lines needs each dialogue on a line of its "
        f"own (`jq -c . {path.name}` rewrites it so), or give one JSON list of them"
    )


def list_then_more(text: str, err: json.JSONDecodeError) -> bool:
    """Whether a file that starts with "[" but is no JSON list holds a one-line list followed by
    more lines: then it is JSON Lines whose first record is a list (blamed on line 1), not a
    broken list."""
    if err.msg != "Extra data":
        return False
    start = len(text) - len(text.lstrip())
    try:
        _value, end = json.JSONDecoder().raw_decode(text, start)
    except json.JSONDecodeError:
        return False
    return "\n" not in text[start:end]


def _read(path: Path, seen: set[str]) -> list[Dialogue]:
    text = read_dialogue_text(path)
    stem = path.stem
    stripped = text.lstrip()
    if stripped.startswith("["):
        try:
            records = json.loads(text)
        except json.JSONDecodeError as err:
            if not list_then_more(text, err):
                raise DatasetError(f"{path}:{err.lineno}: invalid JSON ({err.msg})") from None
        else:
            if not isinstance(records, list):
                raise DatasetError(f"{path}: expected a JSON list of dialogues")
            return [
                _to_dialogue(r, f"{path}: dialogue {i}", f"{stem}_{i}", seen) for i, r in enumerate(records)
            ]

    dialogues: list[Dialogue] = []
    lines = text.split("\n")
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as err:
            if count := concatenated_records(text):  # pretty-printed records: say so once
                raise DatasetError(concatenated_error(path, count)) from None
            if not dialogues:
                # Not JSON Lines after all: maybe a single pretty-printed dialogue object.
                try:
                    whole = json.loads(text)
                except json.JSONDecodeError:
                    hint = not_json_hint(text)
                    raise DatasetError(f"{path}:{number}: invalid JSON ({err.msg}){hint}") from None
                return [_to_dialogue(whole, f"{path}: dialogue 0", f"{stem}_0", seen)]
            raise DatasetError(f"{path}:{number}: invalid JSON ({err.msg})") from None
        index = len(dialogues)
        where = f"{path}:{number} (dialogue {index})"
        dialogues.append(_to_dialogue(record, where, f"{stem}_{index}", seen))
    return dialogues
