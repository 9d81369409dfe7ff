"""How much slower one training run gets when a second one runs beside it, against the machine's own
contention (issue 11: "a grid of independent runs on 2 workers must not be slower per run than one
run alone by more than the machine's contention").

Two measurements, in one invocation:

1. **Machine contention.** Two fixed single-thread loops, each for a fixed number of iterations:
   an fp32 ``torch.matmul`` of [4096, 200] @ [200, 512] (the word-LSTM input projection's shape,
   as in bench_train.py; compute-bound) and an elementwise ``torch.add`` over ``--memory-mb`` MB
   tensors (two read, one written; memory-bound, well beyond L2). Each runs once in one spawned
   process alone, then in two spawned processes at the same time (each with OMP_NUM_THREADS=1 and
   ``torch.set_num_threads(1)``, warmed up, then released together by a barrier). The per-process
   seconds (wall and CPU) of the two concurrent processes over the alone process's is *the
   machine's contention*: 1.00 means the two cores do not slow each other down; above 1 comes from
   shared memory bandwidth, shared caches, hyperthread siblings, or other load on the machine.
   ``--machine-repeats`` alternates alone/concurrent and takes medians.

2. **Grid contention.** Real training runs through the project's own grid machinery, exactly as
   ``mhch reproduce --grid FILE --jobs N`` runs them (``plan_grid`` + ``LocalExecutor`` +
   ``runner.reproduce``, the report left out): a grid of ``--model`` on ``--data``, fold ``--fold``
   of 5, batch ``--batch-size``, ``--epochs`` epochs, seeds 0 and 1, written as a grid TOML into a
   temporary directory. (a) each seed alone, in its own ``--jobs 1`` grid (a fresh worker process
   each, one after the other), then (b) both seeds in one ``--jobs 2`` grid. The one difference
   from ``mhch reproduce``: the worker is wrapped (:func:`timed_train`) so that it also returns its
   own wall and CPU seconds around the executor's ``train_in_worker``. Per run it reports the mean
   epoch seconds from ``epochs.jsonl`` (the trainer's wall clock per epoch: training steps and the
   validation pass; excludes process start, imports, data loading and the test pass), the worker's
   wall and CPU seconds (the whole run), and the ratios 2 workers / alone. ``overlap`` is the share
   of the concurrent runs' time that both were running (1.00: fully overlapped).

How to read it: the issue's criterion holds when the grid's epoch ratio is at most the machine's
contention (the larger of the two loops' wall ratios) within noise (``--tolerance``, default 5%).
A grid ratio well above it means the runs slow each other down beyond what the hardware imposes
(oversubscribed threads, lock contention, shared files). Wall ratios above the CPU ratios mean a
process waited for a core: other load on the machine; the load average is printed at the start and
the end, and a note names every measurement whose wall time exceeds its CPU time by 25%. The same
criterion by CPU seconds (the runs' CPU ratio against the loops' CPU ratios) is printed beside it:
other load moves it less, so under load it is the one to read. Take the real numbers on an otherwise
idle machine.

Usage:
    python benchmarks/bench_contention.py [--data-dir DIR] [--model rssn] [--data makeup2]
        [--fold 0] [--epochs 2] [--batch-size 32] [--max-steps-per-epoch N]
        [--matmul-iters 500] [--memory-iters 150] [--memory-mb 64] [--machine-repeats 3]
        [--skip-machine] [--skip-grid] [--keep] [--tolerance 0.05] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

# No torch or mhch import at module level: grid workers import this module (to find
# timed_train), and they must start exactly as reproduce's workers do, which set the thread
# variables before torch is imported.

THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
MATMUL_SHAPE = (4096, 200, 512)  # m, k, n: [m, k] @ [k, n]
LOOPS = ("matmul", "memory")
SEEDS = (0, 1)
WARMUP_ITERS = 3
BARRIER_TIMEOUT_S = 600.0
# Keys timed_train adds to a run's returned metrics.
WALL_KEY, CPU_KEY, START_KEY, END_KEY = "_bench_wall_s", "_bench_cpu_s", "_bench_start", "_bench_end"


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


@contextmanager
def single_thread_env() -> Iterator[None]:
    """OMP/MKL/OpenBLAS at one thread for the processes spawned inside (they inherit it)."""
    saved = {var: os.environ.get(var) for var in THREAD_VARS}
    os.environ.update(dict.fromkeys(THREAD_VARS, "1"))
    try:
        yield
    finally:
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


def cache_sizes() -> dict[str, str]:
    """cpu0's caches as the kernel reports them (L1d, L2, L3 ...); empty where unknown."""
    sizes: dict[str, str] = {}
    for index in sorted(Path("/sys/devices/system/cpu/cpu0/cache").glob("index*")):
        try:
            level = (index / "level").read_text().strip()
            kind = (index / "type").read_text().strip()
            size = (index / "size").read_text().strip()
        except OSError:
            continue
        if kind != "Instruction":
            sizes[f"L{level}{'d' if kind == 'Data' else ''}"] = size
    return sizes


def ratio(num: float, den: float) -> float:
    return num / den if den > 0 else math.nan


# ----------------------------------------------------------------------------- machine contention


def machine_worker(
    index: int, loops: dict[str, int], memory_mb: int, barrier: Any, queue: Any
) -> None:  # pragma: no cover - runs in a spawned process
    """One process: for each loop, set up and warm up, wait for the others, then time it."""
    try:
        import torch

        torch.set_num_threads(1)
        result: dict[str, Any] = {"index": index, "threads": torch.get_num_threads()}
        for kind, iters in loops.items():
            if kind == "matmul":
                m, k, n = MATMUL_SHAPE
                a, b, c = torch.randn(m, k), torch.randn(k, n), torch.empty(m, n)

                def step(a: Any = a, b: Any = b, c: Any = c) -> None:
                    torch.matmul(a, b, out=c)

            else:
                numel = memory_mb * 2**20 // 4
                x, y, z = torch.randn(numel), torch.randn(numel), torch.empty(numel)

                def step(x: Any = x, y: Any = y, z: Any = z) -> None:
                    torch.add(x, y, out=z)

            for _ in range(WARMUP_ITERS):
                step()
            barrier.wait(timeout=BARRIER_TIMEOUT_S)
            start, wall, cpu = time.time(), time.perf_counter(), time.process_time()
            for _ in range(iters):
                step()
            result[kind] = {
                "wall_s": time.perf_counter() - wall,
                "cpu_s": time.process_time() - cpu,
                "start": start,
                "end": time.time(),
            }
        queue.put(result)
    except BaseException as err:
        queue.put({"index": index, "error": f"{type(err).__name__}: {err}"})
        raise


def run_processes(n: int, loops: dict[str, int], memory_mb: int) -> list[dict[str, Any]]:
    """``n`` spawned processes running :func:`machine_worker` together; their results by index."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(n), ctx.Queue()
    with single_thread_env():
        procs = [
            ctx.Process(target=machine_worker, args=(i, loops, memory_mb, barrier, queue)) for i in range(n)
        ]
        for proc in procs:
            proc.start()
    results: list[dict[str, Any]] = []
    try:
        for _ in range(n):
            results.append(queue.get(timeout=BARRIER_TIMEOUT_S + 60))
    finally:
        for proc in procs:
            proc.join(timeout=60)
            if proc.is_alive():
                proc.terminate()
    errors = [r["error"] for r in results if "error" in r]
    if errors:
        raise RuntimeError(f"a machine-contention process failed: {errors[0]}")
    return sorted(results, key=lambda r: r["index"])


def loop_work(kind: str, memory_mb: int) -> tuple[float, str]:
    """Work per iteration and its unit: FLOPs of the matmul, bytes moved by the add."""
    if kind == "matmul":
        m, k, n = MATMUL_SHAPE
        return 2.0 * m * k * n, "GFLOP/s"
    return 3.0 * memory_mb * 2**20, "GB/s"


def machine_contention(
    matmul_iters: int, memory_iters: int, memory_mb: int, repeats: int, log: Any = print
) -> dict[str, Any]:
    """Each loop alone (1 process) and as 2 concurrent processes, ``repeats`` times, alternating
    which goes first; per loop the medians and the ratios 2-concurrent / alone."""
    loops = {"matmul": matmul_iters, "memory": memory_iters}
    alone: dict[str, list[dict[str, float]]] = {kind: [] for kind in LOOPS}
    concurrent: dict[str, list[list[dict[str, float]]]] = {kind: [] for kind in LOOPS}
    for repeat in range(repeats):
        for n in (1, 2) if repeat % 2 == 0 else (2, 1):
            results = run_processes(n, loops, memory_mb)
            for kind in LOOPS:
                if n == 1:
                    alone[kind].append(results[0][kind])
                else:
                    concurrent[kind].append([r[kind] for r in results])
            log(
                f"machine repeat {repeat + 1}/{repeats}, {n} process(es): "
                + ", ".join(
                    f"{kind} " + "/".join(f"{r[kind]['wall_s']:.2f}" for r in results) + " s wall"
                    for kind in LOOPS
                )
                + f"; load {load()}"
            )
    summary: dict[str, Any] = {}
    for kind in LOOPS:
        work, unit = loop_work(kind, memory_mb)
        iters = loops[kind]
        row: dict[str, Any] = {"iters": iters, "unit": unit}
        for clock in ("wall_s", "cpu_s"):
            a = statistics.median(r[clock] for r in alone[kind])
            # Per repeat the mean of the two processes' seconds, then the median over repeats.
            c = statistics.median(statistics.fmean(p[clock] for p in pair) for pair in concurrent[kind])
            row[f"alone_{clock}"] = a
            row[f"concurrent_{clock}"] = c
            row[f"ratio_{clock.removesuffix('_s')}"] = ratio(c, a)
        row["alone_rate"] = work * iters / row["alone_wall_s"] / 1e9
        row["concurrent_rate"] = work * iters / row["concurrent_wall_s"] / 1e9
        row["overlap"] = statistics.median(overlap(pair) for pair in concurrent[kind])
        summary[kind] = row
    return {
        "settings": {"matmul_shape": list(MATMUL_SHAPE), "memory_mb": memory_mb, "repeats": repeats}
        | {"warmup_iters": WARMUP_ITERS},
        "summary": summary,
        "alone": alone,
        "concurrent": concurrent,
    }


def overlap(spans: Sequence[dict[str, float]]) -> float:
    """The time all of ``spans`` ran together over their mean duration (1: fully overlapped)."""
    together = min(s["end"] for s in spans) - max(s["start"] for s in spans)
    mean = statistics.fmean(s["end"] - s["start"] for s in spans)
    return max(0.0, together) / mean if mean > 0 else math.nan


# ----------------------------------------------------------------------------- grid contention


def timed_train(config: dict[str, Any], run_dir: str) -> dict[str, float]:  # pragma: no cover - worker
    """reproduce's own worker, with its wall and CPU seconds (and start/end times) added."""
    from mhch.experiments.executors import train_in_worker

    start, wall, cpu = time.time(), time.perf_counter(), time.process_time()
    metrics = dict(train_in_worker(config, run_dir))
    metrics[WALL_KEY] = time.perf_counter() - wall
    metrics[CPU_KEY] = time.process_time() - cpu
    metrics[START_KEY], metrics[END_KEY] = start, time.time()
    return metrics


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string for anything json escapes the same way
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{json.dumps(k)} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"cannot write {value!r} to a grid file")


def grid_toml(
    model: str,
    data: str,
    fold: int,
    epochs: int,
    batch_size: int,
    *,
    max_steps_per_epoch: int | None = None,
    params: dict[str, Any] | None = None,
) -> str:
    """The grid file: ``model`` on ``data``, one fold of 5, seeds 0 and 1."""
    overrides: dict[str, Any] = {"epochs": epochs, "batch_size": batch_size}
    if max_steps_per_epoch is not None:
        overrides["max_steps_per_epoch"] = max_steps_per_epoch
    lines = [
        "[grid]",
        'name = "contention"',
        f"datasets = [{_toml_value(data)}]",
        f"models = [{_toml_value(model)}]",
        f"folds = [{fold}]",
        f"seeds = {_toml_value(list(SEEDS))}",
        "n_folds = 5",
        "",
        "[overrides]",
        *(f"{k} = {_toml_value(v)}" for k, v in overrides.items()),
    ]
    if params:
        lines += [
            "",
            f"[params.{json.dumps(model)}]",
            *(f"{json.dumps(k)} = {_toml_value(v)}" for k, v in params.items()),
        ]
    return "\n".join(lines) + "\n"


def run_grid(
    grid_file: Path,
    out_dir: Path,
    jobs: int,
    *,
    seeds: Sequence[int] | None = None,
    data_dir: str | None = None,
    console: Any = None,
) -> list[dict[str, Any]]:
    """``mhch reproduce --grid grid_file [--seeds ...] --jobs jobs --out out_dir`` without the
    report, with :func:`timed_train` as the worker; one record per run."""
    from mhch.experiments.executors import LocalExecutor
    from mhch.experiments.grid import load_grid
    from mhch.experiments.runner import plan_grid, reproduce
    from mhch.training.rundir import EPOCHS

    spec = load_grid(grid_file).narrowed(seeds=list(seeds) if seeds else None)
    out_dir = out_dir.expanduser().resolve()  # as the CLI: workers must see the same paths
    plan = plan_grid(spec, out_dir, data_dir=data_dir)
    if plan.complete:
        raise RuntimeError(f"{out_dir} already holds complete runs: pass a fresh output directory")
    result = reproduce(
        plan, out_dir, LocalExecutor(jobs, worker=timed_train), console=console, with_report=False
    )
    if result.failed:
        first = result.failed[0]
        raise RuntimeError(f"run {first.job.run_dir.name} failed: {first.error}")
    records = []
    for run in result.results:
        epochs_file = run.job.run_dir / EPOCHS
        lines = [json.loads(line) for line in epochs_file.read_text(encoding="utf-8").splitlines() if line]
        epoch_s = [float(line["seconds"]) for line in lines]
        records.append(
            {
                "seed": run.job.config.seed,
                "run": run.job.run_dir.name,
                "jobs": jobs,
                "epoch_s": epoch_s,
                "epoch_mean_s": statistics.fmean(epoch_s),
                "steps_per_epoch": [int(line["steps"]) for line in lines],
                "executor_s": run.seconds,  # submit to result: includes the worker's start
                "wall_s": run.metrics[WALL_KEY],
                "cpu_s": run.metrics[CPU_KEY],
                "start": run.metrics[START_KEY],
                "end": run.metrics[END_KEY],
            }
        )
    return sorted(records, key=lambda r: r["seed"])


def grid_contention(
    grid_file: Path,
    work_dir: Path,
    *,
    data_dir: str | None = None,
    console: Any = None,
    log: Any = print,
) -> dict[str, Any]:
    """Each seed alone (its own jobs=1 grid), then both seeds in one jobs=2 grid."""
    alone: list[dict[str, Any]] = []
    for seed in SEEDS:
        log(f"grid: seed {seed} alone (--jobs 1); load {load()}")
        alone += run_grid(
            grid_file, work_dir / f"alone-seed{seed}", 1, seeds=[seed], data_dir=data_dir, console=console
        )
    log(f"grid: seeds {list(SEEDS)} together (--jobs 2); load {load()}")
    together = run_grid(grid_file, work_dir / "jobs2", 2, data_dir=data_dir, console=console)
    log(f"grid: done; load {load()}")
    by_seed = {r["seed"]: r for r in together}
    runs = []
    for a in alone:
        c = by_seed[a["seed"]]
        runs.append(
            {"seed": a["seed"], "run": a["run"]}
            | {f"{key}_ratio": ratio(c[key], a[key]) for key in ("epoch_mean_s", "wall_s", "cpu_s")}
            | {f"alone_{key}": a[key] for key in ("epoch_mean_s", "wall_s", "cpu_s")}
            | {f"jobs2_{key}": c[key] for key in ("epoch_mean_s", "wall_s", "cpu_s")}
        )
    summary = {
        key: statistics.fmean(r[key] for r in runs)
        for key in ("epoch_mean_s_ratio", "wall_s_ratio", "cpu_s_ratio")
    } | {"overlap": overlap(together)}
    return {"summary": summary, "runs": runs, "alone": alone, "jobs2": together}


# ----------------------------------------------------------------------------- report


def verdict(
    machine: dict[str, Any] | None, grid: dict[str, Any] | None, tolerance: float
) -> dict[str, Any] | None:
    """The issue's criterion: the grid's per-run epoch ratio at most the machine's contention
    (the larger loop wall ratio), times 1 + tolerance. Beside it the same by CPU seconds (the
    runs' whole CPU time against the loops' CPU ratios), which other load on the machine moves
    less: a process waiting for a core costs wall time, not CPU time."""
    if machine is None or grid is None:
        return None
    bound = max(machine["summary"][kind]["ratio_wall"] for kind in LOOPS)
    observed = grid["summary"]["epoch_mean_s_ratio"]
    cpu_bound = max(machine["summary"][kind]["ratio_cpu"] for kind in LOOPS)
    cpu_observed = grid["summary"]["cpu_s_ratio"]
    return {
        "grid_epoch_ratio": observed,
        "machine_contention": bound,
        "tolerance": tolerance,
        "holds": bool(observed <= bound * (1 + tolerance)),
        "grid_cpu_ratio": cpu_observed,
        "machine_cpu_contention": cpu_bound,
        "holds_cpu": bool(cpu_observed <= cpu_bound * (1 + tolerance)),
    }


WAIT_FACTOR = 1.25  # wall above this many times CPU: the process waited (for a core, or was paused)


def waits(payload: dict[str, Any]) -> list[str]:
    """The measurements whose wall seconds exceed their CPU seconds by more than WAIT_FACTOR."""
    found = []
    machine = payload.get("machine")
    if machine is not None:
        for kind in LOOPS:
            spans = [*machine["alone"][kind], *(p for pair in machine["concurrent"][kind] for p in pair)]
            worst = max(ratio(s["wall_s"], s["cpu_s"]) for s in spans)
            if worst > WAIT_FACTOR:
                found.append(f"{kind} loop (wall up to {worst:.2f}x CPU)")
    grid = payload.get("grid")
    if grid is not None:
        for setup in ("alone", "jobs2"):
            for r in grid[setup]:
                if ratio(r["wall_s"], r["cpu_s"]) > WAIT_FACTOR:
                    found.append(f"seed {r['seed']} {setup} run (wall {r['wall_s'] / r['cpu_s']:.2f}x CPU)")
    return found


def print_report(payload: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    # Wide enough for the tables where stdout is a file or a pipe (rich would assume 80 columns).
    console = Console(soft_wrap=True, width=None if sys.stdout.isatty() else 200)
    console.print(
        f"torch {payload['torch']}, {payload['cpu_count']} CPUs ({payload['usable_cpus']} usable), "
        f"caches {payload['caches'] or '?'}; load {payload['load_start']} at the start, "
        f"{payload['load_end']} at the end",
        highlight=False,
    )
    machine = payload.get("machine")
    if machine is not None:
        s = machine["settings"]
        table = Table(
            title=(
                f"machine contention: 1 process alone vs 2 concurrent (1 thread each), median of "
                f"{s['repeats']} repeat(s); seconds per process"
            )
        )
        for column in ("loop", "iters", "alone wall", "alone CPU", "2-conc wall", "2-conc CPU"):
            table.add_column(column, justify="left" if column == "loop" else "right")
        for column in ("ratio wall", "ratio CPU", "rate alone", "rate 2-conc", "overlap"):
            table.add_column(column, justify="right")
        m, k, n = s["matmul_shape"]
        names = {"matmul": f"matmul [{m},{k}]@[{k},{n}]", "memory": f"add {s['memory_mb']} MB"}
        for kind in LOOPS:
            r = machine["summary"][kind]
            table.add_row(
                names[kind],
                str(r["iters"]),
                f"{r['alone_wall_s']:.2f}",
                f"{r['alone_cpu_s']:.2f}",
                f"{r['concurrent_wall_s']:.2f}",
                f"{r['concurrent_cpu_s']:.2f}",
                f"{r['ratio_wall']:.3f}",
                f"{r['ratio_cpu']:.3f}",
                f"{r['alone_rate']:.1f} {r['unit']}",
                f"{r['concurrent_rate']:.1f} {r['unit']}",
                f"{r['overlap']:.2f}",
            )
        console.print(table)
    grid = payload.get("grid")
    if grid is not None:
        g = payload["settings"]
        table = Table(
            title=(
                f"grid contention: {g['model']} on {g['data']} fold {g['fold']}, batch {g['batch_size']}, "
                f"{g['epochs']} epoch(s); each seed alone (--jobs 1) vs both (--jobs 2); seconds per run"
            )
        )
        table.add_column("seed")
        for column in ("epoch alone", "epoch 2 jobs", "ratio", "run wall alone", "run wall 2 jobs", "ratio"):
            table.add_column(column, justify="right")
        for column in ("run CPU alone", "run CPU 2 jobs", "ratio"):
            table.add_column(column, justify="right")
        for r in grid["runs"]:
            table.add_row(
                str(r["seed"]),
                f"{r['alone_epoch_mean_s']:.2f}",
                f"{r['jobs2_epoch_mean_s']:.2f}",
                f"{r['epoch_mean_s_ratio']:.3f}",
                f"{r['alone_wall_s']:.2f}",
                f"{r['jobs2_wall_s']:.2f}",
                f"{r['wall_s_ratio']:.3f}",
                f"{r['alone_cpu_s']:.2f}",
                f"{r['jobs2_cpu_s']:.2f}",
                f"{r['cpu_s_ratio']:.3f}",
            )
        summary = grid["summary"]
        table.add_row(
            "mean",
            "",
            "",
            f"{summary['epoch_mean_s_ratio']:.3f}",
            "",
            "",
            f"{summary['wall_s_ratio']:.3f}",
            "",
            "",
            f"{summary['cpu_s_ratio']:.3f}",
        )
        console.print(table)
        console.print(
            f"the two --jobs 2 runs overlapped for {100 * summary['overlap']:.0f}% of their time; "
            "epoch seconds: the trainer's per-epoch wall clock (training + validation) from epochs.jsonl",
            highlight=False,
        )
    waited = waits(payload)
    if waited:
        console.print(
            f"[yellow]note[/yellow]: processes waited: {'; '.join(waited)}. Other load on the machine (or "
            "a paused process) is in these seconds: take the numbers again on an idle machine.",
            highlight=False,
        )
    v = payload.get("verdict")
    if v is not None:
        word = "holds" if v["holds"] else "does NOT hold"
        console.print(
            f"criterion {word}: 2-worker epoch ratio {v['grid_epoch_ratio']:.3f} vs machine contention "
            f"{v['machine_contention']:.3f} (the larger loop wall ratio; "
            f"tolerance {100 * v['tolerance']:.0f}%)",
            highlight=False,
        )
        word = "holds" if v["holds_cpu"] else "does NOT hold"
        console.print(
            f"by CPU seconds it {word}: 2-worker run CPU ratio {v['grid_cpu_ratio']:.3f} vs the loops' "
            f"CPU ratio {v['machine_cpu_contention']:.3f}",
            highlight=False,
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--data-dir", default=None, help="where datasets live (default: $MHCH_DATA_DIR)")
    parser.add_argument("--model", default="rssn")
    parser.add_argument("--data", default="makeup2", help="a registry name or a .json/.jsonl file")
    parser.add_argument("--fold", type=int, default=0)
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--max-steps-per-epoch", type=int, default=None)
    parser.add_argument("--matmul-iters", type=int, default=500)
    parser.add_argument("--memory-iters", type=int, default=150)
    parser.add_argument("--memory-mb", type=int, default=64, help="size of each of the add's 3 tensors")
    parser.add_argument("--machine-repeats", type=int, default=3)
    parser.add_argument("--skip-machine", action="store_true")
    parser.add_argument("--skip-grid", action="store_true")
    parser.add_argument("--keep", action="store_true", help="keep the grid's run directories (path printed)")
    parser.add_argument("--tolerance", type=float, default=0.05, help="noise allowed in the criterion")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    for name in ("epochs", "batch_size", "matmul_iters", "memory_iters", "memory_mb", "machine_repeats"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1")

    try:
        return measure(args, sys.argv if argv is None else argv)
    except (RuntimeError, ValueError, OSError) as err:  # a failed run, a bad grid, a missing file
        print(f"error: {err}", file=sys.stderr)
        return 1


def measure(args: argparse.Namespace, argv: list[str]) -> int:
    import torch
    from rich.console import Console

    def log(message: str) -> None:
        print(f"{time.strftime('%H:%M:%S')} {message}", file=sys.stderr, flush=True)

    payload: dict[str, Any] = {
        "argv": argv,
        "torch": torch.__version__,
        "cpu_count": os.cpu_count(),
        "usable_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "caches": cache_sizes(),
        "load_start": load(),
        "settings": {
            "model": args.model,
            "data": args.data,
            "fold": args.fold,
            "epochs": args.epochs,
            "batch_size": args.batch_size,
            "max_steps_per_epoch": args.max_steps_per_epoch,
            "seeds": list(SEEDS),
        },
    }
    log(f"torch {torch.__version__}, {payload['cpu_count']} CPUs; load {payload['load_start']}")
    if not args.skip_machine:
        payload["machine"] = machine_contention(
            args.matmul_iters, args.memory_iters, args.memory_mb, args.machine_repeats, log
        )
    if not args.skip_grid:
        data_dir = args.data_dir if args.data_dir is not None else os.environ.get("MHCH_DATA_DIR")
        data_dir = str(Path(data_dir).expanduser().resolve()) if data_dir else None
        data = args.data
        if data.endswith((".json", ".jsonl")):
            data = str(Path(data).expanduser().resolve())
        work = Path(tempfile.mkdtemp(prefix="bench-contention-"))
        payload["work_dir"] = str(work) if args.keep else None
        try:
            grid_file = work / "contention.toml"
            grid_file.write_text(
                grid_toml(
                    args.model,
                    data,
                    args.fold,
                    args.epochs,
                    args.batch_size,
                    max_steps_per_epoch=args.max_steps_per_epoch,
                ),
                encoding="utf-8",
            )
            payload["grid"] = grid_contention(
                grid_file, work, data_dir=data_dir, console=Console(stderr=True), log=log
            )
        finally:
            if args.keep:
                log(f"run directories kept under {work}")
            else:
                shutil.rmtree(work, ignore_errors=True)
    payload["load_end"] = load()
    payload["verdict"] = verdict(payload.get("machine"), payload.get("grid"), args.tolerance)
    print_report(payload)
    if args.json is not None:
        from mhch.atomic import write_json_atomic

        write_json_atomic(args.json, payload)
    return 0


if __name__ == "__main__":
    sys.exit(main())
