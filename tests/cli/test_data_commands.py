"""`mhch data list|download|verify|stats|export`: output, exit codes, one-line errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from download_mirror import mirror_clothing
from typer.testing import CliRunner

from mhch.cli.main import app
from mhch.data.readers.jsonl import read_jsonl

runner = CliRunner()


def test_list_shows_present_and_missing_files(data_dir: Path) -> None:
    result = runner.invoke(app, ["data", "list", "--data-dir", str(data_dir)], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    rows = {line.split("│")[1].strip(): line for line in result.output.splitlines() if line.count("│") == 5}
    assert "clothing/eval.pkl, clothing/test.pkl, clothing/vocab.pkl" in rows["clothing"]
    assert rows["clothing"].rstrip("│ ").endswith("clothing/train.pkl")
    assert "makeup2/train.pkl, makeup2/vocab.pkl" in rows["makeup2"]
    assert "ssa/makeup.zip" in rows["ssa-makeup"]


def test_stats_json(data_dir: Path) -> None:
    result = runner.invoke(app, ["data", "stats", "makeup2", "--data-dir", str(data_dir), "--json"])
    assert result.exit_code == 0, result.output
    stats = json.loads(result.output)
    pooled = stats["parts"]["pooled"]
    assert (pooled["dialogues"], pooled["transferable"], pooled["normal"]) == (708, 1634, 16732)
    assert pooled["satisfaction"] == {"unsatisfied": 236, "met": 236, "well_satisfied": 236}


def test_stats_table(data_dir: Path) -> None:
    result = runner.invoke(app, ["data", "stats", "clothing", "--data-dir", str(data_dir)])
    assert result.exit_code == 0
    pooled = next(line for line in result.output.splitlines() if line.strip().startswith("pooled"))
    assert pooled.split()[:6] == ["pooled", "700", "6853", "9.79", "1321", "5532"]


@pytest.mark.parametrize("name", ["clothing", "makeup2"])
def test_export_reads_back_identical(tmp_path: Path, data_dir: Path, name: str, request) -> None:
    out = tmp_path / f"{name}.jsonl"
    result = runner.invoke(app, ["data", "export", name, "--out", str(out), "--data-dir", str(data_dir)])
    assert result.exit_code == 0, result.output
    assert "wrote 700 dialogues" in result.output or "wrote 708 dialogues" in result.output
    assert read_jsonl(out) == request.getfixturevalue(name).all_dialogues()


def test_export_one_part(tmp_path: Path, data_dir: Path, makeup2) -> None:
    out = tmp_path / "eval.jsonl"
    args = ["data", "export", "makeup2", "--part", "eval", "--out", str(out), "--data-dir", str(data_dir)]
    assert runner.invoke(app, args).exit_code == 0
    assert read_jsonl(out) == makeup2.parts["eval"]
    result = runner.invoke(app, [*args[:3], "--part", "train", *args[5:]])
    assert result.exit_code == 2 and "has no part 'train'" in result.output


def test_library_errors_are_one_line_with_exit_2(tmp_path: Path) -> None:
    result = runner.invoke(
        app, ["data", "stats", "makeup1", "--data-dir", str(tmp_path)], env={"COLUMNS": "300"}
    )
    assert result.exit_code == 2
    assert "Traceback" not in result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and len(lines[0]) > 100  # never wrapped, whatever the terminal width
    assert lines[0].startswith("error: dataset 'makeup1': missing under")
    assert "mhch data download makeup1" in lines[0]
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"session": [{"content": "x", "role": "robot"}]}\n', encoding="utf-8")
    result = runner.invoke(app, ["data", "stats", str(bad)])
    assert result.exit_code == 2 and "role must be one of b, b2c, c, c2b" in result.output


def test_verify_reports_a_mismatch_with_exit_2(tmp_path: Path, data_dir: Path) -> None:
    (tmp_path / "makeup2").mkdir()
    shutil.copyfile(data_dir / "makeup2" / "eval.pkl", tmp_path / "makeup2" / "eval.pkl")
    with (tmp_path / "makeup2" / "eval.pkl").open("ab") as f:
        f.write(b"\0")
    result = CliRunner().invoke(app, ["data", "verify", "makeup2", "--data-dir", str(tmp_path)])
    assert result.exit_code == 2
    assert "makeup2/eval.pkl: mismatch" in result.output


def test_cli_download_reports_failures_with_exit_2(tmp_path: Path, data_dir: Path, serve) -> None:
    base = serve(mirror_clothing(tmp_path / "mirror", data_dir))
    args = ["data", "download", "clothing", "--data-dir", str(tmp_path / "d"), "--base-url", base]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2
    assert "clothing/eval.pkl: downloaded" in result.output
    assert "clothing/train.pkl: FAILED" in result.output and "Traceback" not in result.output


def test_schema_prints_the_json_schema_with_the_allowed_values() -> None:
    result = runner.invoke(app, ["data", "schema"])
    assert result.exit_code == 0, result.output
    schema = json.loads(result.output)
    utterance = schema["properties"]["utterances"]["items"]["properties"]
    assert utterance["role"]["enum"] == ["customer", "agent"]
    assert utterance["label"]["enum"] == ["normal", "transferable", None]
    rssn = json.loads(runner.invoke(app, ["data", "schema", "--format", "rssn"]).output)
    assert rssn["properties"]["session"]["items"]["properties"]["role"]["enum"] == ["b", "b2c", "c", "c2b"]
    result = runner.invoke(app, ["data", "schema", "--format", "csv"])
    assert result.exit_code == 2 and "unknown format 'csv'" in result.output


def test_validate_lists_every_problem_and_exits_1(tmp_path: Path) -> None:
    path = tmp_path / "mine.jsonl"
    good = {"id": "a", "utterances": [{"role": "customer", "text": "hi", "label": "normal"}]}
    bad = {"id": "b", "utterances": [{"role": "bot", "text": "hi", "label": "yes"}]}
    path.write_text(f"{json.dumps(good)}\n{json.dumps(bad)}\n", encoding="utf-8")
    result = runner.invoke(app, ["data", "validate", str(path)])
    assert result.exit_code == 1, result.output
    assert f'{path}:2 (dialogue 1): utterance 0: role must be "customer" or "agent"' in result.output
    assert f"{path}:2 (dialogue 1): utterance 0: label must be one of normal, transferable" in result.output
    assert "2 JSON records, format mhch-jsonl: 2 problem(s)" in result.output
    path.write_text(f"{json.dumps(good)}\n", encoding="utf-8")
    result = runner.invoke(app, ["data", "validate", str(path)])
    assert (
        result.exit_code == 0
        and "1 JSON records, format mhch-jsonl: no problems (1 warning(s))" in result.output
    )
    assert f"warning: {path}: none of the 1 labelled utterances is 'transferable'" in result.output
    result = runner.invoke(app, ["data", "validate", str(tmp_path / "nope.jsonl")])
    assert result.exit_code == 2 and "no such file" in result.output


def test_stats_shows_the_derivation_of_ssa_makeup_train(tmp_path: Path) -> None:
    from ssa_corpus import write_corpus

    root = write_corpus(tmp_path / "data")
    result = runner.invoke(
        app, ["data", "stats", "ssa-makeup-train", "--data-dir", str(root)], env={"COLUMNS": "200"}
    )
    assert result.exit_code == 0, result.output
    rows = {line.split()[0]: line.split()[1:] for line in result.output.splitlines() if line.strip()}
    assert rows["train"][:6] == ["2", "3", "1.50", "0", "0", "3"]
    assert rows["fresh_ids"] == ["2"] and rows["map_ambiguous_types"] == ["2"]
    assert rows["dropped_duplicates"] == ["2", "(train_0,", "train_2)"]
    as_json = runner.invoke(app, ["data", "stats", "ssa-makeup-train", "--data-dir", str(root), "--json"])
    assert json.loads(as_json.output)["details"]["vocab_size"] == 10057


def test_silver_json(data_dir: Path) -> None:
    result = runner.invoke(app, ["data", "silver", "makeup2", "--data-dir", str(data_dir), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert list(report)[:3] == ["eval", "test", "pooled"] and len(report) == 8
    assert report["pooled"]["customer"]["precision"] == 1.0


def test_silver_counts_what_the_rule_labels_in_ssa_makeup_train(tmp_path: Path) -> None:
    from ssa_corpus import write_corpus

    root = write_corpus(tmp_path / "data")
    result = runner.invoke(app, ["data", "silver", "ssa-makeup-train", "--data-dir", str(root), "--json"])
    assert result.exit_code == 0, result.output
    counts = json.loads(result.output)
    assert (
        set(counts["train"]) == {"all", "customer", "agent"} and counts["train"]["agent"]["transferable"] == 0
    )
    table = runner.invoke(
        app, ["data", "silver", "ssa-makeup-train", "--data-dir", str(root)], env={"COLUMNS": "200"}
    )
    assert table.exit_code == 0 and "no gold to compare" in table.output
