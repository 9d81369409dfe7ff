"""Offline decisions: `mhch predict`'s file of one JSON line per utterance."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from serving_helpers import FIXTURE, TinyRun

from mhch.serving.batch import predict_file


def test_predict_file_writes_one_row_per_utterance(tiny_run: TinyRun, tmp_path: Path) -> None:
    run = dataclasses.replace(tiny_run.run, threshold=0.3)
    out = tmp_path / "pred" / "rows.jsonl"
    summary = predict_file(run, FIXTURE, out)
    rows, scored = summary.rows, summary.scored
    lines = [json.loads(line) for line in out.read_text(encoding="utf-8").splitlines()]
    total = sum(len(json.loads(line)["session"]) for line in FIXTURE.read_text(encoding="utf-8").splitlines())
    assert rows == len(lines) == total
    assert scored == sum(1 for r in lines if r["scored"])
    first = lines[0]
    assert first["dialogue_id"] == "zh_1" and first["index"] == 0 and first["role"] == "customer"
    assert first["label"] == "normal"
    # the join key even where ids repeat: each dialogue's place in the file
    starts = [r["dialogue_index"] for r in lines if r["index"] == 0]
    assert starts == list(range(len(starts))) and lines[-1]["dialogue_index"] == len(starts) - 1
    assert first["transfer"] == (first["transfer_probability"] > 0.3)
    assert len(first["user_state"]) == 3
    assert [p.name for p in out.parent.iterdir()] == ["rows.jsonl"]


def _write(path: Path, *records: dict) -> Path:
    path.write_text("".join(json.dumps(r, ensure_ascii=False) + "\n" for r in records), encoding="utf-8")
    return path


def test_a_file_is_checked_utterance_by_utterance_as_the_service_checks_a_request(
    tiny_run: TinyRun, tmp_path: Path
) -> None:
    # A raw-text run given token ids: ids of another vocabulary would be read as its own. The
    # service answers 422; a file gets the same refusal, naming where, and no output file.
    out = tmp_path / "rows.jsonl"
    text_then_ids = {
        "id": "p",
        "utterances": [{"role": "customer", "text": "你好"}, {"role": "customer", "token_ids": [2, 3]}],
    }
    with pytest.raises(
        ValueError, match=r"ids\.jsonl: dialogue 0 \('p'\) utterance 1: this model was trained on raw text"
    ):
        predict_file(tiny_run.run, _write(tmp_path / "ids.jsonl", text_then_ids), out)
    assert not out.exists()
    # A token-id run (no vocabulary): the features it trained with are required, ids must fit.
    ids_run = dataclasses.replace(tiny_run.run, vocab=None)
    features = {"tf": [0.5, 0.25], "pos": [1, 2], "sentiment_score": 0.5}
    without = {"id": "q", "utterances": [{"role": "customer", "token_ids": [2, 3]}]}
    with pytest.raises(
        ValueError, match=r"dialogue 0 \('q'\) utterance 0: this model needs the per-utterance"
    ):
        predict_file(ids_run, _write(tmp_path / "nofeat.jsonl", without), out)
    too_big = {"id": "r", "utterances": [{"role": "customer", "token_ids": [2, 10**6], "features": features}]}
    with pytest.raises(
        ValueError, match=r"\('r'\) utterance 0: token id 1000000 is outside the model's vocabulary"
    ):
        predict_file(ids_run, _write(tmp_path / "big.jsonl", too_big), out)
    assert not out.exists()
    good = {"id": "s", "utterances": [{"role": "customer", "token_ids": [2, 3], "features": features}]}
    assert predict_file(ids_run, _write(tmp_path / "good.jsonl", good), out).rows == 1


def test_predict_notes_text_mostly_unknown_to_the_run_vocabulary(tiny_run: TinyRun, tmp_path: Path) -> None:
    out = tmp_path / "rows.jsonl"
    # Its own training text: every token is in the vocabulary (min_count 1), so no note.
    own = [
        {"id": d.id, "utterances": [{"role": u.role.value, "text": u.text} for u in d.utterances]}
        for d in tiny_run.raw_split.train[:3]
    ]
    summary = predict_file(tiny_run.run, _write(tmp_path / "own.jsonl", *own), out)
    assert summary.tokens > 0 and summary.unknown == 0 and summary.vocabulary_note() is None
    # English text for a (mostly) Chinese vocabulary: 4 of its 5 words are unknown; the note says so.
    english = {"id": "en", "utterances": [{"role": "customer", "text": "where is my parcel please"}]}
    summary = predict_file(tiny_run.run, _write(tmp_path / "en.jsonl", english), out)
    assert (summary.unknown, summary.tokens) == (4, 5)
    assert "80% of the input's 5 tokens are not in the run's vocabulary" in (summary.vocabulary_note() or "")
    # The line sits at UNKNOWN_SHARE_NOTE; a run without a vocabulary (token ids) counts nothing.
    assert dataclasses.replace(summary, unknown=1, tokens=10).vocabulary_note() is None
    assert dataclasses.replace(summary, unknown=2, tokens=10).vocabulary_note() is not None
    ids_run = dataclasses.replace(tiny_run.run, vocab=None)
    features = {"tf": [0.5, 0.25], "pos": [1, 2], "sentiment_score": 0.5}
    unk = {"id": "u", "utterances": [{"role": "customer", "token_ids": [1, 1], "features": features}]}
    assert predict_file(ids_run, _write(tmp_path / "ids.jsonl", unk), out).tokens == 0
