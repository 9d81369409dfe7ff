"""DAMI pickles (Clothing, Makeup1) and the ``vocab.pkl`` both original repositories ship.

A split file is eight pickles in a row (docs/data.md §3.2): word ids [n, 50], roles
(0 = customer), TF [N, 30, 50], POS ids [n, 50], sentiment score [N, 30], raw lengths,
dialogue lengths, labels (1 = transferable). Features arrays are padded to 30 utterances.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mhch.data.readers import (
    DatasetError,
    check_length,
    int_list,
    load_split_pickles,
    map_code,
    record_guard,
)
from mhch.data.safe_pickle import VocabRecord, load_pickles
from mhch.data.schema import (
    FEATURE_POS,
    FEATURE_RAW_LENGTH,
    FEATURE_SENTIMENT_SCORE,
    FEATURE_TERM_FREQUENCY,
    Dialogue,
    Handoff,
    Role,
    Utterance,
)

DAMI_OBJECT_COUNT = 8
DAMI_MAX_TOKENS = 50  # the stored word-id rows were cut here
DAMI_FEATURE_SLOTS = 30  # TF and sentiment arrays are padded/cut to this many utterances

DAMI_ROLES = {0: Role.CUSTOMER, 1: Role.AGENT}
HANDOFF_CODES = {0: Handoff.NORMAL, 1: Handoff.TRANSFERABLE}


@dataclass
class VocabInfo:
    """What mhch uses from a ``vocab.Vocab`` pickle."""

    size: int
    embeddings: np.ndarray | None  # [size, embed_dim] float32
    pos2id: dict[str, int]


def read_vocab(path: Path) -> VocabInfo:
    """Read a desensitised ``vocab.pkl`` (one pickled ``vocab.Vocab``)."""
    path = Path(path)
    (vocab,) = load_pickles(path, 1)
    if not isinstance(vocab, VocabRecord):
        raise DatasetError(f"{path}: expected a vocab.Vocab object, got {type(vocab).__name__}")
    embeddings = getattr(vocab, "embeddings", None)
    if embeddings is not None:
        if not isinstance(embeddings, np.ndarray) or embeddings.ndim != 2:
            raise DatasetError(f"{path}: vocab embeddings must be a 2-d array")
        embeddings = embeddings.astype(np.float32)
    size = vocab.size()
    if embeddings is not None and size and embeddings.shape[0] != size:
        raise DatasetError(f"{path}: vocabulary has {size} entries but {embeddings.shape[0]} embedding rows")
    if not size and embeddings is not None:
        size = int(embeddings.shape[0])
    pos2id = {str(k): int(v) for k, v in (getattr(vocab, "pos2id", None) or {}).items()}
    return VocabInfo(size=size, embeddings=embeddings, pos2id=pos2id)


def read_dami_pickle(path: Path, split: str) -> list[Dialogue]:
    """Read one DAMI split file; dialogue ids are ``f"{split}_{i}"`` (the format has none)."""
    path = Path(path)
    objects = load_split_pickles(path, DAMI_OBJECT_COUNT)
    with record_guard(str(path)):
        ids, roles, tf, pos, senti, raw_lengths, dia_lengths, labels = objects
        n = len(ids)
        for name, obj in (
            ("roles", roles),
            ("POS", pos),
            ("raw lengths", raw_lengths),
            ("dialogue lengths", dia_lengths),
            ("labels", labels),
        ):
            if len(obj) != n:
                raise DatasetError(f"{path}: object '{name}' has {len(obj)} dialogues, word ids have {n}")
        tf = np.asarray(tf)
        senti = np.asarray(senti)
        if tf.shape != (n, DAMI_FEATURE_SLOTS, DAMI_MAX_TOKENS) or senti.shape != (n, DAMI_FEATURE_SLOTS):
            raise DatasetError(
                f"{path}: TF array {tf.shape} / sentiment array {senti.shape}, expected "
                f"({n}, {DAMI_FEATURE_SLOTS}, {DAMI_MAX_TOKENS}) / ({n}, {DAMI_FEATURE_SLOTS})"
            )
    dialogues = []
    for i in range(n):
        where = f"{path}: dialogue {i}"
        with record_guard(where):
            dialogues.append(
                _dialogue(
                    f"{split}_{i}",
                    where,
                    np.asarray(ids[i]),
                    roles[i],
                    tf[i],
                    np.asarray(pos[i]),
                    senti[i],
                    raw_lengths[i],
                    dia_lengths[i],
                    labels[i],
                )
            )
    return dialogues


def _dialogue(
    dialogue_id: str,
    where: str,
    words: np.ndarray,
    roles: list[int],
    tf: np.ndarray,
    tags: np.ndarray,
    senti: np.ndarray,
    raw_lengths: list[int],
    dia_length: int,
    labels: list[int],
) -> Dialogue:
    if words.ndim != 2 or words.shape[1] != DAMI_MAX_TOKENS:
        raise DatasetError(f"{where}: word ids must have shape (n, {DAMI_MAX_TOKENS}), got {words.shape}")
    count = words.shape[0]
    if count == 0:
        raise DatasetError(f"{where}: empty dialogue (no utterances)")
    if int(dia_length) != count:
        raise DatasetError(f"{where}: dialogue length says {dia_length} but there are {count} rows")
    if tags.shape != words.shape:
        raise DatasetError(f"{where}: POS array has shape {tags.shape}, word ids {words.shape}")
    for what, values in (("roles", roles), ("raw lengths", raw_lengths), ("labels", labels)):
        check_length(values, count, what, where)
    role_codes = int_list(roles, "roles", where)
    label_codes = int_list(labels, "labels", where)
    lengths = int_list(raw_lengths, "raw lengths", where)

    utterances = []
    for j in range(count):
        at = f"{where}, utterance {j}"
        if lengths[j] < 0:
            raise DatasetError(f"{at}: negative utterance length {lengths[j]}")
        width = min(lengths[j], DAMI_MAX_TOKENS)
        # Beyond the 30 feature slots the original had no TF/sentiment: zeros, as its padding.
        if j < DAMI_FEATURE_SLOTS:
            term_frequency = tf[j, :width].tolist()
            score = float(senti[j])
        else:
            term_frequency, score = [0.0] * width, 0.0
        utterances.append(
            Utterance(
                role=map_code(DAMI_ROLES, role_codes[j], "role", at),
                token_ids=words[j, :width].tolist(),
                label=map_code(HANDOFF_CODES, label_codes[j], "handoff label", at),
                features={
                    FEATURE_TERM_FREQUENCY: term_frequency,
                    FEATURE_POS: tags[j, :width].tolist(),
                    FEATURE_SENTIMENT_SCORE: score,
                    FEATURE_RAW_LENGTH: lengths[j],
                },
            )
        )
    return Dialogue(id=dialogue_id, utterances=utterances)
