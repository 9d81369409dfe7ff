"""``mhch reproduce --dry-run``: the grid, one row per model x dataset x eta_c x setting
(folds and seeds counted), and what the runs still to do will cost (:mod:`~.estimate`)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from mhch.experiments.estimate import GridEstimate, RunEstimate, estimate_grid, measured_costs
from mhch.experiments.progress import format_duration
from mhch.training.identity import config_hash, identity
from mhch.training.rundir import cpu_model

if TYPE_CHECKING:  # the runner pulls in the executors and the report
    from mhch.experiments.runner import Plan

NO_SETTING = "-"  # a run at every default: its directory name has no hash
COLUMNS: tuple[str, ...] = (
    "model",
    "data",
    "eta_c",
    "setting",
    "folds x seeds",
    "complete",
    "epochs x steps",
    "per run",
)


@dataclass
class PlanRow:
    """The runs of one model on one dataset at one eta_c in one setting."""

    runs: int = 0
    complete: int = 0
    folds: set[int] = field(default_factory=set)
    seeds: set[int] = field(default_factory=set)
    estimates: list[RunEstimate] = field(default_factory=list)


@dataclass
class PlanSummary:
    rows: dict[tuple[str, str, str, str], PlanRow]  # (model, data, eta_c, setting) -> row
    legend: dict[str, str]  # setting hash -> its non-default fields, as JSON


def summarize_plan(plan: Plan, estimate: GridEstimate | None) -> PlanSummary:
    """Group the plan's runs into rows; a row's setting is its runs' directory hash."""
    by_name = {e.run.name: e for e in estimate.runs} if estimate else {}
    summary = PlanSummary(rows={}, legend={})
    for p in plan.runs:
        c = p.run.config
        setting = config_hash(c) or NO_SETTING
        eta_c = c.model_params.get("eta_c")
        key = (c.model, c.data, "-" if eta_c is None else f"{eta_c:g}", setting)
        if setting != NO_SETTING:
            summary.legend[setting] = json.dumps(identity(c), sort_keys=True)
        row = summary.rows.setdefault(key, PlanRow())
        row.runs += 1
        row.complete += p.status == "complete"
        row.folds.add(c.fold)
        row.seeds.add(c.seed)
        if p.run.name in by_name:
            row.estimates.append(by_name[p.run.name])
    return summary


def plan_table(summary: PlanSummary, title: str) -> Table:
    table = Table(title=title)
    # the model and setting name the row: never cut (cem-rssn-u/c/full differ only at the end)
    whole = {
        "model": max((len(k[0]) for k in summary.rows), default=5),
        "data": min(14, max((len(k[1]) for k in summary.rows), default=4)),  # a path may be long
        "setting": 8,
    }
    for column in COLUMNS:
        if column in whole:
            table.add_column(column, min_width=whole[column], no_wrap=True)
        else:
            table.add_column(column)
    for (model, data, eta_c, setting), row in summary.rows.items():
        est = row.estimates
        table.add_row(
            model,
            escape(data),
            eta_c,
            setting,
            f"{len(row.folds)} x {len(row.seeds)}",
            f"{row.complete}/{row.runs}",
            f"{est[0].epochs} x {est[0].steps_per_epoch}" if est else "–",
            format_duration(sum(e.seconds for e in est) / len(est)) if est else "–",
        )
    return table


def dry_run(
    plan: Plan,
    jobs: int,
    out_dir: Path,
    *,
    calibrate: bool,
    out: Console,
    err: Console,
    time_budget: float | None = None,
) -> GridEstimate | None:
    """Print the plan and its estimated cost (``out``; progress notes on ``err``), and with
    ``time_budget`` (seconds) how many runs a call with that budget would start; trains nothing
    and writes nothing. Returns the estimate (None when every run is complete)."""
    estimate = None
    if plan.todo:
        if calibrate:
            err.print("calibrating: timing a few training steps per model setting ...")
        # what finished runs of these settings took, on this CPU where some ran here
        measured = measured_costs(out_dir / "runs", cpu=cpu_model())
        estimate = estimate_grid(
            [p.run for p in plan.todo], jobs, calibrated=calibrate, measured=measured, prepared=plan.prepared
        )
    summary = summarize_plan(plan, estimate)
    out.print(plan_table(summary, f"grid {escape(str(out_dir))}: {len(plan.runs)} runs"))
    for setting, text in summary.legend.items():
        out.print(f"setting {setting}: {escape(text)}", highlight=False, soft_wrap=True)
    if estimate is None:
        out.print(f"every run is already complete: `mhch report {out_dir}` rebuilds the report")
        return None
    out.print(
        f"{len(plan.todo)} runs to do ({len(plan.complete)} complete), {estimate.total_steps} training "
        f"steps: about {format_duration(estimate.total_seconds)} of work, "
        f"{format_duration(estimate.wall_seconds)} wall-clock on {jobs} worker(s)",
        highlight=False,
    )
    _resumed_left(plan, estimate, jobs, out)
    out.print(f"estimate source: {estimate.source}", highlight=False)
    for note in estimate.notes:
        out.print(f"note: {escape(note)}", highlight=False)
    if time_budget is not None:
        _budget_forecast(plan, estimate, jobs, time_budget, out)
    return estimate


def _resumed_left(plan: Plan, estimate: GridEstimate, jobs: int, out: Console) -> None:
    """Where partial runs resume from their checkpoints, what is left of the work above."""
    from mhch.experiments.runner import remaining_seconds

    partial = sum(1 for p in plan.todo if p.status == "partial")
    if not partial:
        return
    left = list(remaining_seconds(plan.todo, estimate).values())
    wall = max(sum(left) / max(1, jobs), max(left))
    out.print(
        f"{partial} of them resume from their last epoch: about {format_duration(sum(left))} of work is "
        f"left, {format_duration(wall)} wall-clock on {jobs} worker(s)",
        highlight=False,
    )


def _budget_forecast(plan: Plan, estimate: GridEstimate, jobs: int, budget: float, out: Console) -> None:
    """How many runs a ``--time-budget`` call would start: the gate's rule played out on this
    estimate (the one the call computes too, with the same --calibrate choice)."""
    from mhch.experiments.runner import remaining_seconds, runs_within_budget

    left = remaining_seconds(plan.todo, estimate)
    fits = runs_within_budget([left[p.run_dir.name] for p in plan.todo], jobs, budget)
    work = sum(s for s, fit in zip(left.values(), fits, strict=True) if fit)
    too_long = sum(1 for s in left.values() if s > budget)
    out.print(
        f"within --time-budget {format_duration(budget)}: {sum(fits)} of the {len(plan.todo)} runs to do "
        f"would start (about {format_duration(work)} of work), if each takes its estimate"
        + (f"; {too_long} alone take(s) longer than the budget and never start under it" if too_long else ""),
        highlight=False,
    )
    if estimate.unpriced:
        out.print(
            f"note: the estimate leaves out part of {', '.join(estimate.unpriced)}, so those runs may end "
            "past the budget",
            highlight=False,
        )
