"""Copying the record files of complete runs from one output directory to another.

A run's records (config, meta, epochs, metrics and a chosen threshold) are a few kilobytes; its
weights, checkpoint and word vectors are megabytes and derived from the data. The records are
what a project commits: the report and `mhch summarise` rebuild from them, and copied back into
a grid's ``--out`` they count as done, so a grid spread over several machines or sittings resumes
where the committed part ends.

Both sides have the ``OUT/runs/RUN/`` layout of `mhch reproduce` (and of `mhch train`'s default
``runs/RUN``, with OUT the current folder). A run is copied only when complete; every file is
written atomically and ``metrics.json`` last, so a copy cut short is an incomplete run, never a
complete one with files missing. A complete run already at the destination with other contents
is a conflict: nothing is written and the error names the run and its files.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path

from mhch.atomic import write_bytes_atomic
from mhch.experiments.records import RUNS_DIR
from mhch.training.rundir import CONFIG, EPOCHS, META, METRICS, THRESHOLD, is_complete

# metrics.json last: its presence is what makes a run complete (mhch.training.rundir).
RECORD_FILES: tuple[str, ...] = (CONFIG, META, EPOCHS, THRESHOLD, METRICS)
REQUIRED_FILES: tuple[str, ...] = (CONFIG, META, EPOCHS, METRICS)


class ArchiveError(ValueError):
    """Records that cannot be copied: a missing source, a damaged run or a conflict."""


@dataclass
class CopyPlan:
    copy: list[str] = field(default_factory=list)  # run names to write at the destination
    present: list[str] = field(default_factory=list)  # complete there with the same records
    incomplete: list[str] = field(default_factory=list)  # not complete at the source: left out


def _runs_dir(out: Path) -> Path:
    return Path(out) / RUNS_DIR


def _records(run_dir: Path) -> dict[str, bytes]:
    return {name: (run_dir / name).read_bytes() for name in RECORD_FILES if (run_dir / name).is_file()}


def plan_copy(src: Path, dest: Path, *, names: Collection[str] | None = None) -> CopyPlan:
    """What :func:`copy_records` would do; raises :class:`ArchiveError` on any problem, before
    anything is written. ``names`` keeps only those run directories (a grid's runs)."""
    src_runs = _runs_dir(src)
    if not src_runs.is_dir():
        raise ArchiveError(f"{src} has no {RUNS_DIR}/ folder of run directories")
    if Path(src).resolve() == Path(dest).resolve():
        raise ArchiveError(f"{src}: source and destination are the same directory")
    plan = CopyPlan()
    problems: list[str] = []
    for run_dir in sorted(p for p in src_runs.iterdir() if p.is_dir()):
        if names is not None and run_dir.name not in names:
            continue
        if not is_complete(run_dir):
            plan.incomplete.append(run_dir.name)
            continue
        missing = [name for name in REQUIRED_FILES if not (run_dir / name).is_file()]
        if missing:
            problems.append(f"{run_dir}: complete but without {', '.join(missing)}")
            continue
        target = _runs_dir(dest) / run_dir.name
        if not is_complete(target):
            plan.copy.append(run_dir.name)  # new, or a partial run that the complete one supersedes
            continue
        ours, theirs = _records(run_dir), _records(target)
        differing = sorted(name for name in set(ours) | set(theirs) if ours.get(name) != theirs.get(name))
        if differing:
            problems.append(
                f"{target} is complete with other records than {run_dir} (differing: {', '.join(differing)}; "
                "another code version or data?): remove one of the two to choose"
            )
        else:
            plan.present.append(run_dir.name)
    if problems:
        raise ArchiveError("; ".join(problems))
    return plan


def copy_records(src: Path, dest: Path, *, names: Collection[str] | None = None) -> CopyPlan:
    """Copy the record files of every complete run under ``SRC/runs/`` to ``DEST/runs/``."""
    plan = plan_copy(src, dest, names=names)
    for name in plan.copy:
        source, target = _runs_dir(src) / name, _runs_dir(dest) / name
        for file_name, content in _records(source).items():
            write_bytes_atomic(target / file_name, content)
    return plan
