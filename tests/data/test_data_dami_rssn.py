"""DAMI and RSSN pickle readers: real files against the data README, crafted bad files."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from crafted_files import dami_objects, rssn_objects, write_pickles

from mhch.data.readers import DatasetError
from mhch.data.readers.dami import read_dami_pickle, read_vocab
from mhch.data.readers.rssn import read_rssn_pickle
from mhch.data.safe_pickle import load_pickles
from mhch.data.schema import Handoff, Role, Satisfaction, Sentiment


def _counts(dialogues):
    utts = [u for d in dialogues for u in d.utterances]
    return {
        "dialogues": len(dialogues),
        "utterances": len(utts),
        "transferable": sum(u.label is Handoff.TRANSFERABLE for u in utts),
        "customer": sum(u.role is Role.CUSTOMER for u in utts),
        "transferable_customer": sum(
            u.label is Handoff.TRANSFERABLE and u.role is Role.CUSTOMER for u in utts
        ),
        "with_transfer": sum(any(u.label is Handoff.TRANSFERABLE for u in d.utterances) for d in dialogues),
        "empty": sum(not u.token_ids for u in utts),
    }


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
    assert _counts(clothing.parts[part]) == expected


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


@pytest.mark.parametrize(
    ("part", "expected", "sentiment"),
    [
        (
            "eval",
            dict(
                dialogues=354,
                utterances=9151,
                transferable=825,
                customer=4446,
                transferable_customer=765,
                with_transfer=174,
                empty=17,
            ),
            (719, 4732, 3700),
        ),
        (
            "test",
            dict(
                dialogues=354,
                utterances=9215,
                transferable=809,
                customer=4452,
                transferable_customer=732,
                with_transfer=163,
                empty=5,
            ),
            (674, 4819, 3722),
        ),
    ],
)
def test_makeup2_counts_match_the_readme(makeup2, part: str, expected: dict, sentiment: tuple) -> None:
    dialogues = makeup2.parts[part]
    assert _counts(dialogues) == expected
    senti = Counter(u.sentiment for d in dialogues for u in d.utterances)
    assert (senti[Sentiment.NEGATIVE], senti[Sentiment.NEUTRAL], senti[Sentiment.POSITIVE]) == sentiment
    assert Counter(d.satisfaction for d in dialogues) == {s: 118 for s in Satisfaction}
    prefix = "dev" if part == "eval" else "test"
    assert [d.id for d in dialogues] == [f"{prefix}_{i}" for i in range(354)]
    assert max(len(d) for d in dialogues) == (107 if part == "eval" else 128)  # nothing cut at 50


def test_makeup2_role_sanity(makeup2) -> None:
    utts = [u for d in makeup2.parts["eval"] for u in d.utterances]
    agent_negative = sum(u.role is Role.AGENT and u.sentiment is Sentiment.NEGATIVE for u in utts)
    assert agent_negative == 26
    assert sum(d.utterances[0].role is Role.CUSTOMER for d in makeup2.parts["eval"]) == 299
    assert max(max(u.token_ids, default=0) for d in makeup2.parts["test"] for u in d.utterances) == 10053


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


def test_crafted_rssn_file_keeps_every_utterance(tmp_path: Path) -> None:
    d0, d1 = read_rssn_pickle(write_pickles(tmp_path / "eval.pkl", rssn_objects()))
    assert (d0.id, d0.satisfaction, d1.satisfaction) == (
        "dev_0",
        Satisfaction.UNSATISFIED,
        Satisfaction.WELL_SATISFIED,
    )
    assert [u.role for u in d0.utterances] == [Role.CUSTOMER, Role.AGENT]
    assert [u.sentiment for u in d0.utterances] == [Sentiment.NEGATIVE, Sentiment.POSITIVE]
    assert d0.utterances[0].token_ids == [11, 12] and d0.utterances[0].features == {"raw_length": 2}
    assert d0.utterances[1].token_ids == [13] * 64
    assert len(d1) == 51 and d1.utterances[50].label is Handoff.TRANSFERABLE
    assert d1.utterances[50].token_ids == [51]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            lambda o: o[5][0].__setitem__(1, -1),
            r"dialogue 0, utterance 1: handoff label code -1 out of range",
        ),
        (lambda o: o[6][1].__setitem__(3, 3), r"dialogue 1, utterance 3: sentiment code 3 out of range"),
        (lambda o: o[7].__setitem__(1, 3), r"dialogue 1: satisfaction code 3 out of range"),
        (lambda o: o[4][1].pop(), r"dialogue 1: roles has 50 entries but the dialogue has 51 utterances"),
        (lambda o: o[2].__setitem__(1, 51), r"dialogue 1: dialogue length says 51"),
        (lambda o: o[1][0].__setitem__(0, 65), r"dialogue 0, utterance 0: token length 65 outside 0..64"),
        (lambda o: o[0].__setitem__(0, np.zeros((0, 64), np.int32)), r"dialogue 0: empty dialogue"),
    ],
)
def test_bad_rssn_files_name_file_dialogue_and_problem(tmp_path: Path, change, message: str) -> None:
    objects = rssn_objects()
    change(objects)
    path = write_pickles(tmp_path / "bad.pkl", objects)
    with pytest.raises(DatasetError, match=message) as err:
        read_rssn_pickle(path)
    assert str(err.value).startswith(str(path))


def test_rssn_wrong_object_count(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="truncated: found 6 of 8"):
        read_rssn_pickle(write_pickles(tmp_path / "a.pkl", rssn_objects()[:6]))
