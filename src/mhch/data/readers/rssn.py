"""RSSN / CEM pickles (Makeup2, Clothes): eight pickles in a row (docs/data.md §3.4).

Word ids [n, 64], token lengths (capped at 64), dialogue lengths (capped at 50), session
ids, roles (1 = customer), labels (1 = transferable), sentiment (0/1/2), satisfaction (0/1/2).
All utterances are kept; cutting to 50 is batching's job.
"""

from __future__ import annotations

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
from mhch.data.readers.dami import HANDOFF_CODES
from mhch.data.schema import FEATURE_RAW_LENGTH, Dialogue, Role, Satisfaction, Sentiment, Utterance

RSSN_OBJECT_COUNT = 8
RSSN_MAX_UTTERANCES = 50  # the stored dialogue-length field is capped here

RSSN_ROLES = {0: Role.AGENT, 1: Role.CUSTOMER}
RSSN_SENTIMENT = {0: Sentiment.NEGATIVE, 1: Sentiment.NEUTRAL, 2: Sentiment.POSITIVE}
RSSN_SATISFACTION = {0: Satisfaction.UNSATISFIED, 1: Satisfaction.MET, 2: Satisfaction.WELL_SATISFIED}


def read_rssn_pickle(path: Path) -> list[Dialogue]:
    """Read one RSSN split file; dialogue ids are the file's session ids."""
    path = Path(path)
    objects = load_split_pickles(path, RSSN_OBJECT_COUNT)
    with record_guard(str(path)):
        n = len(objects[0])
        names = ("token lengths", "dialogue lengths", "session ids", "roles", "labels", "sentiment", "scores")
        for name, obj in zip(names, objects[1:], strict=True):
            if len(obj) != n:
                raise DatasetError(f"{path}: object '{name}' has {len(obj)} dialogues, word ids have {n}")
    dialogues = []
    for i in range(n):
        where = f"{path}: dialogue {i}"
        with record_guard(where):
            dialogues.append(_dialogue(where, *(obj[i] for obj in objects)))
    return dialogues


def _dialogue(
    where: str,
    ids: np.ndarray,
    token_lengths: list[int],
    dia_length: int,
    session_id: str,
    roles: list[int],
    labels: list[int],
    sentiments: list[int],
    score: int,
) -> Dialogue:
    words = np.asarray(ids)
    if words.ndim != 2:
        raise DatasetError(f"{where}: word ids must be a 2-d array, got shape {words.shape}")
    count = words.shape[0]
    if count == 0:
        raise DatasetError(f"{where}: empty dialogue (no utterances)")
    if int(dia_length) != min(count, RSSN_MAX_UTTERANCES):
        raise DatasetError(
            f"{where}: dialogue length says {dia_length} but there are {count} rows "
            f"(expected min({count}, {RSSN_MAX_UTTERANCES}))"
        )
    for what, values in (
        ("token lengths", token_lengths),
        ("roles", roles),
        ("labels", labels),
        ("sentiment", sentiments),
    ):
        check_length(values, count, what, where)
    lengths = int_list(token_lengths, "token lengths", where)
    role_codes = int_list(roles, "roles", where)
    label_codes = int_list(labels, "labels", where)
    senti_codes = int_list(sentiments, "sentiment", where)

    utterances = []
    for j in range(count):
        at = f"{where}, utterance {j}"
        if not 0 <= lengths[j] <= words.shape[1]:
            raise DatasetError(f"{at}: token length {lengths[j]} outside 0..{words.shape[1]}")
        utterances.append(
            Utterance(
                role=map_code(RSSN_ROLES, role_codes[j], "role", at),
                token_ids=words[j, : lengths[j]].tolist(),
                label=map_code(HANDOFF_CODES, label_codes[j], "handoff label", at),
                sentiment=map_code(RSSN_SENTIMENT, senti_codes[j], "sentiment", at),
                features={FEATURE_RAW_LENGTH: lengths[j]},
            )
        )
    if not isinstance(score, int | np.integer) or isinstance(score, bool):
        raise DatasetError(f"{where}: satisfaction score must be an integer, got {score!r}")
    return Dialogue(
        id=str(session_id),
        utterances=utterances,
        satisfaction=map_code(RSSN_SATISFACTION, int(score), "satisfaction", where),
    )
