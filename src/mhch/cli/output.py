"""What every command module shares: the exit codes and the one-line error report.

A library error never reaches the user as a traceback: the command prints ``error: ...`` on
stderr and exits with EXIT_LIBRARY_ERROR, whichever command it was.
"""

from __future__ import annotations

import os
import sys

import typer
from rich.console import Console
from rich.markup import escape

EXIT_RUNS_FAILED = 1  # mhch reproduce: some runs failed (the others are kept)
EXIT_LIBRARY_ERROR = 2  # bad arguments or data, or any other error the library reports
EXIT_INTERRUPTED = 130  # Ctrl-C (128 + SIGINT); the command can be rerun to resume

_stderr = Console(stderr=True)

# Rich draws a table 80 columns wide when stdout is not a terminal (a log, a pipe), cutting the
# dry run's columns to "com…"; a log has room for the whole table. COLUMNS still wins.
LOG_WIDTH = 160


def table_width() -> int | None:
    """The width to draw tables at: the terminal's (None) or, for a log or pipe, LOG_WIDTH."""
    if os.environ.get("COLUMNS") or sys.stdout.isatty():
        return None
    return LOG_WIDTH


def fail(message: str) -> typer.Exit:
    """Print ``error: message`` on stderr (the message verbatim, never read as markup) and
    return the ``typer.Exit`` for the caller to raise."""
    _stderr.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    return typer.Exit(EXIT_LIBRARY_ERROR)


def warn(message: str) -> None:
    """Print a warning line on stderr (verbatim, never read as markup); the command goes on."""
    _stderr.print(f"[bold yellow]{escape(message)}[/]", highlight=False, soft_wrap=True)
