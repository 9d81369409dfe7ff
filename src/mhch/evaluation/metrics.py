"""The MHCH field's metrics as plain functions on arrays (numpy + scipy only).

Definitions follow the original code (docs/design/dami.md §4, docs/design/rssn.md §5,
docs/design/cem.md §7):

* handoff scores are pooled over every scored utterance of every dialogue, both roles;
* ``f1``/``precision``/``recall`` are those of the transferable class (1), 0 when undefined
  (sklearn ``zero_division=0``);
* ``macro_f1`` is sklearn's mean of per-class F1 (RSSN/CEM); ``macro_f1_dami`` is DAMI's
  F1 of macro precision and macro recall, with its 1e-10 guards;
* GT-T is a Gaussian soft match averaged over predicted transfers, then over dialogues;
* IC = FP / (FP + FN), the share of wrong predictions that said "transferable".

Prediction rule: transferable iff p(transferable) > threshold.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.stats import rankdata

__all__ = [
    "DAMI_EPS",
    "GT_EPS",
    "GT_LOGGED_LAMBDAS",
    "GT_TOLERANCES",
    "HANDOFF_CLASSES",
    "THREE_CLASSES",
    "auc",
    "binary_scores",
    "gt_key",
    "gt_t",
    "handoff_metrics",
    "invalid_cost",
    "macro_f1",
    "macro_f1_dami",
    "per_class_f1",
    "satisfaction_metrics",
    "sentiment_metrics",
]

DAMI_EPS = 1e-10  # utility.py's guard in P, R and F denominators
GT_EPS = 1e-7  # utility.py's guard on the tolerance T
GT_TOLERANCES = (1, 2, 3)  # GT-I, GT-II, GT-III
# The asymmetries the originals log next to the headline lambda = 0.
GT_LOGGED_LAMBDAS = (-0.99, -0.75, -0.5, -0.25, 0.25, 0.5, 0.75, 0.99)
HANDOFF_CLASSES = (0, 1)
THREE_CLASSES = (0, 1, 2)  # satisfaction and sentiment


def _as_labels(values: Sequence[int] | np.ndarray, name: str, classes: Sequence[int]) -> np.ndarray:
    """1-D int array whose values lie in ``classes``; a clear error otherwise."""
    arr = np.asarray(values)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {arr.shape}")
    if arr.dtype == np.bool_:
        arr = arr.astype(np.int64)
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not np.issubdtype(arr.dtype, np.number) or not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must hold integer class ids, got dtype {arr.dtype}")
        if not np.all(arr == np.round(arr)):
            raise ValueError(f"{name} must hold integer class ids, found non-integer values")
    arr = arr.astype(np.int64)
    bad = ~np.isin(arr, classes)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{name}[{first}] = {int(arr[first])} is not a valid class; expected one of {list(classes)}"
        )
    return arr


def _pair(
    y_true: Sequence[int] | np.ndarray,
    y_pred: Sequence[int] | np.ndarray,
    classes: Sequence[int] = HANDOFF_CLASSES,
) -> tuple[np.ndarray, np.ndarray]:
    t = _as_labels(y_true, "y_true", classes)
    p = _as_labels(y_pred, "y_pred", classes)
    if t.shape != p.shape:
        raise ValueError(f"y_true has {t.size} entries but y_pred has {p.size}")
    if t.size == 0:  # as sklearn: a score of nothing is no score, not 0
        raise ValueError("cannot score an empty set of predictions")
    return t, p


def _safe_ratio(num: float, den: float) -> float:
    return float(num / den) if den > 0 else 0.0


def _class_prf(t: np.ndarray, p: np.ndarray, cls: int) -> tuple[float, float, float]:
    """Precision, recall, F1 of one class with zero_division=0."""
    tp = float(np.sum((t == cls) & (p == cls)))
    n_pred = float(np.sum(p == cls))
    n_true = float(np.sum(t == cls))
    precision = _safe_ratio(tp, n_pred)
    recall = _safe_ratio(tp, n_true)
    # 2TP / (2TP + FP + FN): equals 2PR/(P+R) and is 0 exactly when that is undefined.
    f1 = _safe_ratio(2 * tp, n_pred + n_true)
    return precision, recall, f1


def _accuracy(t: np.ndarray, p: np.ndarray) -> float:
    if t.size == 0:
        raise ValueError("cannot score an empty set of predictions")
    return float(np.mean(t == p))


def binary_scores(y_true: Sequence[int] | np.ndarray, y_pred: Sequence[int] | np.ndarray) -> dict[str, float]:
    """Precision, recall and F1 of the transferable class (1), and accuracy."""
    t, p = _pair(y_true, y_pred)
    precision, recall, f1 = _class_prf(t, p, 1)
    return {"precision": precision, "recall": recall, "f1": f1, "accuracy": _accuracy(t, p)}


def per_class_f1(
    y_true: Sequence[int] | np.ndarray,
    y_pred: Sequence[int] | np.ndarray,
    classes: Sequence[int] = HANDOFF_CLASSES,
) -> list[float]:
    """F1 of each class in ``classes`` (zero_division=0)."""
    t, p = _pair(y_true, y_pred, classes)
    return [_class_prf(t, p, c)[2] for c in classes]


def macro_f1(
    y_true: Sequence[int] | np.ndarray,
    y_pred: Sequence[int] | np.ndarray,
    classes: Sequence[int] = HANDOFF_CLASSES,
) -> float:
    """sklearn ``f1_score(average='macro', labels=classes, zero_division=0)``: the mean of
    per-class F1. The classes are fixed, so a class absent from both gold and prediction counts
    as F1 0. Empty input raises ValueError, as sklearn does."""
    return float(np.mean(per_class_f1(y_true, y_pred, classes)))


def macro_f1_dami(y_true: Sequence[int] | np.ndarray, y_pred: Sequence[int] | np.ndarray) -> float:
    """DAMI's Macro F1: 2·P̄·R̄ / (P̄ + R̄ + 1e-10), P̄ and R̄ the means over classes {0, 1}
    of P_c = TP_c / (|pred c| + 1e-10) and R_c = TP_c / (|gold c| + 1e-10)."""
    t, p = _pair(y_true, y_pred)
    precisions, recalls = [], []
    for c in HANDOFF_CLASSES:
        tp = float(np.sum((t == c) & (p == c)))
        precisions.append(tp / (float(np.sum(p == c)) + DAMI_EPS))
        recalls.append(tp / (float(np.sum(t == c)) + DAMI_EPS))
    p_bar, r_bar = float(np.mean(precisions)), float(np.mean(recalls))
    return 2 * p_bar * r_bar / (p_bar + r_bar + DAMI_EPS)


def invalid_cost(y_true: Sequence[int] | np.ndarray, y_pred: Sequence[int] | np.ndarray) -> float:
    """IC = FP / (FP + FN): the share of wrong predictions that said "transferable".
    0.0 when no prediction is wrong."""
    t, p = _pair(y_true, y_pred)
    fp = float(np.sum((p == 1) & (t == 0)))
    fn = float(np.sum((p == 0) & (t == 1)))
    return _safe_ratio(fp, fp + fn)


def auc(y_true: Sequence[int] | np.ndarray, scores: Sequence[float] | np.ndarray) -> float:
    """ROC AUC by the Mann-Whitney rank formula; tied scores share their mean rank (count
    one half). NaN when only one class is present (written ``null`` in metrics.json and
    ``--json`` output: strict JSON has no NaN)."""
    t = _as_labels(y_true, "y_true", HANDOFF_CLASSES)
    s = np.asarray(scores, dtype=np.float64)
    if s.shape != t.shape:
        raise ValueError(f"y_true has {t.size} entries but scores has shape {s.shape}")
    if t.size == 0:
        raise ValueError("cannot score an empty set of predictions")
    if not np.all(np.isfinite(s)):
        raise ValueError("scores must be finite numbers (found NaN or inf)")
    n_pos = int(np.sum(t == 1))
    n_neg = t.size - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(s)  # average ranks for ties
    return float((ranks[t == 1].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


# ---------------------------------------------------------------------------------------
# GT-T


def _check_gt_args(t: float, lam: float) -> None:
    if not t > 0:
        raise ValueError(f"GT-T tolerance t must be positive, got {t}")
    if not -1.0 <= lam <= 1.0:
        raise ValueError(f"GT-T asymmetry lambda must lie in [-1, 1], got {lam}")


class _TransferPairs:
    """Every (predicted position p, gold position q) pair of every dialogue, laid out so
    that all GT-T variants are a few vectorised operations: the pairs of one predicted
    position are contiguous (a "group"), and each group belongs to one dialogue."""

    def __init__(
        self,
        labels_per_dialogue: Sequence[Sequence[int] | np.ndarray],
        preds_per_dialogue: Sequence[Sequence[int] | np.ndarray],
    ) -> None:
        if len(labels_per_dialogue) != len(preds_per_dialogue):
            raise ValueError(
                f"{len(labels_per_dialogue)} gold dialogues but {len(preds_per_dialogue)} predicted ones"
            )
        if len(labels_per_dialogue) == 0:
            raise ValueError("GT-T needs at least one dialogue")
        n = len(labels_per_dialogue)
        self.n_dialogues = n
        self.base = np.zeros(n)  # score of dialogues decided without any pair
        self.n_preds = np.zeros(n)
        diffs: list[np.ndarray] = []
        group_sizes: list[int] = []
        group_dialogue: list[int] = []
        for i, (gold, pred) in enumerate(zip(labels_per_dialogue, preds_per_dialogue, strict=True)):
            g = _as_labels(gold, f"labels of dialogue {i}", HANDOFF_CLASSES)
            p = _as_labels(pred, f"predictions of dialogue {i}", HANDOFF_CLASSES)
            if g.shape != p.shape:
                raise ValueError(f"dialogue {i}: {g.size} gold labels but {p.size} predictions")
            q_pos, p_pos = np.flatnonzero(g), np.flatnonzero(p)
            if q_pos.size == 0 or p_pos.size == 0:
                # No gold and no prediction is a perfect abstention; exactly one empty scores 0.
                self.base[i] = 1.0 if q_pos.size == p_pos.size else 0.0
                continue
            self.n_preds[i] = p_pos.size
            diffs.append((p_pos[:, None] - q_pos[None, :]).ravel())
            group_sizes.extend([q_pos.size] * p_pos.size)
            group_dialogue.extend([i] * p_pos.size)
        self.diff = np.concatenate(diffs).astype(np.float64) if diffs else np.zeros(0)
        sizes = np.asarray(group_sizes, dtype=np.int64)
        self.group_starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]) if sizes.size else sizes
        self.group_dialogue = np.asarray(group_dialogue, dtype=np.int64)

    def score(self, t: float, lam: float = 0.0) -> float:
        _check_gt_args(t, lam)
        per_dialogue = self.base.copy()
        if self.diff.size:
            d = self.diff
            # 1 - lam*sign(p - q): late predictions (p > q) get 1 - lam. At |lam| = 1 one side
            # is 0, i.e. an infinite penalty: those pairs score exp(-inf) = 0, as in NumPy.
            stretch = 1.0 - lam * np.sign(d)
            finite = (stretch > 0) | (d == 0)
            safe = np.where(finite, stretch, 1.0)
            pair = np.where(finite, np.exp(-(d**2) / (2.0 * (t + GT_EPS) ** 2 * safe)), 0.0)
            best = np.maximum.reduceat(pair, self.group_starts)  # max over gold q per prediction
            sums = np.bincount(self.group_dialogue, weights=best, minlength=self.n_dialogues)
            has_pairs = self.n_preds > 0
            per_dialogue[has_pairs] = sums[has_pairs] / self.n_preds[has_pairs]
        return float(per_dialogue.mean())


def gt_t(
    labels_per_dialogue: Sequence[Sequence[int] | np.ndarray],
    preds_per_dialogue: Sequence[Sequence[int] | np.ndarray],
    t: float,
    lam: float = 0.0,
) -> float:
    """GT-T (docs/design/dami.md §4): per dialogue, 1 if neither gold nor prediction has a transfer, 0 if
    exactly one has, otherwise the mean over predicted positions p of
    max over gold positions q of exp(-(p-q)^2 / (2 (t+1e-7)^2 (1 - lam*sign(p-q))));
    then the unweighted mean over dialogues. lam > 0 penalises late predictions more."""
    return _TransferPairs(labels_per_dialogue, preds_per_dialogue).score(t, lam)


def gt_key(t: int, lam: float = 0.0) -> str:
    """Metric key of a GT-T variant: ``gt_2`` at lambda 0, ``gt_2_lam+0.25`` otherwise."""
    return f"gt_{t}" if lam == 0 else f"gt_{t}_lam{lam:+.2f}"


# ---------------------------------------------------------------------------------------
# Everything at once


def _flatten_probs(
    labels_per_dialogue: Sequence[Sequence[int] | np.ndarray],
    probs_per_dialogue: Sequence[Sequence[float] | np.ndarray],
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    if len(labels_per_dialogue) != len(probs_per_dialogue):
        raise ValueError(
            f"{len(labels_per_dialogue)} gold dialogues but {len(probs_per_dialogue)} probability lists"
        )
    if len(labels_per_dialogue) == 0:
        raise ValueError("cannot compute handoff metrics on zero dialogues")
    golds, probs = [], []
    for i, (g, p) in enumerate(zip(labels_per_dialogue, probs_per_dialogue, strict=True)):
        g_arr = _as_labels(g, f"labels of dialogue {i}", HANDOFF_CLASSES)
        p_arr = np.asarray(p, dtype=np.float64)
        if p_arr.ndim != 1 or p_arr.shape != g_arr.shape:
            raise ValueError(
                f"dialogue {i}: {g_arr.size} gold labels but probabilities of shape {p_arr.shape}"
            )
        if not np.all(np.isfinite(p_arr)):
            raise ValueError(f"dialogue {i}: transfer probabilities contain NaN or inf")
        golds.append(g_arr)
        probs.append(p_arr)
    return golds, probs


def handoff_metrics(
    labels_per_dialogue: Sequence[Sequence[int] | np.ndarray],
    probs_per_dialogue: Sequence[Sequence[float] | np.ndarray],
    threshold: float = 0.5,
) -> dict[str, float]:
    """All handoff metrics from gold labels and p(transferable), both per dialogue (already
    restricted to the scored utterances). Transferable iff prob > threshold."""
    golds, probs = _flatten_probs(labels_per_dialogue, probs_per_dialogue)
    preds = [(p > threshold).astype(np.int64) for p in probs]
    y_true = np.concatenate(golds)
    y_pred = np.concatenate(preds)
    if y_true.size == 0:
        raise ValueError("cannot compute handoff metrics: the dialogues hold no utterance")

    result: dict[str, float] = binary_scores(y_true, y_pred)
    result["macro_f1"] = macro_f1(y_true, y_pred)
    result["macro_f1_dami"] = macro_f1_dami(y_true, y_pred)
    pairs = _TransferPairs(golds, preds)
    for t in GT_TOLERANCES:
        result[gt_key(t)] = pairs.score(t)
    result["ic"] = invalid_cost(y_true, y_pred)
    result["auc"] = auc(y_true, np.concatenate(probs))
    result["n_dialogues"] = len(golds)
    result["n_utterances"] = int(y_true.size)
    for t in GT_TOLERANCES:
        for lam in GT_LOGGED_LAMBDAS:
            result[gt_key(t, lam)] = pairs.score(t, lam)
    return result


def _as_predictions(values: Sequence | np.ndarray, name: str, n_classes: int) -> np.ndarray:
    """Class ids from either ids [N] or probabilities [N, n_classes] (argmax, ties to the
    lower class like TF's argmax)."""
    arr = np.asarray(values)
    if arr.ndim == 2:
        if arr.shape[1] != n_classes:
            raise ValueError(f"{name} must have {n_classes} columns, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} contain NaN or inf")
        return np.argmax(arr, axis=1)
    return _as_labels(arr, name, list(range(n_classes)))


def _three_class_scores(gold: Sequence[int], pred: Sequence | np.ndarray, prefix: str) -> dict[str, float]:
    t = _as_labels(gold, f"{prefix} gold", THREE_CLASSES)
    p = _as_predictions(pred, f"{prefix} predictions", len(THREE_CLASSES))
    if t.shape != p.shape:
        raise ValueError(f"{t.size} {prefix} gold labels but {p.size} predictions")
    return {
        f"{prefix}_accuracy": _accuracy(t, p),
        f"{prefix}_macro_f1": macro_f1(t, p, THREE_CLASSES),
    }


def satisfaction_metrics(gold: Sequence[int], probs_or_pred: Sequence | np.ndarray) -> dict[str, float]:
    """Dialogue satisfaction accuracy and macro F1 over classes [0, 1, 2]; predictions are
    class ids [N] or probabilities [N, 3]."""
    return _three_class_scores(gold, probs_or_pred, "satisfaction")


def sentiment_metrics(gold: Sequence[int], pred: Sequence | np.ndarray) -> dict[str, float]:
    """Utterance sentiment accuracy and macro F1 over classes [0, 1, 2] (the caller keeps
    customer utterances only, as RSSN does); ``pred`` is ids [N] or probabilities [N, 3]."""
    return _three_class_scores(gold, pred, "sentiment")
