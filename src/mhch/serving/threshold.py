"""Choosing the decision threshold on validation data to meet a target, and recording it.

The rule is the project's: transferable iff p(transferable) > threshold. Candidate
thresholds are the midpoints between consecutive distinct validation probabilities (0 and 1
included as ends) plus 1.0 (nothing transferable), so every achievable decision set is tried
once and a threshold never sits exactly on a validation probability.

Targets (among the thresholds that meet the target, the one with the best F1 wins; ties go
to the threshold closest to 0.5):
  f1             no constraint: the F1-best threshold
  max_ic=V       invalid cost IC = FP / (FP + FN) <= V (CEM paper, Eq. 10; 0 without errors),
                 among thresholds that find a transfer (one that never hands off has IC 0)
  min_recall=V   recall of the transferable class >= V

The choice is written to ``RUN/threshold.json`` (``{"threshold": p, ...}``), which
``load_run`` and therefore the predictor, ``mhch predict`` and ``mhch serve`` use.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mhch.atomic import write_json_atomic
from mhch.data.schema import Handoff
from mhch.training.rundir import THRESHOLD

Target = Literal["f1", "max_ic", "min_recall"]
TARGETS: tuple[Target, ...] = ("f1", "max_ic", "min_recall")


class ThresholdTargetError(ValueError):
    """No threshold meets the requested target on the given data."""


@dataclass(frozen=True)
class ThresholdChoice:
    threshold: float
    target: Target
    value: float | None
    metrics: dict[str, float]  # f1, precision, recall, ic at the chosen threshold
    n_utterances: int
    n_transferable: int
    # "never_transfers" / "always_transfers" when even the chosen threshold marks no validation
    # utterance, or every one, transferable (mhch.evaluation.evaluate.degenerate); else None
    degenerate: str | None = None
    # What the model's slot count left out of the validation dialogues the threshold was chosen
    # on (mhch.data.batching.BeyondLimit.as_dict; docs/design/general.md D1), or None
    beyond_slots: dict[str, int | None] | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def parse_target(spec: str) -> tuple[Target, float | None]:
    """ "f1", "max_ic=0.4" or "min_recall=0.8" -> (target, value)."""
    name, _, raw = spec.partition("=")
    name = name.strip().replace("-", "_")
    if name not in TARGETS:
        raise ValueError(f"unknown threshold target {spec!r}; use f1, max_ic=V or min_recall=V")
    if name == "f1":
        if raw:
            raise ValueError("the f1 target takes no value")
        return "f1", None
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"threshold target {spec!r} needs a number, e.g. {name}=0.4") from None
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"threshold target {spec!r}: the value must be in [0, 1]")
    return name, value


def _flatten(
    labels_per_dialogue: Sequence[Sequence[int]], probs_per_dialogue: Sequence[Sequence[float]]
) -> tuple[np.ndarray, np.ndarray]:
    if len(labels_per_dialogue) != len(probs_per_dialogue):
        raise ValueError(
            f"{len(labels_per_dialogue)} label lists but {len(probs_per_dialogue)} probability lists"
        )
    for i, (y, p) in enumerate(zip(labels_per_dialogue, probs_per_dialogue, strict=True)):
        if len(y) != len(p):
            raise ValueError(f"dialogue {i}: {len(y)} labels but {len(p)} probabilities")
    labels = np.array([int(v) for y in labels_per_dialogue for v in y], dtype=np.int64)
    probs = np.array([float(v) for p in probs_per_dialogue for v in p], dtype=np.float64)
    if labels.size == 0:
        raise ValueError("no utterances to choose a threshold on")
    if not np.isin(labels, (0, 1)).all():
        raise ValueError("handoff labels must be 0 (normal) or 1 (transferable)")
    if not np.isfinite(probs).all() or probs.min() < 0.0 or probs.max() > 1.0:
        raise ValueError("probabilities must be finite and in [0, 1]")
    return labels, probs


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    return np.divide(num, den, out=np.zeros_like(num, dtype=np.float64), where=den > 0)


def threshold_curve(labels: np.ndarray, probs: np.ndarray) -> dict[str, np.ndarray]:
    """Candidate thresholds and f1 / precision / recall / ic at each (vectorised)."""
    values = np.unique(np.concatenate([probs, [0.0, 1.0]]))
    thresholds = np.append((values[:-1] + values[1:]) / 2.0, 1.0)
    positives = np.sort(probs[labels == 1])
    negatives = np.sort(probs[labels == 0])
    # Counts of p > t among gold positives / negatives.
    tp = (positives.size - np.searchsorted(positives, thresholds, side="right")).astype(np.float64)
    fp = (negatives.size - np.searchsorted(negatives, thresholds, side="right")).astype(np.float64)
    fn = positives.size - tp
    precision = _ratio(tp, tp + fp)
    recall = _ratio(tp, np.full_like(tp, positives.size))
    f1 = _ratio(2 * precision * recall, precision + recall)
    return {
        "threshold": thresholds,
        "f1": f1,
        "precision": precision,
        "recall": recall,
        "ic": _ratio(fp, fp + fn),
    }


def choose_threshold(
    labels_per_dialogue: Sequence[Sequence[int]],
    probs_per_dialogue: Sequence[Sequence[float]],
    target: Target = "f1",
    value: float | None = None,
) -> ThresholdChoice:
    labels, probs = _flatten(labels_per_dialogue, probs_per_dialogue)
    curve = threshold_curve(labels, probs)
    if target == "f1":
        feasible = np.ones_like(curve["f1"], dtype=bool)
    elif target in ("max_ic", "min_recall"):
        if value is None:
            raise ValueError(f"target {target} needs a value")
        feasible = curve["ic"] <= value if target == "max_ic" else curve["recall"] >= value
    else:
        raise ValueError(f"unknown threshold target {target!r}; use one of {', '.join(TARGETS)}")
    if target == "max_ic" and labels.sum() > 0:
        # A threshold that finds no transfer (F1 0: every error a miss) has IC 0 and would always
        # meet the bound: it must not be chosen as "meeting" it, for it never hands off.
        finds = curve["f1"] > 0
        if feasible.any() and not (feasible & finds).any():
            lowest = int(np.flatnonzero(finds)[np.argmin(curve["ic"][finds])]) if finds.any() else None
            where = (
                f"; the lowest IC of a threshold that finds any is {curve['ic'][lowest]:.4f} at "
                f"{curve['threshold'][lowest]:.4f} (F1 {curve['f1'][lowest]:.4f})"
                if lowest is not None
                else ""
            )
            raise ThresholdTargetError(
                f"no threshold that finds a transfer reaches max_ic={value} on these {labels.size} "
                f"utterances ({int(labels.sum())} transferable): only thresholds that never hand off do, "
                f"since IC is 0 when every error is a miss{where}; try a larger max_ic, or --target f1"
            )
        feasible &= finds
    if not feasible.any():
        key = "ic" if target == "max_ic" else "recall"
        best = curve[key].min() if target == "max_ic" else curve[key].max()
        why = " (they hold no transferable utterance)" if labels.sum() == 0 else ""
        raise ThresholdTargetError(
            f"no threshold reaches {target}={value} on these {labels.size} utterances{why} "
            f"(best achievable {key}: {best:.4f})"
        )
    # Best F1 among feasible thresholds, then closest to 0.5.
    candidates = np.flatnonzero(feasible)
    order = np.lexsort((np.abs(curve["threshold"][candidates] - 0.5), -curve["f1"][candidates]))
    pick = int(candidates[order[0]])
    return ThresholdChoice(
        threshold=float(curve["threshold"][pick]),
        target=target,
        value=value,
        metrics={k: float(curve[k][pick]) for k in ("f1", "precision", "recall", "ic")},
        n_utterances=int(labels.size),
        n_transferable=int(labels.sum()),
    )


def save_threshold(run_dir: Path, choice: ThresholdChoice, split: str = "validation") -> Path:
    """Record the choice in RUN/threshold.json (atomically)."""
    path = Path(run_dir) / THRESHOLD
    record = {
        **choice.to_dict(),
        "split": split,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }
    write_json_atomic(path, record)
    return path


def calibrate_run(
    run_dir: Path, target: Target, value: float | None, data_dir: str | None = None, data: str | None = None
) -> ThresholdChoice:
    """Choose a threshold on the run's own validation split (same data, fold and text
    preparation as training, with the run's saved vocabulary) and record it. ``data`` is where
    the run's data file is now, if not at the path its config names (it must be the same data)."""
    from mhch.data.batching import beyond_limit
    from mhch.evaluation.evaluate import degenerate, predict
    from mhch.training.data import split_part_of_run
    from mhch.training.rundir import load_run

    run = load_run(Path(run_dir))
    if data is not None and not run.meta.get("data_fingerprint"):
        raise ValueError(
            f"{run_dir}: its meta.json records no data fingerprint, so --data {data} cannot be checked "
            "against what it trained on; run from the directory it trained in instead"
        )
    validation = split_part_of_run(
        run, "validation", data, data_dir, same_data=data is not None, relocate_option="--data"
    )
    labelled = [d for d in validation if d.has_labels]
    if not labelled:
        raise ValueError(f"{run_dir}: the validation split has no fully labelled dialogue")
    if not any(u.label == Handoff.TRANSFERABLE for d in labelled for u in d.utterances):
        raise ValueError(  # F1 is 0, recall undefined and IC 0 or 1 at every threshold
            f"{run_dir}: the validation split has no transferable utterance, so {target} cannot tell one "
            "threshold from another; nothing was recorded (it needs labelled transfers in validation)"
        )
    preds = predict(run.model, labelled, run.model.truncation)
    choice = choose_threshold(
        [[int(y) for y in p.labels if y is not None] for p in preds],
        [p.transfer_probs for p in preds],
        target,
        value,
    )
    beyond = beyond_limit(labelled, run.model.truncation.max_utterances)
    choice = replace(choice, degenerate=degenerate(preds, choice.threshold), beyond_slots=beyond.as_dict())
    save_threshold(Path(run_dir), choice)
    return choice
