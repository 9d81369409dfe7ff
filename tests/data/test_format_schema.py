"""The published JSON Schemas agree with what the readers accept; validate_file lists every problem."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import pytest

from mhch.data.format_schema import mhch_schema, rssn_schema, validate_file
from mhch.data.readers.jsonl import record_problems
from mhch.data.readers.raw_json import record_problems_any
from mhch.data.schema import Handoff, Role, Satisfaction, Sentiment

jsonschema = pytest.importorskip("jsonschema")

GOOD_MHCH: dict[str, Any] = {
    "id": "d0",
    "satisfaction": "met",
    "utterances": [
        {"role": "customer", "text": "my parcel is late", "label": "transferable", "sentiment": "negative"},
        {
            "role": "agent",
            "token_ids": [4, 5],
            "features": {"tf": [0.5, 1.0], "pos": [1, 2], "sentiment_score": 0.4},
        },
    ],
}
GOOD_RSSN: dict[str, Any] = {
    "sessionID": "s1",
    "score": "2",
    "session": [{"content": "hi", "label": 0, "round": 1, "role": "c2b", "senti": 3}],
}


def _variant(base: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    record = copy.deepcopy(base)
    *parents, last = path.split(".")
    target: Any = record
    for key in parents:
        target = target[int(key)] if key.isdigit() else target[key]
    if value is KeyError:
        del target[int(last) if last.isdigit() else last]
    else:
        target[int(last) if last.isdigit() else last] = value
    return record


MHCH_CASES = [
    ("", None, True),
    ("mhch", 1, True),
    ("satisfaction", None, True),
    ("utterances.0.label", None, True),
    ("utterances.1.sentiment", "positive", True),
    ("mhch", 2, False),
    ("id", 3, False),
    ("id", KeyError, False),
    ("utterances", [], False),
    ("utterances", KeyError, False),
    ("satisfaction", "happy", False),
    ("utterances.0.role", "robot", False),
    ("utterances.0.role", KeyError, False),
    ("utterances.0.label", "maybe", False),
    ("utterances.0.sentiment", 1, False),
    ("utterances.0.text", 5, False),
    ("utterances.0.text", KeyError, False),  # neither text nor token ids
    ("utterances.1.token_ids", [1, -1], False),
    ("utterances.1.features", [], False),
    ("utterances.1.features.tf", ["x", 1], False),
    ("utterances.1.features.pos", [1, 1.5], False),
    ("utterances.1.features.sentiment_score", "high", False),
    ("utterances.1.features.raw_length", -1, False),
    ("utterances.0", "text", False),
]
RSSN_CASES = [
    ("", None, True),
    ("score", KeyError, True),
    ("score", 3, True),
    ("session.0.label", KeyError, True),
    ("session.0.senti", "5", True),
    ("sessionID", KeyError, True),
    ("score", 0, False),
    ("session", [], False),
    ("session.0.role", "agent", False),
    ("session.0.content", None, False),
    ("session.0.label", 2, False),
    ("session.0.senti", 6, False),
]


@pytest.mark.parametrize(("path", "value", "valid"), MHCH_CASES)
def test_mhch_schema_and_reader_agree(path: str, value: Any, valid: bool) -> None:
    record = _variant(GOOD_MHCH, path, value) if path else GOOD_MHCH
    schema_ok = jsonschema.Draft202012Validator(mhch_schema()).is_valid(record)
    reader_ok = not record_problems(record, "f:1")
    assert (schema_ok, reader_ok) == (valid, valid)


@pytest.mark.parametrize(("path", "value", "valid"), RSSN_CASES)
def test_rssn_schema_and_reader_agree(path: str, value: Any, valid: bool) -> None:
    record = _variant(GOOD_RSSN, path, value) if path else GOOD_RSSN
    schema_ok = jsonschema.Draft202012Validator(rssn_schema()).is_valid(record)
    found, problems = record_problems_any(record, "f:1", "f_0")
    assert (schema_ok, found == "rssn-json" and not problems) == (valid, valid)


def test_the_schemas_are_valid_json_schemas_listing_the_allowed_values() -> None:
    for schema in (mhch_schema(), rssn_schema()):
        jsonschema.Draft202012Validator.check_schema(schema)
    utterance = mhch_schema()["properties"]["utterances"]["items"]["properties"]
    assert utterance["role"]["enum"] == [r.value for r in Role]
    assert utterance["label"]["enum"] == [*(m.lower() for m in Handoff.__members__), None]
    assert utterance["sentiment"]["enum"] == ["negative", "neutral", "positive", None]
    assert len(utterance["sentiment"]["enum"]) == len(Sentiment) + 1
    satisfaction = mhch_schema()["properties"]["satisfaction"]["enum"]
    assert satisfaction == ["unsatisfied", "met", "well_satisfied", None] and len(Satisfaction) == 3


def test_validate_file_names_every_problem_by_line(tmp_path: Path) -> None:
    bad = _variant(_variant(GOOD_MHCH, "utterances.0.label", "maybe"), "utterances.1.role", "bot")
    rssn = _variant(GOOD_RSSN, "session.0.senti", 9)
    path = tmp_path / "mine.jsonl"
    lines = [json.dumps(GOOD_MHCH), json.dumps(bad), "{oops", "", json.dumps(rssn), json.dumps({"x": 1})]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    report = validate_file(path)
    assert report.records == 4 and report.dialogues == 1 and not report.ok
    assert [p[len(str(path)) :].split(":")[1].split(" ")[0] for p in report.problems] == [
        "2",
        "2",
        "3",
        "5",
        "6",
    ]
    assert "utterance 0: label must be one of normal, transferable or null" in report.problems[0]
    assert 'utterance 1: role must be "customer" or "agent"' in report.problems[1]
    assert "invalid JSON" in report.problems[2] and "senti code 9" in report.problems[3]
    assert 'an mhch dialogue needs an "utterances" list' in report.problems[4]
    assert report.format == "mixed"


def test_validate_file_accepts_a_json_list_and_a_clean_file(tmp_path: Path) -> None:
    path = tmp_path / "list.json"
    path.write_text(json.dumps([GOOD_RSSN, GOOD_RSSN]), encoding="utf-8")
    report = validate_file(path)
    assert report.ok and report.dialogues == 2 and report.format == "rssn-json"
    path.write_text("\n", encoding="utf-8")
    assert validate_file(path).problems == [f"{path}: file is empty"]


def test_the_readme_example_is_a_valid_dialogue_file(tmp_path: Path) -> None:
    import re

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text(encoding="utf-8")
    (example,) = re.findall(r"```jsonl\n(.*?)```", readme, re.DOTALL)
    path = tmp_path / "example.jsonl"
    path.write_text(example, encoding="utf-8")
    report = validate_file(path)
    assert report.ok and report.dialogues == 2 and report.format == "mhch-jsonl", report.problems
    validator = jsonschema.Draft202012Validator(mhch_schema())
    assert all(validator.is_valid(json.loads(line)) for line in example.splitlines())


def _utterance(role: str = "customer", text: str = "hello", label: str | None = "normal") -> dict:
    return {"role": role, "text": text, "label": label}


def test_a_byte_order_mark_and_capitalised_roles_read_as_plain_utf8(tmp_path: Path) -> None:
    """Spreadsheet and Windows exports: a BOM before line 1 and "Customer" are not errors."""
    from mhch.data.registry import load_dataset

    path = tmp_path / "export.jsonl"
    record = {"id": "a", "utterances": [_utterance("Customer"), _utterance("AGENT", label="transferable")]}
    path.write_bytes(b"\xef\xbb\xbf" + json.dumps(record).encode() + b"\n")
    assert validate_file(path).ok
    (dialogue,) = load_dataset(str(path)).parts["all"]
    assert [u.role for u in dialogue.utterances] == [Role.CUSTOMER, Role.AGENT]


def test_a_csv_file_is_named_as_csv_once_not_as_bad_json_per_row(tmp_path: Path) -> None:
    from mhch.data.readers import DatasetError
    from mhch.data.registry import load_dataset

    path = tmp_path / "logs.jsonl"
    path.write_text("id,role,text\n1,customer,hi\n2,agent,hello\n")
    report = validate_file(path)
    assert len(report.problems) == 1 and "looks comma-separated (CSV)" in report.problems[0]
    with pytest.raises(DatasetError, match=r"logs.jsonl:1: invalid JSON .*looks comma-separated.*JSON Lines"):
        load_dataset(str(path))
    path.write_text("{not json\n")  # broken JSON is not called CSV
    assert "CSV" not in validate_file(path).problems[0]


def test_pretty_printed_dialogues_are_named_once_with_the_fix(tmp_path: Path) -> None:
    """`jq .` output (each dialogue over many lines, token ids one per line, some of which are
    JSON on their own) is one problem with the command that fixes it, not an error per line,
    whether the first record or a later one is pretty-printed; one pretty-printed dialogue
    still reads, and a list on line 1 is blamed on line 1."""
    from mhch.data.readers import DatasetError
    from mhch.data.registry import load_dataset

    turns = [{**_utterance(), "token_ids": [3, 4, 5]}, _utterance("agent", label="transferable")]
    records = [{"id": f"c{i}", "utterances": turns} for i in range(3)]
    path = tmp_path / "pretty.jsonl"
    message = (
        f"{path}: 3 JSON records, not one per line; JSON Lines needs each dialogue on a line of its own "
        "(`jq -c . pretty.jsonl` rewrites it so), or give one JSON list of them"
    )
    for text in (
        "".join(json.dumps(r, indent=2) + "\n" for r in records),  # all pretty-printed
        json.dumps(records[0]) + "\n" + json.dumps(records[1], indent=2) + "\n" + json.dumps(records[2]),
        json.dumps(records[0]) + json.dumps(records[1]) + "\n" + json.dumps(records[2]) + "\n",  # 2 on a line
    ):
        path.write_text(text)
        assert validate_file(path).problems == [message], text
        with pytest.raises(DatasetError) as raised:
            load_dataset(str(path))
        assert str(raised.value) == message
    path.write_text("".join(json.dumps(r) + "\n" for r in records))  # the fix: the same, compact
    assert validate_file(path).ok and len(load_dataset(str(path)).parts["all"]) == 3
    path.write_text(json.dumps(records[0], indent=2))  # a single pretty-printed dialogue reads
    assert validate_file(path).ok and len(load_dataset(str(path)).parts["all"]) == 1
    path.write_text("[1, 2]\n" + json.dumps(records[0]) + "\n")  # a list first, then a record
    (problem,) = validate_file(path).problems
    assert problem.startswith(f"{path}:1 "), problem
    with pytest.raises(DatasetError, match=r"pretty.jsonl:1 "):
        load_dataset(str(path))
    # a pretty-printed list with a stray character after it: the list's own error, once
    path.write_text(json.dumps(records, indent=2) + "\n}\n")
    (problem,) = validate_file(path).problems
    assert "invalid JSON (Extra data)" in problem, problem
    with pytest.raises(DatasetError, match="invalid JSON \\(Extra data\\)"):
        load_dataset(str(path))


def test_validate_warns_of_text_the_service_would_refuse(tmp_path: Path) -> None:
    from mhch.data.format_schema import LONG_TEXT_CHARS
    from mhch.serving.app import ServiceLimits

    assert ServiceLimits().max_text_chars == LONG_TEXT_CHARS  # the warning names the service's default
    path = tmp_path / "long.jsonl"
    record = {
        "id": "chat-1",
        "utterances": [_utterance("customer", "a" * (LONG_TEXT_CHARS + 1)), _utterance()],
    }
    path.write_text(json.dumps(record) + "\n")
    (long,) = [w for w in validate_file(path).warnings if "longer than" in w]
    assert f"{path}:1 utterance 0 ({LONG_TEXT_CHARS + 1} characters)" in long and "--max-text-chars" in long


def test_validate_warns_of_what_reads_but_will_surprise(tmp_path: Path) -> None:
    path = tmp_path / "logs (1).jsonl"  # a browser download's name: the " (" is no line marker
    records = [
        {"id": "chat-1", "utterances": [_utterance(), _utterance("agent", "  ")]},
        {"id": "chat-1", "utterances": [_utterance()]},
        {"id": "chat-2", "utterances": [_utterance()]},
    ]
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    report = validate_file(path)
    assert report.ok and len(report.warnings) == 3
    repeated, empty, labels = report.warnings
    assert f"'chat-1' at {path}:1, {path}:2" in repeated and "will not join back" in repeated
    assert empty == f"1 utterance(s) with empty text: {path}:1 utterance 1"
    assert "none of the 4 labelled utterances is 'transferable'" in labels
    for r in records:
        r["id"] += str(records.index(r))
        for u in r["utterances"]:
            u.update(label=None, text="hi")
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    assert validate_file(path).warnings == [
        "no handoff labels: fine for `mhch predict`, but `mhch train` needs them"
    ]
    records[0]["utterances"][0]["label"] = "transferable"
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    assert validate_file(path).warnings == []


def test_warnings_beside_problems_say_which_records_they_count(tmp_path: Path) -> None:
    # Warnings are over the records that read: with a bad record beside them, each says so,
    # or "none of the 1 labelled utterances" would hide the bad record's transfer.
    path = tmp_path / "mixed.jsonl"
    bad = {"id": "a", "utterances": [_utterance()], "satisfaction": "bogus"}
    bad["utterances"][0]["label"] = "transferable"
    path.write_text(json.dumps(bad) + "\n" + json.dumps({"id": "b", "utterances": [_utterance()]}) + "\n")
    report = validate_file(path)
    assert len(report.problems) == 1 and len(report.warnings) == 1
    assert report.warnings[0].endswith("(of the 1 record(s) that read; the 1 with problems are not counted)")


def test_a_byte_that_is_not_utf8_is_named_by_line_and_a_directory_as_such(tmp_path: Path) -> None:
    path = tmp_path / "latin1.jsonl"
    good = json.dumps({"id": "a", "utterances": [_utterance()]})
    path.write_bytes(
        good.encode() + b"\n" + '{"id": "b", "utterances": [{"text": "caf\u00e9"}]}'.encode("latin-1")
    )
    report = validate_file(path)
    assert report.problems == [
        f"{path}:2: not UTF-8 text (byte 0xe9 at offset {len(good) + 41}); save the file as UTF-8"
    ]
    assert validate_file(tmp_path).problems == [f"{tmp_path}: is a directory, not a dialogue file"]
