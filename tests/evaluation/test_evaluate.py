"""Model-on-dialogues evaluation and the predictions file, against hand-computed values."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from training_helpers import make_dialogues

from mhch.data.batching import Truncation
from mhch.data.schema import Dialogue, Handoff, Role, Satisfaction, Sentiment, Utterance
from mhch.evaluation.evaluate import evaluate, predict, write_predictions
from mhch.evaluation.metrics import handoff_metrics
from mhch.models.base import MHCHModel, ModelOutput
from mhch.models.logreg import LogisticRegression


def _utt(role: Role, tokens: list[int], label: int | None = None, sentiment: int | None = None) -> Utterance:
    return Utterance(
        role=role,
        token_ids=tokens,
        label=None if label is None else Handoff(label),
        sentiment=None if sentiment is None else Sentiment(sentiment),
    )


class _FixedModel(MHCHModel):
    """p(transferable) = first token id / 10; sentiment and satisfaction from fixed rules."""

    def __init__(self) -> None:
        super().__init__()
        self.dummy = torch.nn.Parameter(torch.zeros(1))

    def forward(self, batch):  # type: ignore[no-untyped-def]
        flat = batch.token_ids[:, 0].double() / 10.0
        p = flat.new_zeros(batch.mask.shape)
        p[batch.mask] = flat
        handoff = torch.stack([1 - p, p], dim=-1)
        # sentiment: always predicts "negative" with 0.6
        senti = torch.tensor([0.6, 0.3, 0.1]).expand(*batch.mask.shape, 3)
        # satisfaction: class = dialogue length - 2 (capped to 0..2)
        cls = (batch.dialogue_lengths - 2).clamp(0, 2)
        satis = torch.nn.functional.one_hot(cls, 3).double()
        return ModelOutput(handoff_probs=handoff, sentiment_probs=senti, satisfaction_probs=satis)


def _eval_dialogues() -> list[Dialogue]:
    return [
        Dialogue(
            "d0",
            [_utt(Role.CUSTOMER, [8], 1, 0), _utt(Role.AGENT, [2], 0, 2), _utt(Role.CUSTOMER, [3], 1, 0)],
            Satisfaction.MET,
        ),
        Dialogue(
            "d1", [_utt(Role.CUSTOMER, [9], 0, 1), _utt(Role.AGENT, [1], 0, 1)], Satisfaction.UNSATISFIED
        ),
        Dialogue("d2", [_utt(Role.CUSTOMER, [6], 1, 0), _utt(Role.AGENT, [4])], Satisfaction.WELL_SATISFIED),
    ]


def test_predict_follows_the_dialogues_and_truncation() -> None:
    model = _FixedModel().train()
    preds = predict(model, _eval_dialogues(), Truncation(max_utterances=2), batch_size=2)
    assert model.training  # the caller's mode is restored
    assert [p.id for p in preds] == ["d0", "d1", "d2"]
    assert preds[0].transfer_probs == pytest.approx([0.8, 0.2])  # third utterance cut
    assert preds[0].labels == [1, 0]
    assert preds[2].labels == [1, None]
    assert preds[1].satisfaction == 0 and preds[1].satisfaction_probs == [1.0, 0.0, 0.0]


def test_evaluate_combines_handoff_satisfaction_and_customer_sentiment() -> None:
    metrics = evaluate(_FixedModel(), _eval_dialogues(), threshold=0.5)
    # d2 has an unlabelled utterance, so handoff metrics cover d0 and d1 only.
    expected = handoff_metrics([[1, 0, 1], [0, 0]], [[0.8, 0.2, 0.3], [0.9, 0.1]], 0.5)
    for key, value in expected.items():
        assert metrics[key] == pytest.approx(value), key
    # Predictions 0.8 / 0.9 are transferable: TP 1 (d0 t0), FP 1 (d1 t0), FN 1 (d0 t2).
    assert metrics["f1"] == pytest.approx(0.5)
    # Satisfaction predicted as length - 2: d0 -> 1 (gold 1), d1 -> 0 (gold 0), d2 -> 0 (gold 2).
    assert metrics["satisfaction_accuracy"] == pytest.approx(2 / 3)
    # Customer utterances with sentiment gold: d0 t0 neg, d0 t2 neg, d1 t0 neu, d2 t0 neg;
    # always "negative" is right 3 times of 4 (agents are not scored).
    assert metrics["sentiment_accuracy"] == pytest.approx(3 / 4)


def test_evaluate_without_handoff_labels_is_a_clear_error() -> None:
    d = Dialogue("u", [_utt(Role.CUSTOMER, [1])])
    with pytest.raises(ValueError, match="no dialogue with handoff labels"):
        evaluate(_FixedModel(), [d])


def test_write_predictions_rows(tmp_path: Path) -> None:
    preds = predict(_FixedModel(), _eval_dialogues()[:2])
    path = tmp_path / "out" / "pred.jsonl"
    assert write_predictions(preds, path, threshold=0.25) == 5
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    # The predictions schema shared with `mhch predict` and the service.
    assert rows[0] == {
        "dialogue_id": "d0",
        "dialogue_index": 0,
        "scored": True,
        "index": 0,
        "role": "customer",
        "transfer_probability": pytest.approx(0.8),
        "transfer": True,
        "threshold": 0.25,
        "user_state": None,
        "reason": None,
        "label": "transferable",
    }
    assert [r["transfer"] for r in rows] == [True, False, True, True, False]
    assert {(r["dialogue_id"], r["dialogue_index"]) for r in rows} == {("d0", 0), ("d1", 1)}
    assert [p.name for p in path.parent.iterdir()] == ["pred.jsonl"]  # no temp file left


def test_predict_runs_on_generated_dialogues() -> None:
    dialogues = make_dialogues(10, seed=1)
    model = LogisticRegression(vocab_size=22).eval()
    preds = predict(model, dialogues, batch_size=3)
    assert [len(p.transfer_probs) for p in preds] == [len(d) for d in dialogues]
    assert all(p == pytest.approx(0.5) for pr in preds for p in pr.transfer_probs)  # zero init


def test_degenerate_names_a_model_that_never_or_always_transfers() -> None:
    from mhch.evaluation.evaluate import degenerate

    preds = predict(_FixedModel(), _eval_dialogues()[:2])
    probs = [p for pred in preds for p in pred.transfer_probs]
    assert degenerate(preds, max(probs)) == "never_transfers"  # p > threshold is strict
    assert degenerate(preds, min(probs) - 1e-6) == "always_transfers"
    assert degenerate(preds, (min(probs) + max(probs)) / 2) is None
    assert degenerate([], 0.5) is None


def test_a_degenerate_warning_at_a_chosen_threshold_does_not_offer_choosing_one() -> None:
    from mhch.evaluation.evaluate import degenerate_warning

    fresh = degenerate_warning("always_transfers", "the test split", 0.5, "runs/r")
    assert "`mhch threshold runs/r --target f1`" in fresh
    chosen = degenerate_warning("always_transfers", "the test split", 0.2, "runs/r", chosen=True)
    assert (
        "mhch threshold" not in chosen and "already chosen on validation data (RUN/threshold.json)" in chosen
    )
