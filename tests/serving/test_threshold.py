"""Threshold choice on hand-computed cases, cross-checked with the project's metrics."""

from __future__ import annotations

from pathlib import Path

import pytest

from mhch.evaluation.metrics import handoff_metrics
from mhch.serving.threshold import (
    ThresholdTargetError,
    choose_threshold,
    parse_target,
    save_threshold,
    threshold_curve,
)
from mhch.training.rundir import read_threshold

# Two dialogues, flattened: labels 1 0 | 1 0, probabilities 0.9 0.8 | 0.3 0.1.
LABELS = [[1, 0], [1, 0]]
PROBS = [[0.9, 0.8], [0.3, 0.1]]
# Candidates (midpoints of 0, .1, .3, .8, .9, 1, then 1.0) and what each predicts:
#   0.05: all four     TP2 FP2 FN0  P .5   R 1   F1 .667  IC 1
#   0.2 : .9 .8 .3     TP2 FP1 FN0  P .667 R 1   F1 .8    IC 1
#   0.55: .9 .8        TP1 FP1 FN1  P .5   R .5  F1 .5    IC .5
#   0.85: .9           TP1 FP0 FN1  P 1    R .5  F1 .667  IC 0
#   0.95, 1.0: none    TP0 FP0 FN2  F1 0   IC 0


def test_curve_matches_the_hand_computed_table() -> None:
    import numpy as np

    curve = threshold_curve(np.array([1, 0, 1, 0]), np.array([0.9, 0.8, 0.3, 0.1]))
    assert curve["threshold"].tolist() == pytest.approx([0.05, 0.2, 0.55, 0.85, 0.95, 1.0])
    assert curve["f1"].tolist() == pytest.approx([2 / 3, 0.8, 0.5, 2 / 3, 0.0, 0.0])
    assert curve["ic"].tolist() == pytest.approx([1.0, 1.0, 0.5, 0.0, 0.0, 0.0])
    assert curve["recall"].tolist() == pytest.approx([1.0, 1.0, 0.5, 0.5, 0.0, 0.0])


@pytest.mark.parametrize(
    ("target", "value", "threshold", "f1"),
    [
        ("f1", None, 0.2, 0.8),
        ("max_ic", 0.5, 0.85, 2 / 3),  # 0.55 also meets IC <= .5 but has the lower F1
        ("max_ic", 0.0, 0.85, 2 / 3),
        ("min_recall", 1.0, 0.2, 0.8),
        ("min_recall", 0.5, 0.2, 0.8),
    ],
)
def test_choice_meets_the_target(target: str, value: float | None, threshold: float, f1: float) -> None:
    choice = choose_threshold(LABELS, PROBS, target, value)  # type: ignore[arg-type]
    assert choice.threshold == pytest.approx(threshold)
    assert choice.metrics["f1"] == pytest.approx(f1)
    assert (choice.n_utterances, choice.n_transferable) == (4, 2)
    # The project's own metrics agree at the chosen threshold.
    metrics = handoff_metrics(LABELS, PROBS, choice.threshold)
    for key in ("f1", "precision", "recall", "ic"):
        assert metrics[key] == pytest.approx(choice.metrics[key])
    if target == "max_ic":
        assert metrics["ic"] <= value
    if target == "min_recall":
        assert metrics["recall"] >= value


def test_unreachable_target_and_bad_input() -> None:
    # A transferable utterance at probability 0 can never be predicted transferable (p > t).
    with pytest.raises(
        ThresholdTargetError, match=r"no threshold reaches min_recall=1.0.*best achievable recall: 0.5"
    ):
        choose_threshold([[1, 1, 0]], [[0.0, 0.7, 0.2]], "min_recall", 1.0)
    with pytest.raises(ValueError, match="dialogue 0: 2 labels but 1 probabilities"):
        choose_threshold([[1, 0]], [[0.5]])
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        choose_threshold([[1]], [[1.5]])
    with pytest.raises(ValueError, match="needs a value"):
        choose_threshold(LABELS, PROBS, "max_ic")


def test_max_ic_never_picks_a_threshold_that_finds_no_transfer() -> None:
    """IC is 0 when every error is a miss, so "never hand off" meets any max_ic: where nothing that
    finds a transfer meets it, that is an error naming the lowest IC on offer, not a silent F1 of 0."""
    labels, probs = [[0, 0, 1, 0]], [[0.9, 0.8, 0.7, 0.1]]  # two negatives above the one transfer
    with pytest.raises(ThresholdTargetError, match=r"max_ic=0.4.*never hand off.*lowest IC .* is 1.0000"):
        choose_threshold(labels, probs, "max_ic", 0.4)
    loose = choose_threshold(labels, probs, "max_ic", 1.0)
    assert loose.metrics["f1"] > 0 and loose.metrics["recall"] == 1.0
    # without any transfer in the data, IC alone decides (nothing to find)
    assert choose_threshold([[0, 0]], [[0.9, 0.1]], "max_ic", 0.0).metrics["ic"] == 0.0


def test_parse_target() -> None:
    assert parse_target("max_ic=0.4") == ("max_ic", 0.4)
    assert parse_target("min-recall=0.8") == ("min_recall", 0.8)
    assert parse_target("f1") == ("f1", None)
    for bad, message in [("max_ic", "needs a number"), ("fun=1", "unknown"), ("max_ic=2", r"\[0, 1\]")]:
        with pytest.raises(ValueError, match=message):
            parse_target(bad)


def test_saved_choice_is_what_load_run_reads(tmp_path: Path) -> None:
    choice = choose_threshold(LABELS, PROBS, "max_ic", 0.5)
    path = save_threshold(tmp_path, choice)
    assert path.name == "threshold.json"
    assert read_threshold(tmp_path, default=0.5) == pytest.approx(0.85)
