"""RSSN pickle reader: the real makeup2 files against docs/data.md §3.4, crafted bad files."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from crafted_files import dialogue_counts, rssn_objects, write_pickles

from mhch.data.readers import DatasetError
from mhch.data.readers.rssn import read_rssn_pickle
from mhch.data.schema import Handoff, Role, Satisfaction, Sentiment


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
    assert dialogue_counts(dialogues) == expected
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
