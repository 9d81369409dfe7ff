"""word2vec vectors trained on token-id sequences, aligned to mhch's token ids.

Both originals initialised their embedding tables from 200-d CBOW word2vec vectors (DAMI's
``cbow.word2vec.200d``, RSSN's ``<name>_w2v.cbow.200d``), trained with gensim; of the public data
only Clothing ships them (docs/data.md §3.3). :func:`train_word2vec` trains such vectors on any
token-id sequences the caller hands it (a fold's training part, plus unlabelled dialogues if it
likes); it knows nothing of splits, runs or models.

The originals published neither the vector files nor the settings beyond "CBOW, 200-d", so the
defaults (:class:`Word2VecParams`) are gensim's, except two that follow from training on ids:

- ``min_count=1``: the vocabulary is already fixed (the originals kept tokens seen at least twice
  in the whole corpus *and* present in the vector file, so every vocabulary token had a vector);
  dropping ids seen once in a training part would leave them without one.
- ``workers=1`` and a fixed ``seed``: gensim is deterministic only with one worker thread.

Rows of the result: row ``i`` is the vector of token id ``i``. Ids in ``zero_ids`` (padding and
``<unk>``: rows 0 and 1 of both originals' tables start at zero) and ids that occur in no
sequence are zero rows. An unseen id is what a token without a pretrained vector was in the
originals (mapped to ``<unk>``, a zero row), and zero, unlike a random row, adds nothing the
training data did not show.

Determinism: with ``workers=1`` gensim 4 (checked on 4.4.0) draws its initial vectors from
``numpy.random.default_rng(seed)`` and its negative samples and downsampling from a
``RandomState(seed)``; Python's ``hash`` (and so ``PYTHONHASHSEED``) is used only by the
deprecated ``seeded_vector``, which training never calls. The same sequences and parameters give
the same bytes (tested, also across ``PYTHONHASHSEED``), on one machine and gensim version; another
BLAS or CPU may round differently, so the record keeps the gensim version and a hash of the matrix.
"""

from __future__ import annotations

import hashlib
import io
import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mhch.atomic import write_bytes_atomic, write_json_atomic

# The originals' vectors: 200-d CBOW (docs/design/dami.md §1, docs/design/rssn.md §1).
DEFAULT_DIM = 200
DEFAULT_SEED = 1  # gensim's own default seed
ZERO_IDS: tuple[int, ...] = (0, 1)  # padding and <unk>: zero rows in both originals' tables


@dataclass(frozen=True)
class Word2VecParams:
    """gensim ``Word2Vec`` settings; every field is recorded with the vectors."""

    dim: int = DEFAULT_DIM  # vector_size
    sg: int = 0  # 0 = CBOW (the originals' files were CBOW), 1 = skip-gram
    window: int = 5
    min_count: int = 1
    negative: int = 5
    # Downsampling of frequent ids (gensim's default). It scales with the corpus: on a few hundred
    # tokens it drops nearly all of them and training does nothing, so tiny corpora want 0.
    sample: float = 1e-3
    alpha: float = 0.025
    min_alpha: float = 1e-4
    epochs: int = 5
    seed: int = DEFAULT_SEED
    zero_ids: tuple[int, ...] = field(default=ZERO_IDS)

    def __post_init__(self) -> None:
        for name in ("dim", "window", "min_count", "epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"word2vec {name} must be >= 1, got {getattr(self, name)}")
        if self.sg not in (0, 1):
            raise ValueError(f"word2vec sg must be 0 (CBOW) or 1 (skip-gram), got {self.sg}")
        if self.negative < 1:
            raise ValueError(f"word2vec negative must be >= 1, got {self.negative}")
        if self.sample < 0 or self.alpha <= 0 or self.min_alpha < 0:
            raise ValueError("word2vec sample and min_alpha must be >= 0 and alpha > 0")
        if self.seed < 0:
            raise ValueError(f"word2vec seed must be >= 0, got {self.seed}")

    def to_dict(self) -> dict[str, Any]:
        raw = asdict(self)
        raw["zero_ids"] = list(self.zero_ids)
        return raw


def ids_fingerprint(sequences: Iterable[Sequence[int]]) -> str:
    """sha256 over the sequences in order (each as little-endian int64s, then a separator), so
    any change to an id, to the order or to where a sequence ends changes it."""
    digest = hashlib.sha256()
    for seq in sequences:
        digest.update(np.asarray(seq, dtype="<i8").tobytes())
        digest.update(b"|")
    return digest.hexdigest()


def matrix_fingerprint(matrix: np.ndarray) -> str:
    """sha256 of a matrix's dtype, shape and bytes (what the record says the file holds)."""
    digest = hashlib.sha256(f"{matrix.dtype.str}{list(matrix.shape)}".encode())
    digest.update(np.ascontiguousarray(matrix).tobytes())
    return digest.hexdigest()


def row_summary(matrix: np.ndarray) -> dict[str, Any]:
    """Trained (nonzero) and zero rows of a vectors matrix, and how far training moved the trained
    ones: gensim starts them at norm ~0.02 (200-d), and too few passes over a small corpus leave
    most near that (docs/data.md §10)."""
    norms = np.linalg.norm(matrix, axis=1)
    trained = norms[norms > 0]
    return {
        "trained_rows": int(trained.size),
        "zero_rows": int(norms.size - trained.size),
        "trained_norm_median": round(float(np.median(trained)), 4) if trained.size else 0.0,
    }


def _checked_sequences(sequences: Iterable[Sequence[int]], vocab_size: int) -> list[list[int]]:
    checked: list[list[int]] = []
    for n, seq in enumerate(sequences):
        ids = [int(i) for i in seq]
        bad = [i for i in ids if not 0 <= i < vocab_size]
        if bad:
            raise ValueError(
                f"word2vec input sequence {n}: token id {bad[0]} outside [0, {vocab_size}) (vocab_size)"
            )
        checked.append(ids)
    return checked


def train_word2vec(
    sequences: Iterable[Sequence[int]], vocab_size: int, params: Word2VecParams | None = None
) -> tuple[np.ndarray, dict[str, Any]]:
    """Train word2vec on ``sequences`` of token ids (one sentence each; empty ones are skipped)
    and return a ``[vocab_size, dim]`` float32 matrix (row i = id i; ``zero_ids`` and unseen ids
    zero) and a record: gensim version, parameters, numbers of sentences, tokens, distinct and
    unseen ids, and fingerprints of the input ids and of the matrix."""
    from gensim import __version__ as gensim_version  # imported here: it takes a second or two
    from gensim.models import Word2Vec

    params = params or Word2VecParams()
    if vocab_size < 1:
        raise ValueError(f"vocab_size must be >= 1, got {vocab_size}")
    checked = _checked_sequences(sequences, vocab_size)
    sentences = [[str(i) for i in ids] for ids in checked if ids]
    n_tokens = sum(len(s) for s in sentences)
    if n_tokens == 0:
        raise ValueError("word2vec needs at least one token; the input sequences are all empty")
    model = Word2Vec(
        sentences=sentences,
        vector_size=params.dim,
        sg=params.sg,
        window=params.window,
        min_count=params.min_count,
        negative=params.negative,
        hs=0,
        sample=params.sample,
        alpha=params.alpha,
        min_alpha=params.min_alpha,
        epochs=params.epochs,
        seed=params.seed,
        workers=1,
    )
    matrix = np.zeros((vocab_size, params.dim), dtype=np.float32)
    keys = model.wv.index_to_key
    rows = np.fromiter((int(k) for k in keys), dtype=np.int64, count=len(keys))
    matrix[rows] = model.wv.vectors.astype(np.float32, copy=False)
    zeroed = [i for i in params.zero_ids if 0 <= i < vocab_size]
    matrix[zeroed] = 0.0
    record = {
        "method": "word2vec",
        "gensim_version": gensim_version,
        "params": params.to_dict(),
        "vocab_size": vocab_size,
        "sentences": len(sentences),
        "tokens": n_tokens,
        "distinct_ids": len({i for s in checked for i in s}),
        **row_summary(matrix),
        "input_sha256": ids_fingerprint(checked),
        "matrix_sha256": matrix_fingerprint(matrix),
    }
    return matrix, record


# ---------------------------------------------------------------------------------------
# Files: FILE.npy holds the matrix, FILE.json beside it the record (written second, so a
# record always describes a complete matrix file).


def record_path(path: Path) -> Path:
    """The record file beside a vectors file: ``word_vectors.npy`` -> ``word_vectors.json``."""
    return Path(path).with_suffix(".json")


def save_vectors(path: Path | str, matrix: np.ndarray, record: dict[str, Any]) -> Path:
    """Write ``matrix`` to ``path`` (.npy) and ``record`` to the .json beside it, atomically;
    returns the record's path."""
    path = Path(path)
    if path.suffix != ".npy":
        raise ValueError(f"{path}: word vectors are written as .npy (the record goes beside it as .json)")
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(matrix, dtype=np.float32), allow_pickle=False)
    write_bytes_atomic(path, buffer.getvalue())
    meta = record_path(path)
    write_json_atomic(meta, {**record, "file": path.name})
    return meta


def load_vectors(path: Path | str) -> tuple[np.ndarray, dict[str, Any]]:
    """Read what :func:`save_vectors` wrote; refuses a matrix that is not the one its record
    describes (a half-copied or hand-edited file)."""
    path = Path(path)
    meta = record_path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no word-vector file")
    if not meta.is_file():
        raise ValueError(f"{path}: its record {meta.name} is missing")
    try:
        record = json.loads(meta.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{meta}: not a readable JSON record ({err})") from None
    if not isinstance(record, dict) or not isinstance(record.get("matrix_sha256"), str):
        raise ValueError(f"{meta}: a word-vector record must be a JSON object with a matrix_sha256")
    try:
        matrix = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: not a readable .npy matrix ({err})") from None
    if matrix.ndim != 2 or matrix.dtype != np.float32:
        raise ValueError(f"{path}: expected a 2-d float32 matrix, got {matrix.dtype} {list(matrix.shape)}")
    if matrix_fingerprint(matrix) != record["matrix_sha256"]:
        raise ValueError(f"{path}: the matrix does not match matrix_sha256 in {meta.name}")
    return matrix, record
