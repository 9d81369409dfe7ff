"""Run directories: the one consistency check before anything is allocated (shared by
evaluate, predict and serve through load_run), the writer lock, and stale temp files."""

from __future__ import annotations

import json
import resource
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mhch.serving.predictor import HandoffPredictor
from mhch.training.config import RunConfig
from mhch.training.rundir import RunDirError, check_run_dir, load_run, run_lock
from mhch.training.trainer import RunConfigMismatch, train_run

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "raw_dialogues.jsonl"


def _token_config(data: Path, **overrides: object) -> RunConfig:
    base: dict = {"model": "logreg", "data": str(data), "epochs": 1, "batch_size": 8, "lr": 0.5}
    base.update(overrides)
    return RunConfig(**base)


@pytest.fixture(scope="module")
def raw_text_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete raw-text run (jieba tokens, vocab.json) of a tiny logistic regression."""
    torch.set_num_threads(1)
    run_dir = tmp_path_factory.mktemp("raw") / "run"
    config = RunConfig(model="logreg", data=str(FIXTURE), epochs=1, n_folds=3, text={"min_count": 1})
    train_run(config, run_dir, progress=False)
    return run_dir


@pytest.fixture(scope="module")
def token_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from training_helpers import make_dialogues

    from mhch.data.readers.jsonl import write_jsonl

    root = tmp_path_factory.mktemp("token")
    write_jsonl(make_dialogues(40, seed=0), root / "tiny.jsonl")
    train_run(_token_config(root / "tiny.jsonl"), root / "run", progress=False)
    return root / "run"


def _copy(run_dir: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(run_dir, tmp_path / "copy"))


def _edit_meta(run_dir: Path, edit) -> None:
    meta = json.loads((run_dir / "meta.json").read_text())
    edit(meta)
    (run_dir / "meta.json").write_text(json.dumps(meta))


# --- failure 7: a raw-text run without its vocab.json -----------------------------------


def test_raw_text_run_without_vocab_is_refused_by_every_loader(raw_text_run: Path, tmp_path: Path) -> None:
    run_dir = _copy(raw_text_run, tmp_path)
    assert json.loads((run_dir / "meta.json").read_text())["raw_text"] is True
    assert HandoffPredictor(run_dir).vocab is not None  # intact, it serves raw text
    (run_dir / "vocab.json").unlink()
    with pytest.raises(RunDirError, match=r"vocab\.json: missing, but the run was trained on raw text"):
        load_run(run_dir)
    # serve builds this predictor: it used to serve the run as a token-id model.
    with pytest.raises(RunDirError, match="trained on raw text"):
        HandoffPredictor(run_dir)


def test_raw_text_is_recognised_in_runs_written_before_meta_recorded_it(
    raw_text_run: Path, tmp_path: Path
) -> None:
    run_dir = _copy(raw_text_run, tmp_path)
    _edit_meta(run_dir, lambda meta: meta.pop("raw_text"))
    (run_dir / "vocab.json").unlink()
    with pytest.raises(RunDirError, match="trained on raw text"):
        check_run_dir(run_dir)


# --- failure 8: an absurd data_info.vocab_size -------------------------------------------

_CHILD = """
import json, sys
import uvicorn
from typer.testing import CliRunner
from mhch.cli.main import app

uvicorn.run = lambda *args, **kwargs: print("SERVING")  # never reached when the run is refused
run, data = sys.argv[1], sys.argv[2]
results = []
for args in (["evaluate", run], ["predict", run, data, "--out", run + ".rows"], ["serve", run]):
    result = CliRunner().invoke(app, args)
    crashed = result.exception is not None and not isinstance(result.exception, SystemExit)
    results.append([args[0], result.exit_code, result.output, repr(result.exception) if crashed else None])
print(json.dumps(results))
"""


def _limit_memory() -> None:
    # 3 GiB of address space: importing torch fits, a 1e9-row table does not.
    resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))


def test_absurd_vocab_size_is_refused_before_allocating(token_run: Path, tmp_path: Path) -> None:
    run_dir = _copy(token_run, tmp_path)
    text = (run_dir / "meta.json").read_text()
    meta = json.loads(text)
    (run_dir / "meta.json").write_text(
        text.replace(f'"vocab_size": {meta["data_info"]["vocab_size"]}', '"vocab_size": 1e9')
    )
    assert json.loads((run_dir / "meta.json").read_text())["data_info"]["vocab_size"] == 1e9
    data = Path(json.loads((run_dir / "config.json").read_text())["data"])
    # In a child under a memory cap: the old code tried to allocate the 1e9-row table.
    child = subprocess.run(
        [sys.executable, "-c", _CHILD, str(run_dir), str(data)],
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=_limit_memory,
    )
    assert child.returncode == 0, child.stderr[-2000:]
    for command, exit_code, output, crash in json.loads(child.stdout.splitlines()[-1]):
        assert crash is None, (command, crash)
        assert exit_code == 2, (command, output)
        assert "vocab_size 1000000000" in output and "best.safetensors" in output, (command, output)
        assert "Traceback" not in output and "SERVING" not in output


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda m: m["data_info"].update(vocab_size="many"),
            r"data_info\.vocab_size must be a positive integer",
        ),
        (lambda m: m["data_info"].update(vocab_size=-3), r"data_info\.vocab_size must be a positive integer"),
        (
            lambda m: m["data_info"].update(vocab_size=1e300),
            r"data_info\.vocab_size must be a positive integer",
        ),
        (
            lambda m: m["data_info"].update(vocab_size=5),
            r"token_weights\.weight: \[22, 1\] in the file, \[5, 1\]",
        ),
        (lambda m: m["data_info"].update(has_pos="yes"), r"data_info\.has_pos must be true or false"),
        (
            lambda m: m["data_info"].update(embeddings_shape=[10**9, 300]),
            "has 1000000000 rows but vocab_size",
        ),
        (lambda m: m.update(data_info=[]), "data_info must be a JSON object"),
    ],
)
def test_meta_is_checked_against_itself_and_the_weights(
    token_run: Path, tmp_path: Path, edit, message
) -> None:
    run_dir = _copy(token_run, tmp_path)
    _edit_meta(run_dir, edit)
    with pytest.raises(RunDirError, match=message):
        load_run(run_dir)


def test_a_vocabulary_larger_than_the_model_is_refused(raw_text_run: Path, tmp_path: Path) -> None:
    run_dir = _copy(raw_text_run, tmp_path)
    vocab = json.loads((run_dir / "vocab.json").read_text())
    vocab["tokens"] += [f"extra{i}" for i in range(1000)]
    (run_dir / "vocab.json").write_text(json.dumps(vocab))
    with pytest.raises(RunDirError, match=r"vocab\.json: \d+ tokens, more than the model's"):
        load_run(run_dir)


def test_weights_of_another_model_are_refused_from_the_header(token_run: Path, tmp_path: Path) -> None:
    run_dir = _copy(token_run, tmp_path)
    from safetensors.torch import save_file

    save_file({"something.else": torch.zeros(3)}, str(run_dir / "best.safetensors"))
    with pytest.raises(RunDirError, match=r"weights do not fit model 'logreg' \(missing \['bias"):
        check_run_dir(run_dir)


# --- failure 9: one writer per run directory ---------------------------------------------


def test_a_second_writer_is_refused_at_once_and_writes_nothing(tiny_jsonl: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    with run_lock(run_dir):
        with pytest.raises(RunDirError, match="being written by another mhch run"):
            train_run(_token_config(tiny_jsonl), run_dir, progress=False)
        assert [p.name for p in run_dir.iterdir()] == [".lock"]
    train_run(_token_config(tiny_jsonl), run_dir, progress=False)  # released: trains


def test_a_complete_run_of_another_seed_is_not_returned_as_complete(tiny_jsonl: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    train_run(_token_config(tiny_jsonl, seed=0), run_dir, progress=False)
    # What two unlocked writers used to leave: config of one seed, meta (and weights) of another.
    _edit_meta(run_dir, lambda meta: meta.update(seed=1))
    with pytest.raises(RunConfigMismatch, match="meta.json says seed 1 but the run requested seed 0"):
        train_run(_token_config(tiny_jsonl, seed=0), run_dir, progress=False)
    (run_dir / "config.json").unlink()
    with pytest.raises(RunConfigMismatch, match="has test metrics but no config.json"):
        train_run(_token_config(tiny_jsonl, seed=1), run_dir, progress=False)


def test_a_checkpoint_of_another_config_is_not_resumed(tiny_jsonl: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    train_run(_token_config(tiny_jsonl, epochs=2), run_dir, progress=False)
    other = tmp_path / "other"
    train_run(_token_config(tiny_jsonl, epochs=2, seed=5), other, progress=False)
    (run_dir / "metrics.json").unlink()
    shutil.copy(other / "checkpoint.pt", run_dir / "checkpoint.pt")
    with pytest.raises(RunConfigMismatch, match=r"checkpoint\.pt was written by a run with another config"):
        train_run(_token_config(tiny_jsonl, epochs=2), run_dir, progress=False)


def test_a_failed_start_leaves_no_directory_behind(tmp_path: Path) -> None:
    run_dir = tmp_path / "runs" / "run"
    with pytest.raises(FileNotFoundError, match="not found"):
        train_run(_token_config(tmp_path / "missing.jsonl"), run_dir, progress=False)
    assert list(tmp_path.iterdir()) == []  # neither runs/run nor runs/


# --- failure 10: temp files of killed writes ---------------------------------------------


def test_stale_temp_files_are_removed_by_the_next_run(tiny_jsonl: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    # What a write killed mid-way leaves (mhch.atomic names its temp files .NAME.*.tmp).
    stale = [run_dir / ".checkpoint.pt.k1ll3d.tmp", run_dir / ".best.safetensors.k1ll3d.tmp"]
    for path in stale:
        path.write_bytes(b"half a file")
    train_run(_token_config(tiny_jsonl), run_dir, progress=False)
    assert not any(path.exists() for path in stale)
    assert list(run_dir.glob(".*.tmp")) == []


def test_a_dialogue_file_named_another_way_is_the_same_run_when_it_holds_the_same_dialogues(
    tiny_jsonl: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The path of a dialogue file is where it was, not what the run trained on: a relative path
    from the run's own folder, or a copy, finds the finished run and resumes the unfinished one; a
    file with other dialogues at the run's own path is still refused."""
    run_dir = tmp_path / "run"
    metrics = train_run(_token_config(tiny_jsonl, epochs=2), run_dir, progress=False)
    copy = tmp_path / "elsewhere" / "copy.jsonl"
    copy.parent.mkdir()
    shutil.copy(tiny_jsonl, copy)
    monkeypatch.chdir(tiny_jsonl.parent)
    relative = Path(tiny_jsonl.name)
    for data in (relative, copy):
        assert train_run(_token_config(data, epochs=2), run_dir, progress=False) == metrics
    (run_dir / "metrics.json").unlink()  # unfinished: resumes from the checkpoint of epoch 2
    assert train_run(_token_config(copy, epochs=2), run_dir, progress=False) == metrics
    assert json.loads((run_dir / "config.json").read_text())["data"] == str(tiny_jsonl)  # as it started
    lines = copy.read_text().splitlines()
    copy.write_text("\n".join(lines[:-1]) + "\n")  # one dialogue fewer
    with pytest.raises(
        RunConfigMismatch, match="copy.jsonl holds other dialogues than the run's .*tiny.jsonl"
    ):
        train_run(_token_config(copy, epochs=2), run_dir, progress=False)
    with pytest.raises(RunConfigMismatch, match="cannot read .*typo.jsonl, given for its .*tiny.jsonl"):
        train_run(_token_config(tmp_path / "typo.jsonl", epochs=2), run_dir, progress=False)
    (run_dir / "metrics.json").unlink()
    with pytest.raises(RunConfigMismatch, match="the data changed since this run started"):
        train_run(_token_config(copy, epochs=2), run_dir, progress=False)
    with pytest.raises(RunConfigMismatch, match="different config"):  # another setting still is
        train_run(_token_config(copy, epochs=3), run_dir, progress=False)


def test_an_invalid_run_config_is_one_line_in_the_validators_words(tmp_path: Path) -> None:
    from mhch.training.rundir import read_config

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(
        json.dumps({"model": "rssn", "data": "synth", "epochs": 0}), encoding="utf-8"
    )
    with pytest.raises(RunDirError) as caught:
        read_config(run)
    message = str(caught.value)
    assert message == f"{run / 'config.json'}: invalid run config: epochs must be >= 1, got 0", message
