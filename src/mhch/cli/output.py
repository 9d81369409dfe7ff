"""What every command module shares: the exit codes and the one-line error report.

A library error never reaches the user as a traceback: the command prints ``error: ...`` on
stderr and exits with EXIT_LIBRARY_ERROR, whichever command it was.
"""

from __future__ import annotations

import typer
from rich.console import Console
from rich.markup import escape

EXIT_RUNS_FAILED = 1  # mhch reproduce: some runs failed (the others are kept)
EXIT_LIBRARY_ERROR = 2  # bad arguments or data, or any other error the library reports
EXIT_INTERRUPTED = 130  # Ctrl-C (128 + SIGINT); the command can be rerun to resume

_stderr = Console(stderr=True)


def fail(message: str) -> typer.Exit:
    """Print ``error: message`` on stderr (the message verbatim, never read as markup) and
    return the ``typer.Exit`` for the caller to raise."""
    _stderr.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    return typer.Exit(EXIT_LIBRARY_ERROR)


def warn(message: str) -> None:
    """Print a warning line on stderr (verbatim, never read as markup); the command goes on."""
    _stderr.print(f"[bold yellow]{escape(message)}[/]", highlight=False, soft_wrap=True)


# Fewer transferable utterances than this in a validation part make its epoch choice and any
# threshold chosen on it rough (one transfer more or less moves F1 by several points).
FEW_TRANSFERS = 10


def split_label_warnings(split_labels: dict[str, dict[str, int]]) -> list[str]:
    """Warnings about what a run's split parts can teach and test (meta.json ``split_labels``)."""
    warnings = []
    train = split_labels.get("train", {})
    if train.get("labelled") and not train.get("transferable"):
        warnings.append(
            f"warning: none of the training part's {train['labelled']} labelled utterances is transferable: "
            "the model cannot learn to hand off (check the labels: `mhch data validate FILE`)"
        )
    validation = split_labels.get("validation", {})
    transfers = validation.get("transferable", 0)
    if validation.get("labelled") and transfers < FEW_TRANSFERS:
        warnings.append(
            f"warning: the validation part has {transfers} transferable utterance(s): the epoch chosen "
            "on it, and any threshold, rest on very few transfers"
        )
    return warnings
