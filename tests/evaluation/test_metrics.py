"""The metrics against hand-computed cases (arithmetic in the comments)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from mhch.evaluation.metrics import (
    GT_LOGGED_LAMBDAS,
    auc,
    binary_scores,
    gt_key,
    gt_t,
    handoff_metrics,
    invalid_cost,
    macro_f1,
    macro_f1_dami,
    per_class_f1,
    satisfaction_metrics,
    sentiment_metrics,
)

E = 1e-7  # the GT-T tolerance guard


def gauss(d: float, t: float, stretch: float = 1.0) -> float:
    return math.exp(-(d**2) / (2 * (t + E) ** 2 * stretch))


# --- binary scores, macro F1, IC --------------------------------------------------------


def test_binary_scores_hand_computed():
    # gold 0 0 1 1 1 0 / pred 0 1 1 0 1 0: TP = 2 (pos 2, 4), FP = 1 (pos 1), FN = 1 (pos 3), TN = 2
    # P = 2/3, R = 2/3, F1 = 2/3, accuracy = 4/6
    s = binary_scores([0, 0, 1, 1, 1, 0], [0, 1, 1, 0, 1, 0])
    assert s == pytest.approx({"precision": 2 / 3, "recall": 2 / 3, "f1": 2 / 3, "accuracy": 4 / 6})


def test_zero_division_gives_zero():
    # nothing predicted transferable: P undefined -> 0, R = 0/2 = 0, F1 = 0; accuracy 2/4
    s = binary_scores([1, 0, 1, 0], [0, 0, 0, 0])
    assert s == {"precision": 0.0, "recall": 0.0, "f1": 0.0, "accuracy": 0.5}
    # no gold transfer and none predicted: P, R, F1 all undefined -> 0; accuracy 1
    s = binary_scores([0, 0, 0], [0, 0, 0])
    assert s == {"precision": 0.0, "recall": 0.0, "f1": 0.0, "accuracy": 1.0}
    # classes fixed to {0, 1}: F1_0 = 1, F1_1 = 0 (undefined) -> sklearn macro 0.5
    assert macro_f1([0, 0, 0], [0, 0, 0]) == 0.5
    # DAMI: P0 = 3/(3+1e-10), R0 = 3/(3+1e-10) ~ 1, P1 = R1 = 0 -> P̄ = R̄ = 0.5 -> 0.5 / (1 + 1e-10)
    assert macro_f1_dami([0, 0, 0], [0, 0, 0]) == pytest.approx(0.5, abs=1e-9)


def test_macro_f1_dami_differs_from_sklearn_form():
    gold = [1, 1, 1, 1, 0, 0, 0, 0, 0, 0]
    pred = [1, 0, 0, 0, 0, 0, 0, 0, 0, 0]
    # class 1: TP 1, predicted 1, gold 4 -> P1 = 1, R1 = 1/4, F1_1 = 2*1*0.25/1.25 = 0.4
    # class 0: TP 6, predicted 9, gold 6 -> P0 = 2/3, R0 = 1, F1_0 = 2*(2/3)/(5/3) = 0.8
    assert per_class_f1(gold, pred) == pytest.approx([0.8, 0.4])
    # sklearn macro: (0.8 + 0.4)/2 = 0.6
    assert macro_f1(gold, pred) == pytest.approx(0.6)
    # DAMI: P̄ = (1 + 2/3)/2 = 5/6, R̄ = (1/4 + 1)/2 = 5/8,
    # 2 P̄ R̄ / (P̄ + R̄) = (25/24) / (35/24) = 5/7
    assert macro_f1_dami(gold, pred) == pytest.approx(5 / 7, rel=1e-8)
    # the harmonic mean is concave: DAMI's form is never below sklearn's
    assert macro_f1_dami(gold, pred) > macro_f1(gold, pred)


def test_invalid_cost():
    # FP = 2 (pos 0, 1), FN = 1 (pos 3) -> IC = 2/3
    assert invalid_cost([0, 0, 0, 1], [1, 1, 0, 0]) == pytest.approx(2 / 3)
    # only misses: FP = 0, FN = 3 -> 0
    assert invalid_cost([1, 1, 1, 0], [0, 0, 0, 0]) == 0.0
    # only false alarms -> 1
    assert invalid_cost([0, 0], [1, 0]) == 1.0
    # no wrong prediction at all -> defined as 0
    assert invalid_cost([0, 1], [0, 1]) == 0.0


# --- AUC --------------------------------------------------------------------------------


def test_auc_with_ties():
    # positives score 0.4 and 0.8, negatives 0.1 and 0.4. Pairs (pos, neg):
    # (0.4, 0.1) = 1, (0.4, 0.4) tie = 1/2, (0.8, 0.1) = 1, (0.8, 0.4) = 1 -> 3.5 / 4 = 0.875
    assert auc([0, 0, 1, 1], [0.1, 0.4, 0.4, 0.8]) == pytest.approx(0.875)
    # all scores tied -> every pair counts 1/2
    assert auc([0, 1, 0, 1], [0.3, 0.3, 0.3, 0.3]) == pytest.approx(0.5)
    # perfectly reversed ranking
    assert auc([1, 1, 0], [0.1, 0.2, 0.9]) == 0.0


def test_auc_single_class_is_nan():
    assert math.isnan(auc([0, 0, 0], [0.1, 0.5, 0.9]))
    assert math.isnan(auc([1, 1], [0.1, 0.5]))


# --- GT-T -------------------------------------------------------------------------------

# Six dialogues with hand-known scores.
GOLD = [
    [0, 0, 1, 0, 0],  # exact hit -> 1
    [0, 1, 0, 0, 0],  # p = 3, q = 1: d = 2 -> exp(-4 / (2 t^2))
    [1, 0, 0, 0, 1, 0],  # p = 0 hits q = 0 (1); p = 2 is 2 from both q = 0 and q = 4
    [0, 0, 0],  # nothing gold, nothing predicted -> 1
    [0, 1],  # gold only -> 0
    [0, 0],  # prediction only -> 0
]
PRED = [
    [0, 0, 1, 0, 0],
    [0, 0, 0, 1, 0],
    [1, 0, 1, 0, 0, 0],
    [0, 0, 0],
    [0, 0],
    [1, 0],
]


@pytest.mark.parametrize("t", [1, 2, 3])
def test_gt_t_hand_computed(t):
    two_away = gauss(2, t)  # t=1: e^-2 = 0.1353, t=2: e^-0.5 = 0.6065, t=3: e^(-2/9) = 0.8007
    expected = (1 + two_away + (1 + two_away) / 2 + 1 + 0 + 0) / 6
    assert gt_t(GOLD, PRED, t) == pytest.approx(expected, rel=1e-9)


def test_gt_t_known_values():
    # the dialogue with one prediction two turns late, at t = 1, 2, 3
    assert gt_t([[0, 1, 0, 0]], [[0, 0, 0, 1]], 1) == pytest.approx(math.exp(-2), rel=1e-6)
    assert gt_t([[0, 1, 0, 0]], [[0, 0, 0, 1]], 2) == pytest.approx(math.exp(-0.5), rel=1e-6)
    assert gt_t([[0, 1, 0, 0]], [[0, 0, 0, 1]], 3) == pytest.approx(math.exp(-2 / 9), rel=1e-6)


def test_gt_t_edge_cases():
    assert gt_t([[0, 0, 0], [0]], [[0, 0, 0], [0]], 1) == 1.0  # all empty
    assert gt_t([[0, 1, 1]], [[0, 0, 0]], 2) == 0.0  # gold only
    assert gt_t([[0, 0, 0]], [[0, 1, 0]], 2) == 0.0  # prediction only
    # precision-like: one exact hit among many gold transfers still scores 1
    assert gt_t([[1, 1, 1, 1]], [[0, 0, 1, 0]], 1) == 1.0
    # mean over dialogues is unweighted: a long perfect dialogue and a short failed one -> 1/2
    assert gt_t([[0] * 20 + [1], [1]], [[0] * 20 + [1], [0]], 1) == 0.5


def test_gt_t_lambda_asymmetry():
    late = ([[0, 1, 0, 0]], [[0, 0, 0, 1]])  # p - q = +2
    early = ([[0, 0, 0, 1]], [[0, 1, 0, 0]])  # p - q = -2
    # lam = 0.5: late stretch 1 - 0.5 = 0.5 -> exp(-4 / (2*0.5)) = e^-4; early 1.5 -> e^(-4/3)
    assert gt_t(*late, 1, 0.5) == pytest.approx(math.exp(-4), rel=1e-6)
    assert gt_t(*early, 1, 0.5) == pytest.approx(math.exp(-4 / 3), rel=1e-6)
    # lam < 0 mirrors it
    assert gt_t(*late, 1, -0.5) == pytest.approx(math.exp(-4 / 3), rel=1e-6)
    assert gt_t(*early, 1, -0.5) == pytest.approx(math.exp(-4), rel=1e-6)
    # the max over gold picks the side the asymmetry favours: p = 2 is late for q = 0 and
    # early for q = 4; lam = 0.5 -> max(e^-4, e^(-4/3)) = e^(-4/3); p = 0 hits q = 0 -> 1
    assert gt_t([[1, 0, 0, 0, 1]], [[1, 0, 1, 0, 0]], 1, 0.5) == pytest.approx(
        (1 + math.exp(-4 / 3)) / 2, rel=1e-6
    )


def test_gt_t_infinite_side_scores_zero_without_warning():
    late = ([[0, 1, 0, 0]], [[0, 0, 0, 1]])
    early = ([[0, 0, 0, 1]], [[0, 1, 0, 0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert gt_t(*late, 1, 1.0) == 0.0  # infinite penalty on late predictions
        assert gt_t(*early, 1, 1.0) == pytest.approx(math.exp(-1), rel=1e-6)  # stretch 2 -> e^(-4/4)
        assert gt_t(*early, 1, -1.0) == 0.0
        assert gt_t(*late, 1, -1.0) == pytest.approx(math.exp(-1), rel=1e-6)
        assert gt_t([[0, 1]], [[0, 1]], 1, 1.0) == 1.0  # an exact hit is never penalised


def test_gt_t_matches_literal_formula_on_random_dialogues():
    rng = np.random.default_rng(3)
    gold = [rng.random(rng.integers(1, 15)) < 0.2 for _ in range(60)]
    pred = [rng.random(g.size) < 0.25 for g in gold]

    def literal(t: float, lam: float) -> float:
        scores = []
        for g, p in zip(gold, pred, strict=True):
            qs, ps = np.flatnonzero(g), np.flatnonzero(p)
            if qs.size == 0 or ps.size == 0:
                scores.append(1.0 if qs.size == ps.size else 0.0)
                continue
            per_p = [max(gauss(pp - q, t, 1 - lam * np.sign(pp - q)) for q in qs) for pp in ps]
            scores.append(sum(per_p) / len(per_p))
        return sum(scores) / len(scores)

    for t in (1, 2, 3):
        for lam in (-0.75, 0.0, 0.25, 0.99):
            assert gt_t(gold, pred, t, lam) == pytest.approx(literal(t, lam), rel=1e-12)


def test_gt_t_rejects_bad_input():
    with pytest.raises(ValueError, match="dialogue 1"):
        gt_t([[0], [0, 1]], [[0], [0]], 1)
    with pytest.raises(ValueError, match="lambda"):
        gt_t([[1]], [[1]], 1, 1.5)
    with pytest.raises(ValueError, match="2 gold dialogues"):
        gt_t([[1], [0]], [[1]], 1)


# --- everything at once -----------------------------------------------------------------


def test_handoff_metrics_keys_and_values():
    labels = [[0, 1, 0], [0, 0], [1, 0, 0, 1]]
    # prob exactly 0.5 is normal (ties go to "normal")
    probs = [[0.2, 0.9, 0.5], [0.7, 0.1], [0.6, 0.4, 0.3, 0.2]]
    m = handoff_metrics(labels, probs)
    lam_keys = {f"gt_{t}_lam{lam:+.2f}" for t in (1, 2, 3) for lam in GT_LOGGED_LAMBDAS}
    assert (
        set(m)
        == {
            "f1",
            "precision",
            "recall",
            "accuracy",
            "macro_f1",
            "macro_f1_dami",
            "gt_1",
            "gt_2",
            "gt_3",
            "ic",
            "auc",
            "n_dialogues",
            "n_utterances",
        }
        | lam_keys
    )
    assert "gt_1_lam-0.99" in m and "gt_3_lam+0.25" in m
    # pooled: gold 0 1 0 | 0 0 | 1 0 0 1, pred 0 1 0 | 1 0 | 1 0 0 0
    # TP = 2, FP = 1, FN = 1, TN = 5 -> P = R = F1 = 2/3, accuracy 7/9, IC = 1/2
    assert m["precision"] == pytest.approx(2 / 3)
    assert m["recall"] == pytest.approx(2 / 3)
    assert m["f1"] == pytest.approx(2 / 3)
    assert m["accuracy"] == pytest.approx(7 / 9)
    assert m["ic"] == pytest.approx(0.5)
    # class 0: TP 5, predicted 6, gold 6 -> F1_0 = 5/6; macro = (5/6 + 2/3)/2 = 3/4;
    # DAMI: P̄ = R̄ = (5/6 + 2/3)/2 = 3/4 -> 3/4
    assert m["macro_f1"] == pytest.approx(0.75)
    assert m["macro_f1_dami"] == pytest.approx(0.75, rel=1e-8)
    # GT: dialogue 1 exact hit (1), dialogue 2 prediction only (0), dialogue 3 p = 0 hits (1)
    assert m["gt_1"] == pytest.approx(2 / 3)
    assert m["gt_3_lam+0.99"] == pytest.approx(2 / 3)
    # AUC: positives 0.9, 0.6, 0.2; negatives 0.2, 0.5, 0.7, 0.1, 0.4, 0.3.
    # 0.9 beats 6, 0.6 beats 5 (not 0.7), 0.2 beats 0.1 and ties 0.2 -> 1.5; (6 + 5 + 1.5) / 18
    assert m["auc"] == pytest.approx(12.5 / 18)
    assert m["n_dialogues"] == 3 and m["n_utterances"] == 9


def test_handoff_metrics_threshold():
    labels = [[0, 1], [1, 0]]
    probs = [[0.3, 0.35], [0.4, 0.1]]
    assert handoff_metrics(labels, probs)["recall"] == 0.0
    assert handoff_metrics(labels, probs, threshold=0.3)["recall"] == 1.0  # 0.35, 0.4 > 0.3


def test_handoff_metrics_names_the_bad_dialogue():
    with pytest.raises(ValueError, match="dialogue 1"):
        handoff_metrics([[0], [1, 0]], [[0.1], [0.2]])
    with pytest.raises(ValueError, match="dialogue 0.*NaN"):
        handoff_metrics([[0, 1]], [[0.1, float("nan")]])
    with pytest.raises(ValueError, match="labels of dialogue 0"):
        handoff_metrics([[0, 2]], [[0.1, 0.2]])
    with pytest.raises(ValueError, match="zero dialogues"):
        handoff_metrics([], [])


def test_gt_key():
    assert gt_key(2) == "gt_2"
    assert gt_key(1, -0.99) == "gt_1_lam-0.99"
    assert gt_key(3, 0.5) == "gt_3_lam+0.50"


# --- satisfaction and sentiment ---------------------------------------------------------


def test_satisfaction_metrics_ids_and_probabilities():
    gold = [0, 1, 2, 2]
    pred = [0, 2, 2, 1]
    # accuracy 2/4. F1_0 = 1 (1 of 1), F1_1 = 0 (TP 0), F1_2: TP 1, predicted 2, gold 2 -> 0.5
    # macro = (1 + 0 + 0.5)/3 = 0.5
    expected = {"satisfaction_accuracy": 0.5, "satisfaction_macro_f1": 0.5}
    assert satisfaction_metrics(gold, pred) == pytest.approx(expected)
    probs = np.array([[0.8, 0.1, 0.1], [0.1, 0.3, 0.6], [0.2, 0.2, 0.6], [0.3, 0.5, 0.2]])
    assert satisfaction_metrics(gold, probs) == pytest.approx(expected)


def test_sentiment_metrics_counts_absent_class_as_zero():
    # classes fixed to [0, 1, 2]; class 2 appears nowhere -> F1_2 = 0
    # F1_0: TP 1, predicted 1, gold 2 -> 2/3; F1_1: TP 1, predicted 2, gold 1 -> 2/3
    # macro = (2/3 + 2/3 + 0)/3 = 4/9; accuracy 2/3
    m = sentiment_metrics([0, 0, 1], [0, 1, 1])
    assert m == pytest.approx({"sentiment_accuracy": 2 / 3, "sentiment_macro_f1": 4 / 9})
    with pytest.raises(ValueError, match="3 columns"):
        sentiment_metrics([0, 1], np.zeros((2, 2)))
    with pytest.raises(ValueError, match="not a valid class"):
        sentiment_metrics([0, 3], [0, 1])


def test_matches_sklearn_when_available():
    metrics = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(0)
    gold = rng.integers(0, 2, 200)
    scores = np.round(rng.random(200), 1)  # rounding creates ties
    pred = (scores > 0.5).astype(int)
    assert binary_scores(gold, pred)["f1"] == pytest.approx(metrics.f1_score(gold, pred))
    assert macro_f1(gold, pred) == pytest.approx(metrics.f1_score(gold, pred, average="macro"))
    assert auc(gold, scores) == pytest.approx(metrics.roc_auc_score(gold, scores))


@pytest.mark.parametrize("score", [macro_f1, macro_f1_dami, per_class_f1, invalid_cost, binary_scores, auc])
def test_empty_input_is_refused_not_scored_zero(score):
    """As sklearn: a score of no predictions is an error, not 0 (or NaN for AUC)."""
    with pytest.raises(ValueError, match="empty set of predictions"):
        score([], [])
