"""What a grid will cost before it runs (``mhch reproduce --dry-run``).

A run costs epochs x (training steps x seconds per step + validation dialogues x seconds per
evaluated dialogue) + test dialogues x seconds per evaluated dialogue + a fixed start-up
(process, imports, data), plus, for a masked-LM model (BERT rows), its pretraining phase:
passes x MLM steps per pass x seconds per MLM step (calibrated only), and, for a run that
trains its own word2vec vectors, word2vec passes x corpus tokens / :data:`WORD2VEC_TOKENS_PER_SECOND`.
Steps per epoch come
from the run's real split: ceil(train / batch size), capped by max_steps_per_epoch. The two
per-unit costs come from one of:

- ``calibrated``: a few real training steps and evaluations of each distinct model setting,
  timed here with one torch thread (what each worker gets), in this process's CPU time: on a
  machine shared with other jobs the wall clock would time them too, while a worker that has
  its core needs about its CPU time;
- ``table``: :data:`STEP_SECONDS`, measured once per model family with :func:`calibrate` at
  the default dimensions on the project's shared 2-core x86 machine (torch 2.13, one
  thread); rough, and far too high for grids with smaller dimensions (the quick profile),
  so the CLI calibrates unless told not to.

Either is overridden, setting by setting, by what complete runs already in the grid's output
directory measured (:func:`measured_costs`): their epochs' wall time per training step
(validation included) and their masked-LM phase, median over the runs of the same setting, or
failing that of the same model, data, batch size and extra data with other parameters. Where
some of those runs started on this machine's CPU (meta.json ``environment.cpu``), only they
count: records copied from another machine (``mhch records``) price that machine's speed, and
the notes say so.
"""

from __future__ import annotations

import json
import math
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from mhch.data.schema import Dialogue
from mhch.experiments.grid import GridRun
from mhch.experiments.progress import format_duration
from mhch.training.config import RunConfig

if TYPE_CHECKING:
    from mhch.training.data import PreparedCache, PreparedData

# Seconds per training step at the default dims, per model family, and the batch size they were
# measured at (cost is taken as proportional to the batch size): CPU seconds of a fold-0 epoch
# with the default "fused" training layout / its 16 steps at batch 32 (benchmarks/bench_train.py,
# docs/benchmarks.md, issue 11; with "bucketed" they were 1.5 s for RSSN and 0.9 s for DAMI).
STEP_SECONDS: dict[str, tuple[float, int]] = {
    "rssn": (0.45, 32),
    "dami": (0.5, 32),
    "logreg": (0.006, 32),
}
EVAL_FRACTION = 0.25  # evaluating a dialogue costs about this share of training on it (no backward)
STARTUP_SECONDS = 4.0  # per run: data preparation, model construction, worker start-up
CALIBRATION_STEPS = 2  # timed steps after one warm-up step
# gensim word2vec (one worker, 200 dims) in token-passes per second: the runs' own records
# (meta.json word_vectors.record.seconds) on Makeup2 fold 0 with 2 grid workers busy gave
# 0.48-0.74 million (91k tokens x 50 passes in 6.2 s; 630k x 5 in 5.1-6.6 s)
WORD2VEC_TOKENS_PER_SECOND = 600_000.0


@dataclass(frozen=True)
class UnitCost:
    step_seconds: float  # one training step at the run's batch size
    eval_dialogue_seconds: float
    pretraining_seconds: float = 0.0  # a masked-LM model's whole MLM phase, once per run
    pretraining_steps: int = 0  # passes x steps of that phase


@dataclass(frozen=True)
class SplitSizes:
    train: int
    validation: int
    test: int
    word2vec_token_passes: int = 0  # tokens word2vec reads x its passes; 0 when a run trains none


@dataclass
class RunEstimate:
    run: GridRun
    epochs: int
    steps_per_epoch: int
    seconds: float
    # what a resumed run no longer pays: each finished epoch's share, and what comes before
    # epoch 1 (word2vec vectors, which it keeps beside it, and a masked-LM phase)
    epoch_seconds: float = 0.0
    before_first_epoch: float = 0.0

    def seconds_left(self, finished_epochs: int) -> float:
        """Of a run that resumes after ``finished_epochs`` epochs: its epochs left, its test
        pass and start-up (the whole run for 0)."""
        if finished_epochs <= 0:
            return self.seconds
        done = self.before_first_epoch + min(finished_epochs, self.epochs) * self.epoch_seconds
        return max(0.0, self.seconds - done)


@dataclass
class GridEstimate:
    runs: list[RunEstimate]
    jobs: int
    source: str  # where the per-step figures come from, for the user
    notes: list[str] = field(default_factory=list)
    # what the estimate leaves out, so it is too low (a model without a timing figure, say)
    unpriced: list[str] = field(default_factory=list)

    @property
    def total_seconds(self) -> float:
        return sum(r.seconds for r in self.runs)

    @property
    def wall_seconds(self) -> float:
        """Total work spread over the workers, but never below the longest single run."""
        if not self.runs:
            return 0.0
        return max(self.total_seconds / max(1, self.jobs), max(r.seconds for r in self.runs))

    @property
    def total_steps(self) -> int:
        return sum(r.epochs * r.steps_per_epoch for r in self.runs)


def family(model: str) -> str:
    """The backbone a model's cost is dominated by (CEM adds no parameters, and a CEM model's
    like-for-like baseline is its backbone)."""
    from mhch.catalog import get_spec, model_names

    try:
        spec = get_spec(model)
    except KeyError:  # an unknown model has no timing figure of its own
        return model
    if spec.backbone is not None and spec.is_cem:
        return spec.backbone
    for name in model_names():
        other = get_spec(name)
        if other.like_for_like == model and other.backbone is not None:
            return other.backbone
    return model


def _cost_key(config: RunConfig) -> str:
    params = {k: v for k, v in config.model_params.items() if k not in ("eta_c", "eta_s")}
    # extra_train changes a masked-LM model's pretraining corpus, so its cost
    return f"{config.model}|{config.data}|{sorted(params.items())!r}|{config.batch_size}|{config.extra_train}"


def _loose_key(config: RunConfig) -> str:
    """:func:`_cost_key` without the model parameters (a causal mode costs about its faithful one)."""
    return f"{config.model}|{config.data}|{config.batch_size}|{config.extra_train}"


@dataclass(frozen=True)
class MeasuredCost:
    """What complete runs of one setting cost, how many they were and where they ran."""

    cost: UnitCost
    runs: int
    machine: str  # "on this CPU", "on another CPU (...)" or "on a CPU they did not record"


Sample = tuple[tuple[float, float, int], str | None]  # (_measured of one run, the CPU it started on)


@dataclass(frozen=True)
class MeasuredCosts:
    """The complete runs' measurements, by :func:`_cost_key` and by :func:`_loose_key`, and the
    CPU of this machine (None: unknown, every run counts)."""

    exact: dict[str, list[Sample]]
    loose: dict[str, list[Sample]]
    cpu: str | None = None

    def lookup(self, config: RunConfig) -> tuple[MeasuredCost, bool] | None:
        """(what runs measured, exact setting?) for a resolved config, or None. Runs that started
        on this CPU come first, of this setting and then of a close one (CPUs differ more than
        settings that share a model, data, batch and extra data), then runs anywhere."""
        keyed = (
            (self.exact.get(_cost_key(config), []), True),
            (self.loose.get(_loose_key(config), []), False),
        )
        if self.cpu is not None:
            for samples, exact in keyed:
                here = [s for s in samples if s[1] == self.cpu]
                if here:
                    return _summarise(here, "on this CPU"), exact
        for samples, exact in keyed:
            if samples:
                return _summarise(samples, _where([c for _, c in samples], self.cpu)), exact
        return None


def _summarise(samples: list[Sample], machine: str) -> MeasuredCost:
    values = [m for m, _ in samples]
    step = statistics.median(v[0] for v in values)
    mlm = statistics.median(v[1] for v in values)
    passes = max(v[2] for v in values)
    # validation is inside the epochs' time; the test pass is left to STARTUP_SECONDS
    return MeasuredCost(
        UnitCost(step, 0.0, pretraining_seconds=mlm, pretraining_steps=passes), len(values), machine
    )


def _where(cpus: list[str | None], cpu: str | None) -> str:
    """Where runs that did not start on ``cpu`` (this machine's, if known) started."""
    known = sorted({c for c in cpus if c is not None})
    if not known:
        return "on a CPU they did not record"
    some = "; some did not record theirs" if None in cpus else ""
    if cpu is None:  # the caller did not say which CPU this is
        return f"on {', '.join(known)}{some}"
    return f"on another CPU ({', '.join(known)}{some})"


def _measured(lines: list[dict]) -> tuple[float, float, int] | None:
    """(seconds per training step, masked-LM seconds, masked-LM passes) of one run's epochs.jsonl."""
    per_step = [line["seconds"] / line["steps"] for line in lines if "epoch" in line and line.get("steps")]
    if not per_step:
        return None
    mlm = [line["seconds"] for line in lines if "mlm_epoch" in line]
    return statistics.median(per_step), sum(mlm), len(mlm)


def _run_cpu(run_dir: Path) -> str | None:
    """The CPU a run started on (meta.json ``environment.cpu``; runs before it was recorded: None)."""
    try:
        meta = json.loads((run_dir / "meta.json").read_text(encoding="utf-8"))
        cpu = meta["environment"]["cpu"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return cpu if isinstance(cpu, str) and cpu else None


def measured_costs(runs_dir: Path, cpu: str | None = None) -> MeasuredCosts:
    """What the complete runs under ``runs_dir`` (``OUT/runs``) measured, per setting: each run's
    median seconds per training step (an epoch's wall time, validation included, over its steps),
    its masked-LM phase and the CPU it started on. :meth:`MeasuredCosts.lookup` takes the median
    over runs, preferring those that started on ``cpu`` (this machine's,
    :func:`mhch.training.rundir.cpu_model`). Unreadable records are skipped."""
    exact: dict[str, list[Sample]] = {}
    loose: dict[str, list[Sample]] = {}
    for run in sorted(runs_dir.glob("*/metrics.json")) if runs_dir.is_dir() else []:
        try:
            config = RunConfig.model_validate_json((run.parent / "config.json").read_text()).resolved()
            with (run.parent / "epochs.jsonl").open() as lines:
                measured = _measured([json.loads(line) for line in lines if line.strip()])
        except (OSError, ValueError):
            continue
        if measured is not None:
            sample = (measured, _run_cpu(run.parent))
            exact.setdefault(_cost_key(config), []).append(sample)
            loose.setdefault(_loose_key(config), []).append(sample)
    return MeasuredCosts(exact=exact, loose=loose, cpu=cpu)


def table_cost(config: RunConfig) -> UnitCost | None:
    seconds, batch = STEP_SECONDS.get(family(config.model), (None, None))
    if seconds is None or batch is None:
        return None
    step = seconds * (config.batch_size or batch) / batch
    return UnitCost(
        step_seconds=step, eval_dialogue_seconds=EVAL_FRACTION * step / (config.batch_size or batch)
    )


def calibrate(
    config: RunConfig, steps: int = CALIBRATION_STEPS, prepared: PreparedCache | None = None
) -> tuple[UnitCost, SplitSizes]:
    """Time ``steps`` real training steps (after one warm-up step) and the evaluation of a
    few validation dialogues, in this process with one torch thread (CPU time)."""
    import torch

    from mhch.catalog import build_model
    from mhch.data.batching import iterate_batches
    from mhch.evaluation.evaluate import evaluate
    from mhch.training.data import PreparedCache

    config = config.resolved()
    prepared = prepared if prepared is not None else PreparedCache()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(config.seed)
        data = prepared.get(config)
        model, _ = build_model(config.model, config.model_params, data.data_info)
        truncation = model.truncation
        optimizer = torch.optim.Adam(model.parameters(), lr=config.lr or 1e-3)
        model.train()
        train = data.training_dialogues  # with any extra_train dialogues
        times = []
        for i, batch in enumerate(iterate_batches(train, config.batch_size or 32, truncation)):
            if i > steps:
                break
            started = time.process_time()
            loss = model.loss(model(batch), batch).total
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if i > 0:  # the first step pays one-off allocation costs
                times.append(time.process_time() - started)
        sample = list(data.split.validation)[:16]
        started = time.process_time()
        evaluate(model, sample, truncation, config.threshold)
        eval_seconds = (time.process_time() - started) / max(1, len(sample))
        pretraining = _calibrate_pretraining(model, data.pretraining_dialogues, truncation.max_tokens, steps)
    finally:
        torch.set_num_threads(threads)
    step = sum(times) / len(times) if times else 0.0
    return UnitCost(step, eval_seconds, *pretraining), _sizes(config, data, {})


def _calibrate_pretraining(
    model: object, dialogues: Sequence[Dialogue], max_tokens: int | None, steps: int
) -> tuple[float, int]:
    """(seconds, steps) of a masked-LM model's MLM phase: ``steps`` timed MLM steps (after one
    warm-up) at its MLM batch size, times its passes x steps per pass; (0, 0) for other models."""
    import torch

    from mhch.models.base import is_masked_lm
    from mhch.training.pretraining import mlm_corpus, pad_rows

    if not is_masked_lm(model):
        return 0.0, 0
    settings = model.masked_lm_settings()
    corpus = mlm_corpus(dialogues, max_tokens)
    if settings.epochs == 0 or not corpus:
        return 0.0, 0
    per_pass = math.ceil(len(corpus) / settings.batch_size)
    if settings.max_steps_per_epoch is not None:
        per_pass = min(per_pass, settings.max_steps_per_epoch)
    assert isinstance(model, torch.nn.Module)
    optimizer = torch.optim.Adam(model.parameters(), lr=settings.lr)
    generator = torch.Generator().manual_seed(0)
    times = []
    for i in range(min(steps + 1, per_pass)):
        ids, lengths = pad_rows(corpus[i * settings.batch_size : (i + 1) * settings.batch_size])
        started = time.process_time()
        loss = model.masked_lm_loss(ids, lengths, generator)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if i > 0 or per_pass == 1:
            times.append(time.process_time() - started)
    total_steps = settings.epochs * per_pass
    return total_steps * sum(times) / len(times), total_steps


def split_sizes(config: RunConfig) -> SplitSizes:
    from mhch.training.data import prepare_data

    return _sizes(config, prepare_data(config), {})


def vectors_key(config: RunConfig) -> tuple[object, ...]:
    """What decides a run's own word2vec corpus and passes, besides its split."""
    from mhch.training.word_vectors import model_embedding_dim

    has_table = model_embedding_dim(config.model, config.model_params) is not None
    return (has_table, config.word_vectors, config.word2vec_extra_text, config.word2vec_epochs)


def _sizes(config: RunConfig, data: PreparedData, token_passes: dict[tuple[object, ...], int]) -> SplitSizes:
    """The run's split sizes and word2vec work; ``token_passes`` caches the latter by split and
    :func:`vectors_key` (reading the extra text costs seconds)."""
    from mhch.training.data import split_key
    from mhch.training.word_vectors import plan_word_vectors

    key = (split_key(config), vectors_key(config))
    if key not in token_passes:
        plan = plan_word_vectors(config, data)
        token_passes[key] = 0 if plan.params is None else plan.params.epochs * plan.corpus_tokens(data)
    split = data.split
    return SplitSizes(len(data.training_dialogues), len(split.validation), len(split.test), token_passes[key])


def run_seconds(config: RunConfig, cost: UnitCost, sizes: SplitSizes) -> tuple[int, int, float]:
    """(epochs, steps per epoch, seconds) of one run."""
    epochs, steps, seconds, _per_epoch, _before = _run_parts(config, cost, sizes)
    return epochs, steps, seconds


def _run_parts(config: RunConfig, cost: UnitCost, sizes: SplitSizes) -> tuple[int, int, float, float, float]:
    """(epochs, steps per epoch, seconds, seconds per epoch, seconds before epoch 1) of one run."""
    config = config.resolved()
    epochs = int(config.epochs or 1)
    steps = math.ceil(sizes.train / int(config.batch_size or 1))
    if config.max_steps_per_epoch is not None:
        steps = min(steps, config.max_steps_per_epoch)
    per_epoch = steps * cost.step_seconds + sizes.validation * cost.eval_dialogue_seconds
    before = cost.pretraining_seconds + sizes.word2vec_token_passes / WORD2VEC_TOKENS_PER_SECOND
    seconds = epochs * per_epoch + sizes.test * cost.eval_dialogue_seconds + STARTUP_SECONDS + before
    return epochs, steps, seconds, per_epoch, before


def _has_pretraining(model: str) -> bool:
    from mhch.catalog import get_spec

    try:
        return bool(get_spec(model).masked_lm)
    except KeyError:
        return False


def estimate_grid(
    runs: Sequence[GridRun],
    jobs: int,
    *,
    calibrated: bool = True,
    measured: MeasuredCosts | None = None,
    prepared: PreparedCache | None = None,
) -> GridEstimate:
    """Cost of ``runs`` (pass only the runs still to do) on ``jobs`` workers; ``measured``
    (:func:`measured_costs`) wins over calibration and the table where it has the setting.
    ``prepared`` shares the prepared splits with the caller (the grid's preflight)."""
    from mhch.training.data import PreparedCache, split_key

    prepared = prepared if prepared is not None else PreparedCache()
    costs: dict[str, UnitCost] = {}
    sizes: dict[tuple[object, ...], SplitSizes] = {}
    token_passes: dict[tuple[object, ...], int] = {}
    notes: list[str] = []
    unpriced: list[str] = []
    word2vec_noted: set[tuple[object, ...]] = set()
    out: list[RunEstimate] = []
    from_runs = otherwise = 0  # settings priced by complete runs / by calibration or the table
    for run in runs:
        config = run.config.resolved()
        size_key = (split_key(config), vectors_key(config))
        key = _cost_key(config)
        hit = None if measured is None or key in costs else measured.lookup(config)
        if hit is not None:
            found, exact = hit
            costs[key] = found.cost
            from_runs += 1
            mlm = (
                f", masked-LM phase {format_duration(found.cost.pretraining_seconds)}"
                if found.cost.pretraining_steps
                else ""
            )
            elsewhere = "" if found.machine == "on this CPU" else "; this machine may be faster or slower"
            # not "this setting": labels, vectors and epochs do not change a step's cost, so are not keyed
            alike = (
                "the same model, params, data, batch and extra data"
                if exact
                else "the same model, data, batch and extra data"
            )
            notes.append(
                f"{config.model} on {config.data}: measured on {found.runs} complete run(s) of {alike} that "
                f"started {found.machine} ({found.cost.step_seconds:.2f} s per step{mlm}{elsewhere})"
            )
        if key not in costs:
            otherwise += 1
            if calibrated:
                costs[key], sizes[size_key] = calibrate(config, prepared=prepared)
            else:
                cost = table_cost(config)
                if cost is None:
                    notes.append(f"no timing figure for model {config.model!r}; counted as 0 s per step")
                    unpriced.append(f"{config.model} (no timing figure)")
                    cost = UnitCost(0.0, 0.0)
                elif _has_pretraining(config.model):
                    notes.append(
                        f"{config.model}: its masked-LM pretraining is not counted (calibrate to count it)"
                    )
                    unpriced.append(f"{config.model} (masked-LM pretraining)")
                costs[key] = cost
            if costs[key].pretraining_steps and hit is None:
                notes.append(
                    f"{config.model}{' with ' + config.extra_train if config.extra_train else ''}: "
                    f"includes a masked-LM phase of {costs[key].pretraining_steps} steps, about "
                    f"{format_duration(costs[key].pretraining_seconds)} per run"
                )
        if size_key not in sizes:
            sizes[size_key] = _sizes(config, prepared.get(config), token_passes)
        passes = sizes[size_key].word2vec_token_passes
        if (config.model, config.data) not in word2vec_noted and passes:
            word2vec_noted.add((config.model, config.data))
            notes.append(
                f"{config.model} on {config.data}: trains its own word2vec ({passes:,} token-passes on fold "
                f"{config.fold}), about {format_duration(passes / WORD2VEC_TOKENS_PER_SECOND)} per run"
            )
        epochs, steps, seconds, per_epoch, before = _run_parts(config, costs[key], sizes[size_key])
        out.append(RunEstimate(run, epochs, steps, seconds, per_epoch, before))
    source = (
        f"calibrated: {CALIBRATION_STEPS} timed training steps and 16 evaluated dialogues per model setting, "
        "on this machine with one torch thread, in CPU time"
        if calibrated
        else "table: seconds per step measured once per model family at the default dimensions "
        "(rough; too high for smaller dimensions)"
    )
    if from_runs:
        measured_note = (
            f"measured by complete runs in the output directory for {from_runs} setting(s) (their "
            "wall time, so the load they ran under)"
        )
        source = f"{measured_note}; {source} for the others" if otherwise else measured_note
    return GridEstimate(runs=out, jobs=jobs, source=source, notes=notes, unpriced=sorted(set(unpriced)))
