"""Summaries and two-sided t-tests over runs (docs/design/cem.md D16).

Every function takes plain sequences of floats, one per run, so it can be checked by hand.
A test that is undefined (fewer than two runs a side, or no variance, which makes scipy
return NaN or an infinite t) returns None instead of a number that would mislead.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats


@dataclass(frozen=True)
class Summary:
    """Mean and sample standard deviation (ddof=1; None for a single run) of n values."""

    mean: float
    std: float | None
    n: int


@dataclass(frozen=True)
class TTest:
    """One two-sided t-test. ``kind`` is "student", "welch" or "paired"; n_a/n_b are the
    group sizes (for a paired test both equal the number of pairs)."""

    kind: str
    statistic: float
    pvalue: float
    n_a: int
    n_b: int


def summarize(values: Sequence[float]) -> Summary:
    if len(values) == 0:
        raise ValueError("cannot summarise an empty list of values")
    arr = np.asarray(values, dtype=float)
    std = float(arr.std(ddof=1)) if len(arr) > 1 else None
    return Summary(mean=float(arr.mean()), std=std, n=len(arr))


def _run(test: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    # Nearly constant samples make scipy warn about precision loss; the NaN or huge t it
    # then returns is dealt with by _finite, so the warning would only be noise.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return test(*args, **kwargs)


def _finite(result: Any, kind: str, n_a: int, n_b: int) -> TTest | None:
    t, p = float(result.statistic), float(result.pvalue)
    if not (math.isfinite(t) and math.isfinite(p)):  # zero variance: the test is undefined
        return None
    return TTest(kind=kind, statistic=t, pvalue=p, n_a=n_a, n_b=n_b)


def student_ttest(a: Sequence[float], b: Sequence[float]) -> TTest | None:
    """Two-sided independent-samples t-test with pooled variance."""
    if len(a) < 2 or len(b) < 2:
        return None
    return _finite(_run(stats.ttest_ind, a, b, equal_var=True), "student", len(a), len(b))


def welch_ttest(a: Sequence[float], b: Sequence[float]) -> TTest | None:
    """Two-sided independent-samples t-test without assuming equal variances."""
    if len(a) < 2 or len(b) < 2:
        return None
    return _finite(_run(stats.ttest_ind, a, b, equal_var=False), "welch", len(a), len(b))


def pair_up(a: Mapping[Hashable, float], b: Mapping[Hashable, float]) -> tuple[list[float], list[float]]:
    """Values of the keys (e.g. (fold, seed)) present on both sides, in sorted key order."""
    shared = sorted(set(a) & set(b), key=repr)
    return [a[k] for k in shared], [b[k] for k in shared]


def paired_ttest(a: Mapping[Hashable, float], b: Mapping[Hashable, float]) -> TTest | None:
    """Two-sided paired t-test over the keys both sides share (runs matched by fold and seed)."""
    xa, xb = pair_up(a, b)
    if len(xa) < 2:
        return None
    return _finite(_run(stats.ttest_rel, xa, xb), "paired", len(xa), len(xb))


def all_ttests(a: Mapping[Hashable, float], b: Mapping[Hashable, float]) -> dict[str, TTest | None]:
    """Student, Welch and paired tests of group a against group b, keyed by kind."""
    va, vb = list(a.values()), list(b.values())
    return {
        "student": student_ttest(va, vb),
        "welch": welch_ttest(va, vb),
        "paired": paired_ttest(a, b),
    }


@dataclass(frozen=True)
class Trend:
    """Whether a metric moves with a swept value (Fig. 3's eta_c): Spearman's rank correlation
    of value and metric over all n runs (a monotone trend), and a one-way ANOVA over the runs
    grouped by value (any difference between the values' means). Both two-sided."""

    rho: float
    rho_pvalue: float
    anova_f: float
    anova_pvalue: float
    n: int
    values: int


def sweep_trend(by_value: Mapping[float, Sequence[float]]) -> Trend | None:
    """:class:`Trend` of the runs at each swept value; None where a test is undefined (fewer than
    3 values with a run, no value with two runs, or a constant metric)."""
    groups = {v: list(xs) for v, xs in sorted(by_value.items()) if len(xs) > 0}
    xs = [v for v, runs in groups.items() for _ in runs]
    ys = [y for runs in groups.values() for y in runs]
    if len(groups) < 3 or len(ys) <= len(groups) or len(set(ys)) < 2:
        return None
    rho = _run(stats.spearmanr, xs, ys)
    anova = _run(stats.f_oneway, *groups.values())
    numbers = (float(rho.statistic), float(rho.pvalue), float(anova.statistic), float(anova.pvalue))
    # F is infinite where every value's runs agree exactly but the values differ (p = 0, fine);
    # NaN elsewhere (every run equal, say) means a test is undefined
    if any(math.isnan(x) for x in numbers):
        return None
    return Trend(*numbers, n=len(ys), values=len(groups))


def format_p(pvalue: float) -> str:
    return f"{pvalue:.2e}" if pvalue < 1e-3 else f"{pvalue:.3f}"


def format_pvalue(test: TTest | None) -> str:
    return "n/a" if test is None else format_p(test.pvalue)
