"""`mhch data synth`: stream synthetic dialogues (mhch.data.synth) into mhch JSONL."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeRemainingColumn,
)

from mhch.cli.output import fail
from mhch.data.readers.jsonl import write_jsonl
from mhch.data.schema import Dialogue
from mhch.data.synth import iter_dialogues

data_commands = typer.Typer()  # merged into `mhch data` by mhch.cli.main

console = Console()
errors = Console(stderr=True)  # the progress display


def _counted(dialogues: Iterable[Dialogue], progress: Progress, task: TaskID) -> Iterator[Dialogue]:
    for dialogue in dialogues:
        yield dialogue
        progress.advance(task)


@data_commands.command("synth")
def synth(
    out: Annotated[Path, typer.Option("--out", help="Output JSONL file (written atomically).")],
    n: Annotated[int, typer.Option("--n", min=0, help="Number of dialogues.")] = 1000,
    seed: Annotated[
        int, typer.Option("--seed", min=0, help="Seed; dialogue i depends only on (seed, i).")
    ] = 0,
    start: Annotated[
        int, typer.Option("--start", min=0, help="Index of the first dialogue (synth_START).")
    ] = 0,
) -> None:
    """Generate synthetic dialogues with a known causal structure, streaming them to a file."""
    if not out.parent.is_dir():
        raise fail(f"output directory {out.parent} does not exist")
    if out.is_dir():
        raise fail(f"{out} is a directory, expected a file path")
    progress = Progress(
        TextColumn("synthesising"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=errors,
        transient=True,
    )
    try:
        with progress:
            task = progress.add_task("synth", total=n)
            written = write_jsonl(_counted(iter_dialogues(n, seed, start=start), progress, task), out)
    except OSError as err:
        raise fail(f"cannot write {out}: {err}") from None
    console.print(
        f"wrote {written} synthetic dialogues (seed {seed}) to {out}", markup=False, highlight=False
    )
