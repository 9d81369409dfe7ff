"""Packed vs padded utterance encoding: what skipping the padding saves, on real data.

DAMI and RSSN skip padding in the utterance BiLSTM (packed sequences at inference, length
buckets in training; see mhch.models.encoders); mhch.models.reference keeps the originals'
computation (every dialogue padded to all utterance slots, every utterance to the full token
width, the encoder run over all B x slots rows) as ``PaddedDAMI`` / ``PaddedRSSN``. This script
times, in one run and for the same weights and seed:

* one training epoch (forward + loss + backward + Adam step) over the training part of fold 0
  of the public-subset protocol (clothing for DAMI, makeup2 for RSSN), with the model's
  documented batch size, learning rate and weight decay (its TrainingDefaults) and the model's
  own truncation (``model.truncation``);
* inference (eval mode, no grad) over the test fold, at the same batch size;

and checks that packed and padded give the same eval outputs: the max abs difference over the
test fold in float32 (rounding: the two paths sum in different orders), and on the first
CHECK_DIALOGUES test dialogues in float64, where rounding vanishes and a real difference would not.

Usage:
    python benchmarks/bench_packed.py [--data-dir DIR] [--models dami rssn] [--repeats N]
        [--threads N] [--max-batches N] [--seed N] [--json OUT]

``--data-dir`` defaults to $MHCH_DATA_DIR, else ~/.cache/mhch/data; a dataset missing there is
replaced by synthetic dialogues (mhch.data.synth, n=1000, seed 0), and the output says so.
``--max-batches N`` caps the training epoch at N batches (default: the full epoch); the test
fold is always run in full. Batches are collated before the clock starts (collation is the same
for both variants), so the times are model compute only. With ``--repeats N`` each timing is
taken N times, packed and padded alternating which goes first, and the median is reported.
Before the clock, each variant runs one untimed step on WARMUP_DIALOGUES dialogues (allocator).
The script exits with status 1 if the two variants' outputs differ.
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from rich.console import Console
from rich.table import Table

from mhch.atomic import write_json_atomic
from mhch.catalog import DataInfo, ModelSpec, get_spec
from mhch.data.batching import Batch, Truncation, collate
from mhch.data.registry import LoadedDataset, MissingDataError, load_dataset, resolve_data_dir
from mhch.data.splits import Split, make_split
from mhch.models.base import MHCHModel, ModelOutput
from mhch.models.reference import padded_twin
from mhch.training.data import build_data_info
from mhch.training.trainer import epoch_order

DATASET_OF_MODEL = {"dami": "clothing", "rssn": "makeup2"}
SYNTH_N, SYNTH_SEED = 1000, 0
FOLD, N_FOLDS = 0, 5
FLOAT32_TOLERANCE = 1e-4  # rounding only: peaked softmaxes near 1 differ by ~1e-5 (RSSN pooling)
FLOAT64_TOLERANCE = 1e-9  # the same computation in float64 agrees to ~1e-14
CHECK_DIALOGUES = 8  # test dialogues of the float64 check (its padded run is the slow one)
WARMUP_DIALOGUES = 16


@dataclass
class BenchData:
    """One model's training and test batches, collated once, and where they came from."""

    dataset: str
    source: str  # "real" or "synthetic (...)"
    train_batches: list[Batch]
    test_batches: list[Batch]
    warmup_batch: Batch
    check_batch: Batch
    n_train: int
    n_test: int
    train_batches_full: int


@dataclass
class ModelResult:
    model: str
    dataset: str
    source: str
    mode: str
    batch_size: int
    truncation: tuple[int | None, int | None]
    n_train_dialogues: int
    n_test_dialogues: int
    train_batches: int
    train_batches_full: int
    test_batches: int
    real_tokens_train: int
    padded_token_slots_train: int
    parameters: int
    # phase ("train" / "inference") -> variant ("packed" / "padded") -> seconds per repeat
    wall_s: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    cpu_s: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    train_loss: dict[str, float] = field(default_factory=dict)
    eval_max_abs_diff: float = float("nan")  # float32, whole test fold
    eval_max_abs_diff_float64: float = float("nan")  # float64, first CHECK_DIALOGUES test dialogues

    @property
    def outputs_agree(self) -> bool:
        return (
            self.eval_max_abs_diff <= FLOAT32_TOLERANCE
            and self.eval_max_abs_diff_float64 <= FLOAT64_TOLERANCE
        )

    def median(self, phase: str, variant: str, clock: str = "wall") -> float:
        times = self.wall_s if clock == "wall" else self.cpu_s
        return statistics.median(times[phase][variant])

    def ratio(self, phase: str, clock: str = "wall") -> float:
        return self.median(phase, "padded", clock) / self.median(phase, "packed", clock)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data-dir", type=Path, default=None, help="datasets (default $MHCH_DATA_DIR)")
    parser.add_argument("--models", nargs="+", choices=sorted(DATASET_OF_MODEL), default=["dami", "rssn"])
    parser.add_argument("--repeats", type=int, default=1, help="timings per variant (median reported)")
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    parser.add_argument("--max-batches", type=int, default=None, help="cap the training epoch")
    parser.add_argument("--seed", type=int, default=0, help="weights, dropout and epoch order")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    parser.add_argument(
        "--layout",
        default="bucketed",
        help="the packed model's encoder_training_layout (default bucketed: the figures in "
        "docs/benchmarks.md; benchmarks/bench_train.py compares the layouts)",
    )
    args = parser.parse_args(argv)
    for name in ("repeats", "threads", "max_batches"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1, got {value}")
    return args


def load_or_synthesise(name: str, data_dir: Path, console: Console) -> tuple[LoadedDataset, str]:
    try:
        return load_dataset(name, data_dir=data_dir), "real"
    except MissingDataError as err:
        from mhch.data.synth import generate_dialogues

        source = f"synthetic (mhch.data.synth n={SYNTH_N} seed={SYNTH_SEED}; {name} missing)"
        console.print(f"[yellow]{err}[/]\n[yellow]-> falling back to {source}[/]")
        dialogues = generate_dialogues(n=SYNTH_N, seed=SYNTH_SEED)
        vocab = 1 + max((max(u.token_ids) for d in dialogues for u in d.utterances if u.token_ids), default=1)
        synth = LoadedDataset(
            name="synth",
            format="synth",
            parts={"all": dialogues},
            embeddings=None,
            vocab_size=vocab,
            fingerprint="",
            files=[],
            has_handoff_labels=True,
        )
        return synth, source


def prepare(model_name: str, data_dir: Path, console: Console) -> tuple[LoadedDataset, str, Split, DataInfo]:
    """The model's dataset (or its synthetic stand-in), fold FOLD of the split, and its DataInfo."""
    dataset, source = load_or_synthesise(DATASET_OF_MODEL[model_name], data_dir, console)
    split = make_split(dataset, fold=FOLD, n_folds=N_FOLDS)
    info = build_data_info(
        [*split.train, *split.validation, *split.test], dataset.vocab_size, dataset.embeddings
    )
    return dataset, source, split, info


def collate_batches(
    dataset: LoadedDataset,
    source: str,
    split: Split,
    spec: ModelSpec,
    truncation: Truncation,
    args: argparse.Namespace,
) -> BenchData:
    """The trainer's first-epoch batches and the test batches, collated with the model's truncation."""
    size = spec.training.batch_size
    order = epoch_order(len(split.train), args.seed, 1)  # the trainer's first epoch
    starts = list(range(0, len(order), size))
    full = len(starts)
    if args.max_batches is not None:
        starts = starts[: args.max_batches]
    train = [collate([split.train[i] for i in order[s : s + size]], truncation) for s in starts]
    test = [collate(split.test[s : s + size], truncation) for s in range(0, len(split.test), size)]
    return BenchData(
        dataset=dataset.name,
        source=source,
        train_batches=train,
        test_batches=test,
        warmup_batch=collate(split.train[:WARMUP_DIALOGUES], truncation),
        check_batch=collate(split.test[:CHECK_DIALOGUES], truncation),
        n_train=sum(b.batch_size for b in train),
        n_test=len(split.test),
        train_batches_full=full,
    )


def build_pair(
    spec: ModelSpec, info: DataInfo, seed: int, layout: str = "bucketed"
) -> tuple[MHCHModel, MHCHModel, dict[str, torch.Tensor]]:
    """The production model from the registry's builder (training with ``layout``) and its
    padded reference twin (mhch.models.reference) with the same weights."""
    config = spec.config_cls(encoder_training_layout=layout)
    torch.manual_seed(seed)
    packed = spec.build(config, info)
    padded = padded_twin(packed)
    initial = {k: v.detach().clone() for k, v in packed.state_dict().items()}
    return packed, padded, initial


@dataclass
class Stopwatch:
    """Wall seconds and this process's CPU seconds (all threads) since start."""

    wall: float = field(default_factory=time.perf_counter)
    cpu: float = field(default_factory=time.process_time)

    def read(self) -> tuple[float, float]:
        return time.perf_counter() - self.wall, time.process_time() - self.cpu


def train_epoch(
    model: MHCHModel, initial: dict[str, torch.Tensor], batches: list[Batch], lr: float, wd: float, seed: int
) -> tuple[tuple[float, float], float]:
    """(wall, CPU) seconds for one epoch from the initial weights, and the mean training loss."""
    model.load_state_dict(initial)
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=wd)
    torch.manual_seed(seed)  # same dropout stream for each run of this variant
    total = 0.0
    clock = Stopwatch()
    for batch in batches:
        loss = model.loss(model(batch), batch).total
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        total += float(loss.detach())
    return clock.read(), total / len(batches)


def infer(
    model: MHCHModel, initial: dict[str, torch.Tensor], batches: list[Batch]
) -> tuple[tuple[float, float], list[ModelOutput]]:
    model.load_state_dict(initial)
    model.eval()
    outputs: list[ModelOutput] = []
    clock = Stopwatch()
    with torch.no_grad():
        for batch in batches:
            outputs.append(model(batch))
    return clock.read(), outputs


def max_abs_diff(a: list[ModelOutput], b: list[ModelOutput], batches: list[Batch]) -> float:
    """Largest difference over every output the model gives, on real utterances only."""
    worst = 0.0
    for oa, ob, batch in zip(a, b, batches, strict=True):
        pairs = [(oa.handoff_probs[batch.mask], ob.handoff_probs[batch.mask])]
        for name in ("sentiment_probs", "pooling_weights"):
            x, y = getattr(oa, name), getattr(ob, name)
            if (x is None) != (y is None):
                raise RuntimeError(f"{name} is None in one variant only")
            if x is not None:
                pairs.append((x[batch.mask], y[batch.mask]))
        if oa.satisfaction_probs is not None and ob.satisfaction_probs is not None:
            pairs.append((oa.satisfaction_probs, ob.satisfaction_probs))
        for x, y in pairs:
            worst = max(worst, float((x - y).abs().max()))
    return worst


def float64_diff(
    packed: MHCHModel, padded: MHCHModel, initial: dict[str, torch.Tensor], batch: Batch
) -> float:
    """Packed vs padded eval outputs with every weight in float64: what remains is not rounding."""
    weights = {k: v.double() if v.is_floating_point() else v for k, v in initial.items()}
    twins = [copy.deepcopy(m).double() for m in (packed, padded)]
    (_, a), (_, b) = (infer(m, weights, [batch]) for m in twins)
    return max_abs_diff(a, b, [batch])


def count_tokens(batches: list[Batch], model: MHCHModel) -> tuple[int, int]:
    """Real tokens, and the token slots the padded path runs the encoder over."""
    slots, width = model.config.slots, model.config.token_slots
    real = sum(int(b.token_lengths.sum()) for b in batches)
    return real, sum(b.batch_size * slots * width for b in batches)


def alternating(variants: dict[str, MHCHModel], repeat: int) -> list[tuple[str, MHCHModel]]:
    items = list(variants.items())
    return items if repeat % 2 == 0 else items[::-1]


def bench_model(
    model_name: str,
    data_dir: Path,
    args: argparse.Namespace,
    console: Console,
    progress: Callable[[str], None],
) -> ModelResult:
    spec = get_spec(model_name)
    dataset, source, split, info = prepare(model_name, data_dir, console)
    packed, padded, initial = build_pair(spec, info, args.seed, args.layout)
    truncation = packed.truncation
    data = collate_batches(dataset, source, split, spec, truncation, args)
    variants = {"packed": packed, "padded": padded}
    defaults = spec.training
    real, slotted = count_tokens(data.train_batches, packed)
    result = ModelResult(
        model=model_name,
        dataset=data.dataset,
        source=data.source,
        mode=str(packed.config.mode),
        batch_size=defaults.batch_size,
        truncation=(truncation.max_utterances, truncation.max_tokens),
        n_train_dialogues=data.n_train,
        n_test_dialogues=data.n_test,
        train_batches=len(data.train_batches),
        train_batches_full=data.train_batches_full,
        test_batches=len(data.test_batches),
        real_tokens_train=real,
        padded_token_slots_train=slotted,
        parameters=sum(p.numel() for p in packed.parameters()),
        wall_s={phase: {"packed": [], "padded": []} for phase in ("train", "inference")},
        cpu_s={phase: {"packed": [], "padded": []} for phase in ("train", "inference")},
    )
    for model in variants.values():
        train_epoch(model, initial, [data.warmup_batch], defaults.lr, defaults.weight_decay, args.seed)
        infer(model, initial, [data.warmup_batch])

    eval_outputs: dict[str, list[ModelOutput]] = {}
    for repeat in range(args.repeats):
        for variant, model in alternating(variants, repeat):
            progress(f"{model_name} {variant} train epoch, repeat {repeat + 1}/{args.repeats}")
            (wall, cpu), loss = train_epoch(
                model, initial, data.train_batches, defaults.lr, defaults.weight_decay, args.seed
            )
            result.wall_s["train"][variant].append(wall)
            result.cpu_s["train"][variant].append(cpu)
            result.train_loss[variant] = loss
            progress(f"{model_name} {variant} inference, repeat {repeat + 1}/{args.repeats}")
            (wall, cpu), outputs = infer(model, initial, data.test_batches)
            result.wall_s["inference"][variant].append(wall)
            result.cpu_s["inference"][variant].append(cpu)
            eval_outputs[variant] = outputs
    result.eval_max_abs_diff = max_abs_diff(eval_outputs["packed"], eval_outputs["padded"], data.test_batches)
    progress(f"{model_name} float64 check on {data.check_batch.batch_size} test dialogues")
    result.eval_max_abs_diff_float64 = float64_diff(packed, padded, initial, data.check_batch)
    return result


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(threads: int) -> dict[str, Any]:
    return {
        "torch": torch.__version__,
        "python": platform.python_version(),
        "threads": threads,
        "cpu": cpu_name(),
        "logical_cpus": os.cpu_count(),
        "platform": platform.platform(),
    }


def load_average() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # not available on this platform
        return []


def peak_rss_gib() -> float:
    """The process's peak resident memory (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def results_table(results: list[ModelResult]) -> Table:
    table = Table(
        title="packed vs padded utterance encoding (seconds, median of repeats)",
        caption=(
            "wall and CPU seconds (CPU = this process, all threads); ratio = padded / packed; "
            "batches = timed / in the full epoch"
        ),
    )
    columns = ("model", "data", "phase", "batches", "packed s", "padded s", "ratio")
    for column in (*columns, "packed CPU s", "padded CPU s", "CPU ratio"):
        table.add_column(column, justify="left" if column in ("model", "data", "phase") else "right")
    for r in results:
        data = r.dataset if r.source == "real" else f"{r.dataset} (synthetic)"
        train_batches = f"{r.train_batches}/{r.train_batches_full}"
        phases = (("train epoch", "train", train_batches), ("inference", "inference", str(r.test_batches)))
        for label, phase, batches in phases:
            table.add_row(
                r.model,
                data,
                label,
                batches,
                f"{r.median(phase, 'packed'):.2f}",
                f"{r.median(phase, 'padded'):.2f}",
                f"{r.ratio(phase):.2f}x",
                f"{r.median(phase, 'packed', 'cpu'):.2f}",
                f"{r.median(phase, 'padded', 'cpu'):.2f}",
                f"{r.ratio(phase, 'cpu'):.2f}x",
            )
    return table


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    console = Console()
    data_dir = resolve_data_dir(args.data_dir)
    machine = machine_info(torch.get_num_threads())
    load_start = load_average()
    console.print(
        f"torch {machine['torch']}, {machine['threads']} threads, CPU {machine['cpu']} "
        f"({machine['logical_cpus']} logical), python {machine['python']}"
    )
    console.print(f"data dir {data_dir}; load average (1/5/15 min) at start: {load_start}")
    cpus = machine["logical_cpus"] or 1
    if load_start and load_start[0] >= cpus:
        # Other processes already fill the CPUs: every time is inflated, and threads that wait on
        # each other (threads > 1) slow the many-small-ops packed path most.
        console.print(
            f"[yellow]warning: load {load_start[0]} on {cpus} CPUs; timings will be inflated and noisy"
            f"{'' if args.threads == 1 else ', --threads 1 suffers least'}[/]"
        )

    def progress(message: str) -> None:
        console.print(f"[dim]{time.strftime('%H:%M:%S')} {message}[/]")

    wall = time.perf_counter()
    results = [bench_model(name, data_dir, args, console, progress) for name in args.models]
    load_end = load_average()

    console.print(results_table(results))
    failed = False
    for r in results:
        failed |= not r.outputs_agree
        verdict = (
            "[green]same[/]"
            if r.outputs_agree
            else f"[red]DIFFERENT (tolerances {FLOAT32_TOLERANCE:g} / {FLOAT64_TOLERANCE:g})[/]"
        )
        console.print(
            f"{r.model}: eval outputs packed vs padded, max abs diff {r.eval_max_abs_diff:.3g} (float32, "
            f"{r.n_test_dialogues} test dialogues), {r.eval_max_abs_diff_float64:.3g} (float64, first "
            f"{min(CHECK_DIALOGUES, r.n_test_dialogues)}) -> {verdict}; "
            f"train {r.n_train_dialogues} dialogues, test {r.n_test_dialogues}; mode {r.mode}; "
            f"batch {r.batch_size}; truncation {r.truncation}; "
            f"real tokens {r.real_tokens_train} of {r.padded_token_slots_train} padded token slots "
            f"({100 * r.real_tokens_train / r.padded_token_slots_train:.1f}%) in the epoch"
        )
    console.print(
        f"load average (1/5/15 min) at end: {load_end}; total wall {time.perf_counter() - wall:.1f} s; "
        f"repeats {args.repeats}; peak resident memory {peak_rss_gib():.1f} GiB"
    )
    if args.json is not None:
        payload = {
            "command": " ".join(
                ["python", Path(sys.argv[0]).as_posix(), *(sys.argv[1:] if argv is None else argv)]
            ),
            "machine": machine,
            "load_average_start": load_start,
            "load_average_end": load_end,
            "peak_rss_gib": peak_rss_gib(),
            "data_dir": str(data_dir),
            "repeats": args.repeats,
            "max_batches": args.max_batches,
            "seed": args.seed,
            "results": [
                {
                    **r.__dict__,
                    "median_s": {
                        clock: {
                            phase: {v: r.median(phase, v, clock) for v in ("packed", "padded")}
                            for phase in ("train", "inference")
                        }
                        for clock in ("wall", "cpu")
                    },
                    "ratio_padded_over_packed": {
                        clock: {p: r.ratio(p, clock) for p in ("train", "inference")}
                        for clock in ("wall", "cpu")
                    },
                }
                for r in results
            ],
        }
        write_json_atomic(args.json, payload)
        console.print(f"wrote {args.json}")
    if failed:
        console.print("[red]packed and padded eval outputs differ: the timings compare different models[/]")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
