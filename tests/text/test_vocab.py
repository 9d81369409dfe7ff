"""Vocabulary limits, ids, JSON round trip."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mhch.text.features import TermFrequencyTable
from mhch.text.vocab import PAD_ID, UNK_ID, Vocabulary

CORPUS = [["a", "b", "a"], ["b", "c"], ["a", "d", "d"]]  # counts a 3, b 2, d 2, c 1


def test_min_count_and_deterministic_order() -> None:
    vocab = Vocabulary.build(CORPUS, min_count=2)
    # b and d tie on count 2: alphabetical order breaks the tie.
    assert vocab.tokens == ["<pad>", "<unk>", "a", "b", "d"]
    assert vocab.encode(["a", "c", "zzz", "d"]) == [2, UNK_ID, UNK_ID, 4]
    assert Vocabulary.build(CORPUS, min_count=1).tokens == ["<pad>", "<unk>", "a", "b", "d", "c"]


def test_max_size_counts_the_special_tokens() -> None:
    vocab = Vocabulary.build(CORPUS, min_count=1, max_size=4)
    assert len(vocab) == 4
    assert vocab.tokens[2:] == ["a", "b"]
    assert vocab.token_id("d") == UNK_ID


def test_special_token_strings_never_become_padding() -> None:
    vocab = Vocabulary.build([["<pad>", "<pad>", "x", "x"]], min_count=1)
    assert vocab.tokens == ["<pad>", "<unk>", "x"]
    assert vocab.encode(["<pad>", "<unk>", "x"]) == [UNK_ID, UNK_ID, 2]
    assert PAD_ID not in vocab.encode(["<pad>"])


def test_save_load_round_trip_is_atomic(tmp_path: Path) -> None:
    table = TermFrequencyTable.fit(CORPUS)
    vocab = Vocabulary.build(CORPUS, term_frequency=table, text_options={"language": "en"})
    path = tmp_path / "vocab.json"
    vocab.save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["vocab.json"]  # no temp file left
    loaded = Vocabulary.load(path)
    assert loaded.tokens == vocab.tokens
    assert loaded.text_options == {"language": "en"}
    assert loaded.term_frequency is not None
    assert loaded.term_frequency.scaled(["b", "c", "a"]) == table.scaled(["b", "c", "a"])


def test_bad_vocabulary_files_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "v.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match=r"v\.json: not valid JSON"):
        Vocabulary.load(bad)
    bad.write_text(json.dumps({"format": "mhch-vocabulary", "version": 1, "tokens": ["a"]}))
    with pytest.raises(ValueError, match=r"v\.json: a vocabulary must start with"):
        Vocabulary.load(bad)
    with pytest.raises(ValueError, match="not found"):
        Vocabulary.load(tmp_path / "missing.json")
