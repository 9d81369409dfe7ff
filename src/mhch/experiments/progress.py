"""One live progress display for a whole grid: runs done / running / left, elapsed time and
an estimate of the time remaining. Where stdout is not a terminal (a log file, nohup, CI), one
plain line per finished run instead.

The estimate weighs each run by what the dry run's cost model expects of it (``expected``, from
:func:`mhch.experiments.estimate.estimate_grid`), scaled by how the runs finished so far in this
session compare with their expectation: a grid of 2-second logreg runs and 9-minute RSSN runs is
not priced by their mean. Without expectations, the mean of the finished runs times the runs left.
"""

from __future__ import annotations

import re
import sys
import time
from collections.abc import Mapping
from types import TracebackType

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TaskID, TextColumn

from mhch.experiments.executors import RunEvent


def format_duration(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    seconds = int(round(seconds))
    days, rest = divmod(seconds, 86400)
    hours, rest = divmod(rest, 3600)
    minutes, secs = divmod(rest, 60)
    if days:
        return f"{days}d {hours:02d}:{minutes:02d}:{secs:02d}"
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


_NUMBER = r"(\d+(?:\.\d+)?)"
_DURATION = re.compile("".join(f"(?:{_NUMBER}{unit})?" for unit in "dhms"))


def parse_duration(text: str) -> float:
    """Seconds of a duration written like ``2h30m``, ``90m``, ``1.5h``, ``45s`` or ``1d``; a
    ValueError that shows the accepted forms otherwise (a bare number has no unit, so it is refused)."""
    match = _DURATION.fullmatch("".join(text.split()).lower())  # "2h 30m" reads as 2h30m
    if not text.strip() or match is None or not any(match.groups()):
        raise ValueError(f"{text!r} is not a duration: write it like 2h30m, 90m, 1.5h or 45s")
    days, hours, minutes, seconds = (float(g) if g else 0.0 for g in match.groups())
    total = days * 86400 + hours * 3600 + minutes * 60 + seconds
    if total <= 0:
        raise ValueError(f"{text!r}: a duration must be longer than 0")
    return total


class GridProgress:
    """Receives executor events (``on_update``) and shows them; also usable without a display
    (``console=None``) to keep the counts, which the tests read."""

    def __init__(
        self,
        total: int,
        skipped: int,
        jobs: int,
        console: Console | None = None,
        plain_lines: bool | None = None,
        expected: Mapping[str, float] | None = None,
    ) -> None:
        self.total = total
        # run directory name -> the seconds the cost model expects of what is left of it
        self.expected = dict(expected) if expected else None
        self._started: set[str] = set()
        self._finished: set[str] = set()
        self._measured: list[tuple[float, float]] = []  # (seconds taken, seconds expected)
        self._deferred: set[str] = set()
        self.skipped = skipped  # complete before this session: counted as done
        self.jobs = max(1, jobs)
        self.done = 0
        self.failed = 0
        self.running = 0
        self.deferred = 0  # not started: they would have ended past the time budget
        self.run_seconds: list[float] = []
        self.started = time.monotonic()
        self._console = console
        self._progress: Progress | None = None
        self._task: TaskID | None = None
        # Default: plain lines where a display was asked for but stdout is not a terminal.
        self.plain_lines = (
            (console is not None and not sys.stdout.isatty()) if plain_lines is None else plain_lines
        )

    @property
    def left(self) -> int:
        return self.total - self.skipped - self.done - self.failed - self.running - self.deferred

    def remaining_seconds(self) -> float | None:
        """The work still to do spread over the workers: the expected seconds of the runs not
        started and half of those in flight (on average half done), times taken / expected of
        this session's finished runs (1 before any finished); without expectations, the mean time
        of the finished runs x the runs still to do."""
        workers = min(self.jobs, max(1, self.left + self.running))
        if self.expected is not None:
            not_waiting = self._started | self._deferred
            waiting = [s for name, s in self.expected.items() if name not in not_waiting]
            running = [self.expected[n] for n in self._started - self._finished if n in self.expected]
            taken, wanted = sum(t for t, _ in self._measured), sum(e for _, e in self._measured)
            scale = taken / wanted if wanted > 0 else 1.0
            return scale * (sum(waiting) + 0.5 * sum(running)) / workers
        if not self.run_seconds:
            return None
        mean = sum(self.run_seconds) / len(self.run_seconds)
        todo = self.left + self.running * 0.5  # runs in flight are, on average, half done
        return mean * todo / workers

    def status_line(self) -> str:
        finished = self.skipped + self.done
        parts = [
            f"done {finished}/{self.total}" + (f" ({self.skipped} already complete)" if self.skipped else ""),
            f"running {self.running}",
            f"left {self.left}",
        ]
        if self.failed:
            parts.append(f"failed {self.failed}")
        if self.deferred:
            parts.append(f"not started (time budget) {self.deferred}")
        parts.append(f"elapsed {format_duration(time.monotonic() - self.started)}")
        parts.append(f"remaining ~{format_duration(self.remaining_seconds())}")
        return " | ".join(parts)

    def on_update(self, event: RunEvent) -> None:
        name = None if event.job is None else event.job.run_dir.name
        if event.kind == "started":
            self.running += 1
            if name is not None:
                self._started.add(name)
        elif event.kind == "deferred":
            self.deferred += 1
            if name is not None:
                self._deferred.add(name)
        elif event.kind in ("done", "failed"):
            self.running -= 1
            if name is not None:
                self._started.add(name)
                self._finished.add(name)
            if event.kind == "done":
                self.done += 1
                if event.result is not None:
                    self.run_seconds.append(event.result.seconds)
                    wanted = None if self.expected is None or name is None else self.expected.get(name)
                    if wanted is not None and wanted > 0:
                        self._measured.append((event.result.seconds, wanted))
            else:
                self.failed += 1
                if self._console is not None and event.result is not None and event.job is not None:
                    name, error = event.job.run_dir.name, escape(event.result.error or "")
                    self._console.print(f"[red]run {name} failed:[/red] {error}")
            if self.plain_lines:
                print(self._finished_line(event), flush=True)
        self._refresh()

    def _finished_line(self, event: RunEvent) -> str:
        name = "?" if event.job is None else event.job.run_dir.name
        if event.kind == "done":
            took = "" if event.result is None else f" in {format_duration(event.result.seconds)}"
            head = f"run {name} done{took}"
        else:
            head = f"run {name} failed"
        return f"{head} | {self.status_line()}"

    def _refresh(self) -> None:
        if self._progress is not None and self._task is not None:
            self._progress.update(
                self._task,
                completed=self.skipped + self.done + self.failed,
                status=self.status_line(),
            )

    def __enter__(self) -> GridProgress:
        # Not on a terminal, a bar only prints its last frame, cut to the console's width; the
        # plain line per finished run says all of it
        if self._console is not None and self._console.is_terminal:
            self._progress = Progress(
                TextColumn("[bold]grid"),
                BarColumn(),
                TextColumn("{task.fields[status]}"),
                console=self._console,
                refresh_per_second=2,
            )
            self._task = self._progress.add_task(
                "grid", total=self.total, completed=self.skipped, status=self.status_line()
            )
            self._progress.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._refresh()
        if self._progress is not None:
            self._progress.stop()
