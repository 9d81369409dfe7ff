"""Silver handoff labels from gold sentiment: a customer utterance is transferable iff its
sentiment is negative; every other utterance is normal.

On Makeup2 the gold labels nearly follow this rule (docs/data.md §11.3 measures how nearly), so it
can label dialogues that have sentiment but no handoff labels (``ssa-makeup-train``). Silver
labels are a proxy: they are only ever applied on request (RunConfig.extra_train_labels).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

from mhch.data.registry import LoadedDataset
from mhch.data.schema import Dialogue, Handoff, Role, Sentiment, Utterance


def silver_label(utterance: Utterance) -> Handoff | None:
    """The rule's label; None where the utterance has no sentiment to apply it to."""
    if utterance.sentiment is None:
        return None
    negative_customer = utterance.role is Role.CUSTOMER and utterance.sentiment is Sentiment.NEGATIVE
    return Handoff.TRANSFERABLE if negative_customer else Handoff.NORMAL


def with_silver_labels(dialogues: Iterable[Dialogue]) -> list[Dialogue]:
    """Copies of ``dialogues`` whose handoff labels are the rule's (the inputs are not modified)."""
    return [
        replace(d, utterances=[replace(u, label=silver_label(u)) for u in d.utterances]) for d in dialogues
    ]


@dataclass(frozen=True)
class Agreement:
    """The rule against gold labels, transferable as the positive class."""

    utterances: int
    tp: int
    fp: int
    fn: int
    tn: int

    @property
    def precision(self) -> float:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else 0.0

    @property
    def recall(self) -> float:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else 0.0

    @property
    def f1(self) -> float:
        p, r = self.precision, self.recall
        return 2 * p * r / (p + r) if p + r else 0.0

    @property
    def agreement(self) -> float:
        return (self.tp + self.tn) / self.utterances if self.utterances else 0.0

    def to_dict(self) -> dict[str, float | int]:
        return {
            "utterances": self.utterances,
            "tp": self.tp,
            "fp": self.fp,
            "fn": self.fn,
            "tn": self.tn,
            "precision": round(self.precision, 6),
            "recall": round(self.recall, 6),
            "f1": round(self.f1, 6),
            "agreement": round(self.agreement, 6),
        }


def silver_agreement(dialogues: Sequence[Dialogue], role: Role | None = None) -> Agreement:
    """How the rule's labels compare with the gold ones over utterances that have both (of
    ``role`` only, when given)."""
    tp = fp = fn = tn = 0
    for d in dialogues:
        for u in d.utterances:
            silver = silver_label(u)
            if u.label is None or silver is None or (role is not None and u.role is not role):
                continue
            gold_t, silver_t = u.label is Handoff.TRANSFERABLE, silver is Handoff.TRANSFERABLE
            tp += gold_t and silver_t
            fp += silver_t and not gold_t
            fn += gold_t and not silver_t
            tn += not gold_t and not silver_t
    return Agreement(tp + fp + fn + tn, tp, fp, fn, tn)


ROLES_REPORTED: dict[str, Role | None] = {"all": None, "customer": Role.CUSTOMER, "agent": Role.AGENT}


def silver_report(dataset: LoadedDataset, n_folds: int = 5) -> dict[str, dict[str, dict[str, float | int]]]:
    """The rule against the gold labels of every part, pooled, and the test part of each
    public-subset fold (``mhch.data.splits``): row -> role ("all", "customer", "agent") -> numbers."""
    from mhch.data.splits import make_split

    if not dataset.has_handoff_labels:
        raise ValueError(f"dataset {dataset.name!r} has no gold handoff labels to compare the rule with")
    _check_sentiment(dataset)
    groups: dict[str, list[Dialogue]] = dict(dataset.parts)
    groups["pooled"] = dataset.all_dialogues()
    if "train" not in dataset.parts:  # the folds every public-subset run uses
        for fold in range(n_folds):
            groups[f"fold {fold} test"] = make_split(dataset, fold=fold, n_folds=n_folds).test
    return {
        name: {role_name: silver_agreement(ds, role).to_dict() for role_name, role in ROLES_REPORTED.items()}
        for name, ds in groups.items()
    }


def _check_sentiment(dataset: LoadedDataset) -> None:
    if not any(u.sentiment is not None for d in dataset.all_dialogues() for u in d.utterances):
        raise ValueError(f"dataset {dataset.name!r} has no gold sentiment labels for the rule to read")


def silver_counts(dataset: LoadedDataset) -> dict[str, dict[str, dict[str, float | int]]]:
    """What the rule labels in a dataset without gold handoff labels (``ssa-makeup-train``): per
    part and pooled, row -> role -> utterances with sentiment, silver transferable, their share."""
    _check_sentiment(dataset)
    groups: dict[str, list[Dialogue]] = dict(dataset.parts)
    if len(groups) > 1:
        groups["pooled"] = dataset.all_dialogues()
    report: dict[str, dict[str, dict[str, float | int]]] = {}
    for name, dialogues in groups.items():
        report[name] = {}
        for role_name, role in ROLES_REPORTED.items():
            labels = [
                label
                for d in dialogues
                for u in d.utterances
                if (role is None or u.role is role) and (label := silver_label(u)) is not None
            ]
            transferable = sum(label is Handoff.TRANSFERABLE for label in labels)
            report[name][role_name] = {
                "utterances": len(labels),
                "transferable": transferable,
                "share": round(transferable / len(labels), 6) if labels else 0.0,
            }
    return report
