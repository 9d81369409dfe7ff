"""Offline decisions: `mhch predict`'s file of one JSON line per utterance."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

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
