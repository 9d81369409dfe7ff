"""Vocabulary limits, ids, JSON round trip; TF scaling per slot (hand-computed)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mhch.text.features import TF_SLOTS, TermFrequencyTable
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


def test_term_frequency_is_scaled_per_slot() -> None:
    table = TermFrequencyTable.fit([["a", "b"], ["b", "c", "a"], ["a"]])  # a 3, b 2, c 1
    # Slot maxima: slot 0 max(a 3, b 2, a 3) = 3; slot 1 max(b 2, c 1) = 2; slot 2 a = 3;
    # slots nobody reached fall back to the largest scale, 3.
    assert table.slot_max[:3] == [3.0, 2.0, 3.0]
    assert table.slot_max[3:] == [3.0] * (TF_SLOTS - 3)
    assert table.scaled(["b", "c", "a"]) == pytest.approx([2 / 3, 1 / 2, 1.0])
    # Unseen tokens count 1; "a" in slot 1 would be 3/2, clipped to 1.
    assert table.scaled(["zz", "a", "q"]) == pytest.approx([1 / 3, 1.0, 1 / 3])


def test_positions_past_the_last_slot_use_its_scale() -> None:
    table = TermFrequencyTable({"a": 2}, slot_max=[4.0, 8.0])
    assert table.scaled(["a", "a", "a", "a"]) == [0.5, 0.25, 0.25, 0.25]
    with pytest.raises(ValueError, match="positive"):
        TermFrequencyTable({}, slot_max=[0.0])
