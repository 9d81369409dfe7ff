"""Copying the record files of complete runs from one output directory to another.

A run's records (config, meta, epochs, metrics and a chosen threshold) are a few kilobytes; its
weights, checkpoint and word vectors are megabytes and derived from the data. The records are
what a project commits: the report and `mhch summarise` rebuild from them, and copied back into
a grid's ``--out`` they count as done, so a grid spread over several machines or sittings resumes
where the committed part ends.

Both sides have the ``OUT/runs/RUN/`` layout of `mhch reproduce` (and of `mhch train`'s default
``runs/RUN``, with OUT the current folder). Every problem is found before anything is written:
every source record is read first, and a complete run already at the destination with other
contents is a conflict. A partial run at the destination (what a killed sitting left) is
superseded: its run files (checkpoint, weights, vectors, threshold) are removed under its writer
lock, so no stale weights sit beside the copied metrics. Every file is written atomically and
``metrics.json`` last, so a copy cut short is an incomplete run, never a complete one.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path

from mhch.atomic import write_bytes_atomic
from mhch.experiments.records import RUNS_DIR
from mhch.training.rundir import (
    BEST_WEIGHTS,
    CHECKPOINT,
    CONFIG,
    EPOCHS,
    META,
    METRICS,
    THRESHOLD,
    VOCAB,
    WORD_VECTORS,
    WORD_VECTORS_RECORD,
    is_complete,
    metrics_problem,
    run_lock,
)

# metrics.json last: its presence is what makes a run complete (mhch.training.rundir).
RECORD_FILES: tuple[str, ...] = (CONFIG, META, EPOCHS, THRESHOLD, METRICS)
REQUIRED_FILES: tuple[str, ...] = (CONFIG, META, EPOCHS, METRICS)
# What a superseded partial run loses besides its records: files of a training that did not finish.
STALE_RUN_FILES: tuple[str, ...] = (CHECKPOINT, BEST_WEIGHTS, VOCAB, WORD_VECTORS, WORD_VECTORS_RECORD)


class ArchiveError(ValueError):
    """Records that cannot be copied: a missing source, a damaged run or a conflict."""


@dataclass
class CopyPlan:
    copy: list[str] = field(default_factory=list)  # run names to write at the destination
    present: list[str] = field(default_factory=list)  # complete there with the same records
    incomplete: list[str] = field(default_factory=list)  # no metrics.json at the source (in flight): left out
    damaged: list[str] = field(default_factory=list)  # "RUN: why": a metrics.json that is no finished run's
    absent: list[str] = field(default_factory=list)  # asked for by name, not under the source
    records: dict[str, dict[str, bytes]] = field(default_factory=dict, repr=False)  # run -> file -> bytes


def _records(run_dir: Path) -> dict[str, bytes]:
    return {name: (run_dir / name).read_bytes() for name in RECORD_FILES if (run_dir / name).is_file()}


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def _check_ends(src: Path, dest: Path) -> None:
    src_runs = src / RUNS_DIR
    if not src_runs.is_dir():
        if src.name == RUNS_DIR or any(src.glob(f"*/{METRICS}")):
            raise ArchiveError(f"{src} holds run directories itself: give the folder that holds {RUNS_DIR}/")
        raise ArchiveError(f"{src} has no {RUNS_DIR}/ folder of run directories")
    a, b = src.resolve(), dest.resolve()
    if a == b:
        raise ArchiveError(f"{src}: source and destination are the same directory")
    if _inside(b, a / RUNS_DIR) or _inside(a, b / RUNS_DIR):
        raise ArchiveError(f"{dest}: one of source and destination lies inside the other's {RUNS_DIR}/")
    for path in (dest, dest / RUNS_DIR):
        if path.exists() and not path.is_dir():
            raise ArchiveError(f"{path} is a file, not a directory")


def plan_copy(src: Path, dest: Path, *, names: Collection[str] | None = None) -> CopyPlan:
    """What :func:`copy_records` would do, with every source record read; raises
    :class:`ArchiveError` on any problem, before anything is written. ``names`` keeps only those
    run directories (a grid's runs)."""
    src, dest = Path(src), Path(dest)
    _check_ends(src, dest)
    plan = CopyPlan()
    problems: list[str] = []
    seen: set[str] = set()
    for run_dir in sorted(p for p in (src / RUNS_DIR).iterdir() if p.is_dir()):
        if names is not None and run_dir.name not in names:
            continue
        seen.add(run_dir.name)
        problem = metrics_problem(run_dir)  # one read: is_complete is this returning None
        if problem is not None:
            if (run_dir / METRICS).exists():  # training writes it last and atomically: not a killed run
                plan.damaged.append(f"{run_dir.name}: {problem}")
            else:  # in flight
                plan.incomplete.append(run_dir.name)
            continue
        missing = [name for name in REQUIRED_FILES if not (run_dir / name).is_file()]
        if missing:
            problems.append(f"{run_dir}: complete but without {', '.join(missing)}")
            continue
        target = dest / RUNS_DIR / run_dir.name
        if target.exists() and not target.is_dir():
            problems.append(f"{target} is a file, not a run directory")
            continue
        try:
            ours = _records(run_dir)
        except OSError as err:
            problems.append(f"{run_dir}: cannot read its records ({err.strerror or err})")
            continue
        if not is_complete(target):
            plan.copy.append(run_dir.name)  # new, or a partial run that the complete one supersedes
            plan.records[run_dir.name] = ours
            continue
        theirs = _records(target)
        differing = sorted(name for name in set(ours) | set(theirs) if ours.get(name) != theirs.get(name))
        if differing:
            problems.append(
                f"{target} is complete with other records than {run_dir} (differing: {', '.join(differing)}; "
                "another code version or data?): remove one of the two to choose"
            )
        else:
            plan.present.append(run_dir.name)
    if names is not None:
        plan.absent = sorted(set(names) - seen)
    if problems:
        raise ArchiveError("\n  ".join([f"{len(problems)} run(s) cannot be copied:", *problems]))
    return plan


def _write_run(target: Path, records: dict[str, bytes]) -> None:
    for name in (*STALE_RUN_FILES, *(n for n in RECORD_FILES if n not in records)):
        (target / name).unlink(missing_ok=True)  # a superseded partial run's own files
    for name, content in records.items():  # in RECORD_FILES order: metrics.json last
        write_bytes_atomic(target / name, content)


def copy_records(src: Path, dest: Path, *, names: Collection[str] | None = None) -> CopyPlan:
    """Copy the record files of every complete run under ``SRC/runs/`` to ``DEST/runs/``."""
    plan = plan_copy(src, dest, names=names)
    for name in plan.copy:
        target = Path(dest) / RUNS_DIR / name
        if target.exists():  # a partial run: a trainer may still hold it (RunLockedError then)
            with run_lock(target):
                _write_run(target, plan.records[name])
        else:
            _write_run(target, plan.records[name])
    return plan
