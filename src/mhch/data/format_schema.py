"""The dialogue formats mhch reads, written down: JSON Schemas and a whole-file validator.

The schemas are built from the same enums and code tables the readers use
(:mod:`mhch.data.schema`, :mod:`mhch.data.readers.raw_json`), so the allowed values cannot
drift apart; tests check that the schema and the reader accept and reject the same records.
Two rules the readers enforce cannot be said in JSON Schema and are stated in the
descriptions instead: per-token features have one entry per token id, and an utterance needs
``text`` or ``token_ids``. ``mhch data schema`` prints these; ``mhch data validate FILE``
runs :func:`validate_file`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

from mhch.data.readers import DatasetError
from mhch.data.readers.jsonl import FORMAT_KEY, FORMAT_VERSION
from mhch.data.readers.raw_json import (
    FORMAT_MHCH,
    FORMAT_RAW,
    RAW_LABELS,
    RAW_ROLES,
    RAW_SATISFACTION,
    RAW_SENTIMENT,
    concatenated_error,
    concatenated_records,
    list_then_more,
    not_json_hint,
    parse_record_any,
    read_dialogue_text,
)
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
)

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
SCHEMA_FORMATS = ("mhch", "rssn")


def _names(cls: type[Enum]) -> list[str]:
    return [m.lower() for m in cls.__members__]


def _nullable_enum(values: list[Any], description: str) -> dict[str, Any]:
    return {"enum": [*values, None], "description": description}


def mhch_schema() -> dict[str, Any]:
    """JSON Schema of one dialogue (one line of a .jsonl file) in mhch's own format."""
    count = {"type": "integer", "minimum": 0}
    utterance = {
        "type": "object",
        "description": "One turn. Needs text (raw text, tokenised by mhch) or token_ids (already tokenised).",
        "required": ["role"],
        "anyOf": [
            {"required": ["text"], "properties": {"text": {"type": "string"}}},
            {"required": ["token_ids"], "properties": {"token_ids": {"type": "array"}}},
        ],
        "properties": {
            "role": {
                "enum": [r.value for r in Role],
                "description": "Who speaks: the customer or the agent (the chatbot).",
            },
            "text": {"type": ["string", "null"], "description": "The utterance text."},
            "token_ids": {
                "type": ["array", "null"],
                "items": count,
                "description": "Vocabulary ids of the tokens (no padding); leave out for raw text.",
            },
            "label": _nullable_enum(
                _names(Handoff),
                "Handoff label: transferable = the chat should go to a human at this utterance; "
                "null = not annotated (live data).",
            ),
            "sentiment": _nullable_enum(
                _names(Sentiment),
                "Utterance sentiment; null = not annotated (raw text then gets it from the sentiment "
                "scorer).",
            ),
            "features": {
                "type": "object",
                "description": "Optional precomputed DAMI features; per-token lists have one entry per "
                "token id. Other keys are kept and ignored.",
                "properties": {
                    FEATURE_TERM_FREQUENCY: {
                        "type": "array",
                        "items": {"type": "number"},
                        "description": "Scaled term frequency per token, in [0, 1].",
                    },
                    FEATURE_POS: {"type": "array", "items": count, "description": "POS tag id per token."},
                    FEATURE_SENTIMENT_SCORE: {
                        "type": "number",
                        "description": "Sentiment score of the utterance, in [0, 1] (0.5 = neutral).",
                    },
                    FEATURE_RAW_LENGTH: {**count, "description": "Token count before any storage cut."},
                },
            },
        },
    }
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": "mhch dialogue",
        "description": "One dialogue per line of a JSON Lines file (or a JSON list of them). Enum values "
        "are written in lower case (read case-insensitively). Unknown keys are ignored.",
        "type": "object",
        "required": ["id", "utterances"],
        "properties": {
            FORMAT_KEY: {
                "const": FORMAT_VERSION,
                "description": "Format version marker; optional (a record with utterances is mhch format).",
            },
            "id": {"type": "string", "description": "Dialogue id, unique in the file."},
            "satisfaction": _nullable_enum(
                _names(Satisfaction), "The customer's satisfaction with the whole dialogue; null = unknown."
            ),
            "utterances": {"type": "array", "minItems": 1, "items": utterance},
        },
    }


def _codes(codes: dict[Any, Any]) -> list[Any]:
    """Raw codes are read as integers or as digit strings."""
    return [*codes, *(str(c) for c in codes), None]


def rssn_schema() -> dict[str, Any]:
    """JSON Schema of one dialogue in the RSSN repository's raw-text schema."""
    turn = {
        "type": "object",
        "required": ["content", "role"],
        "properties": {
            "content": {"type": "string", "description": "The utterance text."},
            "role": {
                "enum": list(RAW_ROLES),
                "description": "b2c / b = the agent (chatbot) speaks, c2b / c = the customer.",
            },
            "label": {
                "enum": _codes(RAW_LABELS),
                "description": "Handoff label: 1 = transferable, 0 = normal, absent/null = not annotated.",
            },
            "senti": {
                "enum": _codes(RAW_SENTIMENT),
                "description": "Sentiment 1-5: 1-2 negative, 3 neutral, 4-5 positive.",
            },
            "round": {"description": "Turn number; read and ignored."},
        },
    }
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": "RSSN raw dialogue",
        "description": "The raw-text schema of the RSSN repository's README: a JSON list of dialogues or "
        "one per line. Unknown keys are ignored.",
        "type": "object",
        "required": ["session"],
        "not": {"anyOf": [{"required": [FORMAT_KEY]}, {"required": ["utterances"]}]},
        "properties": {
            "sessionID": {
                "type": ["string", "integer"],
                "description": "Dialogue id; default FILE-STEM_INDEX.",
            },
            "score": {
                "enum": _codes(RAW_SATISFACTION),
                "description": "Satisfaction: 1 unsatisfied, 2 met, 3 well satisfied.",
            },
            "session": {"type": "array", "minItems": 1, "items": turn},
        },
    }


def dialogue_schema(format_name: str = "mhch") -> dict[str, Any]:
    if format_name == "mhch":
        return mhch_schema()
    if format_name == "rssn":
        return rssn_schema()
    raise ValueError(f"unknown format {format_name!r}; choose one of {', '.join(SCHEMA_FORMATS)}")


@dataclass
class ValidationReport:
    path: Path
    dialogues: int = 0  # records that read without a problem
    records: int = 0
    formats: set[str] = field(default_factory=set)
    problems: list[str] = field(default_factory=list)
    read: list[tuple[str, Dialogue]] = field(default_factory=list, repr=False)  # (where, dialogue)

    @property
    def warnings(self) -> list[str]:
        """What reads but will likely surprise: see :func:`dialogue_warnings`. Counted over the
        records that read; where others have problems, each warning says so."""
        warnings = dialogue_warnings(self.read)
        skipped = self.records - self.dialogues
        if skipped and warnings:
            note = (
                f" (of the {self.dialogues} record(s) that read; the {skipped} with problems are not counted)"
            )
            warnings = [w + note for w in warnings]
        return warnings

    @property
    def format(self) -> str:
        """The format the file looks like: mhch-jsonl, rssn-json, mixed, or unknown."""
        if len(self.formats) == 1:
            return next(iter(self.formats))
        return "mixed" if self.formats else "unknown"

    @property
    def ok(self) -> bool:
        return not self.problems and self.records > 0


def _listed(items: list[str], limit: int = 3) -> str:
    more = f" and {len(items) - limit} more" if len(items) > limit else ""
    return ", ".join(items[:limit]) + more


# Longer utterances are rare in chat logs and refused by `mhch serve` by default (its
# --max-text-chars; ServiceLimits takes its default from here)
LONG_TEXT_CHARS = 2000


def dialogue_warnings(read: list[tuple[str, Dialogue]]) -> list[str]:
    """Things a file may hold that read fine but that a user should hear of before training or
    serving: repeated dialogue ids, empty or very long utterances, and handoff labels that cannot
    train."""
    warnings = []
    places: dict[str, list[str]] = {}
    for where, dialogue in read:
        places.setdefault(dialogue.id, []).append(where)
    repeated = {i: w for i, w in places.items() if len(w) > 1}
    if repeated:
        first = next(iter(repeated))
        warnings.append(
            f"{len(repeated)} dialogue id(s) repeat, e.g. {first!r} at {_listed(repeated[first])}: "
            "predictions name dialogues by id, so they will not join back to the input"
        )
    empty = [
        f"{where} utterance {i}"
        for where, dialogue in read
        for i, u in enumerate(dialogue.utterances)
        if u.text is not None and not u.text.strip() and not u.token_ids
    ]
    if empty:
        warnings.append(f"{len(empty)} utterance(s) with empty text: {_listed(empty)}")
    long = [
        f"{where} utterance {i} ({len(u.text)} characters)"
        for where, dialogue in read
        for i, u in enumerate(dialogue.utterances)
        if u.text is not None and len(u.text) > LONG_TEXT_CHARS
    ]
    if long:
        warnings.append(
            f"{len(long)} utterance(s) longer than {LONG_TEXT_CHARS} characters: {_listed(long)}; training "
            "reads them (cut to the model's token slots), but `mhch serve` refuses such text with 413 unless "
            "started with a larger --max-text-chars"
        )
    labels = [u.label for _, d in read for u in d.utterances if u.label is not None]
    if read and not labels:
        warnings.append("no handoff labels: fine for `mhch predict`, but `mhch train` needs them")
    elif labels and Handoff.TRANSFERABLE not in labels:
        warnings.append(
            f"none of the {len(labels)} labelled utterances is 'transferable': a model trained on this file "
            "can only learn never to hand off"
        )
    return warnings


def _check(report: ValidationReport, record: Any, where: str, default_id: str) -> None:
    report.records += 1
    found, dialogue, problems = parse_record_any(record, where, default_id)
    if found is not None:
        report.formats.add(found)
    report.problems.extend(problems)
    report.dialogues += not problems
    if dialogue is not None and not problems:
        report.read.append((where.rsplit(" (dialogue ", 1)[0], dialogue))  # "file:line"; a name may hold " ("


def validate_file(path: Path | str) -> ValidationReport:
    """Every problem of a JSON / JSON Lines dialogue file, each naming its line (or list
    index) and field; unlike reading, a bad line does not stop the check."""
    path = Path(path)
    report = ValidationReport(path)
    try:
        text = read_dialogue_text(path)
    except DatasetError as err:
        report.problems.append(str(err))
        return report
    stripped = text.lstrip()
    if stripped.startswith("["):
        try:
            records = json.loads(text)
        except json.JSONDecodeError as err:
            if not list_then_more(text, err):
                report.problems.append(f"{path}:{err.lineno}: invalid JSON ({err.msg})")
                return report
        else:
            for i, record in enumerate(records):
                _check(report, record, f"{path}: dialogue {i}", f"{path.stem}_{i}")
            return report
    lines = text.split("\n")
    bad_json: list[str] = []
    index = 0
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as err:
            bad_json.append(f"{path}:{number}: invalid JSON ({err.msg})")
            continue
        _check(report, record, f"{path}:{number} (dialogue {index})", f"{path.stem}_{index}")
        index += 1
    if bad_json:
        # Not JSON Lines after all. The lines that were JSON on their own (a token id of a
        # pretty-printed dialogue, say) are no records then: start the report again.
        fresh = ValidationReport(path)
        if count := concatenated_records(text):  # several pretty-printed records: say so once
            fresh.problems.append(concatenated_error(path, count))
            return fresh
        try:  # maybe one pretty-printed dialogue
            whole = json.loads(text)
        except json.JSONDecodeError:
            if report.records == 0 and (hint := not_json_hint(text)):  # a spreadsheet export: once
                fresh.problems.append(f"{path}: no line is JSON{hint}")
                return fresh
        else:
            _check(fresh, whole, f"{path}: dialogue 0", f"{path.stem}_0")
            return fresh
    # keep the problems in line order
    report.problems = sorted([*bad_json, *report.problems], key=lambda m: _line_of(m, path))
    return report


def _line_of(message: str, path: Path) -> int:
    rest = message[len(str(path)) + 1 :]
    digits = rest.split(" ", 1)[0].split(":", 1)[0]
    return int(digits) if digits.isdigit() else 0


__all__ = [
    "FORMAT_MHCH",
    "FORMAT_RAW",
    "SCHEMA_FORMATS",
    "ValidationReport",
    "dialogue_schema",
    "mhch_schema",
    "rssn_schema",
    "validate_file",
]
