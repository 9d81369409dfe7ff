"""cli/main.py assembles every command module's commands, also when run as a module."""

from __future__ import annotations

import os
import subprocess
import sys

from typer.testing import CliRunner

from mhch.cli.main import app

TOP_LEVEL = ["train", "evaluate", "reproduce", "report", "serve", "predict", "threshold", "data"]
DATA = ["list", "download", "verify", "stats", "export", "synth"]


def _listed(help_text: str) -> list[str]:
    """Command names of a rich help panel, in the order shown."""
    rows = [line.strip("│ ").split() for line in help_text.splitlines() if line.startswith("│ ")]
    return [row[0] for row in rows if row and not row[0].startswith("-")]


def test_help_lists_every_command_in_order() -> None:
    runner = CliRunner()
    top = runner.invoke(app, ["--help"], env={"COLUMNS": "200"})
    assert top.exit_code == 0, top.output
    assert [name for name in _listed(top.output) if name in TOP_LEVEL] == TOP_LEVEL
    data = runner.invoke(app, ["data", "--help"], env={"COLUMNS": "200"})
    assert [name for name in _listed(data.output) if name in DATA] == DATA


def test_python_dash_m_runs_the_same_app() -> None:
    # Run as __main__, the module must still see the commands (they once registered on a
    # second copy of mhch.cli.main and `python -m` listed none).
    result = subprocess.run(
        [sys.executable, "-m", "mhch.cli.main", "--help"],
        capture_output=True,
        text=True,
        env={**os.environ, "COLUMNS": "200"},
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert [name for name in _listed(result.stdout) if name in TOP_LEVEL] == TOP_LEVEL
