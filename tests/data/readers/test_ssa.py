"""SSA zip reader: the real makeup archive against docs/data.md §3.5, crafted bad files."""

from __future__ import annotations

import zipfile
from collections import Counter
from pathlib import Path

import pytest

from mhch.data.readers import DatasetError
from mhch.data.readers.ssa import read_ssa_zip
from mhch.data.schema import Role, Satisfaction, Sentiment


def test_ssa_makeup_counts_match_the_readme(ssa_makeup) -> None:
    sizes = {p: (len(ds), sum(len(d) for d in ds)) for p, ds in ssa_makeup.parts.items()}
    assert sizes == {"train": (2832, 76080), "eval": (354, 9151), "test": (354, 9215)}
    dev = ssa_makeup.parts["eval"]
    assert Counter(d.satisfaction for d in dev) == {s: 118 for s in Satisfaction}
    senti = Counter(u.sentiment for d in dev for u in d.utterances)
    assert (senti[Sentiment.NEGATIVE], senti[Sentiment.NEUTRAL], senti[Sentiment.POSITIVE]) == (
        719,
        4732,
        3700,
    )
    roles = Counter(u.role for d in dev for u in d.utterances)
    assert (roles[Role.AGENT], roles[Role.CUSTOMER]) == (4705, 4446)
    assert all(u.label is None for d in dev for u in d.utterances)
    assert not ssa_makeup.has_handoff_labels
    # SSA word ids move up by one so that 0 stays padding: max SSA id 23315 -> 23316
    assert ssa_makeup.vocab_size == 23317
    assert dev[0].utterances[0].token_ids == [123, 3, 6, 117, 50, 4, 27, 64, 4, 47]


def test_ssa_makeup_dev_is_makeup2_eval(ssa_makeup, makeup2) -> None:
    """docs/data.md §6: same dialogues in the same order, once the codes are mapped."""
    for ssa, rssn in zip(ssa_makeup.parts["eval"], makeup2.parts["eval"], strict=True):
        assert ssa.id == rssn.id
        assert ssa.satisfaction is rssn.satisfaction
        assert [u.role for u in ssa.utterances] == [u.role for u in rssn.utterances]
        assert [u.sentiment for u in ssa.utterances] == [u.sentiment for u in rssn.utterances]


def _zip(path: Path, files: dict[str, str]) -> Path:
    with zipfile.ZipFile(path, "w") as z:
        for name, text in files.items():
            z.writestr(name, text)
    return path


DEV = "1\n0\tc:\t0 5\t1\n1\tb:\t7\t3\n\n3\n0\tb:\t2 2 2\t2\n"


def test_crafted_ssa_zip_skips_macos_entries(tmp_path: Path) -> None:
    path = _zip(
        tmp_path / "toy.zip",
        {
            "toy/text_dev.txt": DEV,
            "toy/.DS_Store": "\0\0junk",
            "__MACOSX/toy/._text_dev.txt": "resource fork",
            "toy/text_train.txt": "2\n0\tc:\t1\t2\n",
        },
    )
    parts = read_ssa_zip(path, splits=("train", "dev"))
    d0, d1 = parts["dev"]
    assert (d0.id, d0.satisfaction, d1.satisfaction) == (
        "dev_0",
        Satisfaction.UNSATISFIED,
        Satisfaction.WELL_SATISFIED,
    )
    assert [(u.role, u.token_ids, u.sentiment) for u in d0.utterances] == [
        (Role.CUSTOMER, [1, 6], Sentiment.NEGATIVE),
        (Role.AGENT, [8], Sentiment.POSITIVE),
    ]
    assert d1.utterances[0].token_ids == [3, 3, 3] and parts["train"][0].satisfaction is Satisfaction.MET
    with pytest.raises(DatasetError, match="no text_test.txt"):
        read_ssa_zip(path)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("4\n0\tc:\t1\t2\n", r"text_dev.txt:1: satisfaction code '4' out of range"),
        ("1\n0\tx:\t1\t2\n", r"text_dev.txt:2 \(dialogue dev_0\): role code 'x:' out of range"),
        ("1\n0\tc:\t1\t0\n", r"text_dev.txt:2 \(dialogue dev_0\): sentiment code '0' out of range"),
        ("1\n0\tc:\t1\t2\n2\tc:\t1\t2\n", r"text_dev.txt:3 \(dialogue dev_0\): turn index '2', expected 1"),
        ("1\n0\tc:\t1 a\t2\n", r"word ids must be space-separated integers"),
        ("1\n0\tc:\t1\n", r"expected 4 tab-separated fields, got 3"),
        ("1\n0\tc:\t1\t2\n\n2\n", r"text_dev.txt:4: dialogue dev_1 is empty"),
    ],
)
def test_bad_ssa_text_names_file_line_and_problem(tmp_path: Path, text: str, message: str) -> None:
    path = _zip(tmp_path / "bad.zip", {"bad/text_dev.txt": text})
    with pytest.raises(DatasetError, match=message) as err:
        read_ssa_zip(path, splits=("dev",))
    assert str(err.value).startswith(str(path))
