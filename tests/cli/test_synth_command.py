"""`mhch data synth`: writes a readable file, refuses a missing directory."""

from __future__ import annotations

from typer.testing import CliRunner

from mhch.cli.main import app
from mhch.data.readers.jsonl import read_jsonl
from mhch.data.synth import (
    generate_dialogues,
)


def test_cli_writes_a_readable_file(tmp_path):
    out = tmp_path / "demo.jsonl"
    result = CliRunner().invoke(app, ["data", "synth", "--n", "25", "--seed", "4", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "wrote 25" in result.output
    assert read_jsonl(out) == generate_dialogues(25, seed=4)

    result = CliRunner().invoke(
        app, ["data", "synth", "--n", "5", "--start", "20", "--seed", "4", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert read_jsonl(out) == generate_dialogues(25, seed=4)[20:]


def test_cli_rejects_a_missing_directory(tmp_path):
    out = tmp_path / "missing" / "x.jsonl"
    result = CliRunner().invoke(app, ["data", "synth", "--n", "5", "--out", str(out)])
    assert result.exit_code == 2
    assert "does not exist" in result.output
    assert not out.parent.exists()
