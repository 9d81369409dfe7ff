"""Word vectors of a run: trained on the training part only, recorded in meta.json, stored
beside the run and reused on resume; the default leaves a run as it was."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from training_helpers import make_dialogues

import mhch.training.trainer as trainer
import mhch.training.word_vectors as word_vectors
from mhch.data.readers.jsonl import write_jsonl
from mhch.data.schema import Dialogue
from mhch.text.word2vec import Word2VecParams, ids_fingerprint, load_vectors
from mhch.training.config import RunConfig
from mhch.training.data import prepare_split
from mhch.training.identity import run_id
from mhch.training.rundir import RunDirError
from mhch.training.trainer import train_run
from mhch.training.word_vectors import (
    model_embedding_dim,
    resolve_word_vectors,
    split_vectors,
    training_sequences,
)

SMALL = Word2VecParams(dim=8, epochs=2, sample=0.0)  # no downsampling: the corpus is tiny
TINY_DAMI = {"embedding_dim": 8, "rnn_dim": 4, "dense_dim": 4}


def _write(dialogues: list[Dialogue], path: Path) -> str:
    write_jsonl(dialogues, path)
    return str(path)


def _changed(dialogues: list[Dialogue], dialogue_id: str) -> list[Dialogue]:
    """A copy where one dialogue's first utterance holds other (in-range) ids."""
    out = []
    for d in dialogues:
        if d.id == dialogue_id:
            first = d.utterances[0]
            tokens = [2 + (t + 7) % 19 for t in (first.token_ids or [])] + [3, 5]
            d = dataclasses.replace(
                d, utterances=[dataclasses.replace(first, token_ids=tokens), *d.utterances[1:]]
            )
        out.append(d)
    return out


def _parts(split: object) -> tuple[list[str], ...]:
    return tuple([d.id for d in getattr(split, part)] for part in ("train", "validation", "test"))


def test_vectors_come_from_the_training_part_only(tmp_path: Path) -> None:
    dialogues = make_dialogues(60, seed=0)
    base = prepare_split(_write(dialogues, tmp_path / "base.jsonl"), None, fold=2, n_folds=5)
    reference, record = split_vectors(base, SMALL)
    assert record["input_sha256"] == ids_fingerprint(training_sequences(base.split.train))
    assert (record["part"], record["fold"], record["dialogues"]) == ("train", 2, len(base.split.train))
    split = base.split
    for part, dialogue_id, same in (
        ("test", split.test[0].id, True),
        ("validation", split.validation[0].id, True),
        ("train", split.train[0].id, False),
    ):
        path = _write(_changed(dialogues, dialogue_id), tmp_path / f"{part}.jsonl")
        other = prepare_split(path, None, fold=2, n_folds=5)
        assert _parts(other.split) == _parts(split), "the change must not move a dialogue between parts"
        assert other.data_info.vocab_size == base.data_info.vocab_size
        matrix, _ = split_vectors(other, SMALL)
        assert (matrix.tobytes() == reference.tobytes()) is same, part


def test_embedding_dim_comes_from_the_model_or_its_backbone() -> None:
    assert model_embedding_dim("dami", {}) == 200
    assert model_embedding_dim("rssn", {"embedding_dim": 16}) == 16
    assert model_embedding_dim("cem-dami-c", {"backbone": TINY_DAMI}) == 8
    assert model_embedding_dim("cem-rssn-full", {}) == 200
    assert model_embedding_dim("logreg", {}) is None
    assert model_embedding_dim("dami", {"no_such_param": 1}) is None  # build_model reports it


def _config(data: str, **overrides: object) -> RunConfig:
    base: dict = {
        "model": "dami", "data": data, "model_params": TINY_DAMI, "epochs": 1, "batch_size": 16,
        "max_steps_per_epoch": 2,
    }  # fmt: skip
    base.update(overrides)
    return RunConfig(**base)


def _capture_tables(monkeypatch: pytest.MonkeyPatch) -> list[np.ndarray | None]:
    """The pretrained table each model of the test is built with."""
    seen: list[np.ndarray | None] = []
    build = trainer.build_model

    def spy(name, params, data_info):  # type: ignore[no-untyped-def]
        seen.append(data_info.embeddings)
        return build(name, params, data_info)

    monkeypatch.setattr(trainer, "build_model", spy)
    return seen


def test_a_word2vec_run_trains_stores_records_and_reuses_its_vectors(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    data = _write(make_dialogues(60, seed=0), tmp_path / "tiny.jsonl")
    tables = _capture_tables(monkeypatch)
    config = _config(data, word_vectors="word2vec")
    run_dir = tmp_path / "w2v"
    metrics = train_run(config, run_dir, progress=False)
    matrix, record = load_vectors(run_dir / "word_vectors.npy")
    expected, _ = split_vectors(prepare_split(data, None, 0, 5), Word2VecParams(dim=8))
    assert matrix.tobytes() == expected.tobytes()
    assert tables[-1] is not None and tables[-1].tobytes() == matrix.tobytes()
    meta = json.loads((run_dir / "meta.json").read_text())
    assert meta["word_vectors"]["source"] == "word2vec" and meta["word_vectors"]["file"] == "word_vectors.npy"
    assert meta["word_vectors"]["record"]["matrix_sha256"] == record["matrix_sha256"]
    assert meta["data_info"]["embeddings_shape"] == list(matrix.shape)

    # Resume: the stored vectors are read back, never retrained.
    def no_training(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise AssertionError("word2vec retrained on resume")

    monkeypatch.setattr(word_vectors, "train_word2vec", no_training)
    (run_dir / "metrics.json").unlink()
    assert train_run(config, run_dir, progress=False) == metrics
    assert tables[-1] is not None and tables[-1].tobytes() == matrix.tobytes()

    # Vectors that belong to other ids are refused, naming the file.
    saved = json.loads((run_dir / "word_vectors.json").read_text())
    (run_dir / "word_vectors.json").write_text(json.dumps({**saved, "input_sha256": "0" * 64}))
    (run_dir / "metrics.json").unlink()
    with pytest.raises(RunDirError, match=r"word_vectors.npy: .*input_sha256"):
        train_run(config, run_dir, progress=False)


def test_the_default_leaves_a_run_as_it_was(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data = _write(make_dialogues(60, seed=0), tmp_path / "tiny.jsonl")
    tables = _capture_tables(monkeypatch)
    default = _config(data)
    assert run_id(default) == run_id(_config(data, word_vectors="dataset"))
    assert run_id(default) != run_id(_config(data, word_vectors="word2vec"))
    train_run(default, tmp_path / "default", progress=False)
    assert tables == [None]  # random init, as before the option existed
    assert not list((tmp_path / "default").glob("word_vectors*"))
    meta = json.loads((tmp_path / "default" / "meta.json").read_text())
    assert meta["word_vectors"] == {"option": "dataset", "source": "random", "file": None, "record": None}


def test_shipped_vectors_win_unless_word2vec_only(tmp_path: Path) -> None:
    data = _write(make_dialogues(60, seed=0), tmp_path / "tiny.jsonl")
    prepared = prepare_split(data, None, 0, 5)
    shipped = np.ones((prepared.data_info.vocab_size, 8), dtype=np.float32)
    with_vectors = dataclasses.replace(
        prepared, data_info=dataclasses.replace(prepared.data_info, embeddings=shipped)
    )
    # word2vec settings where no word2vec is trained are refused, not ignored
    with pytest.raises(ValueError, match="word2vec_epochs=50: .* ships its own vectors.*'word2vec-only'"):
        resolve_word_vectors(
            _config(data, word_vectors="word2vec", word2vec_epochs=50), with_vectors, tmp_path
        )
    for option, source in (("dataset", "dataset"), ("word2vec", "dataset"), ("word2vec-only", "word2vec")):
        run_dir = tmp_path / option
        run_dir.mkdir()
        out, meta = resolve_word_vectors(_config(data, word_vectors=option), with_vectors, run_dir)
        assert meta["source"] == source, option
        assert (out.data_info.embeddings is shipped) is (source == "dataset")
        assert (run_dir / "word_vectors.npy").exists() is (source == "word2vec")


def test_a_model_without_an_embedding_table_uses_no_vectors(tmp_path: Path) -> None:
    data = _write(make_dialogues(60, seed=0), tmp_path / "tiny.jsonl")
    config = RunConfig(model="logreg", data=data, epochs=1, batch_size=16, lr=0.5, word_vectors="word2vec")
    train_run(config, tmp_path / "logreg", progress=False)
    meta = json.loads((tmp_path / "logreg" / "meta.json").read_text())
    assert meta["word_vectors"]["source"] == "none"
    assert not list((tmp_path / "logreg").glob("word_vectors*"))


def test_word2vec_epochs_train_the_vectors_longer_and_are_recorded(tmp_path: Path) -> None:
    data = _write(make_dialogues(60, seed=0), tmp_path / "tiny.jsonl")
    prepared = prepare_split(data, None, 0, 5)
    longer = _config(data, word_vectors="word2vec", word2vec_epochs=12)
    assert run_id(longer) != run_id(_config(data, word_vectors="word2vec"))  # its own run directory
    (tmp_path / "w2v12").mkdir()
    _, meta = resolve_word_vectors(longer, prepared, tmp_path / "w2v12")
    expected, _ = split_vectors(prepared, Word2VecParams(dim=8, epochs=12))
    matrix, _ = load_vectors(tmp_path / "w2v12" / "word_vectors.npy")
    assert matrix.tobytes() == expected.tobytes()
    assert meta["record"]["params"]["epochs"] == 12
    # vectors of a 5-epoch attempt are refused on resume, naming what differs
    (tmp_path / "w2v5").mkdir()
    resolve_word_vectors(_config(data, word_vectors="word2vec"), prepared, tmp_path / "w2v5")
    with pytest.raises(RunDirError, match="params"):
        resolve_word_vectors(longer, prepared, tmp_path / "w2v5")


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"word2vec_epochs": 0, "word_vectors": "word2vec"}, "word2vec_epochs must be >= 1"),
        ({"word2vec_epochs": 20}, "needs word_vectors 'word2vec' or 'word2vec-only'"),
    ],
)
def test_word2vec_epochs_are_checked(fields: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        RunConfig(model="dami", data="makeup2", **fields)
