"""DAMI pickle reader: the real clothing files against docs/data.md §3.2, crafted bad files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from crafted_files import dami_objects, dialogue_counts, write_pickles

from mhch.data.readers import DatasetError
from mhch.data.readers.dami import read_dami_pickle, read_vocab
from mhch.data.safe_pickle import load_pickles
from mhch.data.schema import Handoff, Role


@pytest.mark.parametrize(
    ("part", "expected"),
    [
        (
            "eval",
            dict(
                dialogues=350,
                utterances=3457,
                transferable=665,
                customer=1819,
                transferable_customer=222,
                with_transfer=320,
                empty=14,
            ),
        ),
        (
            "test",
            dict(
                dialogues=350,
                utterances=3396,
                transferable=656,
                customer=1832,
                transferable_customer=213,
                with_transfer=320,
                empty=9,
            ),
        ),
    ],
)
def test_clothing_counts_match_the_readme(clothing, part: str, expected: dict) -> None:
    assert dialogue_counts(clothing.parts[part]) == expected


def test_clothing_utterance_fields(clothing, data_dir: Path) -> None:
    raw = load_pickles(data_dir / "clothing" / "eval.pkl", 8)
    first = clothing.parts["eval"][0]
    assert first.id == "eval_0" and first.satisfaction is None
    u = first.utterances[0]
    assert u.token_ids == [4, 2137, 4]
    assert u.features["pos"] == [1, 2, 1]
    assert u.features["tf"] == [1.0, float(np.float32(0.16625173)), float(np.float32(0.38506225))]
    assert u.features["sentiment_score"] == 0.0 and u.sentiment is None
    # a cut utterance keeps its 50 stored tokens and its raw length
    utts = [(i, j, u) for i, d in enumerate(clothing.parts["eval"]) for j, u in enumerate(d.utterances)]
    long = [(i, j, u) for i, j, u in utts if u.features["raw_length"] > 50]
    assert len(long) == 321
    assert max(u.features["raw_length"] for _, _, u in long) == 184
    i, j, u = long[0]
    assert len(u.token_ids) == len(u.features["tf"]) == len(u.features["pos"]) == 50
    assert u.token_ids == raw[0][i][j].tolist()
    assert all(0 not in u.token_ids for _, _, u in utts)  # id 0 is padding only


def test_clothing_vocab(clothing, data_dir: Path) -> None:
    vocab = read_vocab(data_dir / "clothing" / "vocab.pkl")
    assert vocab.size == 2297 and len(vocab.pos2id) == 52
    assert vocab.embeddings.dtype == np.float32 and vocab.embeddings.shape == (2297, 200)
    zero_rows = np.flatnonzero(~vocab.embeddings.any(axis=1)).tolist()
    assert zero_rows == [0, 1]
    assert clothing.embeddings is not None and np.array_equal(clothing.embeddings, vocab.embeddings)


def test_crafted_dami_file_is_read_exactly(tmp_path: Path) -> None:
    dialogues = read_dami_pickle(write_pickles(tmp_path / "eval.pkl", dami_objects()), "eval")
    assert [d.id for d in dialogues] == ["eval_0", "eval_1"]
    a, b = dialogues[0].utterances
    assert a.role is Role.CUSTOMER and b.role is Role.AGENT
    assert a.token_ids == [5, 6, 7] and a.features["pos"] == [3, 7, 1]
    assert a.features["tf"] == [0.5, 0.25, 1.0] and a.features["raw_length"] == 3
    assert b.token_ids == list(range(10, 60)) and b.features["raw_length"] == 60
    assert b.label is Handoff.TRANSFERABLE and b.features["tf"] == [0.125] * 50
    empty = dialogues[1].utterances[1]
    assert empty.token_ids == [] and empty.features["tf"] == [] and empty.features["pos"] == []
    assert dialogues[1].utterances[2].features["sentiment_score"] == -0.5


def _bad_dami(tmp_path: Path, change) -> Path:
    objects = dami_objects()
    change(objects)
    return write_pickles(tmp_path / "bad.pkl", objects)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda o: o[7][1].__setitem__(2, 2), r"dialogue 1, utterance 2: handoff label code 2 out of range"),
        (lambda o: o[1][0].__setitem__(0, 5), r"dialogue 0, utterance 0: role code 5 out of range"),
        (lambda o: o[7][1].pop(), r"dialogue 1: labels has 2 entries but the dialogue has 3 utterances"),
        (lambda o: o[5][0].append(4), r"dialogue 0: raw lengths has 3 entries but the dialogue has 2"),
        (lambda o: o[6].__setitem__(0, 4), r"dialogue 0: dialogue length says 4 but there are 2 rows"),
        (lambda o: o[0].__setitem__(1, np.zeros((0, 50), np.int32)), r"dialogue 1: empty dialogue"),
        (lambda o: o[7].pop(), r"object 'labels' has 1 dialogues, word ids have 2"),
        (lambda o: o.__setitem__(6, 7), r"bad\.pkl: malformed record \(TypeError"),
        (lambda o: o[1].__setitem__(0, None), r"dialogue 0: roles is not a sequence"),
        (lambda o: o.__setitem__(2, o[2][:, :, :40]), r"TF array \(2, 30, 40\)"),
    ],
)
def test_bad_dami_files_name_file_dialogue_and_problem(tmp_path: Path, change, message: str) -> None:
    path = _bad_dami(tmp_path, change)
    with pytest.raises(DatasetError, match=message) as err:
        read_dami_pickle(path, "eval")
    assert str(err.value).startswith(str(path))


def test_dami_wrong_object_count_and_truncation(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="truncated: found 7 of 8"):
        read_dami_pickle(write_pickles(tmp_path / "a.pkl", dami_objects()[:7]), "eval")
    with pytest.raises(DatasetError, match="wrong object count"):
        read_dami_pickle(write_pickles(tmp_path / "b.pkl", [*dami_objects(), [0]]), "eval")
