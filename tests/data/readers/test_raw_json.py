"""The raw RSSN-schema JSON / JSON Lines reader."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mhch.data.readers import DatasetError
from mhch.data.readers.jsonl import write_jsonl
from mhch.data.readers.raw_json import read_json_dialogues, read_json_file
from mhch.data.schema import Handoff, Role, Satisfaction, Sentiment

REPO = Path(__file__).resolve().parents[3]
FIXTURE = REPO / "tests" / "fixtures" / "raw_dialogues.jsonl"


def test_raw_jsonl_fixture_maps_codes() -> None:
    dialogues, schema = read_json_file(FIXTURE)
    assert schema == "rssn-json" and len(dialogues) == 12
    first = dialogues[0]
    assert first.id == "zh_1" and first.satisfaction is Satisfaction.UNSATISFIED
    assert [u.role for u in first.utterances] == [Role.CUSTOMER, Role.AGENT] * 2 + [Role.CUSTOMER]
    assert [int(u.label) for u in first.utterances] == [0, 0, 1, 1, 1]
    assert [u.sentiment for u in first.utterances] == [
        Sentiment.NEUTRAL,
        Sentiment.POSITIVE,
        Sentiment.NEGATIVE,
        Sentiment.NEUTRAL,
        Sentiment.NEGATIVE,
    ]
    assert (
        first.utterances[0].text == "你好，我买的衣服什么时候发货？" and first.utterances[0].token_ids is None
    )


def _raw(**changes) -> dict:
    turn = {"content": "hi", "label": "1", "round": 0, "role": "c", "senti": "2"}
    turn.update(changes.pop("turn", {}))
    record = {
        "score": 2,
        "session": [turn, {"content": "ok", "label": 0, "round": 1, "role": "b", "senti": 5}],
    }
    record.update(changes)
    return record


def test_json_list_with_short_roles_and_string_codes(tmp_path: Path) -> None:
    path = tmp_path / "chats.json"
    path.write_text(json.dumps([_raw(), _raw(sessionID="s9", score="3")], indent=2), encoding="utf-8")
    a, b = read_json_dialogues(path)
    assert (a.id, b.id) == ("chats_0", "s9")
    assert (a.satisfaction, b.satisfaction) == (Satisfaction.MET, Satisfaction.WELL_SATISFIED)
    assert [(u.role, u.label, u.sentiment) for u in a.utterances] == [
        (Role.CUSTOMER, Handoff.TRANSFERABLE, Sentiment.NEGATIVE),
        (Role.AGENT, Handoff.NORMAL, Sentiment.POSITIVE),
    ]


def test_unannotated_fields_are_none(tmp_path: Path) -> None:
    record = _raw()
    del record["score"]
    for turn in record["session"]:
        del turn["label"], turn["senti"]
    path = tmp_path / "live.jsonl"
    path.write_text(json.dumps(record) + "\n", encoding="utf-8")
    (d,) = read_json_dialogues(path)
    assert d.satisfaction is None and all(u.label is None and u.sentiment is None for u in d.utterances)


@pytest.mark.parametrize(
    ("record", "message"),
    [
        (_raw(turn={"role": "agent"}), r"dialogue 1\), utterance 0: role must be one of b, b2c, c, c2b"),
        (_raw(turn={"label": 2}), r"utterance 0: handoff label code 2 out of range"),
        (_raw(turn={"senti": 6}), r"utterance 0: senti code 6 out of range"),
        (_raw(turn={"label": True}), r"utterance 0: handoff label code True out of range"),
        (_raw(turn={"content": None}), r"utterance 0: content must be a string"),
        (_raw(score="0"), r"dialogue 1\): score code 0 out of range"),
        (_raw(session=[]), r"dialogue 1\): empty dialogue"),
        ({"id": "x"}, r'an mhch dialogue needs an "utterances" list, an RSSN raw dialogue a "session" list'),
        (
            _raw(turn={"role": "agent", "senti": 9}),
            r"role must be .* \(and 1 more problem in this record\) \[read as RSSN",
        ),
    ],
)
def test_bad_raw_records(tmp_path: Path, record: dict, message: str) -> None:
    path = tmp_path / "bad.jsonl"
    path.write_text(json.dumps(_raw()) + "\n" + json.dumps(record) + "\n", encoding="utf-8")
    with pytest.raises(DatasetError, match=message) as err:
        read_json_dialogues(path)
    assert str(err.value).startswith(f"{path}:2")


def test_a_record_with_utterances_and_no_marker_is_read_as_mhch(tmp_path: Path) -> None:
    path = tmp_path / "own.jsonl"
    record = {"id": "a", "utterances": [{"role": "customer", "text": "hello", "label": "normal"}]}
    path.write_text(json.dumps(record) + "\n", encoding="utf-8")
    dialogues, schema = read_json_file(path)
    assert schema == "mhch-jsonl" and dialogues[0].utterances[0].text == "hello"


def test_invalid_json_and_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "broken.jsonl"
    path.write_text(json.dumps(_raw()) + "\n{oops\n", encoding="utf-8")
    with pytest.raises(DatasetError, match=r"broken\.jsonl:2: invalid JSON"):
        read_json_dialogues(path)
    path.write_text("  \n", encoding="utf-8")
    with pytest.raises(DatasetError, match="file is empty"):
        read_json_dialogues(path)


def test_mhch_jsonl_is_detected(tmp_path: Path) -> None:
    originals = read_json_dialogues(FIXTURE)
    path = tmp_path / "export.jsonl"
    write_jsonl(originals, path)
    dialogues, schema = read_json_file(path)
    assert schema == "mhch-jsonl" and dialogues == originals
