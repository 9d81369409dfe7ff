"""RunConfig.word2vec_extra_text: an unlabelled dataset in the run's word ids adds its utterances
to word2vec's corpus, and nothing else: the training part still decides the vectors together with
it, the text of validation and test never does, and the table keeps the run's own size. (Which
of the extension's words carry which id is the extension's derivation: docs/data.md §10.)"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError
from ssa_corpus import write_random_corpus
from training_helpers import make_dialogues

from mhch.data.readers.jsonl import write_jsonl
from mhch.data.schema import Dialogue
from mhch.text.word2vec import Word2VecParams, load_vectors
from mhch.training.config import RunConfig
from mhch.training.data import prepare_data, prepare_split
from mhch.training.rundir import RunDirError
from mhch.training.word_vectors import ExtraText, resolve_word_vectors, split_vectors

SMALL = Word2VecParams(dim=8, epochs=2, sample=0.0)  # no downsampling: the corpus is tiny
TINY_RSSN = {"embedding_dim": 8, "rnn_dim": 4, "dense_dim": 8, "attention_size": 4, "heads": 2,
             "ff_dim": 8, "slots": 8}  # fmt: skip


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_random_corpus(tmp_path_factory.mktemp("ssa") / "data")


def _with_first_utterance(dialogues: list[Dialogue], index: int, tokens: list[int]) -> list[Dialogue]:
    out = list(dialogues)
    d = out[index]
    first = dataclasses.replace(d.utterances[0], token_ids=tokens)
    out[index] = dataclasses.replace(d, utterances=[first, *d.utterances[1:]])
    return out


def test_extra_text_joins_the_corpus_but_validation_and_test_never_do(tmp_path: Path) -> None:
    dialogues = make_dialogues(60, seed=0)
    write_jsonl(dialogues, tmp_path / "base.jsonl")
    base = prepare_split(str(tmp_path / "base.jsonl"), None, fold=1, n_folds=5)
    rows = base.data_info.vocab_size
    # extra text in the same ids, with two words past the run's table (the extension's own)
    extra_dialogues = _with_first_utterance(make_dialogues(40, seed=5), 0, [2, 3, rows, rows + 1])
    extra = ExtraText("more", extra_dialogues, "f" * 64, rows + 2)

    alone, _ = split_vectors(base, SMALL)
    reference, record = split_vectors(base, SMALL, extra)
    assert reference.shape == alone.shape == (rows, 8)  # the run's table, not the extension's ids
    assert reference.tobytes() != alone.tobytes()
    assert record["extra_text"] == {"data": "more", "fingerprint": "f" * 64, "dialogues": 40,
                                    "utterances": sum(len(d) for d in extra_dialogues)}  # fmt: skip
    assert record["corpus_vocab_size"] == rows + 2 and record["vocab_size"] == rows
    inside = ExtraText("more", make_dialogues(40, seed=5), "f" * 64, rows)  # no id past the table
    assert split_vectors(base, SMALL, inside)[1]["corpus_vocab_size"] == rows
    assert record["trained_rows"] + record["zero_rows"] == rows
    assert record["dialogues"] == len(base.split.train)

    # a changed test or validation dialogue changes nothing; a changed extra dialogue does
    split = base.split
    for part, dialogue_id in (("test", split.test[0].id), ("validation", split.validation[0].id)):
        index = next(i for i, d in enumerate(dialogues) if d.id == dialogue_id)
        path = tmp_path / f"{part}.jsonl"
        write_jsonl(_with_first_utterance(dialogues, index, [5, 7, 11, 13]), path)
        other = prepare_split(str(path), None, fold=1, n_folds=5)
        assert [d.id for d in other.split.test] == [d.id for d in split.test]
        matrix, _ = split_vectors(other, SMALL, extra)
        assert matrix.tobytes() == reference.tobytes(), part
    changed = ExtraText("more", _with_first_utterance(extra_dialogues, 3, [5, 7, 11, 13]), "f" * 64, rows + 2)
    matrix, _ = split_vectors(base, SMALL, changed)
    assert matrix.tobytes() != reference.tobytes()


def test_it_needs_a_word2vec_mode_and_a_dataset_that_extends_the_run(corpus: Path, tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="word2vec_extra_text.*needs word_vectors"):
        RunConfig(model="rssn", data="makeup2", word2vec_extra_text="ssa-makeup-train")
    config = RunConfig(model="rssn", data="makeup2", data_dir=str(corpus), model_params=TINY_RSSN,
                       word_vectors="word2vec", word2vec_extra_text="makeup2")  # fmt: skip
    with pytest.raises(ValueError, match="word2vec_extra_text 'makeup2' is not a dataset that extends"):
        resolve_word_vectors(config, prepare_data(config), tmp_path)
    # on a dataset with its own vectors, the dataset check comes first (its advice would not help)
    data = prepare_data(config.model_copy(update={"word2vec_extra_text": None}))
    shipped = np.ones((data.data_info.vocab_size, 8), dtype=np.float32)
    data = dataclasses.replace(data, data_info=dataclasses.replace(data.data_info, embeddings=shipped))
    wrong = config.model_copy(update={"word2vec_extra_text": "makeup2"})
    with pytest.raises(ValueError, match="not a dataset that extends"):
        resolve_word_vectors(wrong, data, tmp_path)
    fits = config.model_copy(update={"word2vec_extra_text": "ssa-makeup-train"})
    with pytest.raises(ValueError, match="ships its own vectors.*word2vec-only"):
        resolve_word_vectors(fits, data, tmp_path)


def test_a_run_trains_on_its_own_table_and_records_the_extra_text(corpus: Path, tmp_path: Path) -> None:
    config = RunConfig(model="rssn", data="makeup2", data_dir=str(corpus), model_params=TINY_RSSN,
                       word_vectors="word2vec", word2vec_extra_text="ssa-makeup-train")  # fmt: skip
    data = prepare_data(config)
    assert data.extra is None  # text for the vectors only: no dialogue joins the epochs
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    out, meta = resolve_word_vectors(config, data, run_dir)
    table = out.data_info.embeddings
    assert table is not None and table.shape == (data.data_info.vocab_size, 8)
    record = meta["record"]
    assert record["extra_text"]["data"] == "ssa-makeup-train" and record["extra_text"]["dialogues"] == 30
    assert record["corpus_vocab_size"] > data.data_info.vocab_size  # the SSA-only words were context
    norms = np.linalg.norm(table, axis=1)  # the record describes the table, not the wider corpus
    assert record["trained_rows"] == int(np.count_nonzero(norms))
    assert record["trained_norm_median"] == pytest.approx(float(np.median(norms[norms > 0])), abs=1e-4)
    stored, saved = load_vectors(run_dir / "word_vectors.npy")
    assert stored.tobytes() == table.tobytes() and saved["extra_text"] == record["extra_text"]

    # with extra_train too, the table has the extension's rows, and its first rows are the same
    both = config.model_copy(update={"extra_train": "ssa-makeup-train"})
    both_dir = tmp_path / "both"
    both_dir.mkdir()
    grown, _ = resolve_word_vectors(both, prepare_data(both), both_dir)
    assert grown.data_info.embeddings is not None
    assert grown.data_info.embeddings.shape[0] == record["corpus_vocab_size"]
    assert np.array_equal(grown.data_info.embeddings[: table.shape[0]], table)

    # vectors stored without the extra text are refused on resume, naming the file
    plain = config.model_copy(update={"word2vec_extra_text": None})
    plain_dir = tmp_path / "plain"
    plain_dir.mkdir()
    resolve_word_vectors(plain, prepare_data(plain), plain_dir)
    with pytest.raises(RunDirError, match=r"word_vectors.npy: .*input_sha256"):
        resolve_word_vectors(config, data, plain_dir)
    assert json.loads((plain_dir / "word_vectors.json").read_text())["extra_text"] is None
