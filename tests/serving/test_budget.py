"""The hard time budget for request-text preparation."""

from __future__ import annotations

import contextlib
import time

import pytest

from mhch.serving.budget import BudgetExceeded, run_within


def test_work_within_the_budget_returns_its_result() -> None:
    result, seconds = run_within(5.0, lambda: sum(range(1000)))
    assert result == 499500 and 0 <= seconds < 1


def test_pure_python_work_is_stopped_at_the_budget_and_nothing_leaks_afterwards() -> None:
    def forever() -> None:
        while True:
            pass

    start = time.perf_counter()
    with pytest.raises(BudgetExceeded, match="more than 0.2 s"):
        run_within(0.2, forever)
    assert time.perf_counter() - start < 1.0
    # Many calls finishing right at their budget: a late timer never raises in later code.
    for _ in range(200):
        with contextlib.suppress(BudgetExceeded):
            run_within(0.0005, lambda: sum(range(2000)))
    time.sleep(0.05)
    assert sum(range(10)) == 45
