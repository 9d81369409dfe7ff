"""`mhch reproduce`, `report`, `summarise` and `records`: argument parsing and printing only; the work is in
:mod:`mhch.experiments`."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.markup import escape

from mhch.cli.output import EXIT_INTERRUPTED, EXIT_RUNS_FAILED, fail, table_width

# Merged into the `mhch` app by mhch.cli.main.
commands = typer.Typer()

_err = Console(stderr=True, soft_wrap=True)
_out = Console(soft_wrap=True, width=table_width())


def _figures(n: int) -> str:
    return "1 figure" if n == 1 else f"{n} figures"


def _split(values: list[str] | None) -> list[str] | None:
    """Accept both repeated options and comma-separated lists: --seeds 0,1 --seeds 2."""
    if not values:
        return None
    return [part.strip() for value in values for part in value.split(",") if part.strip()]


def _ints(values: list[str] | None, option: str) -> list[int] | None:
    items = _split(values)
    if items is None:
        return None
    try:
        return [int(v) for v in items]
    except ValueError:
        raise fail(f"{option} takes integers, got {', '.join(items)}") from None


@commands.command("reproduce")
def reproduce(
    profile: str = typer.Option("quick", "--profile", help="Shipped grid: quick (minutes) or paper (days)."),
    grid: Path | None = typer.Option(None, "--grid", help="Your own grid TOML file (overrides --profile)."),
    data: list[str] | None = typer.Option(None, "--data", help="Datasets to use instead of the grid's."),
    models: list[str] | None = typer.Option(None, "--models", help="Models to use instead of the grid's."),
    folds: list[str] | None = typer.Option(None, "--folds", help="Folds instead of the grid's, e.g. 0,1,2."),
    seeds: list[str] | None = typer.Option(None, "--seeds", help="Seeds instead of the grid's, e.g. 0,1."),
    jobs: int | None = typer.Option(None, "--jobs", min=1, help="Parallel runs (default: number of cores)."),
    out: Path | None = typer.Option(None, "--out", help="Output directory (default: results/<grid name>)."),
    data_dir: str | None = typer.Option(
        None, "--data-dir", help="Where datasets live (else $MHCH_DATA_DIR)."
    ),
    executor: str = typer.Option("local", "--executor", help="local (worker processes) or ray."),
    address: str | None = typer.Option(None, "--address", help="Ray cluster address (with --executor ray)."),
    dry_run: bool = typer.Option(
        False, "--dry-run", help="Print the grid and its estimated cost; train nothing."
    ),
    calibrate: bool = typer.Option(
        True,
        "--calibrate/--no-calibrate",
        help="Dry run and --time-budget: time a few real steps per model (else a rough table).",
    ),
    time_budget: str | None = typer.Option(
        None,
        "--time-budget",
        help="Start only the runs the cost model expects to end within this long, e.g. 2h30m "
        "(the rest are left for the next call; --dry-run says how many fit).",
    ),
) -> None:
    """Train a grid of model x dataset x fold x seed runs in parallel, then write the report.

    Runs whose directory is already complete are skipped, so an interrupted grid resumes
    where it stopped. The report is rebuilt from every run directory under OUT/runs/.
    """
    import time
    from datetime import UTC, datetime

    from mhch.experiments.dryrun import dry_run as print_dry_run
    from mhch.experiments.executors import default_jobs, make_executor
    from mhch.experiments.grid import load_grid, load_profile
    from mhch.experiments.progress import parse_duration
    from mhch.experiments.report import build_report
    from mhch.experiments.runner import BudgetGate, plan_grid, preflight, record_invocation
    from mhch.experiments.runner import reproduce as run_grid
    from mhch.training.rundir import code_version

    started, code = datetime.now(UTC).isoformat(timespec="seconds"), code_version()
    try:  # the budget's clock starts with the call: planning and checks count against it
        gate = None if time_budget is None else BudgetGate(parse_duration(time_budget), time.monotonic())
    except ValueError as err:
        raise fail(f"--time-budget: {err}") from None
    try:
        spec = load_grid(grid) if grid is not None else load_profile(profile)
        spec = spec.narrowed(
            datasets=_split(data),
            models=_split(models),
            folds=_ints(folds, "--folds"),
            seeds=_ints(seeds, "--seeds"),
        )
        # Absolute paths: workers (and Ray nodes) must find the same directories, and a resumed
        # run's saved config must match however the path was spelled the first time.
        out_dir = (out if out is not None else Path("results") / spec.name).expanduser().resolve()
        if data_dir is not None:
            data_dir = str(Path(data_dir).expanduser().resolve())
        n_jobs = jobs or default_jobs()
        plan = plan_grid(spec, out_dir, data_dir=data_dir)
        for note in plan.expansion.notes:
            _err.print(f"note: {escape(note)}", highlight=False)
        preflight(plan)  # every setting against its data, before a run trains (or is priced)
        if dry_run:
            budget = None if gate is None else gate.budget
            print_dry_run(plan, n_jobs, out_dir, calibrate=calibrate, out=_out, err=_err, time_budget=budget)
            return
        runner = make_executor(executor, jobs=n_jobs, address=address)
        if gate is not None and calibrate:
            _err.print("calibrating: timing a few training steps per model setting for --time-budget ...")
        result = run_grid(
            plan, out_dir, runner, console=_err, gate=gate, calibrate=calibrate, with_report=False
        )
        if result.results:  # logged before the report, which an interrupt may cut short
            options = {"grid": None if grid is None else str(grid), "profile": None if grid else profile,
                       "data": data, "models": models, "folds": folds, "seeds": seeds, "jobs": n_jobs,
                       "executor": executor, "data_dir": data_dir, "time_budget": time_budget}  # fmt: skip
            record_invocation(out_dir, spec, result, options, started, code)
        result.report = build_report(out_dir)
    except typer.Exit:
        raise
    except KeyboardInterrupt:
        _err.print("interrupted: complete runs are kept; run the same command again to resume")
        raise typer.Exit(EXIT_INTERRUPTED) from None
    except (ValueError, KeyError, OSError, RuntimeError) as err:
        raise fail(str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)) from None

    ran = len(result.results)
    _out.print(
        f"{len(plan.runs)} runs: {len(plan.complete)} were already complete, {ran} ran here, "
        f"{len(result.failed)} failed" + (f", {len(result.deferred)} not started" if result.deferred else ""),
        highlight=False,
    )
    waiting = len(result.deferred) - len(result.too_long)
    if waiting:
        _out.print(
            f"{waiting} run(s) would have ended past --time-budget {time_budget}: the same command again "
            "goes on with them",
            highlight=False,
        )
    if result.too_long:
        _out.print(
            f"{len(result.too_long)} run(s) are expected to take longer than the whole --time-budget "
            f"{time_budget} and never start under it: give them a longer budget, or none",
            highlight=False,
        )
    for failed in result.failed:
        _err.print(f"[red]failed[/red] {failed.job.run_dir}: {escape(failed.error or '')}", highlight=False)
    built = result.report
    if built is not None:
        _out.print(f"report: {built.path} ({built.n_runs} runs, {_figures(len(built.figures))})")
    if result.failed:
        raise typer.Exit(EXIT_RUNS_FAILED)


@commands.command("report")
def report(
    out: Path = typer.Argument(
        ..., help="A `mhch reproduce` output directory, or a folder of committed records."
    ),
    dest: Path | None = typer.Option(
        None, "--out", help="Folder for report.md and the figures [default: OUT itself]."
    ),
) -> None:
    """Rebuild report.md and the figures from the run directories under OUT/runs/ (no training)."""
    from mhch.experiments.report import build_report

    try:
        result = build_report(out, dest)
    except (ValueError, OSError) as err:
        raise fail(str(err)) from None
    _out.print(f"report: {result.path} ({result.n_runs} runs, {_figures(len(result.figures))})")
    if result.n_incomplete:
        _out.print(f"{result.n_incomplete} incomplete run(s) left out", highlight=False)
    for problem in result.problems:  # report.md lists them too, but a shell should not miss them
        _err.print(f"[yellow]warning:[/] {escape(problem)}", highlight=False)


@commands.command("summarise")
def summarise(
    outs: list[Path] = typer.Argument(..., help="`mhch reproduce` outputs or folders of `mhch train` runs."),
    reference: str | None = typer.Option(
        None, "--reference", help="Model to test every other setting against (paired and Welch t-tests)."
    ),
    reference_setting: tuple[str, str] | None = typer.Option(
        None,
        "--reference-setting",
        metavar="DATA VECTORS",
        help="Test every setting against the same model and params at this data and vectors label.",
    ),
    folds: list[str] | None = typer.Option(None, "--folds", help="Only these folds, e.g. 0 or 0,1."),
    paper: int | None = typer.Option(None, "--paper", help="Print the paper's Table 1 or 3 layout instead."),
    data: str | None = typer.Option(None, "--data", help="The dataset of the --paper table."),
    with_claims: bool = typer.Option(
        False,
        "--claims",
        help="With --reference: whether each CEM setting raises GT-T, lowers IC and keeps F1 (paired tests).",
    ),
    against: str | None = typer.Option(
        None,
        "--against",
        metavar="FIELD=VALUE",
        help="Test every setting against its twin with this config value or model parameter, e.g. "
        "batch_size=32 or mode=faithful (paired t-tests).",
    ),
    reference_with: str | None = typer.Option(
        None,
        "--reference-with",
        metavar="FIELD=VALUE",
        help="With --reference-setting: the reference is the setting there with this config value, "
        "e.g. batch_size=5 (a control that differs in one more field).",
    ),
    metrics: list[str] | None = typer.Option(
        None,
        "--metrics",
        help="The metrics of the t-test tables, e.g. f1,macro_f1,gt_1,gt_2,gt_3,ic (default f1,gt_1,ic,auc).",
    ),
) -> None:
    """Mean ± sd of every setting's test metrics (AUC, degenerate runs and selected epochs included)
    as Markdown, and t-tests against a reference (no training)."""
    from mhch.experiments.summary import summary_lines

    chosen = _ints(folds, "--folds")
    if paper is not None and paper not in (1, 3):
        raise fail(f"--paper takes 1 or 3 (the paper's Tables 1 and 3), got {paper}")
    if paper is None and data is not None:
        raise fail("--data chooses the dataset of a --paper table; give --paper 1 or 3 with it")
    if paper is not None and (reference or reference_setting):
        raise fail(
            "--paper prints the paper's layout, without tests: leave out --reference / --reference-setting"
        )
    if metrics and paper is not None:
        raise fail(
            "--metrics chooses the rows of the t-test tables, which --paper does not print; leave it out"
        )
    if paper is not None and against:
        raise fail("--paper prints the paper's layout, without tests: leave out --against")
    if metrics and not (reference or reference_setting or against):
        raise fail(
            "--metrics chooses the rows of the t-test tables; give --reference, --reference-setting "
            "or --against"
        )
    if reference_with and not reference_setting:
        raise fail("--reference-with chooses the --reference-setting's reference; give --reference-setting")
    if with_claims and not reference:
        raise fail("--claims tests the CEM settings against a --reference model; give --reference")
    incomplete: list[Path] = []
    try:
        lines = summary_lines(
            [str(o) for o in outs],
            folds=None if chosen is None else set(chosen),
            reference=reference,
            reference_setting=reference_setting,
            paper=paper,
            data=data,
            incomplete=incomplete,
            with_claims=with_claims,
            metrics=_split(metrics),
            against=against,
            reference_with=reference_with,
        )
    except (ValueError, OSError) as err:
        raise fail(str(err)) from None
    typer.echo("\n".join(lines))  # Markdown, exactly (no console markup or wrapping)
    if incomplete:
        _err.print(f"note: {len(incomplete)} incomplete run(s) left out (no metrics.json)", highlight=False)


@commands.command("records")
def records(
    src: Path = typer.Argument(..., help="Where the runs are: a `mhch reproduce` --out (holding runs/)."),
    dest: Path = typer.Argument(..., help="Where their records go, e.g. a folder under docs/ to commit."),
    grid: list[Path] | None = typer.Option(
        None, "--grid", help="Only the runs of this grid TOML (repeatable); else every complete run."
    ),
    dry_run: bool = typer.Option(False, "--dry-run", help="Say what would be copied; write nothing."),
) -> None:
    """Copy the records of every complete run under SRC/runs/ to DEST/runs/: config, meta,
    epochs and metrics (and a chosen threshold), without weights, checkpoints or word vectors.

    These small files are what to commit: `mhch report` and `mhch summarise` rebuild from them,
    and copied back into a grid's --out (`mhch records DEST OUT`) they count as done, so the grid
    resumes on another machine. A complete run already at DEST with other records is refused.
    """
    from mhch.experiments.archive import copy_records, plan_copy
    from mhch.experiments.grid import expand, load_grid
    from mhch.experiments.records import RUNS_DIR

    try:
        names: set[str] | None = None
        if grid:
            names = set()
            for path in grid:
                # Run names do not depend on where the data is, so the grid's datasets need not be
                # here: every dataset counts as present, with every fold (a superset is a safe filter).
                spec = load_grid(path)
                expansion = expand(spec, is_available=lambda _: True, original_split=lambda _: False)
                names.update(run.name for run in expansion.runs)
        plan = (plan_copy if dry_run else copy_records)(src, dest, names=names)
    except (ValueError, OSError) as err:
        raise fail(str(err)) from None
    verb = "would copy" if dry_run else "copied"
    for name in plan.copy:
        _out.print(f"{verb} {escape(name)}", highlight=False)
    _out.print(
        f"{verb} {len(plan.copy)} run(s) to {dest / RUNS_DIR}; {len(plan.present)} already there",
        highlight=False,
    )
    if plan.incomplete:
        _err.print(f"note: {len(plan.incomplete)} incomplete run(s) left out", highlight=False)
    for line in plan.damaged:
        _err.print(f"warning: {escape(line)}; left out", highlight=False)
    if plan.absent:
        where = src / RUNS_DIR
        _err.print(f"note: {len(plan.absent)} of the grid's runs are not under {where}", highlight=False)
