"""Which vectors a run's embedding table starts from, and word2vec vectors for a split.

``RunConfig.word_vectors`` (docs/data.md §10):

- ``"dataset"`` (default): the dataset's own vectors (only Clothing ships them), else the
  model's random init, as before the option existed;
- ``"word2vec"``: the dataset's own vectors, else word2vec trained on the run's training part;
- ``"word2vec-only"``: that word2vec even where the dataset has vectors.

word2vec is trained on the utterances of the training part only, never on validation or test
(plus, with ``RunConfig.word2vec_extra_text``, those of an unlabelled dataset in the same word
ids, such as ``ssa-makeup-train``: :class:`ExtraText`), with the ids the run itself trains on
(:func:`split_vectors`); ``mhch embeddings train`` calls the same function, so its file for a fold
equals the one a run of that fold trains. The vectors' dimension is the model's ``embedding_dim``
(200 for DAMI and RSSN, as the originals' vectors). A run keeps them in its directory
(``word_vectors.npy`` + ``.json``, derived data, never committed), reuses them when it resumes,
and records in meta.json's ``word_vectors`` which vectors it used. A model without an embedding
table (``logreg``) uses none, whatever the option.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from mhch.catalog import get_spec
from mhch.data.schema import Dialogue
from mhch.text.word2vec import (
    Word2VecParams,
    ids_fingerprint,
    load_vectors,
    matrix_fingerprint,
    row_summary,
    save_vectors,
    train_word2vec,
)
from mhch.training.config import RunConfig
from mhch.training.data import PreparedData
from mhch.training.extra_train import load_extension
from mhch.training.rundir import WORD_VECTORS, RunDirError

# Sources a run's meta.json can name.
SOURCE_DATASET = "dataset"  # the dataset's shipped vectors
SOURCE_WORD2VEC = "word2vec"  # trained on the run's training part
SOURCE_RANDOM = "random"  # the model's own random init
SOURCE_NONE = "none"  # the model has no embedding table


def training_sequences(dialogues: list[Dialogue]) -> list[list[int]]:
    """One token-id sequence per utterance, in dialogue order (word2vec's sentences)."""
    return [list(u.token_ids or []) for d in dialogues for u in d.utterances]


def model_embedding_dim(model: str, params: dict[str, Any]) -> int | None:
    """The width of a model's word-embedding table (its config's ``embedding_dim``, or its
    backbone's for a CEM model), or None for a model without one or whose parameters do not
    validate (building it then reports the error properly)."""
    spec = get_spec(model)
    try:
        config = spec.config_cls.model_validate(params or {})
    except (ValidationError, ValueError):
        return None
    dim = getattr(config, "embedding_dim", None)
    if isinstance(dim, int):
        return dim
    if spec.backbone is not None:
        backbone = getattr(config, "backbone", None)
        return model_embedding_dim(spec.backbone, dict(backbone) if isinstance(backbone, dict) else {})
    return None


@dataclasses.dataclass(frozen=True)
class ExtraText:
    """Unlabelled dialogues whose utterances join word2vec's corpus only (RunConfig.word2vec_extra_text)."""

    name: str
    dialogues: list[Dialogue]
    fingerprint: str
    vocab_size: int  # its ids run up to this (fresh ids beyond the run's table included)

    def to_record(self) -> dict[str, Any]:
        return {
            "data": self.name,
            "fingerprint": self.fingerprint,
            "dialogues": len(self.dialogues),
            "utterances": sum(len(d) for d in self.dialogues),
        }


def load_extra_text(
    name: str | None, data: PreparedData, data_dir: str | None, option: str = "word2vec_extra_text"
) -> ExtraText | None:
    """The ``word2vec_extra_text`` dataset for a run on ``data``: one in its word ids (it extends
    it) with no dialogue equal to a validation or test one of the split; None for no name. Errors
    name ``option`` (the command line's own option, where one gave it)."""
    if name is None:
        return None
    added = data.extra
    if added is not None and added.name == name:  # loaded and checked already as extra_train
        return ExtraText(name, added.dialogues, added.fingerprint, added.vocab_size)
    extension = load_extension(option, name, data.dataset_name, data.split, data_dir)
    return ExtraText(name, extension.all_dialogues(), extension.fingerprint, int(extension.vocab_size))


def _corpus(data: PreparedData, extra: ExtraText | None) -> list[list[int]]:
    """word2vec's sentences: the split's training part, then any extra text; never validation or test."""
    return training_sequences(data.split.train) + (training_sequences(extra.dialogues) if extra else [])


def split_vectors(
    data: PreparedData, params: Word2VecParams, extra: ExtraText | None = None
) -> tuple[np.ndarray, dict[str, Any]]:
    """word2vec on the training part of ``data``'s split (never validation or test), plus the
    utterances of ``extra`` if given, one row per token id of the run's table; the record also
    names the data, fold and part it came from, and the extra text."""
    split = data.split
    rows = data.data_info.vocab_size
    started = time.perf_counter()
    # extra text may hold ids past the run's table (words only it has): they are context for
    # word2vec, but no row of the table
    vocab = max(rows, extra.vocab_size) if extra is not None else rows
    matrix, record = train_word2vec(_corpus(data, extra), vocab, params)
    if vocab > rows:
        matrix = np.ascontiguousarray(matrix[:rows])
        summary = row_summary(matrix)
        record.update({"vocab_size": rows, **summary, "matrix_sha256": matrix_fingerprint(matrix)})
    if extra is not None:  # the corpus's id range; its distinct_ids count ids past the table too
        record["corpus_vocab_size"] = vocab
    record.update(
        {
            "data": data.dataset_name,
            "data_fingerprint": data.fingerprint,
            "protocol": data.protocol,
            "fold": getattr(split, "fold", None),
            "n_folds": getattr(split, "n_folds", None),
            "part": "train",
            "dialogues": len(split.train),
            "extra_text": None if extra is None else extra.to_record(),
            "seconds": round(time.perf_counter() - started, 3),
        }
    )
    return matrix, record


def _stored_vectors(
    path: Path, data: PreparedData, params: Word2VecParams, extra: ExtraText | None
) -> tuple[np.ndarray, dict[str, Any]] | None:
    """The vectors an earlier attempt of this run wrote, or None if there are none; refuses
    vectors trained on other ids or with other settings."""
    if not path.exists():
        return None
    matrix, record = load_vectors(path)
    expected = {
        "input_sha256": ids_fingerprint(_corpus(data, extra)),
        "params": params.to_dict(),
        "vocab_size": data.data_info.vocab_size,
    }
    differs = [key for key, value in expected.items() if record.get(key) != value]
    if differs:
        raise RunDirError(
            f"{path}: these word vectors were trained on other data or settings ({', '.join(differs)} "
            "differ from this run's); delete the run directory or choose another --out"
        )
    return matrix, record


@dataclasses.dataclass(frozen=True)
class VectorsPlan:
    """Where a run's table starts: ``source`` (one of the SOURCE_* names), and for word2vec its
    parameters and extra text."""

    source: str
    params: Word2VecParams | None = None
    extra: ExtraText | None = None

    def corpus_tokens(self, data: PreparedData) -> int:
        """Tokens word2vec reads in one pass (0 when no word2vec is trained)."""
        return 0 if self.params is None else sum(map(len, _corpus(data, self.extra)))


def plan_word_vectors(config: RunConfig, data: PreparedData) -> VectorsPlan:
    """Which vectors a run of ``config`` on ``data`` starts from, without training any; refuses
    word2vec settings that would have no effect."""
    dim = model_embedding_dim(config.model, config.model_params)
    shipped = data.data_info.embeddings
    option = config.word_vectors
    if dim is None:
        return VectorsPlan(SOURCE_NONE)
    # checked first: whether the extra text fits this dataset at all
    extra = load_extra_text(config.word2vec_extra_text, data, config.data_dir)
    if option == "word2vec" and shipped is not None:
        for name in ("word2vec_extra_text", "word2vec_epochs"):
            if getattr(config, name) is not None:
                raise ValueError(
                    f"{name}={getattr(config, name)!r}: {data.dataset_name!r} ships its own vectors, which "
                    "word_vectors 'word2vec' uses, so no word2vec is trained; use 'word2vec-only'"
                )
    if option == "dataset" or (option == "word2vec" and shipped is not None):
        return VectorsPlan(SOURCE_DATASET if shipped is not None else SOURCE_RANDOM)
    params = Word2VecParams(dim=dim, epochs=config.word2vec_epochs or Word2VecParams.epochs)
    return VectorsPlan(SOURCE_WORD2VEC, params, extra)


def resolve_word_vectors(
    config: RunConfig, data: PreparedData, run_dir: Path
) -> tuple[PreparedData, dict[str, Any]]:
    """``data`` with the vectors the run's table starts from, and meta.json's record of them.
    word2vec vectors are trained once per run directory and read back on resume."""
    plan = plan_word_vectors(config, data)
    meta: dict[str, Any] = {"option": config.word_vectors, "file": None, "record": None}
    if plan.params is None:
        return data, {**meta, "source": plan.source}
    params, extra = plan.params, plan.extra
    path = run_dir / WORD_VECTORS
    stored = _stored_vectors(path, data, params, extra)
    if stored is None:
        matrix, record = split_vectors(data, params, extra)
        save_vectors(path, matrix, record)
        record = {**record, "file": path.name}
    else:
        matrix, record = stored
    info = dataclasses.replace(data.data_info, embeddings=matrix)
    meta.update({"source": SOURCE_WORD2VEC, "file": WORD_VECTORS, "record": record})
    return dataclasses.replace(data, data_info=info), meta
