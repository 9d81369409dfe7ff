"""Run a model over dialogues and score it: per-utterance predictions, all metrics, and a
per-utterance predictions file.

Only the utterances the model sees count: a dialogue cut by the model's truncation is
scored on its first ``max_utterances`` utterances, as both original evaluators do.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from mhch.atomic import write_lines_atomic
from mhch.data.batching import NO_TRUNCATION, Truncation, iterate_batches
from mhch.data.schema import Dialogue, Handoff, Role
from mhch.evaluation.metrics import handoff_metrics, satisfaction_metrics, sentiment_metrics
from mhch.models.base import MHCHModel


@dataclass
class DialoguePrediction:
    """Model outputs for one dialogue's scored utterances (gold values alongside)."""

    id: str
    roles: list[Role]
    labels: list[int | None]  # gold handoff labels
    transfer_probs: list[float]  # p(transferable) per utterance
    sentiment_labels: list[int | None]
    sentiment_probs: list[list[float]] | None  # [n, 3] where the model predicts local sentiment
    satisfaction: int | None  # gold dialogue satisfaction
    satisfaction_probs: list[float] | None  # [3] where the model predicts satisfaction
    user_states: list[list[float]] | None = None  # CEM models: extras["user_state"] per utterance


def _device_of(model: torch.nn.Module) -> torch.device:
    for p in model.parameters():
        return p.device
    return torch.device("cpu")


def predict(
    model: MHCHModel,
    dialogues: Sequence[Dialogue],
    truncation: Truncation = NO_TRUNCATION,
    batch_size: int = 64,
) -> list[DialoguePrediction]:
    """Predictions in the order of ``dialogues`` (eval mode, no gradients; the model's
    previous train/eval mode is restored afterwards)."""
    if not dialogues:
        return []
    device = _device_of(model)
    was_training = model.training
    model.eval()
    out: list[DialoguePrediction] = []
    try:
        with torch.no_grad():
            start = 0
            for batch in iterate_batches(dialogues, batch_size, truncation):
                output = model(batch.to(device))
                transfer = output.transfer_probability.detach().cpu().double().numpy()
                senti = output.sentiment_probs
                senti = None if senti is None else senti.detach().cpu().double().numpy()
                satis = output.satisfaction_probs
                satis = None if satis is None else satis.detach().cpu().double().numpy()
                states = output.extras.get("user_state")
                states = None if states is None else states.detach().cpu().double().numpy()
                lengths = batch.dialogue_lengths.tolist()
                for b, n in enumerate(lengths):
                    d = dialogues[start + b]
                    utts = d.utterances[:n]
                    out.append(
                        DialoguePrediction(
                            id=d.id,
                            roles=[u.role for u in utts],
                            labels=[None if u.label is None else int(u.label) for u in utts],
                            transfer_probs=transfer[b, :n].tolist(),
                            sentiment_labels=[
                                None if u.sentiment is None else int(u.sentiment) for u in utts
                            ],
                            sentiment_probs=None if senti is None else senti[b, :n].tolist(),
                            satisfaction=None if d.satisfaction is None else int(d.satisfaction),
                            satisfaction_probs=None if satis is None else satis[b].tolist(),
                            user_states=None if states is None else states[b, :n].tolist(),
                        )
                    )
                start += len(lengths)
    finally:
        model.train(was_training)
    return out


def metrics_from_predictions(preds: Sequence[DialoguePrediction], threshold: float = 0.5) -> dict[str, float]:
    """Handoff metrics over fully labelled dialogues, satisfaction metrics where the model
    predicts it and gold exists, customer sentiment likewise."""
    labelled = [p for p in preds if p.labels and all(y is not None for y in p.labels)]
    if not labelled:
        raise ValueError("no dialogue with handoff labels to evaluate on")
    result = handoff_metrics(
        [[int(y) for y in p.labels if y is not None] for p in labelled],
        [p.transfer_probs for p in labelled],
        threshold,
    )
    sat = [
        (p.satisfaction, p.satisfaction_probs)
        for p in preds
        if p.satisfaction is not None and p.satisfaction_probs is not None
    ]
    if sat:
        result.update(satisfaction_metrics([g for g, _ in sat], np.array([probs for _, probs in sat])))
    gold_sent: list[int] = []
    prob_sent: list[list[float]] = []
    for p in preds:
        if p.sentiment_probs is None:
            continue
        for role, gold, probs in zip(p.roles, p.sentiment_labels, p.sentiment_probs, strict=True):
            # RSSN scores local sentiment on customer turns only.
            if role is Role.CUSTOMER and gold is not None:
                gold_sent.append(gold)
                prob_sent.append(probs)
    if gold_sent:
        result.update(sentiment_metrics(gold_sent, np.array(prob_sent)))
    return result


Degenerate = Literal["never_transfers", "always_transfers"]


def degenerate(preds: Sequence[DialoguePrediction], threshold: float) -> Degenerate | None:
    """``"never_transfers"`` when no scored utterance gets ``p > threshold`` (F1 is 0 however
    good the accuracy looks: transfers are rare), ``"always_transfers"`` when every one does,
    else None. Recorded in metrics.json as ``degenerate``."""
    decisions = [p > threshold for pred in preds for p in pred.transfer_probs]
    if not decisions:
        return None
    if not any(decisions):
        return "never_transfers"
    return "always_transfers" if all(decisions) else None


def degenerate_warning(
    kind: str,
    where: str,
    threshold: float,
    run: Path | str | None = None,
    thresholdable: bool = True,
    chosen: bool = False,
) -> str:
    """The one-line warning the CLI prints for a degenerate model, pointing to the fix: a
    threshold chosen on validation data, unless that holds no transfer (``thresholdable`` False)
    or the threshold already is one (``chosen``: RUN/threshold.json)."""
    what = "no utterance" if kind == "never_transfers" else "every utterance"
    command = f"mhch threshold {run if run is not None else 'RUN'} --target f1"
    if chosen:
        fix = (
            "this threshold was already chosen on validation data (RUN/threshold.json), so the validation "
            "part does not predict this one: retrain, with handoff_class_weight set when transfers are rare"
        )
    elif thresholdable:
        fix = (
            f"choose a threshold on validation data with `{command}`, or retrain with handoff_class_weight "
            "set when transfers are rare"
        )
    else:
        fix = (
            "the validation part has no transferable utterance to choose a threshold on: label some "
            "transfers (or add dialogues that have them) and retrain"
        )
    return (
        f"warning: degenerate predictions: the model marks {what} transferable on {where} at threshold "
        f"{threshold:.4g} ({kind}); {fix}"
    )


def evaluate(
    model: MHCHModel,
    dialogues: Sequence[Dialogue],
    truncation: Truncation = NO_TRUNCATION,
    threshold: float = 0.5,
    batch_size: int = 64,
) -> dict[str, float]:
    """All metrics of ``model`` on ``dialogues`` (see :func:`metrics_from_predictions`)."""
    return metrics_from_predictions(predict(model, dialogues, truncation, batch_size), threshold)


def prediction_rows(preds: Sequence[DialoguePrediction], threshold: float = 0.5) -> list[dict[str, Any]]:
    """One row per scored utterance, in the predictions schema shared with ``mhch predict``
    and the service (docs/serving.md "Predictions schema"): ``transfer`` is
    ``transfer_probability > threshold``."""
    rows = []
    for number, p in enumerate(preds):
        for i, (role, label, prob) in enumerate(zip(p.roles, p.labels, p.transfer_probs, strict=True)):
            rows.append(
                {
                    "dialogue_id": p.id,
                    "dialogue_index": number,  # the dialogue's place in the split part
                    "scored": True,
                    "index": i,
                    "role": role.value,
                    "transfer_probability": prob,
                    "transfer": prob > threshold,
                    "threshold": threshold,
                    "user_state": None if p.user_states is None else p.user_states[i],
                    "reason": None,  # why a row is unscored; evaluate writes scored rows only
                    "label": None if label is None else Handoff(label).name.lower(),
                }
            )
    return rows


def write_predictions(preds: Sequence[DialoguePrediction], path: Path, threshold: float = 0.5) -> int:
    """Write one JSON line per utterance (atomically); returns the number of rows."""
    rows = prediction_rows(preds, threshold)
    write_lines_atomic(path, rows)
    return len(rows)
