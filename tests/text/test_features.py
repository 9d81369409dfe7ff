"""TF scaling per slot (hand-computed)."""

from __future__ import annotations

import pytest

from mhch.text.features import TF_SLOTS, TermFrequencyTable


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
