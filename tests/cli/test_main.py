"""cli/main.py assembles every command module's commands, also when run as a module; every
command answers bad arguments and bad files with a clear error, never a traceback."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from mhch.cli.main import app

TOP_LEVEL = [
    "train",
    "evaluate",
    "reproduce",
    "report",
    "serve",
    "predict",
    "threshold",
    "data",
    "embeddings",
]
DATA = ["list", "download", "verify", "stats", "silver", "export", "synth"]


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


# --- every command, bad arguments and bad files: a clear error, never a traceback --------


def _command_paths() -> list[str]:
    """Every command the app registers, walked from its click tree ("train", "data stats")."""
    import typer.main

    def walk(command, prefix: str) -> list[str]:
        sub = getattr(command, "commands", None)
        if sub is None:
            return [prefix.strip()]
        return [path for name, child in sub.items() for path in walk(child, f"{prefix} {name}")]

    return walk(typer.main.get_command(app), "")


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A trained run, good and bad dialogue files, and run directories damaged in several ways."""
    from training_helpers import make_dialogues

    from mhch.data.readers.jsonl import dialogue_to_record, write_jsonl
    from mhch.training.config import RunConfig
    from mhch.training.trainer import train_run

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("cli-errors")
    dialogues = make_dialogues(30, seed=0)
    write_jsonl(dialogues, root / "good.jsonl")
    config = RunConfig(model="logreg", data=str(root / "good.jsonl"), epochs=1, batch_size=8)
    train_run(config, root / "run", progress=False)

    def dialogue_file(name: str, edit) -> Path:
        records = [json.loads(json.dumps(dialogue_to_record(d))) for d in dialogues]  # deep copies
        edit(records[2])  # line 3
        (root / name).write_text("".join(json.dumps(r) + "\n" for r in records), encoding="utf-8")
        return root / name

    def score_high(record: dict) -> None:
        for u in record["utterances"]:
            u["features"]["sentiment_score"] = "high"

    def damaged(name: str, edit) -> Path:
        target = Path(shutil.copytree(root / "run", root / name))
        meta = json.loads((target / "meta.json").read_text())
        edit(meta)
        (target / "meta.json").write_text(json.dumps(meta))
        return target

    (root / "grid.toml").write_text("this is = not [toml\n")
    (root / "not-json.jsonl").write_text("{oops\n")
    (root / "no-runs").mkdir()
    return {
        "root": root,
        "no_runs": root / "no-runs",
        "good": root / "good.jsonl",
        "run": root / "run",
        "score_high": dialogue_file("score_high.jsonl", score_high),
        "tf_x": dialogue_file("tf_x.jsonl", lambda r: r["utterances"][1]["features"].update(tf="x")),
        "not_json": root / "not-json.jsonl",
        "grid": root / "grid.toml",
        "wrong_vocab": damaged("wrong_vocab", lambda m: m["data_info"].update(vocab_size=5)),
        "raw_no_vocab": damaged("raw_no_vocab", lambda m: m.update(raw_text=True)),
        "bad_meta": damaged("bad_meta", lambda m: m["data_info"].update(vocab_size="many")),
    }


def _cases(f: dict[str, Path]) -> dict[str, list[tuple[list[str], str]]]:
    """(arguments, text the error must contain) for every command; a new command needs its own."""
    root, run, good = f["root"], str(f["run"]), str(f["good"])
    return {
        "train": [
            (["--model", "logreg", "--data", str(f["score_high"]), "--out", str(root / "t1")],
             "score_high.jsonl:3 (dialogue 2): utterance 0: features.sentiment_score must be a finite"),
            (["--model", "logreg", "--data", str(f["tf_x"]), "--out", str(root / "t2")],
             "tf_x.jsonl:3 (dialogue 2): utterance 1: features.tf must be a list of finite numbers"),
            (["--model", "logreg", "--data", good, "--epochs", "many"], "Invalid value for '--epochs'"),
            (["--model", "logreg", "--data", good, "--device", "toaster", "--out", str(root / "t3")],
             "not a torch device"),
            (["--model", "logreg", "--data", good, "--out", good], "is a file, not a run directory"),
            (["--model", "nope", "--data", good, "--out", str(root / "t4")], "unknown model"),
            (["--model", "dami", "--data", good, "--word-vectors", "glove", "--out", str(root / "t5")],
             "word_vectors: Input should be 'dataset', 'word2vec' or 'word2vec-only'"),
            (["--model", "logreg", "--data", good, "--extra-train-labels", "gold", "--out", str(root / "t6")],
             "extra_train_labels: Input should be 'silver'"),
            (["--model", "logreg", "--data", good, "--extra-train", "ssa-makeup-train",
              "--out", str(root / "t7")], "in the word ids of 'makeup2', not of 'good'"),  # dataset first
        ],
        "evaluate": [
            ([str(f["wrong_vocab"])], "data_info.vocab_size 5"),
            ([str(f["bad_meta"])], "data_info.vocab_size must be a positive integer"),
            ([str(f["raw_no_vocab"])], "trained on raw text"),
            ([run, "--split", "bogus"], "unknown split part"),
            ([run, "--predictions", str(root)], "is a directory"),
            ([good], "no such run directory"),
        ],
        "reproduce": [
            (["--grid", str(f["grid"]), "--dry-run"], "not valid TOML"),
            (["--grid", str(root / "none.toml"), "--dry-run"], "cannot read grid file"),
            (["--jobs", "0", "--dry-run"], "Invalid value for '--jobs'"),
            (["--seeds", "a,b", "--dry-run"], "--seeds takes integers"),
        ],
        "report": [([str(root / "nope")], "no runs/ directory")],
        "models": [(["dmai"], "unknown model 'dmai'; did you mean 'dami'?")],
        "records": [
            ([str(root / "nope"), str(root / "r")], "nope has no runs/ folder"),
            ([str(root), str(root / "r"), "--grid", str(root / "none.toml")], "cannot read grid file"),
        ],
        "summarise": [
            ([str(root / "nope")], "nope: no such directory"),
            ([str(f["no_runs"])], "no complete run"),
            ([str(root), "--folds", "x"], "--folds takes integers"),
            ([str(root), "--paper", "2"], "--paper takes 1 or 3"),
        ],
        "serve": [
            ([run, "--port", "99999"], "Invalid value for '--port'"),
            ([run, "--port", "0"], "Invalid value for '--port'"),
            ([str(f["raw_no_vocab"])], "trained on raw text"),
            ([str(f["wrong_vocab"])], "data_info.vocab_size 5"),
            ([run, "--max-conversations", "0"], "max_conversations must be >= 1"),
            ([run, "--threshold", "nan"], "--threshold must be in [0, 1]"),
        ],
        "predict": [
            ([run, str(f["tf_x"]), "--out", str(root / "p.jsonl")], "tf_x.jsonl:3"),
            ([run, str(f["not_json"]), "--out", str(root / "p.jsonl")], "not-json.jsonl:1: invalid JSON"),
            ([run, str(root / "missing.jsonl")], "dataset file not found"),
            ([run, good, "--out", str(root)], "is a directory"),
            ([str(f["bad_meta"]), good], "data_info.vocab_size must be a positive integer"),
        ],
        "threshold": [
            ([run, "--target", "bogus"], "unknown threshold target"),
            ([run, "--target", "max_ic=nan"], "the value must be in [0, 1]"),
            ([str(f["wrong_vocab"]), "--target", "f1"], "data_info.vocab_size 5"),
        ],
        "data list": [(["extra"], "unexpected extra argument")],
        "data download": [
            (["nope", "--data-dir", str(root / "d")], "unknown dataset"),
            (["clothing", "--data-dir", good], "Not a directory"),
        ],
        "data verify": [(["nope"], "unknown dataset")],
        "data stats": [
            ([str(f["score_high"])], "score_high.jsonl:3"),
            ([str(f["tf_x"])], "features.tf"),
            ([str(root / "missing.jsonl")], "dataset file not found"),
        ],
        "data silver": [
            (["nope"], "unknown dataset"),
            ([str(f["tf_x"])], "tf_x.jsonl:3"),
            ([good, "--n-folds", "1"], "n_folds must be at least 2"),
        ],
        "data export": [
            ([good, "--out", str(root)], "is a directory"),
            ([good, "--out", str(root / "e.jsonl"), "--part", "bogus"], "has no part 'bogus'"),
            ([str(f["tf_x"]), "--out", str(root / "e.jsonl")], "tf_x.jsonl:3"),
        ],
        "data schema": [(["--format", "csv"], "unknown format 'csv'")],
        "data validate": [
            ([str(f["tf_x"])], "tf_x.jsonl:3 (dialogue 2): utterance 1: features.tf must be a list"),
            ([str(f["not_json"])], "not-json.jsonl:1: invalid JSON"),
            ([str(root / "missing.jsonl")], "no such file"),
        ],
        "embeddings train": [
            ([str(root / "missing.jsonl")], "dataset file not found"),
            ([good, "--out", str(root / "v.txt")], "give a .npy file name"),
            ([good, "--out", str(root)], "is a directory"),
            ([good, "--dim", "0", "--out", str(root / "v.npy")], "dim must be >= 1"),
            ([good, "--fold", "7", "--out", str(root / "v.npy")], "fold must be in 0..4"),
        ],
        "data synth": [
            (["--out", str(root / "no-such-dir" / "s.jsonl")], "does not exist"),
            (["--out", str(root), "--n", "3"], "is a directory"),
            (["--out", str(root / "s.jsonl"), "--n", "-1"], "Invalid value for '--n'"),
        ],
    }  # fmt: skip


def test_every_command_answers_bad_input_with_an_error_not_a_traceback(
    files: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    import uvicorn

    def never(*args: object, **kwargs: object) -> None:
        raise AssertionError("serve started a server for a run or arguments it should refuse")

    monkeypatch.setattr(uvicorn, "run", never)
    monkeypatch.setenv("COLUMNS", "400")  # usage errors in one line, so needles are not wrapped
    cases = _cases(files)
    assert sorted(cases) == sorted(_command_paths()), "every command needs its bad-input cases here"
    runner = CliRunner()
    for path, invocations in cases.items():
        for args, needle in invocations:
            result = runner.invoke(app, [*path.split(), *args])
            shown = f"mhch {path} {' '.join(args)}\n{result.output}"
            crashed = result.exception is not None and not isinstance(result.exception, SystemExit)
            assert not crashed, f"{shown}\nraised {result.exception!r}"
            assert result.exit_code != 0, shown
            assert "Traceback" not in result.output, shown
            assert needle in result.output, shown


def test_ctrl_c_while_the_command_line_starts_up_is_one_line_and_status_130(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """An interrupt that lands while mhch.cli.main is still being imported (numpy, pydantic, the
    command modules) never reaches a command's own handler: the script's entry point takes it."""
    import importlib.abc

    from mhch.cli import entry

    class InterruptedImport(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):  # type: ignore[no-untyped-def]
            if name == "mhch.cli.main":
                raise KeyboardInterrupt
            return None

    monkeypatch.delitem(sys.modules, "mhch.cli.main")
    monkeypatch.setattr(sys, "meta_path", [InterruptedImport(), *sys.meta_path])
    with pytest.raises(SystemExit) as exited:
        entry.main()
    assert exited.value.code == 130 and capsys.readouterr().err == "interrupted\n"


def test_the_script_runs_the_app(monkeypatch: pytest.MonkeyPatch) -> None:
    from mhch.cli import entry

    monkeypatch.setattr(sys, "argv", ["mhch", "--help"])
    with pytest.raises(SystemExit) as exited:
        entry.main()
    assert exited.value.code == 0
