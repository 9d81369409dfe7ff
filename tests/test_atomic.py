"""mhch.atomic: a written file gets the mode a plain open() would give it (mkstemp's is 0600), or
keeps the mode of the file it replaces."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from mhch import atomic


@pytest.mark.skipif(os.name != "posix", reason="POSIX file modes")
def test_new_files_follow_the_umask_and_replaced_files_keep_their_mode(tmp_path: Path) -> None:
    mask = os.umask(0)
    os.umask(mask)
    new = tmp_path / "metrics.json"
    atomic.write_json_atomic(new, {"f1": 0.5})
    assert stat.S_IMODE(new.stat().st_mode) == 0o666 & ~mask
    new.chmod(0o640)
    atomic.write_json_atomic(new, {"f1": 0.6})
    assert stat.S_IMODE(new.stat().st_mode) == 0o640
    new.chmod(0o444)  # read-only records (unpacked so) are still replaced, and stay read-only
    atomic.write_json_atomic(new, {"f1": 0.7})
    assert stat.S_IMODE(new.stat().st_mode) == 0o444 and "0.7" in new.read_text(encoding="utf-8")
    assert not list(tmp_path.glob(".*.tmp"))


@pytest.mark.skipif(os.name != "posix", reason="POSIX file modes")
def test_the_umask_is_read_at_each_write(tmp_path: Path) -> None:
    old = os.umask(0o077)
    try:
        atomic.write_text_atomic(tmp_path / "private.txt", "x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "private.txt").stat().st_mode) == 0o600


def test_json_files_are_strict_json_with_undefined_numbers_as_null(tmp_path: Path) -> None:
    import json
    import math

    record = {"auc": math.nan, "parts": [{"x": math.inf}, (1.5, -math.inf)], "flag": None, "n": 3}
    expected = {"auc": None, "parts": [{"x": None}, [1.5, None]], "flag": None, "n": 3}
    atomic.write_json_atomic(tmp_path / "m.json", record)
    atomic.write_lines_atomic(tmp_path / "e.jsonl", [record])
    atomic.append_json_line(tmp_path / "e.jsonl", record)
    texts = [(tmp_path / "m.json").read_text(), *(tmp_path / "e.jsonl").read_text().splitlines()]
    assert len(texts) == 3
    for text in texts:  # Python's json would accept NaN; strict parsers (jq, JavaScript) do not
        assert json.loads(text, parse_constant=lambda name: pytest.fail(name)) == expected
    assert record["auc"] != record["auc"]  # the caller's object is left as it was
