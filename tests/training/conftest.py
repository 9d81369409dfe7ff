"""Fixtures of the trainer tests: a tiny hand-built dataset written to tmp as mhch JSONL."""

from __future__ import annotations

from pathlib import Path

import pytest
from training_helpers import make_dialogues

from mhch.data.readers.jsonl import write_jsonl


@pytest.fixture
def tiny_jsonl(tmp_path: Path) -> Path:
    path = tmp_path / "tiny.jsonl"
    write_jsonl(make_dialogues(60, seed=0), path)
    return path
