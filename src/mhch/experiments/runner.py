"""``mhch reproduce`` as a library call: expand a grid, skip the runs already complete,
execute the rest on an executor with one progress display, then rebuild the report."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.console import Console

from mhch.experiments.executors import LocalExecutor, RayExecutor, RunJob, RunResult
from mhch.experiments.grid import Expansion, GridError, GridRun, GridSpec, expand
from mhch.experiments.progress import GridProgress
from mhch.experiments.records import RUNS_DIR
from mhch.experiments.report import ReportResult, build_report
from mhch.training.data import PreparedCache, split_key
from mhch.training.rundir import EPOCHS, META, is_complete

if TYPE_CHECKING:
    from mhch.experiments.estimate import GridEstimate


@dataclass
class PlannedRun:
    run: GridRun
    run_dir: Path
    status: str  # "complete", "partial" (has finished epochs; will resume) or "pending"


@dataclass
class Plan:
    expansion: Expansion
    runs: list[PlannedRun]
    source: str = "<grid>"  # the grid file or profile, for messages
    # each split prepared once, shared by the preflight and the dry run's estimate
    prepared: PreparedCache = field(default_factory=PreparedCache)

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
    # runs to do that were never started: they would have ended past the time budget, and of
    # those the ones expected to take longer than the whole budget
    deferred: list[Path] = field(default_factory=list)
    too_long: list[Path] = field(default_factory=list)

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
    return Plan(expansion=expansion, runs=planned, source=spec.source)


def preflight(plan: Plan) -> None:
    """Fail with every cell that cannot start, before any run trains; a grid otherwise trains
    the cells that can and fails the others one at a time, hours in:

    - the model of every setting still to run, built once against its data (labels the model
      needs that the data lack, vectors of another width, epochs that are all pretraining);
    - every run directory already there (complete or partial) must have trained on the data
      the grid reads now (its dataset, extra training dialogues and word2vec extra text): a
      complete run on an edited file would be reported beside new ones.
    The prepared splits stay in ``plan.prepared`` for the dry run's estimate."""
    import dataclasses
    import json

    from mhch.data.registry import load_dataset
    from mhch.training.data import matches_trained_data
    from mhch.training.trainer import build_run_model, recorded_inputs
    from mhch.training.word_vectors import SOURCE_WORD2VEC, plan_word_vectors

    checked: set[str] = set()
    unreadable: dict[tuple[object, ...], str] = {}
    problems: list[str] = []
    for planned in plan.todo:
        config = planned.run.config.resolved()
        # one check per setting: the fold and seed change no requirement
        setting = config.model_copy(update={"fold": 0, "seed": 0}).model_dump_json()
        if setting in checked:
            continue
        checked.add(setting)
        params = ", ".join(f"{k}={json.dumps(v)}" for k, v in sorted(config.model_params.items()))
        where = f"{config.model}{f' ({params})' if params else ''} on {config.data}"
        key = split_key(config)
        try:
            if key in unreadable:
                raise ValueError(unreadable[key])
            data = plan.prepared.get(config)
        except (ValueError, OSError) as err:  # bad or missing data (MissingDataError is an OSError)
            unreadable[key] = str(err)
            problems.append(f"{where}: {err}")
            continue
        try:
            if plan_word_vectors(config, data).source == SOURCE_WORD2VEC:  # its own vectors, of its width
                info = dataclasses.replace(data.data_info, embeddings=None)
                data = dataclasses.replace(data, data_info=info)
            build_run_model(config, data)
        except ValueError as err:
            problems.append(f"{where}: {err}")
    fingerprints: dict[tuple[str, str | None], tuple[str, str | None] | None] = {}
    for planned in plan.runs:
        meta_path = planned.run_dir / META
        if not meta_path.exists():
            continue
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue  # the run itself reports an unreadable meta.json when it resumes
        if not isinstance(meta, dict):
            continue
        config = planned.run.config
        for what, name, saved, digest in recorded_inputs(config, meta):
            source = (name, config.data_dir)
            if source not in fingerprints:
                try:
                    dataset = load_dataset(name, data_dir=config.data_dir)
                    fingerprints[source] = (dataset.fingerprint, dataset.content_digest)
                except (ValueError, OSError):
                    fingerprints[source] = None  # missing: reported above (or its runs are all complete)
            current = fingerprints[source]
            if current is not None and not matches_trained_data(*current, saved, digest):
                problems.append(
                    f"{planned.run_dir.name}: its {planned.status} run trained on other {what} than {name} "
                    f"holds now (fingerprint {saved[:12]} -> {current[0][:12]}); move it away or use another "
                    "--out"
                )
    if problems:
        unique = list(dict.fromkeys(problems))
        listed = "\n  ".join(unique)
        raise GridError(
            f"{plan.source}: {len(unique)} setting(s) or run(s) cannot start, nothing was run:\n  {listed}"
        )


def execute_plan(
    plan: Plan,
    executor: LocalExecutor | RayExecutor,
    *,
    console: Console | None = None,
    gate: BudgetGate | None = None,
    calibrate: bool = False,
) -> list[RunResult]:
    """Train every run of the plan that is not complete; completed ones count as done. With a
    ``gate`` (``--time-budget``) a run starts only where it is expected to end within the budget;
    the others are left for a later call. ``calibrate`` times a few steps per setting for those
    expectations, as the dry run does by default (the progress display alone never pays for it)."""
    todo: Sequence[PlannedRun] = plan.todo
    jobs = [RunJob(config=p.run.config, run_dir=p.run_dir) for p in todo]
    for job in jobs:
        job.run_dir.parent.mkdir(parents=True, exist_ok=True)
    expected = expected_seconds(plan, executor.jobs, calibrated=calibrate and gate is not None)
    if gate is not None:
        if expected is None:
            raise GridError(
                f"{plan.source}: --time-budget needs a cost estimate of each run, and the dry run's cost "
                "model could not make one here (`mhch reproduce --dry-run` says why); run without it"
            )
        gate.expected = expected
    progress = GridProgress(
        total=len(plan.runs),
        skipped=len(plan.complete),
        jobs=executor.jobs,
        console=console,
        expected=expected,
    )
    with progress:
        return executor.run(jobs, progress.on_update, may_start=gate)


@dataclass
class BudgetGate:
    """``may_start`` for a time budget: a run starts where the time since ``start`` (the call's
    start, on ``clock``) plus what the cost model expects of it (by run directory name) fits in
    ``budget`` seconds. Runs refused because they alone are longer than the budget are kept in
    ``too_long``: no later call with this budget starts them either."""

    budget: float
    start: float
    expected: dict[str, float] = field(default_factory=dict)
    clock: Callable[[], float] = time.monotonic
    too_long: list[str] = field(default_factory=list)

    def __call__(self, job: RunJob) -> bool:
        need = self.expected.get(job.run_dir.name, 0.0)
        if need > self.budget:
            self.too_long.append(job.run_dir.name)
            return False
        return self.clock() - self.start + need <= self.budget


def runs_within_budget(seconds: Sequence[float], jobs: int, budget: float) -> list[bool]:
    """Which runs, in order, a grid on ``jobs`` workers would start under ``budget`` if every run
    took what it is expected to: :class:`BudgetGate`'s rule, played out on the estimates (the
    dry run's forecast of a ``--time-budget`` call)."""
    free = [0.0] * max(1, jobs)  # when each worker is next free
    started = []
    for need in seconds:
        worker = min(range(len(free)), key=free.__getitem__)
        fits = free[worker] + need <= budget
        if fits:
            free[worker] += need
        started.append(fits)
    return started


def _completed_epochs(run_dir: Path) -> int:
    """Training epochs recorded in a partial run's epochs.jsonl (masked-LM lines are not)."""
    try:
        with (run_dir / EPOCHS).open(encoding="utf-8") as lines:
            records = [json.loads(line) for line in lines if line.strip()]
    except (OSError, ValueError):
        return 0
    return sum(1 for r in records if isinstance(r, dict) and "epoch" in r)


def expected_seconds(plan: Plan, jobs: int, *, calibrated: bool = False) -> dict[str, float] | None:
    """What the dry run's cost model (the step-time table, or with ``calibrated`` a few timed
    steps, where complete runs in the output directory measured nothing, on this CPU first)
    expects of each run still to do, by run directory name; a resumed run only its epochs left.
    None where it cannot say: the progress display then falls back to the mean of finished runs,
    since an estimate must never stop a grid."""
    from mhch.experiments.estimate import estimate_grid, measured_costs
    from mhch.training.rundir import cpu_model

    todo = plan.todo
    if not todo:
        return {}
    try:
        runs_dir = todo[0].run_dir.parent
        measured = measured_costs(runs_dir, cpu=cpu_model())
        estimate = estimate_grid(
            [p.run for p in todo], jobs, calibrated=calibrated, measured=measured, prepared=plan.prepared
        )
    except Exception:  # noqa: BLE001 - the display's estimate is best effort
        return None
    return remaining_seconds(todo, estimate)


def remaining_seconds(todo: Sequence[PlannedRun], estimate: GridEstimate) -> dict[str, float]:
    """What ``estimate`` (of ``todo``'s runs, in order) expects of each, by run directory name: a
    partial run only its epochs left, its test pass and start-up (:meth:`RunEstimate.seconds_left`)."""
    return {
        planned.run_dir.name: run.seconds_left(
            _completed_epochs(planned.run_dir) if planned.status == "partial" else 0
        )
        for planned, run in zip(todo, estimate.runs, strict=True)
    }


INVOCATIONS = "reproduce-log.jsonl"  # OUT/: one line per `mhch reproduce` that ran anything


def record_invocation(
    out_dir: Path,
    spec: GridSpec,
    result: ReproduceResult,
    options: dict[str, Any],
    started: str,
    code: str,
) -> None:
    """Append to OUT/reproduce-log.jsonl what this call was asked (its options, and the grid as
    read and narrowed), the code it ran, and how each run it ran ended: the grid file may change
    or be lost, and a failed cell leaves no metrics to be reported from. ``code`` is
    :func:`mhch.training.rundir.code_version` taken when the call started."""
    from datetime import UTC, datetime

    from mhch.atomic import append_json_line

    record = {
        "started": started,
        "finished": datetime.now(UTC).isoformat(timespec="seconds"),
        "options": options,
        "grid_source": spec.source,
        "grid": spec.model_dump(mode="json", exclude={"source"}),
        "code_version": code,  # as the call started: commits during a long grid are not its code
        "runs": len(result.plan.runs),
        "already_complete": len(result.plan.complete),
        "ran": [
            {"run": r.job.run_dir.name, "status": r.status, "seconds": round(r.seconds, 1), "error": r.error}
            for r in result.results
        ],
    }
    append_json_line(Path(out_dir) / INVOCATIONS, record)


def reproduce(
    plan: Plan,
    out_dir: Path,
    executor: LocalExecutor | RayExecutor,
    *,
    console: Console | None = None,
    with_report: bool = True,
    gate: BudgetGate | None = None,
    calibrate: bool = False,
) -> ReproduceResult:
    """Run a plan made by :func:`plan_grid` and rebuild the report of ``out_dir``; with a
    ``gate`` only the runs expected to end within its budget (:func:`execute_plan`)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    result = ReproduceResult(plan=plan)
    result.results = execute_plan(plan, executor, console=console, gate=gate, calibrate=calibrate)
    ran = {r.job.run_dir for r in result.results}
    result.deferred = [p.run_dir for p in plan.todo if p.run_dir not in ran]
    too_long = set() if gate is None else set(gate.too_long)
    result.too_long = [d for d in result.deferred if d.name in too_long]
    if with_report:
        result.report = build_report(out_dir)
    return result
