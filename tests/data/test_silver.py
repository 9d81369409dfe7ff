"""Silver handoff labels from gold sentiment, and how close they come to the gold labels."""

from __future__ import annotations

import pytest

from mhch.data.registry import LoadedDataset
from mhch.data.schema import Dialogue, Handoff, Role, Sentiment, Utterance
from mhch.data.silver import silver_agreement, silver_counts, silver_report, with_silver_labels

C, A = Role.CUSTOMER, Role.AGENT
NEG, NEU, POS = Sentiment.NEGATIVE, Sentiment.NEUTRAL, Sentiment.POSITIVE
T, N = Handoff.TRANSFERABLE, Handoff.NORMAL


def dialogue(rows: list[tuple[Role, Sentiment | None, Handoff | None]], name: str = "d") -> Dialogue:
    return Dialogue(name, [Utterance(role, [2], label=label, sentiment=s) for role, s, label in rows])


def test_a_negative_customer_turn_is_transferable_and_nothing_else_is() -> None:
    source = dialogue([(C, NEG, None), (A, NEG, None), (C, NEU, None), (C, None, None), (C, POS, T)])
    (silver,) = with_silver_labels([source])
    assert [u.label for u in silver.utterances] == [T, N, N, None, N]
    assert source.utterances[0].label is None  # the input is left alone


def test_agreement_counts_against_gold() -> None:
    d = dialogue([(C, NEG, T), (C, NEG, N), (C, NEU, T), (A, NEU, T), (A, NEU, N), (C, POS, N), (C, None, T)])
    every = silver_agreement([d])
    assert (every.utterances, every.tp, every.fp, every.fn, every.tn) == (6, 1, 1, 2, 2)
    assert (every.precision, every.recall, every.agreement) == (0.5, 1 / 3, 0.5)
    assert every.f1 == pytest.approx(0.4)
    customer = silver_agreement([d], Role.CUSTOMER)
    assert (customer.tp, customer.fp, customer.fn, customer.tn) == (1, 1, 1, 1)
    assert silver_agreement([], Role.AGENT).to_dict()["f1"] == 0.0


def test_report_covers_parts_pooled_and_folds() -> None:
    dialogues = [dialogue([(C, NEG, T), (A, POS, N)], f"d{i}") for i in range(10)]
    dataset = LoadedDataset(
        "toy", "x", {"eval": dialogues[:5], "test": dialogues[5:]}, None, 3, "f", [], True
    )
    report = silver_report(dataset, n_folds=2)
    assert list(report) == ["eval", "test", "pooled", "fold 0 test", "fold 1 test"]
    assert report["pooled"]["all"]["agreement"] == 1.0 and report["pooled"]["agent"]["tn"] == 10
    unlabelled = LoadedDataset("bare", "x", {"all": dialogues}, None, 3, "f", [], False)
    with pytest.raises(ValueError, match="no gold handoff labels"):
        silver_report(unlabelled)


def test_a_dataset_without_sentiment_is_refused_and_one_without_handoff_is_counted() -> None:
    """clothing has handoff labels but no sentiment: an error, not a table of zeros. A dataset with
    sentiment but no handoff labels (ssa-makeup-train) gets what the rule labels there."""
    bare = [dialogue([(C, None, T), (A, None, N)], f"d{i}") for i in range(4)]
    no_sentiment = LoadedDataset("clothes", "x", {"eval": bare[:2], "test": bare[2:]}, None, 3, "f", [], True)
    with pytest.raises(ValueError, match="'clothes' has no gold sentiment"):
        silver_report(no_sentiment)
    unlabelled = [
        dialogue([(C, NEG, None), (C, POS, None), (A, NEG, None), (C, None, None)], f"u{i}") for i in range(3)
    ]
    counts = silver_counts(LoadedDataset("ssa", "x", {"train": unlabelled}, None, 3, "f", [], False))
    assert list(counts) == ["train"]  # one part: no pooled row
    assert counts["train"]["all"] == {"utterances": 9, "transferable": 3, "share": round(3 / 9, 6)}
    assert counts["train"]["customer"]["share"] == 0.5 and counts["train"]["agent"]["transferable"] == 0


def test_makeup2_rule_numbers(makeup2) -> None:
    """docs/data.md §11.3: every negative customer turn is transferable."""
    pooled = silver_report(makeup2)["pooled"]
    assert (pooled["all"]["tp"], pooled["all"]["fp"], pooled["all"]["fn"]) == (1350, 0, 284)
    assert (pooled["customer"]["fn"], pooled["agent"]["fn"]) == (147, 137)
