"""Run many training runs at once: local worker processes, or a Ray cluster.

Both executors share one interface, ``run(jobs, on_update) -> list[RunResult]``: every job
is a (RunConfig, run directory) pair and is trained by a worker function, by default
:func:`train_in_worker`, which calls ``mhch.training.trainer.train_run`` with one torch
thread. Each run writes only its own run directory, so results do not depend on which
executor (or machine) ran them. A failed run is reported and the others go on.
At most ``jobs`` runs are in flight at a time, so an interrupted grid loses only those.
"""

from __future__ import annotations

import logging
import os
import re
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypeVar

if TYPE_CHECKING:  # a worker process imports this module: keep it free of torch until it trains
    from mhch.training.config import RunConfig

Worker = Callable[[dict[str, Any], str], dict[str, float]]

TICK_SECONDS = 0.5  # how often the progress display is refreshed while runs are in flight


@dataclass(frozen=True)
class RunJob:
    config: RunConfig
    run_dir: Path


@dataclass
class RunResult:
    job: RunJob
    status: Literal["done", "failed"]
    metrics: dict[str, float] = field(default_factory=dict)
    error: str | None = None
    seconds: float = 0.0


@dataclass(frozen=True)
class RunEvent:
    """What ``on_update`` receives: a run started, finished or failed, or was ``deferred`` (not
    started: ``may_start`` said no); ``tick`` events (job None) only ask the display to refresh."""

    kind: Literal["started", "done", "failed", "deferred", "tick"]
    job: RunJob | None = None
    result: RunResult | None = None


OnUpdate = Callable[[RunEvent], None]
MayStart = Callable[[RunJob], bool]  # asked as a worker frees up: start this job now?
Outcome = tuple[dict[str, float] | None, str | None]  # (metrics, None) or (None, error)
_Handle = TypeVar("_Handle")  # a Future or a Ray ObjectRef


def _limit_threads() -> None:
    # Several runs share the cores: one intra-op thread each avoids oversubscription.
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"
    import torch

    torch.set_num_threads(1)


def train_in_worker(config: dict[str, Any], run_dir: str) -> dict[str, float]:
    """The default worker: train (or resume) one run and return its test metrics."""
    _limit_threads()
    from mhch.training.config import RunConfig
    from mhch.training.trainer import train_run

    return train_run(RunConfig.model_validate(config), Path(run_dir), progress=False)


def _call(worker: Worker, config: dict[str, Any], run_dir: str) -> Outcome:
    """Run the worker and turn any exception into a message, so a broken run cannot take the
    pool (or a Ray task's error wrapping) down with it."""
    try:
        return worker(config, run_dir), None
    except Exception as err:  # reported per run; the grid goes on
        detail = "".join(traceback.format_exception_only(type(err), err)).strip()
        where = traceback.extract_tb(err.__traceback__)[-1:] if err.__traceback__ else []
        at = f" (at {where[0].filename}:{where[0].lineno})" if where else ""
        return None, f"{detail}{at}"


def _result(job: RunJob, outcome: Outcome, started: float) -> RunResult:
    metrics, error = outcome
    seconds = time.monotonic() - started
    if error is not None:
        return RunResult(job=job, status="failed", error=error, seconds=seconds)
    return RunResult(job=job, status="done", metrics=dict(metrics or {}), seconds=seconds)


def _emit(on_update: OnUpdate | None, event: RunEvent) -> None:
    if on_update is not None:
        on_update(event)


def _schedule(
    jobs: Sequence[RunJob],
    capacity: int,
    in_flight: dict[_Handle, tuple[RunJob, float]],
    submit: Callable[[dict[str, Any], str], _Handle],
    ready: Callable[[], Iterable[_Handle]],
    outcome: Callable[[_Handle], Outcome],
    on_update: OnUpdate | None,
    may_start: MayStart | None = None,
) -> list[RunResult]:
    """The loop both executors run: keep at most ``capacity`` jobs in flight, take the ones
    ``ready`` reports finished (it waits up to a tick), record each as done or failed, and
    tick the display. ``in_flight`` belongs to the caller, which cancels what is left in it
    when interrupted; ``submit`` starts a job, ``outcome`` reads a finished one. A job that
    ``may_start`` refuses when a worker is free for it is never started (a ``deferred`` event);
    the ones after it are still asked, since a shorter run may fit where a long one did not."""
    results: list[RunResult] = []
    pending = list(jobs)
    while pending or in_flight:
        while pending and len(in_flight) < capacity:
            job = pending.pop(0)
            if may_start is not None and not may_start(job):
                _emit(on_update, RunEvent("deferred", job))
                continue
            handle = submit(job.config.model_dump(mode="json"), str(job.run_dir))
            in_flight[handle] = (job, time.monotonic())
            _emit(on_update, RunEvent("started", job))
        for handle in ready():
            job, started = in_flight.pop(handle)
            result = _result(job, outcome(handle), started)
            results.append(result)
            _emit(on_update, RunEvent(result.status, job, result))
        _emit(on_update, RunEvent("tick"))
    return results


def _future_outcome(future: Future[Outcome]) -> Outcome:
    try:
        return future.result()
    except Exception as err:  # the worker process itself died
        return None, f"worker process failed: {err!r}"


def _exit_with_parent() -> None:
    """A local worker's initializer: end this worker as soon as the grid process that started it
    is gone (``kill``, a scheduler's SIGTERM or SIGKILL), instead of training on, unwatched, in a
    run directory that the next ``mhch reproduce`` resumes. Its run keeps its last checkpoint
    (written atomically) and resumes from there."""
    import multiprocessing
    import threading
    from multiprocessing.connection import wait as wait_for

    parent = multiprocessing.parent_process()
    if parent is None:  # not a worker process
        return

    def watch() -> None:
        wait_for([parent.sentinel])  # readable once the parent has exited, on every platform
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """End the pool's worker processes now (their runs resume from their checkpoints later);
    ``shutdown(wait=False)`` alone would let the interpreter wait for the runs in flight."""
    processes = list((getattr(pool, "_processes", None) or {}).values())  # no public handle before 3.14
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()


class LocalExecutor:
    """Worker processes on this machine (``spawn`` start method, so each run starts clean);
    they end with the grid process (:func:`_exit_with_parent`)."""

    def __init__(self, jobs: int | None = None, worker: Worker = train_in_worker) -> None:
        self.jobs = max(1, jobs or default_jobs())
        self.worker = worker

    def run(
        self, jobs: Sequence[RunJob], on_update: OnUpdate | None = None, may_start: MayStart | None = None
    ) -> list[RunResult]:
        if not jobs:
            return []
        in_flight: dict[Future[Outcome], tuple[RunJob, float]] = {}
        workers = min(self.jobs, len(jobs))
        pool = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=get_context("spawn"),
            initializer=_exit_with_parent,
        )
        try:
            results = _schedule(
                jobs,
                workers,
                in_flight,
                lambda config, run_dir: pool.submit(_call, self.worker, config, run_dir),
                lambda: wait(in_flight, timeout=TICK_SECONDS, return_when=FIRST_COMPLETED)[0],
                _future_outcome,
                on_update,
                may_start,
            )
        except BaseException:
            # Ctrl-C (or SIGINT to this process alone): queue nothing more and end the workers;
            # runs in flight resume from their checkpoints later.
            _stop_workers(pool)
            raise
        pool.shutdown(wait=True)
        return results


class RayExecutor:
    """Ray tasks, one CPU each. With ``address=None`` a local Ray instance is started with
    ``num_cpus=jobs`` (and stopped afterwards); otherwise the cluster at ``address`` is
    joined (e.g. "auto" or "ray://head:10001"). Every node must have mhch installed and see
    the data directory and the output directory (a shared file system)."""

    def __init__(
        self,
        address: str | None = None,
        jobs: int | None = None,
        worker: Worker = train_in_worker,
        runtime_env: dict[str, Any] | None = None,
    ) -> None:
        self.address = address
        self.jobs = max(1, jobs or default_jobs())
        self.worker = worker
        self.runtime_env = runtime_env  # e.g. {"env_vars": {"PYTHONPATH": ...}} for the workers

    def run(
        self, jobs: Sequence[RunJob], on_update: OnUpdate | None = None, may_start: MayStart | None = None
    ) -> list[RunResult]:
        try:
            import ray
        except ImportError:
            raise RuntimeError("the Ray executor needs ray: pip install 'mhch[ray]'") from None
        results: list[RunResult] = []
        if not jobs:
            return results
        started_here = not ray.is_initialized()
        if started_here:
            options: dict[str, Any] = {
                "log_to_driver": False,
                "logging_level": logging.WARNING,
                "runtime_env": self.runtime_env,
            }
            if self.address is None:
                options |= {"num_cpus": self.jobs, "include_dashboard": False}
            else:
                options["address"] = self.address
            ray.init(**options)
        try:
            # Keep at most as many tasks queued as the cluster has CPUs, so an interruption
            # leaves little half-done work.
            capacity = max(1, int(ray.cluster_resources().get("CPU", self.jobs)))
            remote_call = ray.remote(num_cpus=1, max_retries=0)(_call)
            in_flight: dict[Any, tuple[RunJob, float]] = {}

            def outcome(ref: Any) -> Outcome:
                try:
                    return ray.get(ref)
                except Exception as err:  # the task's worker died or could not unpickle it
                    return None, f"ray task failed: {_plain(err)}"

            try:
                results = _schedule(
                    jobs,
                    capacity,
                    in_flight,
                    lambda config, run_dir: remote_call.remote(self.worker, config, run_dir),
                    lambda: ray.wait(list(in_flight), num_returns=1, timeout=TICK_SECONDS)[0],
                    outcome,
                    on_update,
                    may_start,
                )
            except BaseException:
                for ref in in_flight:
                    ray.cancel(ref, force=True)
                raise
        finally:
            if started_here:
                ray.shutdown()
        return results


def _plain(err: BaseException) -> str:
    """A Ray error's cause in one line, without the colour codes Ray puts in its messages."""
    cause = getattr(err, "cause", None) or err
    text = "".join(traceback.format_exception_only(type(cause), cause)).strip()
    return re.sub(r"\x1b\[[0-9;]*m", "", text).splitlines()[-1]


def default_jobs() -> int:
    """The number of cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def make_executor(
    kind: str, *, jobs: int | None = None, address: str | None = None
) -> LocalExecutor | RayExecutor:
    if kind == "local":
        if address is not None:
            raise ValueError("--address only applies to --executor ray")
        return LocalExecutor(jobs)
    if kind == "ray":
        return RayExecutor(address=address, jobs=jobs)
    raise ValueError(f"unknown executor {kind!r}; choose 'local' or 'ray'")
