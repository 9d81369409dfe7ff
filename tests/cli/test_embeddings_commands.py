"""`mhch embeddings train`: the vectors of a fold's training part, the same file a run trains."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mhch.cli import embeddings_commands
from mhch.cli.main import app
from mhch.text.word2vec import Word2VecParams, load_vectors
from mhch.training.config import RunConfig
from mhch.training.data import prepare_split
from mhch.training.trainer import train_run
from mhch.training.word_vectors import split_vectors

TINY_DAMI = {"embedding_dim": 8, "rnn_dim": 4, "dense_dim": 4}


def test_train_writes_the_vectors_a_run_of_that_fold_trains(tiny_jsonl: Path, tmp_path: Path) -> None:
    out = tmp_path / "vectors" / "tiny.npy"
    result = CliRunner().invoke(
        app, ["embeddings", "train", str(tiny_jsonl), "--fold", "1", "--dim", "8", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert "fold 1 of 5" in result.output and "CBOW 8-d" in result.output
    assert f"wrote {out}" in result.output
    matrix, record = load_vectors(out)
    assert record["fold"] == 1 and record["part"] == "train" and record["params"]["dim"] == 8
    assert json.loads(out.with_suffix(".json").read_text())["file"] == "tiny.npy"
    expected, _ = split_vectors(prepare_split(str(tiny_jsonl), None, 1, 5), Word2VecParams(dim=8))
    assert matrix.tobytes() == expected.tobytes()

    config = RunConfig(
        model="dami", data=str(tiny_jsonl), fold=1, model_params=TINY_DAMI, epochs=1, batch_size=32,
        max_steps_per_epoch=1, word_vectors="word2vec",
    )  # fmt: skip
    train_run(config, tmp_path / "run", progress=False)
    from_run, _ = load_vectors(tmp_path / "run" / "word_vectors.npy")
    assert from_run.tobytes() == matrix.tobytes()


def test_the_default_file_goes_under_runs(
    tiny_jsonl: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, ["embeddings", "train", str(tiny_jsonl), "--dim", "4", "--epochs", "1"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "runs" / "word_vectors" / "tiny-fold0of5-word2vec4-e1.npy").is_file()
    assert (tmp_path / "runs" / "word_vectors" / "tiny-fold0of5-word2vec4-e1.json").is_file()


def test_extra_text_gives_the_vectors_of_a_run_with_word2vec_extra_text(tmp_path: Path) -> None:
    from ssa_corpus import write_random_corpus

    corpus = write_random_corpus(tmp_path / "data")
    out = tmp_path / "ssa.npy"
    args = ["embeddings", "train", "makeup2", "--data-dir", str(corpus), "--dim", "8", "--out", str(out)]
    result = CliRunner().invoke(app, [*args, "--extra-text", "ssa-makeup-train"])
    assert result.exit_code == 0, result.output
    assert "+ 30 of ssa-makeup-train (text only)" in result.output
    matrix, record = load_vectors(out)
    assert record["extra_text"]["data"] == "ssa-makeup-train"

    rssn = {"embedding_dim": 8, "rnn_dim": 4, "dense_dim": 8, "attention_size": 4, "heads": 2, "ff_dim": 8,
            "slots": 8}  # fmt: skip
    config = RunConfig(
        model="rssn", data="makeup2", data_dir=str(corpus), model_params=rssn, epochs=1, batch_size=8,
        max_steps_per_epoch=1, word_vectors="word2vec", word2vec_extra_text="ssa-makeup-train",
    )  # fmt: skip
    train_run(config, tmp_path / "run", progress=False)
    from_run, _ = load_vectors(tmp_path / "run" / "word_vectors.npy")
    assert from_run.tobytes() == matrix.tobytes()

    bad = CliRunner().invoke(app, [*args, "--extra-text", "clothing"])
    assert bad.exit_code != 0 and "--extra-text 'clothing' is not a dataset that extends" in bad.output


def test_more_passes_give_the_vectors_of_a_run_with_word2vec_epochs(
    tiny_jsonl: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """--epochs N writes what a run with word2vec_epochs=N trains; the record has the trained rows'
    median norm, and a small one gets a note that suggests more passes."""
    out = tmp_path / "e3.npy"
    args = ["embeddings", "train", str(tiny_jsonl), "--dim", "8", "--epochs", "3"]
    result = CliRunner().invoke(app, [*args, "--out", str(out)])
    assert result.exit_code == 0, result.output
    matrix, record = load_vectors(out)
    norms = np.linalg.norm(matrix, axis=1)
    assert record["trained_norm_median"] == pytest.approx(float(np.median(norms[norms > 0])), abs=1e-4)
    norm = record["trained_norm_median"]
    for share, hinted in ((norm / (0.1 * 8**0.5)) * 2, True), ((norm / (0.1 * 8**0.5)) / 2, False):
        monkeypatch.setattr(embeddings_commands, "SMALL_NORM_SHARE", share)
        again = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "again.npy")])
        assert ("try more passes, e.g. --epochs 30" in again.output) is hinted, again.output
    config = RunConfig(
        model="dami", data=str(tiny_jsonl), model_params=TINY_DAMI, epochs=1, batch_size=32,
        max_steps_per_epoch=1, word_vectors="word2vec", word2vec_epochs=3,
    )  # fmt: skip
    train_run(config, tmp_path / "run", progress=False)
    from_run, _ = load_vectors(tmp_path / "run" / "word_vectors.npy")
    assert from_run.tobytes() == matrix.tobytes()
