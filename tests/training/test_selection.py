"""Selection by the validation metric (docs/design/dami.md D11)."""

from __future__ import annotations

import pytest

from mhch.training.selection import labels_to_select_on, selection_value


def test_selection_value_sums_joined_keys() -> None:
    assert selection_value({"a": 0.25, "b": 0.5}, "a+b") == pytest.approx(0.75)
    with pytest.raises(ValueError, match="'satisfaction_macro_f1' is not among"):
        selection_value({"macro_f1": 0.3}, "macro_f1+satisfaction_macro_f1")


def test_labels_to_select_on_names_the_auxiliary_labels() -> None:
    assert labels_to_select_on("f1") == []
    assert labels_to_select_on("macro_f1 + satisfaction_macro_f1") == ["dialogue satisfaction"]
    assert labels_to_select_on("macro_f1+sentiment_macro_f1") == ["utterance sentiment"]
