"""t-tests and summaries against hand-computed values."""

from __future__ import annotations

import math

import pytest
from scipy import stats as scipy_stats

from mhch.experiments.stats import (
    all_ttests,
    format_pvalue,
    paired_ttest,
    student_ttest,
    summarize,
    sweep_trend,
    welch_ttest,
)


def test_summary_uses_the_sample_standard_deviation() -> None:
    # mean 2; squared deviations 1, 0, 1 -> sum 2 / (n - 1 = 2) = 1 -> std 1 (ddof 0 would give 0.816)
    s = summarize([1.0, 2.0, 3.0])
    assert (s.mean, s.std, s.n) == (2.0, 1.0, 3)
    single = summarize([0.42])
    assert single.std is None and single.n == 1
    with pytest.raises(ValueError, match="empty"):
        summarize([])


def test_student_ttest_by_hand() -> None:
    # a = 1,2,3 (mean 2, var 1); b = 4,5,6 (mean 5, var 1); pooled var 1
    # t = (2 - 5) / sqrt(1 * (1/3 + 1/3)) = -3 / 0.81650 = -3.6742, df = 4
    t = student_ttest([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    assert t is not None and t.kind == "student"
    assert t.statistic == pytest.approx(-3.674235, abs=1e-6)
    assert t.pvalue == pytest.approx(2 * scipy_stats.t.sf(3.674235, df=4), rel=1e-6)
    assert t.pvalue == pytest.approx(0.02131, abs=1e-5)


def test_welch_differs_from_student_when_variances_differ() -> None:
    a, b = [1.0, 2.0, 3.0], [2.0, 6.0, 10.0, 14.0]
    # a: mean 2, var 1; b: mean 8, var (36+4+4+36)/3 = 26.667
    # Welch: se^2 = 1/3 + 26.667/4 = 7.0; t = -6 / sqrt(7) = -2.26779
    # df = 7^2 / ((1/3)^2/2 + (6.6667)^2/3) = 49 / (0.05556 + 14.8148) = 3.2951
    welch = welch_ttest(a, b)
    assert welch is not None
    assert welch.statistic == pytest.approx(-6 / math.sqrt(7.0), abs=1e-6)
    assert welch.pvalue == pytest.approx(2 * scipy_stats.t.sf(6 / math.sqrt(7.0), df=3.29508), rel=1e-4)
    # Student: pooled var = (2*1 + 3*26.667)/5 = 16.4; se = sqrt(16.4 * (1/3 + 1/4)) = 3.0932
    student = student_ttest(a, b)
    assert student is not None
    assert student.statistic == pytest.approx(-6 / math.sqrt(16.4 * 7 / 12), abs=1e-6)
    assert student.pvalue != pytest.approx(welch.pvalue)


def test_paired_ttest_matches_runs_by_key() -> None:
    # pairs by (fold, seed): differences -3, -4, -2 -> mean -3, sd 1, t = -3 / (1 / sqrt 3) = -5.19615, df 2
    a = {(0, 0): 1.0, (0, 1): 2.0, (0, 2): 3.0, (1, 0): 100.0}  # (1, 0) has no partner: ignored
    b = {(0, 2): 5.0, (0, 0): 4.0, (0, 1): 6.0}
    t = paired_ttest(a, b)
    assert t is not None and t.n_a == 3
    assert t.statistic == pytest.approx(-5.196152, abs=1e-6)
    assert t.pvalue == pytest.approx(2 * scipy_stats.t.sf(5.196152, df=2), rel=1e-6)


def test_degenerate_inputs_give_no_test_instead_of_nan() -> None:
    assert student_ttest([1.0], [2.0, 3.0]) is None
    assert welch_ttest([1.0, 1.0], [1.0, 1.0]) is None  # no variance at all: NaN in scipy
    assert paired_ttest({(0, 0): 1.0, (0, 1): 2.0}, {(0, 0): 2.0, (0, 1): 3.0}) is None  # constant difference
    tests = all_ttests({(0, 0): 1.0}, {(0, 0): 2.0})
    assert tests == {"student": None, "welch": None, "paired": None}
    assert format_pvalue(None) == "n/a"


def test_pvalue_formatting() -> None:
    t = student_ttest([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    assert format_pvalue(t) == "0.021"
    tiny = student_ttest([1.0, 1.1, 0.9, 1.0], [9.0, 9.1, 8.9, 9.0])
    assert tiny is not None and format_pvalue(tiny).endswith(tuple(f"e-{k:02d}" for k in range(4, 20)))


def test_sweep_trend_tells_a_rising_metric_from_a_flat_one() -> None:
    rising = {0.0: [0.3, 0.32, 0.31], 0.01: [0.4, 0.41, 0.39], 0.1: [0.5, 0.52, 0.51], 1.0: [0.6, 0.62, 0.61]}
    trend = sweep_trend(rising)
    assert trend is not None and trend.n == 12 and trend.values == 4
    xs = [v for v, runs in rising.items() for _ in runs]
    ys = [y for runs in rising.values() for y in runs]
    assert trend.rho == pytest.approx(scipy_stats.spearmanr(xs, ys).statistic) and trend.rho > 0.9
    assert trend.rho_pvalue < 1e-3 and trend.anova_pvalue < 1e-6
    flat = {0.0: [0.5, 0.4, 0.6], 0.01: [0.6, 0.5, 0.4], 0.1: [0.4, 0.6, 0.5]}
    flat_trend = sweep_trend(flat)
    assert flat_trend is not None and flat_trend.anova_pvalue == pytest.approx(1.0)
    assert abs(flat_trend.rho) < 0.1 and flat_trend.rho_pvalue > 0.5


def test_sweep_trend_is_none_where_a_test_is_undefined() -> None:
    assert sweep_trend({0.0: [0.5, 0.6], 1.0: [0.4, 0.3]}) is None  # two values: no trend across them
    assert sweep_trend({0.0: [0.5], 0.1: [0.6], 1.0: [0.4]}) is None  # one run a value: no spread
    assert sweep_trend({0.0: [0.5, 0.5], 0.1: [0.5], 1.0: [0.5]}) is None  # constant
    exact = sweep_trend({0.0: [0.1, 0.1], 0.1: [0.6, 0.6], 1.0: [0.2, 0.2]})  # no spread within values
    assert exact is not None and math.isinf(exact.anova_f) and exact.anova_pvalue == 0.0
