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
