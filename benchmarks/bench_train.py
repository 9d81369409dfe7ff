"""Seconds per training epoch and per validation pass for each encoder training layout.

For each model (default: dami and cem-dami-c on Clothing, rssn and cem-rssn-full on Makeup2), on
fold 0 of the public-subset protocol, with ``--batch-size`` (default 32, the paper's CEM batch)
and the model's documented lr / weight decay / truncation, this script times in one process, for
each ``encoder_training_layout`` of ``--layouts`` (default: ``bucketed``, the reference the
committed results were trained with, and ``fused``, the default since issue 11):

* a training epoch as the trainer runs it: the trainer's first-epoch order (``epoch_order``),
  batches collated per step (``iterate_batches``), forward + loss + backward + Adam step;
* a validation pass as the trainer runs it (``mhch.evaluation.evaluate.evaluate`` on the
  validation part: eval mode, no_grad, batches of 64; always the packed path, so this column
  should not move between layouts);
* the word encoder alone (embedding, dropout masks, BiLSTM, word attention; forward + backward of
  its output's sum) on the first ``--encoder-batches`` training batches;

and the ratio of the first layout's seconds to each other's. Every layout starts from the same
weights and seeds the same dropout stream; repeats alternate which layout goes first.

Seconds are this process's CPU time (``time.process_time``; wall time in brackets): the machine
may be shared, and CPU time is robust to other processes except through the busy sibling
hyperthread. The load average is printed with every timing.

Counted FLOPs are the matmul FLOPs of the LSTMs (per executed step: 8·H·(D+H) forward per
direction, every step the kernel runs, bucket waste included; the fused BiLSTM's exact steps) and
of the dense layers (2·in·out per row), times 3 for forward + backward; elementwise work and the
few raw ``@`` products (word attention, similarity features) are not counted. "% of matmul" divides
them by the seconds and by the fp32 rate of a ``torch.matmul`` loop of [4096, 200] @ [200, 512]
(the word-LSTM input projection's shape) measured in the same process at its start and end (the
larger of the two), on the same thread count.

Usage:
    python benchmarks/bench_train.py [--data-dir DIR] [--models ...] [--layouts bucketed fused]
        [--batch-size 32] [--max-batches N] [--repeats N] [--threads 1] [--json OUT]
        [--profile DIR [--profile-steps N]]

``--profile DIR`` instead runs torch.profiler over ``--profile-steps`` training steps of each model
and layout and writes the key_averages tables to DIR/<model>-<layout>.txt.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from mhch.catalog import get_spec
from mhch.data.batching import Batch, Truncation, iterate_batches
from mhch.data.registry import load_dataset, resolve_data_dir
from mhch.data.schema import Dialogue
from mhch.data.splits import make_split
from mhch.evaluation.evaluate import evaluate
from mhch.models import encoders
from mhch.models.base import MHCHModel
from mhch.models.dami import DAMI
from mhch.training.data import build_data_info
from mhch.training.trainer import epoch_order

DATASET_OF_MODEL = {
    "dami": "clothing",
    "cem-dami-c": "clothing",
    "logreg": "clothing",
    "rssn": "makeup2",
    "cem-rssn-full": "makeup2",
}
FOLD, N_FOLDS = 0, 5


@dataclass
class Prepared:
    model_name: str
    dataset: str
    train: list[Dialogue]
    validation: list[Dialogue]
    truncation: Truncation
    lr: float
    weight_decay: float
    build: Callable[[str], MHCHModel]


def prepare(model_name: str, data_dir: Path) -> Prepared:
    spec = get_spec(model_name)
    dataset = load_dataset(DATASET_OF_MODEL[model_name], data_dir=data_dir)
    split = make_split(dataset, fold=FOLD, n_folds=N_FOLDS)
    info = build_data_info(
        [*split.train, *split.validation, *split.test], dataset.vocab_size, dataset.embeddings
    )

    def build(layout: str) -> MHCHModel:  # callers seed the initial weights
        if model_name == "logreg":
            return spec.build(spec.config_cls(), info)
        params: dict[str, Any] = {"encoder_training_layout": layout}
        if spec.is_cem:
            params = {"backbone": params}
        return spec.build(spec.config_cls.model_validate(params), info)

    defaults = spec.training
    return Prepared(
        model_name=model_name,
        dataset=dataset.name,
        train=list(split.train),
        validation=list(split.validation),
        truncation=build("bucketed").truncation,  # the built model's own, as the trainer's
        lr=defaults.lr,
        weight_decay=defaults.weight_decay,
        build=build,
    )


# ----------------------------------------------------------------------------- FLOP counting


class FlopCounter:
    """Matmul FLOPs (forward) of nn.LSTM and nn.Linear calls, via forward hooks, and of the fused
    BiLSTM, by wrapping the runner :meth:`PackedBiLSTM.forward_flat` looks up."""

    def __init__(self, model: torch.nn.Module) -> None:
        self.lstm = 0
        self.dense = 0
        self.handles = []
        for module in model.modules():
            if isinstance(module, torch.nn.LSTM):
                self.handles.append(module.register_forward_hook(self._lstm_hook))
            elif isinstance(module, torch.nn.Linear):
                self.handles.append(module.register_forward_hook(self._dense_hook))
        self._fused = encoders.fused_lstm_pair

        def counted(forward_rnn, backward_rnn, fw_in, bw_in, flat, buckets):  # type: ignore[no-untyped-def]
            h, d = forward_rnn.hidden_size, forward_rnn.input_size
            self.lstm += 2 * 2 * flat.n_tokens * 4 * h * (d + h)
            return self._fused(forward_rnn, backward_rnn, fw_in, bw_in, flat, buckets)

        encoders.fused_lstm_pair = counted

    def _lstm_hook(self, module: torch.nn.LSTM, inputs: Any, output: Any) -> None:
        x = inputs[0]
        if isinstance(x, torch.nn.utils.rnn.PackedSequence):
            steps = int(x.data.shape[0])  # rows x real steps
        else:
            steps = int(x.shape[0] * x.shape[1]) if x.dim() == 3 else int(x.shape[0])
        h, d = module.hidden_size, module.input_size
        self.lstm += 2 * steps * 4 * h * (d + h) * (2 if module.bidirectional else 1)

    def _dense_hook(self, module: torch.nn.Linear, inputs: Any, output: Any) -> None:
        rows = inputs[0].numel() // inputs[0].shape[-1]
        self.dense += 2 * rows * module.in_features * module.out_features

    def remove(self) -> None:
        for h in self.handles:
            h.remove()
        encoders.fused_lstm_pair = self._fused

    @property
    def total(self) -> int:
        return 3 * (self.lstm + self.dense)


def count_flops(model: torch.nn.Module, run: Callable[[], Any]) -> dict[str, int]:
    counter = FlopCounter(model)
    try:
        run()
    finally:
        counter.remove()
    return {"lstm_forward": counter.lstm, "dense_forward": counter.dense, "total": counter.total}


def matmul_rate(m: int = 4096, k: int = 200, n: int = 512, seconds: float = 1.0) -> float:
    """fp32 FLOP/s of a torch.matmul loop on this thread count (CPU time)."""
    a, b = torch.randn(m, k), torch.randn(k, n)
    for _ in range(3):
        torch.matmul(a, b)
    count, start = 0, time.process_time()
    while time.process_time() - start < seconds:
        torch.matmul(a, b)
        count += 1
    return 2 * m * k * n * count / (time.process_time() - start)


# ----------------------------------------------------------------------------- timing


@dataclass
class Seconds:
    wall: float
    cpu: float


def timed(fn: Callable[[], Any]) -> Seconds:
    start, cpu = time.perf_counter(), time.process_time()
    fn()
    return Seconds(time.perf_counter() - start, time.process_time() - cpu)


def training_batches(p: Prepared, batch_size: int, seed: int, limit: int | None) -> Iterable[Batch]:
    order = epoch_order(len(p.train), seed, 1)
    for i, batch in enumerate(iterate_batches(p.train, batch_size, p.truncation, order=order)):
        if limit is not None and i >= limit:
            return
        yield batch


def train_epoch(
    model: MHCHModel,
    initial: dict[str, torch.Tensor],
    p: Prepared,
    args: argparse.Namespace,
    limit: int | None,
) -> tuple[Seconds, float]:
    """One epoch from ``initial`` (batch building included): seconds and mean loss."""
    model.load_state_dict(initial)
    model.on_epoch_start(1)
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=p.lr, weight_decay=p.weight_decay)
    torch.manual_seed(args.seed)
    total, steps = 0.0, 0

    def run() -> None:
        nonlocal total, steps
        for batch in training_batches(p, args.batch_size, args.seed, limit):
            loss = model.loss(model(batch), batch).total
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total += float(loss.detach())
            steps += 1

    seconds = timed(run)
    return seconds, total / max(steps, 1)


def encode(model: MHCHModel, batch: Batch) -> torch.Tensor:
    """The word encoder's output for ``batch`` in the model's training layout."""
    backbone = getattr(model, "backbone", model)
    if isinstance(backbone, DAMI):
        inputs = backbone._flat_inputs(batch)
        if backbone.utterance_encoder.uses_flat_layout(batch.token_ids.device):
            return backbone._encode_flat(inputs)
        return backbone._encode(inputs)
    encoder = (
        backbone._encode_tokens_flat
        if backbone.token_encoder.uses_flat_layout(batch.token_ids.device)
        else backbone._encode_tokens
    )
    return encoder(batch.token_ids, batch.token_lengths)


# ----------------------------------------------------------------------------- results


@dataclass
class Result:
    model: str
    dataset: str
    batch_size: int
    train_steps: int
    train_dialogues: int
    validation_dialogues: int
    train_cpu_s: dict[str, list[float]] = field(default_factory=dict)
    train_wall_s: dict[str, list[float]] = field(default_factory=dict)
    val_cpu_s: dict[str, list[float]] = field(default_factory=dict)
    val_wall_s: dict[str, list[float]] = field(default_factory=dict)
    loss: dict[str, float] = field(default_factory=dict)
    flops: dict[str, dict[str, int]] = field(default_factory=dict)
    encoder: dict[str, dict[str, float]] = field(default_factory=dict)

    def median(self, table: dict[str, list[float]], layout: str) -> float:
        return statistics.median(table[layout])


def bench(name: str, args: argparse.Namespace, data_dir: Path, log: Callable[[str], None]) -> Result:
    p = prepare(name, data_dir)
    layouts = ["bucketed"] if name == "logreg" else args.layouts
    models: dict[str, MHCHModel] = {}
    for layout in layouts:
        torch.manual_seed(args.seed)  # the same initial weights for every layout
        models[layout] = p.build(layout)
    initial = {k: v.detach().clone() for k, v in models[layouts[0]].state_dict().items()}
    limit = args.max_batches
    n_steps = len(range(0, len(p.train), args.batch_size))
    n_steps = n_steps if limit is None else min(n_steps, limit)
    result = Result(
        name,
        p.dataset,
        args.batch_size,
        n_steps,
        min(len(p.train), n_steps * args.batch_size),
        len(p.validation),
    )

    if args.encoder_batches and name != "logreg":
        enc_batches = list(training_batches(p, args.batch_size, args.seed, args.encoder_batches))
        for layout, model in models.items():
            model.load_state_dict(initial)
            model.train()
            torch.manual_seed(args.seed)

            def run(model: MHCHModel = model) -> None:
                for batch in enc_batches:
                    encode(model, batch).sum().backward()

            flops = count_flops(model, run)
            best = min(timed(run).cpu for _ in range(2))
            result.encoder[layout] = {"cpu_s": best, "flops": flops["total"], "batches": len(enc_batches)}
            log(f"{name} {layout} word encoder: {best:.2f} s CPU for {len(enc_batches)} batches")

    for layout, model in models.items():  # FLOPs, and the warm-up
        log(f"{name} {layout}: counting FLOPs / warm-up")
        result.flops[layout] = count_flops(
            model, lambda model=model: train_epoch(model, initial, p, args, limit)
        )
    for repeat in range(args.repeats):
        order = list(models.items())
        if repeat % 2:
            order.reverse()
        for layout, model in order:
            seconds, loss = train_epoch(model, initial, p, args, limit)
            result.loss[layout] = loss
            val = timed(lambda model=model: evaluate(model, p.validation, p.truncation, 0.5))
            result.train_cpu_s.setdefault(layout, []).append(seconds.cpu)
            result.train_wall_s.setdefault(layout, []).append(seconds.wall)
            result.val_cpu_s.setdefault(layout, []).append(val.cpu)
            result.val_wall_s.setdefault(layout, []).append(val.wall)
            log(
                f"{name} {layout} repeat {repeat + 1}: "
                f"train {seconds.cpu:.2f} s CPU ({seconds.wall:.2f} wall), "
                f"validation {val.cpu:.2f} s CPU ({val.wall:.2f} wall), mean loss {loss:.6f}, load {load()}"
            )
    return result


def profile(names: Sequence[str], args: argparse.Namespace, data_dir: Path, out: Path) -> None:
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    out.mkdir(parents=True, exist_ok=True)
    for name in names:
        p = prepare(name, data_dir)
        for layout in ["bucketed"] if name == "logreg" else args.layouts:
            torch.manual_seed(args.seed)
            model = p.build(layout)
            initial = {k: v.detach().clone() for k, v in model.state_dict().items()}
            train_epoch(model, initial, p, args, args.profile_steps)  # warm-up
            with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
                seconds, _ = train_epoch(model, initial, p, args, args.profile_steps)
            table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25)
            header = (
                f"{name} on {p.dataset} fold {FOLD}, layout {layout}: {args.profile_steps} training steps, "
                f"batch {args.batch_size}, {torch.get_num_threads()} thread(s); {seconds.cpu:.2f} s CPU "
                f"({seconds.wall:.2f} wall) under the profiler; torch {torch.__version__}; load {load()}\n"
            )
            (out / f"{name}-{layout}.txt").write_text(header + table + "\n")
            print(header + table)


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def report(results: list[Result], rate: float) -> list[dict[str, Any]]:
    print("\nseconds: this process's CPU time (wall in brackets), median of repeats")
    print(
        f"{'model':14} {'layout':9} {'steps':>5} {'train s':>16} {'val s':>14} {'GFLOP':>7} "
        f"{'% matmul':>8} {'mean loss':>10}"
    )
    rows: list[dict[str, Any]] = []
    for r in results:
        for layout in r.train_cpu_s:
            t, v = r.median(r.train_cpu_s, layout), r.median(r.val_cpu_s, layout)
            tw, vw = r.median(r.train_wall_s, layout), r.median(r.val_wall_s, layout)
            flops = r.flops[layout]["total"]
            frac = flops / t / rate
            print(
                f"{r.model:14} {layout:9} {r.train_steps:5d} {t:7.2f} ({tw:6.2f}) {v:6.2f} ({vw:5.2f}) "
                f"{flops / 1e9:7.1f} {100 * frac:8.1f} {r.loss[layout]:10.6f}"
            )
            rows.append(
                {"model": r.model, "layout": layout, "train_cpu_s": t, "val_cpu_s": v, "train_flops": flops}
                | {"matmul_fraction": frac, "mean_loss": r.loss[layout]}
            )
        for layout, e in r.encoder.items():
            frac = e["flops"] / e["cpu_s"] / rate
            rows.append({"model": r.model, "layout": layout, "encoder": e, "encoder_matmul_fraction": frac})
            print(
                f"{r.model:14} {layout:9} word encoder alone ({int(e['batches'])} batches, fwd+bwd): "
                f"{e['cpu_s']:.2f} s CPU, {e['flops'] / 1e9:.1f} GFLOP, {100 * frac:.1f}% of the matmul rate"
            )
        layouts = list(r.train_cpu_s)
        for layout in layouts[1:]:
            ref = layouts[0]
            train_ratio = r.median(r.train_cpu_s, ref) / r.median(r.train_cpu_s, layout)
            val_ratio = r.median(r.val_cpu_s, ref) / r.median(r.val_cpu_s, layout)
            enc_ratio = (
                r.encoder[ref]["cpu_s"] / r.encoder[layout]["cpu_s"] if layout in r.encoder else float("nan")
            )
            rows.append(
                {"model": r.model, "ratio": f"{ref}/{layout}", "train": train_ratio, "val": val_ratio}
                | {"encoder": enc_ratio}
            )
            print(
                f"{r.model:14} {ref}/{layout}: train {train_ratio:.2f}x, validation {val_ratio:.2f}x, "
                f"word encoder {enc_ratio:.2f}x"
            )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--data-dir", type=Path, default=None)
    parser.add_argument("--models", nargs="+", choices=sorted(DATASET_OF_MODEL), default=None)
    parser.add_argument(
        "--layouts",
        nargs="+",
        choices=encoders.TRAINING_LAYOUTS,
        default=["bucketed", "fused"],
        help="the first is the reference of the ratios",
    )
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--max-batches", type=int, default=None, help="cap the training epoch")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--encoder-batches", type=int, default=4, help="word-encoder-only timing (0: skip)")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--profile", type=Path, default=None, help="write profiler tables here instead")
    parser.add_argument("--profile-steps", type=int, default=5)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    data_dir = resolve_data_dir(args.data_dir)

    def log(message: str) -> None:
        print(f"{time.strftime('%H:%M:%S')} {message}", flush=True)

    if args.profile is not None:
        profile(
            args.models or ["dami", "cem-dami-c", "rssn", "cem-rssn-full", "logreg"],
            args,
            data_dir,
            args.profile,
        )
        return 0

    names = args.models or ["dami", "cem-dami-c", "rssn", "cem-rssn-full"]
    load_start = load()
    rate_start = matmul_rate()
    log(
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s); "
        f"fp32 matmul {rate_start / 1e9:.1f} GFLOP/s; load {load_start}"
    )
    results = [bench(name, args, data_dir, log) for name in names]
    rate_end = matmul_rate()
    log(f"fp32 matmul at the end {rate_end / 1e9:.1f} GFLOP/s; load {load()}")
    rows = report(results, max(rate_start, rate_end))
    if args.json is not None:
        payload = {
            "argv": sys.argv if argv is None else argv,
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "matmul_flops_per_s": [rate_start, rate_end],
            "load_start": load_start,
            "load_end": load(),
            "summary": rows,
            "results": [r.__dict__ for r in results],
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
