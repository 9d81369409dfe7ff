"""`mhch data list|download|verify|stats|export|schema|validate`: thin wrappers over mhch.data."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, TypeVar

import typer
from rich.console import Console
from rich.table import Table

from mhch.atomic import dumps_json
from mhch.cli.output import EXIT_RUNS_FAILED, fail
from mhch.data.download import (
    ABSENT,
    DOWNLOADED,
    FAILED,
    MISMATCH,
    PRESENT,
    FileResult,
    download_dataset,
    verify_dataset,
)
from mhch.data.format_schema import SCHEMA_FORMATS, dialogue_schema, validate_file
from mhch.data.readers.jsonl import write_jsonl
from mhch.data.registry import DATASETS, load_dataset, present_files, resolve_data_dir
from mhch.data.silver import silver_counts, silver_report
from mhch.data.stats import dataset_stats, details_table, stats_table

data_commands = typer.Typer()  # merged into `mhch data` by mhch.cli.main

console = Console()

DataDirOption = Annotated[
    Path | None,
    typer.Option("--data-dir", help="Data directory (default: $MHCH_DATA_DIR or ~/.cache/mhch/data)."),
]
_T = TypeVar("_T")


@contextmanager
def _clean_errors() -> Iterator[None]:
    """Library errors become one line on stderr and exit code 2, not a traceback."""
    try:
        yield
    except (ValueError, OSError) as err:  # DatasetError, MissingDataError, UnsafePickleError included
        raise fail(str(err)) from None


def _run(action: Callable[[], _T]) -> _T:
    with _clean_errors():
        return action()


@data_commands.command("list")
def list_datasets(data_dir: DataDirOption = None) -> None:
    """Registered datasets, their format, and which of their files are present."""
    directory = resolve_data_dir(data_dir)
    table = Table(title=f"datasets under {directory}")
    for column in ("name", "format", "present", "missing"):
        table.add_column(column)
    for spec in DATASETS.values():
        present, missing = present_files(spec, directory)
        if not spec.files:
            table.add_row(spec.name, spec.format, "(generated, no files)", "")
            continue
        table.add_row(
            spec.name,
            spec.format,
            ", ".join(f.path for f in present) or "-",
            ", ".join(f.path for f in missing) or "-",
        )
    console.print(table)


@data_commands.command("download")
def download(
    name: Annotated[str, typer.Argument(help="Dataset name (see `mhch data list`).")],
    data_dir: DataDirOption = None,
    base_url: Annotated[
        str | None,
        typer.Option("--base-url", help="Mirror of raw.githubusercontent.com (or $MHCH_DOWNLOAD_BASE_URL)."),
    ] = None,
) -> None:
    """Fetch a dataset's original files, verifying each checksum before keeping it."""

    def report(result: FileResult) -> None:
        marks = {PRESENT: "already present", DOWNLOADED: "downloaded", FAILED: "FAILED"}
        suffix = f": {result.detail}" if result.status == FAILED else ""
        console.print(f"{result.path}: {marks[result.status]}{suffix}", markup=False, highlight=False)

    results = _run(lambda: download_dataset(name, data_dir, base_url, on_result=report))
    failed = [r for r in results if r.status == FAILED]
    if failed:
        raise fail(f"{len(failed)} of {len(results)} files of {name!r} could not be downloaded")


@data_commands.command("verify")
def verify(name: Annotated[str, typer.Argument()], data_dir: DataDirOption = None) -> None:
    """Check the sha256 (or git blob id) of every present file of a dataset."""
    results = _run(lambda: verify_dataset(name, data_dir))
    for r in results:
        detail = f" ({r.detail})" if r.detail else ""
        console.print(f"{r.path}: {r.status}{detail}", markup=False, highlight=False)
    bad = [r for r in results if r.status == MISMATCH]
    if bad:
        raise fail(f"{len(bad)} file(s) of {name!r} do not match their published checksum")
    if all(r.status == ABSENT for r in results):
        raise fail(f"no file of {name!r} is present under {resolve_data_dir(data_dir)}")


@data_commands.command("stats")
def stats(
    name: Annotated[str, typer.Argument(help="Dataset name or .json/.jsonl path.")],
    data_dir: DataDirOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print machine-readable JSON.")] = False,
) -> None:
    """Dialogue, handoff-label and satisfaction counts per part and pooled (the papers' Table 2);
    for a derived dataset (ssa-makeup-train) also how it was derived (the id map's coverage)."""
    result = _run(lambda: dataset_stats(load_dataset(name, data_dir)))
    if as_json:
        typer.echo(dumps_json(result.to_dict(), indent=2))
    else:
        console.print(stats_table(result))
        if result.details:
            console.print(details_table(result))


@data_commands.command("silver")
def silver(
    name: Annotated[
        str,
        typer.Argument(help="A dataset with gold sentiment: makeup2, or ssa-makeup-train (no gold handoff)."),
    ],
    data_dir: DataDirOption = None,
    n_folds: Annotated[int, typer.Option("--n-folds", help="Public-subset folds to report.")] = 5,
    as_json: Annotated[bool, typer.Option("--json", help="Print machine-readable JSON.")] = False,
) -> None:
    """How close the silver rule (customer utterance transferable iff its gold sentiment is
    negative) comes to the gold handoff labels: per part, pooled, and per fold's test part. On a
    dataset without handoff labels (ssa-makeup-train): what the rule labels there."""
    dataset = _run(lambda: load_dataset(name, data_dir))
    if not dataset.has_handoff_labels:
        counts = _run(lambda: silver_counts(dataset))
        if as_json:
            typer.echo(dumps_json(counts, indent=2))
            return
        table = Table(
            title=f"{name}: silver labels (customer & negative -> transferable); no gold to compare"
        )
        for column in ("rows", "role", "utterances", "transferable", "share %"):
            table.add_column(column, justify="left" if column in ("rows", "role") else "right")
        for row, by_role in counts.items():
            for role, m in by_role.items():
                table.add_row(
                    row, role, str(m["utterances"]), str(m["transferable"]), f"{100 * m['share']:.2f}"
                )
        console.print(table)
        return
    report = _run(lambda: silver_report(dataset, n_folds=n_folds))
    if as_json:
        typer.echo(dumps_json(report, indent=2))
        return
    table = Table(title=f"{name}: silver labels (customer & negative -> transferable) vs gold")
    for column in (
        "rows",
        "utterances",
        "utterances",
        "TP",
        "FP",
        "FN",
        "precision",
        "recall",
        "F1",
        "agree",
    ):
        table.add_column(column, justify="left" if column == "rows" else "right")
    table.columns[1].header = "role"
    for row, by_role in report.items():
        for role, m in by_role.items():
            table.add_row(
                row,
                role,
                str(m["utterances"]),
                *(str(m[k]) for k in ("tp", "fp", "fn")),
                *(f"{100 * m[k]:.2f}" for k in ("precision", "recall", "f1", "agreement")),
            )
    console.print(table)


@data_commands.command("export")
def export(
    name: Annotated[str, typer.Argument(help="Dataset name or .json/.jsonl path.")],
    out: Annotated[Path, typer.Option("--out", help="Output .jsonl file.")],
    part: Annotated[
        str | None, typer.Option("--part", help="Only this part (train, eval, test, all).")
    ] = None,
    data_dir: DataDirOption = None,
) -> None:
    """Write a dataset (or one part) as mhch JSON Lines."""

    def run() -> int:
        if out.is_dir():
            raise ValueError(f"--out {out} is a directory; give a file path")
        dataset = load_dataset(name, data_dir)
        if part is not None and part not in dataset.parts:
            raise ValueError(f"dataset {name!r} has no part {part!r} (parts: {', '.join(dataset.parts)})")
        dialogues = dataset.parts[part] if part is not None else dataset.all_dialogues()
        return write_jsonl(dialogues, out)

    count = _run(run)
    console.print(f"wrote {count} dialogues to {out}", markup=False, highlight=False)


@data_commands.command("schema")
def schema(
    format_name: Annotated[
        str,
        typer.Option("--format", help=f"Which format: {' or '.join(SCHEMA_FORMATS)} (the RSSN raw schema)."),
    ] = "mhch",
) -> None:
    """Print the JSON Schema of one dialogue record (allowed roles, labels, sentiments, satisfaction)."""
    typer.echo(json.dumps(_run(lambda: dialogue_schema(format_name)), indent=2, ensure_ascii=False))


@data_commands.command("validate")
def validate(
    path: Annotated[Path, typer.Argument(help="A .json or .jsonl dialogue file.")],
) -> None:
    """Check a dialogue file and name the line and field of every problem; exit 1 if there are any."""
    if path.is_dir():
        raise fail(f"{path}: is a directory; give one .json or .jsonl dialogue file")
    if not path.is_file():
        raise fail(f"{path}: no such file")
    report = _run(lambda: validate_file(path))
    for problem in report.problems:
        typer.echo(problem)
    for warning in report.warnings:
        typer.echo(f"warning: {path}: {warning}", err=True)
    summary = f"{path}: {report.records} JSON records, format {report.format}"
    if report.ok:
        typer.echo(
            f"{summary}: no problems" + (f" ({len(report.warnings)} warning(s))" if report.warnings else "")
        )
        return
    typer.echo(f"{summary}: {len(report.problems)} problem(s)", err=True)
    raise typer.Exit(EXIT_VALIDATION_PROBLEMS)


EXIT_VALIDATION_PROBLEMS = EXIT_RUNS_FAILED  # 1: the file has problems (2 stays "could not check")
