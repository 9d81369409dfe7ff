"""``mhch reproduce`` as a library call: expand a grid, skip the runs already complete,
execute the rest on an executor with one progress display, then rebuild the report."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console

from mhch.experiments.executors import LocalExecutor, RayExecutor, RunJob, RunResult
from mhch.experiments.grid import Expansion, GridRun, GridSpec, expand
from mhch.experiments.progress import GridProgress
from mhch.experiments.records import RUNS_DIR
from mhch.experiments.report import ReportResult, build_report
from mhch.training.rundir import EPOCHS, is_complete


@dataclass
class PlannedRun:
    run: GridRun
    run_dir: Path
    status: str  # "complete", "partial" (has finished epochs; will resume) or "pending"


@dataclass
class Plan:
    expansion: Expansion
    runs: list[PlannedRun]

    @property
    def todo(self) -> list[PlannedRun]:
        return [p for p in self.runs if p.status != "complete"]

    @property
    def complete(self) -> list[PlannedRun]:
        return [p for p in self.runs if p.status == "complete"]


@dataclass
class ReproduceResult:
    plan: Plan
    results: list[RunResult] = field(default_factory=list)
    report: ReportResult | None = None

    @property
    def failed(self) -> list[RunResult]:
        return [r for r in self.results if r.status == "failed"]


def plan_grid(spec: GridSpec, out_dir: Path, *, data_dir: str | None = None) -> Plan:
    expansion = expand(spec, data_dir=data_dir)
    planned = []
    for run in expansion.runs:
        run_dir = Path(out_dir) / RUNS_DIR / run.name
        if is_complete(run_dir):
            status = "complete"
        elif (run_dir / EPOCHS).exists():
            status = "partial"
        else:
            status = "pending"
        planned.append(PlannedRun(run=run, run_dir=run_dir, status=status))
    return Plan(expansion=expansion, runs=planned)


def execute_plan(
    plan: Plan,
    executor: LocalExecutor | RayExecutor,
    *,
    console: Console | None = None,
) -> list[RunResult]:
    """Train every run of the plan that is not complete; completed ones count as done."""
    todo: Sequence[PlannedRun] = plan.todo
    jobs = [RunJob(config=p.run.config, run_dir=p.run_dir) for p in todo]
    for job in jobs:
        job.run_dir.parent.mkdir(parents=True, exist_ok=True)
    progress = GridProgress(
        total=len(plan.runs), skipped=len(plan.complete), jobs=executor.jobs, console=console
    )
    with progress:
        return executor.run(jobs, progress.on_update)


def reproduce(
    plan: Plan,
    out_dir: Path,
    executor: LocalExecutor | RayExecutor,
    *,
    console: Console | None = None,
    with_report: bool = True,
) -> ReproduceResult:
    """Run a plan made by :func:`plan_grid` and rebuild the report of ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    result = ReproduceResult(plan=plan)
    result.results = execute_plan(plan, executor, console=console)
    if with_report:
        result.report = build_report(out_dir)
    return result
