"""What a run's split parts can teach and test, from the label counts meta.json records
(``split_labels``): the warnings both ``mhch train`` and :func:`mhch.train` give."""

from __future__ import annotations

# Fewer transferable utterances than this in a validation part make its epoch choice and any
# threshold chosen on it rough (one transfer more or less moves F1 by several points).
FEW_TRANSFERS = 10


def split_label_warnings(split_labels: dict[str, dict[str, int]]) -> list[str]:
    """Warnings about what a run's split parts can teach and test (meta.json ``split_labels``)."""
    warnings = []
    train = split_labels.get("train", {})
    if train.get("labelled") and not train.get("transferable"):
        warnings.append(
            f"warning: none of the training part's {train['labelled']} labelled utterances is transferable: "
            "the model cannot learn to hand off (check the labels: `mhch data validate FILE`)"
        )
    validation = split_labels.get("validation", {})
    transfers = validation.get("transferable", 0)
    if validation.get("labelled") and transfers < FEW_TRANSFERS:
        warnings.append(
            f"warning: the validation part has {transfers} transferable utterance(s): the epoch chosen "
            "on it, and any threshold, rest on very few transfers"
        )
    return warnings
