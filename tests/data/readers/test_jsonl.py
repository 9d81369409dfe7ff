from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mhch.data.readers import DatasetError
from mhch.data.readers.jsonl import (
    dialogue_to_record,
    iter_jsonl,
    read_jsonl,
    record_problems,
    record_to_dialogue,
    write_jsonl,
)
from mhch.data.schema import Dialogue, Handoff, Role, Satisfaction, Sentiment, Utterance


def _dialogues() -> list[Dialogue]:
    return [
        Dialogue(
            id="d0",
            satisfaction=Satisfaction.WELL_SATISFIED,
            utterances=[
                Utterance(
                    Role.CUSTOMER,
                    token_ids=[4, 2137],
                    label=Handoff.TRANSFERABLE,
                    sentiment=Sentiment.NEGATIVE,
                    features={"tf": [0.16625173389911652, 1 / 3], "pos": [1, 2], "raw_length": 2},
                ),
                Utterance(Role.AGENT, token_ids=[], label=Handoff.NORMAL, features={"sentiment_score": 0.45}),
            ],
        ),
        Dialogue(id="d1", utterances=[Utterance(Role.AGENT, text="亲，您好")]),
    ]


def test_write_then_read_gives_equal_dialogues(tmp_path: Path) -> None:
    path = tmp_path / "out.jsonl"
    assert write_jsonl(iter(_dialogues()), path) == 2
    assert read_jsonl(path) == _dialogues()
    assert not (tmp_path / "out.part").exists()


def test_enums_are_written_by_name(tmp_path: Path) -> None:
    record = dialogue_to_record(_dialogues()[0])
    assert record["mhch"] == 1
    assert record["satisfaction"] == "well_satisfied"
    first = record["utterances"][0]
    assert (first["role"], first["label"], first["sentiment"]) == ("customer", "transferable", "negative")
    second = dialogue_to_record(_dialogues()[1])["utterances"][0]
    assert second["token_ids"] is None and second["label"] is None and second["text"] == "亲，您好"


def test_failed_write_leaves_neither_file_nor_part(tmp_path: Path) -> None:
    path = tmp_path / "out.jsonl"

    def broken():
        yield _dialogues()[0]
        raise RuntimeError("generator failed")

    with pytest.raises(RuntimeError):
        write_jsonl(broken(), path)
    assert list(tmp_path.iterdir()) == []


def test_errors_name_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.jsonl"
    good = json.dumps(dialogue_to_record(_dialogues()[1]), ensure_ascii=False)
    bad = dialogue_to_record(_dialogues()[0])
    bad["utterances"][0]["label"] = "maybe"
    path.write_text(good + "\n\n" + json.dumps(bad) + "\n", encoding="utf-8")
    with pytest.raises(
        DatasetError, match=r"bad\.jsonl:3: utterance 0: label must be one of normal, transferable"
    ):
        read_jsonl(path)
    path.write_text(good + "\n{not json\n", encoding="utf-8")
    it = iter_jsonl(path)
    assert next(it) == _dialogues()[1]
    with pytest.raises(DatasetError, match=r"bad\.jsonl:2: invalid JSON"):
        next(it)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: r.update(mhch=2), '"mhch" is the format version and must be 1'),
        (lambda r: r["utterances"][0].update(token_ids=None, text=None), "needs text .* or token_ids"),
        (lambda r: r["utterances"][0].pop("role"), "utterance 0: no role"),
        (lambda r: r.update(utterances=[]), "has no utterances"),
        (lambda r: r["utterances"][0].update(role="robot"), 'role must be "customer" or "agent"'),
        (lambda r: r["utterances"][0].update(token_ids=[1, -2]), "token_ids must be a list of non-negative"),
        (lambda r: r.update(satisfaction="happy"), "satisfaction must be one of"),
        (lambda r: r.pop("id"), 'no "id"'),
        (lambda r: r.update(id=True), "id must be a string, got true"),  # JSON's spelling, not Python's
    ],
)
def test_bad_records_are_rejected(change, message: str) -> None:
    record = dialogue_to_record(_dialogues()[0])
    change(record)
    with pytest.raises(DatasetError, match=message):
        record_to_dialogue(record, "f.jsonl:7")


def test_the_format_marker_is_optional() -> None:
    record = dialogue_to_record(_dialogues()[0])
    del record["mhch"]
    assert record_to_dialogue(record, "f.jsonl:1") == _dialogues()[0]


def test_every_problem_of_a_record_is_collected_and_the_error_names_the_format() -> None:
    record = dialogue_to_record(_dialogues()[0])
    record["utterances"][0]["label"] = "maybe"
    record["utterances"][1]["role"] = "robot"
    record["satisfaction"] = "happy"
    problems = record_problems(record, "f.jsonl:7")
    assert [p.split(": ", 2)[1] for p in problems] == [
        "utterance 0",
        "utterance 1",
        'satisfaction must be one of unsatisfied, met, well_satisfied or null, got "happy"',
    ]
    with pytest.raises(
        DatasetError,
        match=r"f\.jsonl:7: utterance 0: label .* \(and 2 more problems in this record\) \[read as mhch",
    ):
        record_to_dialogue(record, "f.jsonl:7")


def test_an_rssn_record_in_an_mhch_file_is_named() -> None:
    with pytest.raises(DatasetError, match=r'has "session", so it looks like an RSSN raw dialogue'):
        record_to_dialogue({"id": "x", "session": []}, "f.jsonl:1")


def test_numpy_feature_values_are_written_as_plain_numbers(tmp_path: Path) -> None:
    d = Dialogue(
        "n", [Utterance(Role.AGENT, token_ids=[1], features={"tf": np.array([0.5]), "n": np.int64(3)})]
    )
    write_jsonl([d], tmp_path / "n.jsonl")
    (back,) = read_jsonl(tmp_path / "n.jsonl")
    assert back.utterances[0].features == {"tf": [0.5], "n": 3}


@pytest.mark.parametrize(
    ("feature", "value", "message"),
    [
        ("sentiment_score", "high", r"features.sentiment_score must be a finite number in \[0, 1\]"),
        # the ranges the service accepts: a training file must not hold what live input may not
        ("sentiment_score", 3, r"features.sentiment_score must be a finite number in \[0, 1\], got 3"),
        ("sentiment_score", -0.05, "features.sentiment_score must be a finite number in"),
        ("tf", [0.5, 5], r"features.tf must hold scaled term frequencies in \[0, 1\], got \[0.5, 5\]"),
        ("tf", [-0.1, 0.5], "features.tf must hold scaled term frequencies in"),
        ("sentiment_score", float("nan"), "features.sentiment_score must be a finite number"),
        ("sentiment_score", True, "features.sentiment_score must be a finite number"),
        ("tf", "x", "features.tf must be a list of finite numbers, got 'x'"),
        ("tf", [0.5, "x"], "features.tf must be a list of finite numbers"),
        ("tf", [0.5], "features.tf has 1 entries for 2 token ids"),
        ("pos", [1, -1], "features.pos must be a list of tag ids"),
        ("raw_length", 2.5, "features.raw_length must be a non-negative integer"),
    ],
)
def test_feature_values_are_checked_naming_file_line_and_field(
    tmp_path: Path, feature: str, value: object, message: str
) -> None:
    # One bad value on one utterance is an error: it used to fail inside the batcher without
    # a file or line (sentiment_score "high"), or switch the feature off unnoticed (tf "x").
    good = json.dumps(dialogue_to_record(_dialogues()[1]), ensure_ascii=False)
    bad = dialogue_to_record(_dialogues()[0])
    bad["utterances"][0]["features"][feature] = value
    path = tmp_path / "bad.jsonl"
    path.write_text(good + "\n" + json.dumps(bad) + "\n", encoding="utf-8")
    with pytest.raises(DatasetError, match=rf"bad\.jsonl:2: utterance 0: {message}"):
        read_jsonl(path)
