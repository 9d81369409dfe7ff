"""The one error report every command uses."""

from __future__ import annotations

import pytest

from mhch.cli.output import EXIT_LIBRARY_ERROR, fail


def test_fail_prints_one_verbatim_line_on_stderr_and_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    exit_ = fail("no file [clothing/eval.pkl] under /data")
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err == "error: no file [clothing/eval.pkl] under /data\n"  # brackets are not markup
    assert exit_.exit_code == EXIT_LIBRARY_ERROR == 2


def test_tables_in_a_log_are_drawn_wide_enough_to_read(monkeypatch: pytest.MonkeyPatch) -> None:
    """Rich draws 80 columns when stdout is not a terminal, which cut the dry run's columns."""
    from mhch.cli import output

    monkeypatch.delenv("COLUMNS", raising=False)
    monkeypatch.setattr(output.sys.stdout, "isatty", lambda: False)
    assert output.table_width() == output.LOG_WIDTH
    monkeypatch.setenv("COLUMNS", "100")  # the user's choice wins
    assert output.table_width() is None
