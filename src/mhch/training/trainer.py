"""Train one run: seeded, resumable, with per-epoch validation and best-epoch selection.

The checkpoint written after every epoch is the single source of truth for resuming: it
holds the model, the optimiser, every RNG state, the selection state and the epoch history,
so a run killed at any point and started again ends with the same weights and metrics as
an uninterrupted one. The epoch order comes from ``random.Random(seed + epoch)`` with
epochs counted from 1 (seed 7 gives the originals' ``random.seed(epoch + 7)``).

Selection follows dami.md D11 (also the RSSN trainer): the best value starts at 0, a
later epoch replaces it only when strictly greater, and if no epoch ever beats 0 the
last epoch is selected.
"""

from __future__ import annotations

import json
import math
import os
import random
import time
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from mhch.catalog import ModelConfig, build_model
from mhch.data.batching import Truncation, iterate_batches
from mhch.data.schema import FEATURE_SENTIMENT_SCORE, FEATURE_TERM_FREQUENCY, Dialogue
from mhch.evaluation.evaluate import evaluate
from mhch.models.base import MHCHModel
from mhch.training.checkpoint import (
    append_json_line,
    load_checkpoint,
    read_json,
    rng_state,
    save_checkpoint,
    save_weights_atomic,
    set_rng_state,
    write_json_atomic,
    write_lines_atomic,
)
from mhch.training.config import RunConfig
from mhch.training.data import PreparedData, data_info_to_dict, prepare_data
from mhch.training.rundir import (
    BEST_WEIGHTS,
    CHECKPOINT,
    CONFIG,
    EPOCHS,
    META,
    METRICS,
    VOCAB,
    RunDirError,
    code_version,
    is_complete,
)

SELECTION_START = 0.0  # dami.md D11: the originals' best-so-far starts at 0


class RunConfigMismatch(RunDirError):
    """The run directory holds a run with another config."""


# ---------------------------------------------------------------------------------------
# Epoch order and the DAMI shuffle bug


def epoch_order(n: int, seed: int, epoch: int) -> list[int]:
    """The permutation of the training dialogues for ``epoch`` (1-based): position i holds
    original index order[i]."""
    order = list(range(n))
    random.Random(seed + epoch).shuffle(order)
    return order


def dami_feature_sources(order: Sequence[int]) -> list[int]:
    """dami.md §3 "Data order": after the original's aliased in-place slice assignment,
    TF/sentiment row i holds original row f(i), f(i) = π(i) if π(i) >= i else f(π(i))."""
    sources: list[int] = []
    for i, p in enumerate(order):
        # p < i means row p was already overwritten, with row f(p), before row i copied it.
        sources.append(p if p >= i else sources[p])
    return sources


def _donor_features(receiver: Dialogue, donor: Dialogue) -> Dialogue:
    """``receiver`` with the TF and sentiment-score features of ``donor``, position by
    position, as the original's [N, 30, 50] / [N, 30] rows would pair them (zeros where the
    donor has no utterance or no token there)."""
    utterances = []
    for t, u in enumerate(receiver.utterances):
        source = donor.utterances[t] if t < len(donor.utterances) else None
        features = dict(u.features)
        if FEATURE_TERM_FREQUENCY in features:
            width = len(features[FEATURE_TERM_FREQUENCY])
            donor_tf = [] if source is None else list(source.features.get(FEATURE_TERM_FREQUENCY, []))[:width]
            features[FEATURE_TERM_FREQUENCY] = donor_tf + [0.0] * (width - len(donor_tf))
        if FEATURE_SENTIMENT_SCORE in features:
            value = None if source is None else source.features.get(FEATURE_SENTIMENT_SCORE)
            features[FEATURE_SENTIMENT_SCORE] = 0.0 if value is None else value
        utterances.append(replace(u, features=features))
    return replace(receiver, utterances=utterances)


def dami_misaligned_epoch(dialogues: Sequence[Dialogue], order: Sequence[int]) -> list[Dialogue]:
    """The epoch's dialogue list in ``order`` with TF/sentiment features taken from the
    rows the original's buggy shuffle leaves there (dami.md D13)."""
    sources = dami_feature_sources(order)
    return [
        dialogues[p] if sources[i] == p else _donor_features(dialogues[p], dialogues[sources[i]])
        for i, p in enumerate(order)
    ]


# ---------------------------------------------------------------------------------------
# Selection


def selection_value(metrics: dict[str, float], selection_metric: str) -> float:
    """The metric (or '+'-joined sum of metrics) an epoch is selected by."""
    total = 0.0
    for key in selection_metric.split("+"):
        key = key.strip()
        if key not in metrics:
            raise ValueError(
                f"selection metric {key!r} is not among the validation metrics "
                f"({', '.join(sorted(metrics))}); does the validation data carry its labels?"
            )
        total += float(metrics[key])
    return total


class _Selection:
    """Best epoch so far and a copy of its weights (kept in the checkpoint too, so the
    selected weights survive a kill at any point)."""

    def __init__(self) -> None:
        self.value = SELECTION_START
        self.epoch: int | None = None
        self.state: dict[str, torch.Tensor] | None = None

    def offer(self, epoch: int, value: float, model: torch.nn.Module, is_last: bool) -> bool:
        """Strictly better than the best so far; or the D11 fallback: the last epoch when
        nothing ever beat the start value."""
        if value > self.value or (self.epoch is None and is_last):
            self.value, self.epoch = value, epoch
            self.state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            return True
        return False

    def to_checkpoint(self) -> dict[str, Any]:
        return {"best_value": self.value, "best_epoch": self.epoch, "best_state": self.state}

    @classmethod
    def from_checkpoint(cls, payload: dict[str, Any]) -> _Selection:
        selection = cls()
        selection.value = float(payload["best_value"])
        selection.epoch = None if payload["best_epoch"] is None else int(payload["best_epoch"])
        selection.state = payload["best_state"]
        return selection


# ---------------------------------------------------------------------------------------
# Run directory bookkeeping


def _json_roundtrip(obj: Any) -> Any:
    return json.loads(json.dumps(obj))


def _config_dict(config: RunConfig) -> dict[str, Any]:
    return _json_roundtrip(config.model_dump(mode="json"))


def check_saved_config(run_dir: Path, config: RunConfig) -> None:
    """Refuse to touch a run directory that holds a run with another config."""
    path = run_dir / CONFIG
    if not path.exists():
        return
    saved = read_json(path, "run config")
    wanted = _config_dict(config)
    if saved == wanted:
        return
    keys = sorted(set(saved) | set(wanted)) if isinstance(saved, dict) else sorted(wanted)
    diffs = [
        f"{k}: saved {saved.get(k)!r}, requested {wanted.get(k)!r}"
        for k in keys
        if not isinstance(saved, dict) or saved.get(k) != wanted.get(k)
    ]
    raise RunConfigMismatch(
        f"{run_dir} holds a run with a different config ({'; '.join(diffs)}); "
        "refusing to resume it: choose another --out directory or delete this one"
    )


def _model_mode(model_config: ModelConfig, model: torch.nn.Module) -> str | None:
    """The model's mode; a wrapper without one of its own (CEM) has its backbone's."""
    mode = getattr(model_config, "mode", None)
    if mode is None:
        mode = getattr(getattr(getattr(model, "backbone", None), "config", None), "mode", None)
    return mode


def _meta(
    config: RunConfig,
    data: PreparedData,
    model_config: ModelConfig,
    model_mode: str | None,
    selection_metric: str,
    truncation: Truncation,
) -> dict:
    split = data.split
    return {
        "seed": config.seed,
        "model": config.model,
        "model_mode": model_mode,
        "model_preset": getattr(model_config, "preset", None),
        "model_config": _json_roundtrip(model_config.model_dump(mode="json")),
        "data": data.dataset_name,
        "data_format": data.dataset_format,
        "data_fingerprint": data.fingerprint,
        "protocol": data.protocol,
        "fold": getattr(split, "fold", config.fold),
        "n_folds": getattr(split, "n_folds", config.n_folds),
        "split_description": data.description,
        "split_sizes": {part: len(getattr(split, part)) for part in ("train", "validation", "test")},
        "data_info": data_info_to_dict(data.data_info),
        "selection_metric": selection_metric,
        "truncation": [truncation.max_utterances, truncation.max_tokens],
        "dami_shuffle_bug": config.dami_shuffle_bug,
        "code_version": code_version(),
        "torch_version": torch.__version__,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }


@contextmanager
def _deterministic(device: torch.device) -> Any:
    """Deterministic kernels for the duration of a run on an accelerator (restored
    afterwards: the flag is process-wide). CPU kernels of the ops the models use are
    deterministic already, and setting the flag costs seconds (it imports torch._inductor),
    so CPU runs skip it; the determinism tests check CPU runs bit for bit."""
    if device.type == "cpu":
        yield
        return
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # cuBLAS needs it for determinism
    enabled = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(enabled, warn_only=warn_only)


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _progress(enabled: bool) -> Progress:
    console = Console(stderr=True)
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[loss]}  {task.fields[val]}"),
        TimeElapsedColumn(),
        console=console,
        transient=True,
        disable=not (enabled and console.is_terminal),
    )


# ---------------------------------------------------------------------------------------
# Training


def _train_epoch(
    model: MHCHModel,
    optimizer: torch.optim.Optimizer,
    dialogues: Sequence[Dialogue],
    order: list[int] | None,
    batch_size: int,
    truncation: Truncation,
    max_steps: int | None,
    device: torch.device,
    progress: Progress,
    task: Any,
) -> dict[str, Any]:
    model.train()
    steps = 0
    total = 0.0
    parts: dict[str, float] = {}
    labels: dict[str, Any] = {}
    for batch in iterate_batches(dialogues, batch_size, truncation, order=order):
        if max_steps is not None and steps >= max_steps:
            break
        batch = batch.to(device)
        output = model(batch)
        terms = model.loss(output, batch)
        loss = terms.total
        if not torch.isfinite(loss):
            raise FloatingPointError(f"training loss became {float(loss)} at step {steps + 1}")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        steps += 1
        total += float(loss.detach())
        for name, value in terms.parts.items():
            if isinstance(value, int | float) and not isinstance(value, bool):
                parts[name] = parts.get(name, 0.0) + float(value)
            else:  # a label such as a training phase: keep the last one, do not average it
                labels[name] = value
        progress.update(task, advance=1, loss=f"loss {total / steps:.4f}")
    if steps == 0:
        raise ValueError("the training part produced no batch")
    return {
        "train_loss": total / steps,
        "train_parts": {**{k: v / steps for k, v in parts.items()}, **labels},
        "steps": steps,
    }


def train_run(config: RunConfig, run_dir: Path, *, progress: bool = True) -> dict[str, float]:
    """Train (or resume, or return at once if run_dir/metrics.json exists) and return test metrics."""
    run_dir = Path(run_dir)
    config = config.resolved()
    assert config.epochs is not None and config.batch_size is not None
    assert config.lr is not None and config.weight_decay is not None
    check_saved_config(run_dir, config)
    if is_complete(run_dir):
        return read_json(run_dir / METRICS, "test metrics")

    defaults = config.training_defaults()
    selection_metric = defaults.selection_metric
    device = torch.device(config.device)

    with _deterministic(device):
        _seed_everything(config.seed)
        data = prepare_data(config)
        model, model_config = build_model(config.model, config.model_params, data.data_info)
        truncation = model.truncation  # from the model's own config (e.g. --param slots=40)
        model.to(device)
        optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)

        run_dir.mkdir(parents=True, exist_ok=True)
        meta_path = run_dir / META
        if meta_path.exists():
            saved_meta = read_json(meta_path, "run metadata")
            if saved_meta.get("data_fingerprint") != data.fingerprint:
                raise RunConfigMismatch(
                    f"{run_dir}: the data changed since this run started (fingerprint "
                    f"{saved_meta.get('data_fingerprint')} -> {data.fingerprint}); refusing to resume"
                )
        else:
            mode = _model_mode(model_config, model)
            write_json_atomic(
                meta_path, _meta(config, data, model_config, mode, selection_metric, truncation)
            )
        if not (run_dir / CONFIG).exists():
            write_json_atomic(run_dir / CONFIG, _config_dict(config))
        if data.vocab is not None and not (run_dir / VOCAB).exists():
            data.vocab.save(run_dir / VOCAB)

        start_epoch = 0
        selection = _Selection()
        history: list[dict[str, Any]] = []
        if (run_dir / CHECKPOINT).exists():
            state = load_checkpoint(run_dir / CHECKPOINT)
            model.load_state_dict(state["model"])
            optimizer.load_state_dict(state["optimizer"])
            set_rng_state(state["rng"])
            start_epoch = int(state["epoch"])
            selection = _Selection.from_checkpoint(state)
            history = json.loads(state["history_json"])
            # A kill after the checkpoint but before these writes leaves them stale: redo them.
            write_lines_atomic(run_dir / EPOCHS, history)
            if selection.state is not None:
                save_weights_atomic(run_dir / BEST_WEIGHTS, selection.state)
        else:
            for stale in (EPOCHS, BEST_WEIGHTS):  # from an attempt that never checkpointed
                (run_dir / stale).unlink(missing_ok=True)

        train = list(data.split.train)
        steps_per_epoch = math.ceil(len(train) / config.batch_size)
        if config.max_steps_per_epoch is not None:
            steps_per_epoch = min(steps_per_epoch, config.max_steps_per_epoch)

        with _progress(progress) as bar:
            task = bar.add_task("training", total=steps_per_epoch, loss="", val="")
            for epoch in range(start_epoch + 1, config.epochs + 1):
                started = time.perf_counter()
                hook = getattr(model, "on_epoch_start", None)
                if callable(hook):
                    hook(epoch)
                bar.reset(task, total=steps_per_epoch, description=f"epoch {epoch}/{config.epochs}")
                order = epoch_order(len(train), config.seed, epoch)
                if config.dami_shuffle_bug:
                    dialogues, batch_order = dami_misaligned_epoch(train, order), None
                else:
                    dialogues, batch_order = train, order
                record: dict[str, Any] = {"epoch": epoch}
                record.update(
                    _train_epoch(
                        model,
                        optimizer,
                        dialogues,
                        batch_order,
                        config.batch_size,
                        truncation,
                        config.max_steps_per_epoch,
                        device,
                        bar,
                        task,
                    )
                )
                bar.update(task, val="validating")
                validation = evaluate(model, data.split.validation, truncation, config.threshold)
                value = selection_value(validation, selection_metric)
                is_best = selection.offer(epoch, value, model, is_last=epoch == config.epochs)
                record.update(
                    {
                        "validation": validation,
                        "selection_metric": selection_metric,
                        "selection_value": value,
                        "is_best": is_best,
                        "seconds": round(time.perf_counter() - started, 3),
                    }
                )
                history.append(record)
                # The checkpoint first: every later write of this epoch can be redone from it.
                save_checkpoint(
                    run_dir / CHECKPOINT,
                    {
                        "epoch": epoch,
                        "model": model.state_dict(),
                        "optimizer": optimizer.state_dict(),
                        "rng": rng_state(),
                        **selection.to_checkpoint(),
                        # One string instead of thousands of small objects: cheap to (un)pickle.
                        "history_json": json.dumps(history),
                        "config": _config_dict(config),
                    },
                )
                if is_best:
                    assert selection.state is not None
                    save_weights_atomic(run_dir / BEST_WEIGHTS, selection.state)
                append_json_line(run_dir / EPOCHS, record)
                bar.update(task, val=f"val {selection_metric} {value:.4f} (best {selection.value:.4f})")

        if selection.epoch is None or selection.state is None:
            raise RunDirError(f"{run_dir}: no epoch was selected; delete the directory and rerun")
        model.load_state_dict(selection.state)
        metrics = evaluate(model, data.split.test, truncation, config.threshold)
        metrics["selected_epoch"] = selection.epoch
        metrics["validation_best"] = selection.value
        write_json_atomic(run_dir / METRICS, metrics)
    return metrics
