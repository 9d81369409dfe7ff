"""Train one run: seeded, resumable, with per-epoch validation and best-epoch selection.

``train_run`` reads as three steps: open the run (seed, data, model, optimiser, run files,
and the resume checkpoint if there is one), train the remaining epochs (after the masked-LM
phase of a model that has one, :mod:`mhch.training.pretraining`), and finish (test the
selected weights). The checkpoint written after every epoch is the single source of
truth for resuming: it holds the model, the optimiser, every RNG state, the selection state
and the epoch history, so a run killed at any point and started again ends with the same
weights and metrics as an uninterrupted one. The epoch order comes from
``random.Random(seed + epoch)`` with epochs counted from 1 (seed 7 gives the originals'
``random.seed(epoch + 7)``).

Selection (:mod:`mhch.training.selection`) follows docs/design/dami.md D11; the optional
reproduction of DAMI's shuffle bug is in :mod:`mhch.training.dami_shuffle`.
"""

from __future__ import annotations

import json
import math
import os
import random
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

from mhch.atomic import append_json_line, remove_stale_temp_files, write_json_atomic, write_lines_atomic
from mhch.catalog import ModelConfig, build_model
from mhch.data.batching import Truncation, beyond_limit, iterate_batches
from mhch.data.schema import Dialogue, Handoff
from mhch.evaluation.evaluate import degenerate, evaluate, metrics_from_predictions, predict
from mhch.models.base import MHCHModel, is_masked_lm
from mhch.models.registry import DataInfo, MissingLabelsError
from mhch.training.checkpoint import (
    load_checkpoint,
    read_json,
    rng_state,
    save_checkpoint,
    save_weights,
    set_rng_state,
)
from mhch.training.config import RunConfig
from mhch.training.dami_shuffle import dami_misaligned_epoch
from mhch.training.data import PreparedData, data_info_to_dict, matches_trained_data, prepare_data
from mhch.training.device import check_device
from mhch.training.pretraining import mlm_corpus, pretrain_masked_lm, pretraining_meta
from mhch.training.rundir import (
    BEST_WEIGHTS,
    CHECKPOINT,
    CONFIG,
    EPOCHS,
    LOCK,
    META,
    METRICS,
    THRESHOLD,
    VOCAB,
    WORD_VECTORS,
    WORD_VECTORS_RECORD,
    RunDirError,
    code_version,
    environment,
    is_complete,
    read_metrics,
    run_lock,
)
from mhch.training.selection import Selection, labels_to_select_on, selection_value
from mhch.training.word_vectors import resolve_word_vectors


class RunConfigMismatch(RunDirError):
    """The run directory holds a run with another config."""


def epoch_order(n: int, seed: int, epoch: int) -> list[int]:
    """The permutation of the training dialogues for ``epoch`` (1-based): position i holds
    original index order[i]."""
    order = list(range(n))
    random.Random(seed + epoch).shuffle(order)
    return order


def _epoch_dialogues(
    train: Sequence[Dialogue], order: list[int], dami_shuffle_bug: bool
) -> tuple[Sequence[Dialogue], list[int] | None]:
    """The dialogues of one epoch and the order to batch them in (None: as listed). With the
    DAMI shuffle bug the list comes already in epoch order, with the mis-paired features."""
    if dami_shuffle_bug:
        return dami_misaligned_epoch(train, order), None
    return train, order


# ---------------------------------------------------------------------------------------
# Run directory bookkeeping


def _json_roundtrip(obj: Any) -> Any:
    return json.loads(json.dumps(obj))


def _config_dict(config: RunConfig) -> dict[str, Any]:
    return _json_roundtrip(config.model_dump(mode="json"))


def _added_since(saved: Any, wanted: dict[str, Any]) -> bool:
    """``saved`` differs from ``wanted`` only by fields RunConfig gained after it was written,
    at their defaults (e.g. ``handoff_class_weight`` None, ``word_vectors`` "dataset"): the same
    config."""
    if not isinstance(saved, dict):
        return False
    defaults = _field_defaults()
    return all(saved.get(k, defaults.get(k)) == wanted.get(k) for k in set(saved) | set(wanted))


def _field_defaults() -> dict[str, Any]:
    """RunConfig's plain field defaults as a saved config would hold them."""
    return {
        name: _json_roundtrip(info.default)
        for name, info in RunConfig.model_fields.items()
        if not info.is_required() and info.default_factory is None
    }


def _is_dialogue_file(data: Any) -> bool:
    """Whether a config's ``data`` names a dialogue file (not a registered dataset)."""
    from mhch.data.registry import DATASETS

    return isinstance(data, str) and data not in DATASETS and Path(data).suffix.lower() in (".json", ".jsonl")


def _same_config(saved: Any, wanted: dict[str, Any]) -> bool:
    """``saved`` (config.json's, or a checkpoint's) is the config ``wanted``: equal, or equal but
    for fields added since it was written, or but for the path of its dialogue file. That path
    is only where the file was (./logs.jsonl from one folder, /abs/logs.jsonl from another):
    whether it holds the dialogues the run trained on is checked against meta.json's
    fingerprint and content digest once it is read."""
    if (
        isinstance(saved, dict)
        and _is_dialogue_file(saved.get("data"))
        and _is_dialogue_file(wanted.get("data"))
    ):
        saved = saved | {"data": wanted["data"]}
    return saved == wanted or _added_since(saved, wanted)


def check_saved_config(run_dir: Path, config: RunConfig) -> None:
    """Refuse to touch a run directory that holds a run with another config."""
    path = run_dir / CONFIG
    if not path.exists():
        return
    saved = read_json(path, "run config")
    wanted = _config_dict(config)
    if _same_config(saved, wanted):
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


def _check_saved_identity(run_dir: Path, config: RunConfig) -> None:
    """meta.json and metrics.json must belong to the config.json beside them: a complete run
    directory without its config, or whose meta names another seed or model, is not this run."""
    meta_path = run_dir / META
    if is_complete(run_dir) and not (run_dir / CONFIG).exists():
        raise RunConfigMismatch(f"{run_dir}: has test metrics but no {CONFIG}; refusing to call it complete")
    if not meta_path.exists():
        return
    meta = read_json(meta_path, "run metadata")
    for key, wanted in (("seed", config.seed), ("model", config.model)):
        saved = meta.get(key) if isinstance(meta, dict) else None
        if saved != wanted:
            raise RunConfigMismatch(
                f"{meta_path} says {key} {saved!r} but the run requested {key} {wanted!r}; "
                "refusing to resume it: choose another --out directory or delete this one"
            )


def recorded_inputs(config: RunConfig, meta: dict[str, Any]) -> list[tuple[str, str, str, str | None]]:
    """(what, dataset name, its fingerprint when the run trained, its content digest or None) of
    every input dataset a run's meta.json records: its data, extra training dialogues and word2vec
    extra text. Only the data has a digest here: a dialogue file saved again with the same
    dialogues still matches (:func:`mhch.training.data.matches_trained_data`)."""
    record = ((meta.get("word_vectors") or {}).get("record") or {}).get("extra_text") or {}
    inputs = (
        ("data", config.data, meta.get("data_fingerprint"), meta.get("data_content_digest")),
        ("extra training data", config.extra_train, (meta.get("extra_train") or {}).get("fingerprint"), None),
        ("word2vec extra text", config.word2vec_extra_text, record.get("fingerprint"), None),
    )
    return [
        (what, name, saved, digest) for what, name, saved, digest in inputs if name and isinstance(saved, str)
    ]


def _check_finished_data(run_dir: Path, config: RunConfig) -> None:
    """A finished run's metrics answer for the data it trained on (its dataset, extra training
    dialogues and word2vec extra text): if one changed since, training "again" must not hand
    back the old metrics as if they were of the new data."""
    from mhch.data.registry import load_dataset

    meta_path = run_dir / META
    meta = read_json(meta_path, "run metadata") if meta_path.exists() else {}
    config_path = run_dir / CONFIG
    named = read_json(config_path, "run config").get("data") if config_path.exists() else config.data
    for what, name, saved, digest in recorded_inputs(config, meta):
        # config.json's own dialogue file, or another path to it (_same_config): only the former
        # may be missing (another machine, a moved file), since the latter is what was asked for
        elsewhere = what == "data" and name != named
        try:
            current = load_dataset(name, data_dir=config.data_dir)
        except OSError as err:
            if not elsewhere:
                continue  # nothing here to compare
            raise RunConfigMismatch(f"{run_dir}: cannot read {name}, given for its {named} ({err})") from None
        if not matches_trained_data(current.fingerprint, current.content_digest, saved, digest):
            if elsewhere:
                raise RunConfigMismatch(
                    f"{run_dir}: {name} holds other dialogues than the run's {named} held when it trained "
                    f"(fingerprint {saved[:12]} -> {current.fingerprint[:12]}); train into another --out "
                    "directory to train on them"
                )
            raise RunConfigMismatch(
                f"{run_dir}: the {what} ({name}) changed since this run finished (fingerprint {saved[:12]} "
                f"-> {current.fingerprint[:12]}), so its metrics are of the old data; train into another "
                "--out directory (or delete this run directory) to train on the new data"
            )


def label_counts(dialogues: Sequence[Dialogue]) -> dict[str, int]:
    """Labelled and transferable utterances of a split part."""
    labels = [u.label for d in dialogues for u in d.utterances if u.label is not None]
    return {"labelled": len(labels), "transferable": sum(label == Handoff.TRANSFERABLE for label in labels)}


def _text_language(data: PreparedData) -> dict[str, Any] | None:
    """For raw text: the language path the corpus got (its sentiment scorer and POS) and the share
    of training utterances with Chinese characters it was chosen from, so a mixed corpus is seen."""
    if data.vocab is None:
        return None
    from mhch.text.prepare import CORPUS_LANGUAGE_KEY, chinese_share

    texts = [u.text for d in data.split.train for u in d.utterances if u.text]
    share = chinese_share(texts)
    return {
        "corpus": data.vocab.text_options.get(CORPUS_LANGUAGE_KEY),
        "chinese_share": None if share is None else round(share, 4),
    }


def _meta(
    config: RunConfig,
    data: PreparedData,
    model_config: ModelConfig,
    model: MHCHModel,
    selection_metric: str,
    word_vectors: dict[str, Any],
) -> dict:
    truncation = model.truncation
    description = model.describe()
    split = data.split
    return {
        "seed": config.seed,
        "model": config.model,
        "model_mode": description["mode"],
        # Whether output t depends only on utterances 1..t (a model with no mode switch says it here).
        "model_causal": bool(model.is_causal),
        "model_preset": description.get("preset"),
        "model_description": _json_roundtrip(description),
        # The weight the loss used: RunConfig's, or the model's own (logreg's "balanced").
        "handoff_class_weight": model.handoff_class_weight,
        "model_config": _json_roundtrip(model_config.model_dump(mode="json")),
        "data": data.dataset_name,
        "data_format": data.dataset_format,
        "data_fingerprint": data.fingerprint,
        "data_content_digest": data.content_digest,
        "protocol": data.protocol,
        "fold": getattr(split, "fold", config.fold),
        "n_folds": getattr(split, "n_folds", config.n_folds),
        "split_description": data.description,
        "split_sizes": {part: len(getattr(split, part)) for part in ("train", "validation", "test")},
        # what each part can teach and test: a part without a transferable utterance cannot do either
        "split_labels": {
            part: label_counts(getattr(split, part)) for part in ("train", "validation", "test")
        },
        "data_info": data_info_to_dict(data.data_info),
        "word_vectors": word_vectors,  # which vectors the embedding table started from
        "selection_metric": selection_metric,
        "truncation": [truncation.max_utterances, truncation.max_tokens],
        "beyond_slots": beyond_slots(split, model, data),  # docs/design/general.md D1: counted, never silent
        "dami_shuffle_bug": config.dami_shuffle_bug,
        # dialogues added to the training part only (RunConfig.extra_train), or None
        "extra_train": None if data.extra is None else data.extra.to_meta(),
        # the masked-LM phase before epoch 1 (mhch.training.pretraining), or None
        "pretraining": pretraining_meta(
            model, split.train, data.extra, data.extra is not None and data.extra.in_epochs
        ),
        "raw_text": data.vocab is not None,  # serving such a run needs its vocab.json
        "text_language": _text_language(data),
        "code_version": code_version(),
        "torch_version": torch.__version__,
        "environment": environment(),  # where the run started (a resumed run may finish elsewhere)
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }


PARTS = ("train", "validation", "test")


def beyond_slots(split: Any, model: MHCHModel, extra: PreparedData | None = None) -> dict[str, Any]:
    """What the model's slot count N leaves out of each part (docs/design/general.md D1): training
    and the papers' evaluation use each dialogue's first N utterances; recorded in meta.json
    (all parts) and metrics.json (validation and test), and said in the progress output. With
    ``extra`` (the run's prepared data), the extra training dialogues that join its epochs
    (RunConfig.extra_train) are counted too, as part ``extra_train``."""
    limit = model.truncation.max_utterances
    counts: dict[str, Any] = {part: beyond_limit(getattr(split, part), limit).as_dict() for part in PARTS}
    if extra is not None and extra.extra is not None and extra.extra.in_epochs:
        counts["extra_train"] = beyond_limit(extra.extra.dialogues, limit).as_dict()
    counts["limit"] = limit
    counts["scored_past_limit"] = "window" if model.is_causal and limit is not None else "no"
    return counts


def beyond_slots_line(counts: dict[str, Any], model_name: str) -> str | None:
    """One line for the progress output when some dialogue is longer than the slot count."""
    present = [part for part in (*PARTS, "extra_train") if part in counts]
    if not any(counts[part]["dialogues"] for part in present):
        return None
    parts = "; ".join(
        f"{part} {c['dialogues']} of {c['total_dialogues']} dialogues, {c['utterances']} utterances "
        f"({c['labelled']} labelled)"
        for part, c in ((part, counts[part]) for part in present)
    )
    later = (
        "`mhch predict` and `mhch serve` score them with a sliding window (docs/design/general.md D1)"
        if counts["scored_past_limit"] == "window"
        else "this model is not causal, so `mhch predict` leaves them unscored"
    )
    return (
        f"note: {model_name} has {counts['limit']} utterance slots: training and the validation/test metrics "
        f"use each dialogue's first {counts['limit']} utterances (the papers' cut); past them: {parts}; "
        f"{later}"
    )


@contextmanager
def _deterministic(device: torch.device) -> Iterator[None]:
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
# Opening a run: fresh or resumed


@dataclass
class _Run:
    """An opened run: what its epochs share, and where it stands (epochs done, selection,
    history), fresh or restored from the checkpoint."""

    config: RunConfig  # resolved: epochs, batch_size, lr and weight_decay are set
    run_dir: Path
    data: PreparedData
    model: MHCHModel
    optimizer: torch.optim.Optimizer
    truncation: Truncation
    selection_metric: str
    device: torch.device
    completed_epochs: int = 0
    selection: Selection = field(default_factory=Selection)
    history: list[dict[str, Any]] = field(default_factory=list)


def _write_run_files(
    run_dir: Path,
    config: RunConfig,
    data: PreparedData,
    model_config: ModelConfig,
    model: MHCHModel,
    selection_metric: str,
    word_vectors: dict[str, Any],
) -> None:
    """meta.json, config.json and vocab.json, written once; a resumed run must see the data
    it started with."""
    run_dir.mkdir(parents=True, exist_ok=True)
    meta_path = run_dir / META
    if meta_path.exists():
        saved_meta = read_json(meta_path, "run metadata")
        trained = saved_meta.get("data_fingerprint")
        if trained is None or not matches_trained_data(
            data.fingerprint, data.content_digest, trained, saved_meta.get("data_content_digest")
        ):
            raise RunConfigMismatch(
                f"{run_dir}: the data changed since this run started (fingerprint "
                f"{saved_meta.get('data_fingerprint')} -> {data.fingerprint}); refusing to resume"
            )
        saved_record = saved_meta.get("extra_train") or {}
        saved_extra = saved_record.get("fingerprint")
        extra = None if data.extra is None else data.extra.fingerprint
        if saved_extra != extra:
            raise RunConfigMismatch(
                f"{run_dir}: the extra training data changed since this run started (fingerprint "
                f"{saved_extra} -> {extra}); refusing to resume"
            )
        # runs that started before the digest was recorded have none to compare
        saved_digest, digest = saved_record.get("content_digest"), getattr(data.extra, "content_digest", None)
        if saved_digest and digest and saved_digest != digest:
            raise RunConfigMismatch(
                f"{run_dir}: the extra training dialogues changed since this run started (content digest "
                f"{saved_digest[:12]} -> {digest[:12]}, same inputs, so the derivation changed); "
                "refusing to resume"
            )
    else:
        write_json_atomic(meta_path, _meta(config, data, model_config, model, selection_metric, word_vectors))
    if not (run_dir / CONFIG).exists():
        write_json_atomic(run_dir / CONFIG, _config_dict(config))
    if data.vocab is not None and not (run_dir / VOCAB).exists():
        data.vocab.save(run_dir / VOCAB)


def _resume(run: _Run) -> None:
    """Restore model, optimiser, RNG states, selection and history from the checkpoint, or
    clear what an attempt that never checkpointed left behind."""
    run_dir = run.run_dir
    if not (run_dir / CHECKPOINT).exists():
        for stale in (EPOCHS, BEST_WEIGHTS):
            (run_dir / stale).unlink(missing_ok=True)
        return
    state = load_checkpoint(run_dir / CHECKPOINT)
    wanted = _config_dict(run.config)
    if not _same_config(state.get("config", wanted), wanted):
        raise RunConfigMismatch(
            f"{run_dir / CHECKPOINT} was written by a run with another config; "
            "refusing to resume it: choose another --out directory or delete this one"
        )
    run.model.load_state_dict(state["model"])
    run.optimizer.load_state_dict(state["optimizer"])
    set_rng_state(state["rng"])
    run.completed_epochs = int(state["epoch"])
    run.selection = Selection.from_checkpoint(state)
    run.history = json.loads(state["history_json"])
    # A kill after the checkpoint but before these writes leaves them stale: redo them.
    write_lines_atomic(run_dir / EPOCHS, run.history)
    if run.selection.state is not None:
        save_weights(run_dir / BEST_WEIGHTS, run.selection.state)


def _check_selection_labels(model: str, metric: str, info: DataInfo, dataset: str) -> None:
    """Refuse before the first epoch, not after it, a run whose selection metric the data cannot
    give (RSSN selects on satisfaction Macro-F1, which Clothing has no labels for)."""
    available = {
        "dialogue satisfaction": info.has_satisfaction,
        "utterance sentiment": info.has_sentiment_labels,
    }
    missing = [what for what in labels_to_select_on(metric) if not available[what]]
    if missing:
        raise ValueError(
            f"dataset {dataset!r}: {model} selects its epoch on {metric}, which needs "
            f"{' and '.join(missing)} labels, and the data carry none; use a dataset with them "
            "(makeup2 has satisfaction and utterance sentiment)"
        )


def build_run_model(config: RunConfig, data: PreparedData) -> tuple[MHCHModel, ModelConfig]:
    """The run's model for its data, or the error that stops the run before its first epoch:
    labels the model trains or selects on that the data lack, vectors of another width, epochs
    that are all pretraining. A grid calls it for every setting before it starts any
    (:func:`mhch.experiments.runner.preflight`)."""
    config = config.resolved()
    try:
        model, model_config = build_model(config.model, config.model_params, data.data_info)
    except MissingLabelsError as err:
        raise ValueError(f"dataset {data.dataset_name!r}: {err}") from None
    _check_selection_labels(
        config.model, config.training_defaults().selection_metric, data.data_info, data.dataset_name
    )
    assert config.epochs is not None
    if not any(model.selectable_epoch(epoch) for epoch in range(1, config.epochs + 1)):
        raise ValueError(
            f"{config.model}: none of the run's {config.epochs} epochs trains the handoff output "
            "(all are pretraining), so no epoch could be selected; train for more epochs or "
            "shorten the pretraining (--param pre_epochs=N)"
        )
    return model, model_config


def _open_run(config: RunConfig, run_dir: Path, device: torch.device) -> _Run:
    """Seed, prepare the data, build the model and optimiser, write the run files, resume."""
    assert config.lr is not None and config.weight_decay is not None
    defaults = config.training_defaults()
    _seed_everything(config.seed)
    data, word_vectors = resolve_word_vectors(config, prepare_data(config), run_dir)
    model, model_config = build_run_model(config, data)
    # Statistics of what the epochs train on (models/base.py contract: never validation or test),
    # extra dialogues that join them included; before _resume, which restores the same values.
    model.fit_training_part(data.training_dialogues)
    if config.handoff_class_weight is not None:  # an explicit weight wins over a model's own
        model.handoff_class_weight = config.handoff_class_weight  # read by the model's loss
    model.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    _write_run_files(run_dir, config, data, model_config, model, defaults.selection_metric, word_vectors)
    run = _Run(
        config=config,
        run_dir=run_dir,
        data=data,
        model=model,
        optimizer=optimizer,
        truncation=model.truncation,  # from the model's own config (e.g. --param slots=40)
        selection_metric=defaults.selection_metric,
        device=device,
    )
    _resume(run)
    return run


# ---------------------------------------------------------------------------------------
# Pretraining


def _pretrain(run: _Run, progress: bool) -> None:
    """A masked-LM model's MLM phase, before epoch 1 of a run that has no checkpoint yet (one
    that resumes from a checkpoint holds the pretrained weights already). Seeded by the run
    seed; one epochs.jsonl line per pass, kept in the history the checkpoint carries."""
    model = run.model
    if run.completed_epochs or not is_masked_lm(model):
        return
    sequences = mlm_corpus(run.data.pretraining_dialogues, run.truncation.max_tokens)
    passes = model.masked_lm_settings().epochs

    def record(line: dict[str, Any]) -> None:
        run.history.append(line)
        append_json_line(run.run_dir / EPOCHS, line)
        if progress:
            print(
                f"mlm pass {line['mlm_epoch']}/{passes}  loss {line['mlm_loss']:.4f}  "
                f"{line['utterances']} utterances  {line['seconds']:.1f} s",
                flush=True,
            )

    pretrain_masked_lm(model, sequences, run.config.seed, run.device, record)


# ---------------------------------------------------------------------------------------
# Training epochs


@dataclass(frozen=True)
class EpochInputs:
    """What one pass over the training part reads."""

    dialogues: Sequence[Dialogue]
    order: list[int] | None  # batch the dialogues in this order; None: as listed
    batch_size: int
    truncation: Truncation
    max_steps: int | None  # stop after this many optimiser steps
    device: torch.device


def _train_epoch(
    model: MHCHModel,
    optimizer: torch.optim.Optimizer,
    inputs: EpochInputs,
    on_step: Callable[[float], None],
) -> dict[str, Any]:
    """One pass of optimiser steps; ``on_step`` gets the running mean loss after each."""
    model.train()
    steps = 0
    total = 0.0
    parts: dict[str, float] = {}
    labels: dict[str, Any] = {}
    for batch in iterate_batches(inputs.dialogues, inputs.batch_size, inputs.truncation, order=inputs.order):
        if inputs.max_steps is not None and steps >= inputs.max_steps:
            break
        batch = batch.to(inputs.device)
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
        on_step(total / steps)
    if steps == 0:
        raise ValueError("the training part produced no batch")
    return {
        "train_loss": total / steps,
        "train_parts": {**{k: v / steps for k, v in parts.items()}, **labels},
        "steps": steps,
    }


@dataclass(frozen=True)
class _Bar:
    """The progress bar's task for the epochs of one run; with ``lines``, also one plain line
    per epoch on stdout (for a log file, nohup or CI, where the bar shows nothing)."""

    progress: Progress
    task: TaskID
    lines: bool = False

    def step(self, mean_loss: float) -> None:
        self.progress.update(self.task, advance=1, loss=f"loss {mean_loss:.4f}")

    def show(self, val: str) -> None:
        self.progress.update(self.task, val=val)

    def epoch_done(self, line: str) -> None:
        if self.lines:
            print(line, flush=True)


def _save_epoch(run: _Run, epoch: int, record: dict[str, Any], is_best: bool) -> None:
    """The checkpoint first: every later write of this epoch can be redone from it."""
    save_checkpoint(
        run.run_dir / CHECKPOINT,
        {
            "epoch": epoch,
            "model": run.model.state_dict(),
            "optimizer": run.optimizer.state_dict(),
            "rng": rng_state(),
            **run.selection.to_checkpoint(),
            # One string instead of thousands of small objects: cheap to (un)pickle.
            "history_json": json.dumps(run.history),
            "config": _config_dict(run.config),
        },
    )
    if is_best:
        assert run.selection.state is not None
        save_weights(run.run_dir / BEST_WEIGHTS, run.selection.state)
    append_json_line(run.run_dir / EPOCHS, record)


def _run_epoch(run: _Run, train: Sequence[Dialogue], epoch: int, steps: int, bar: _Bar) -> None:
    """Train, validate, offer the epoch for selection and save it."""
    config = run.config
    assert config.epochs is not None and config.batch_size is not None
    started = time.perf_counter()
    if run.model.on_epoch_start(epoch):
        # The model's phase changed (models/base.py contract): Adam restarts from a clean state.
        run.optimizer.state.clear()
    bar.progress.reset(bar.task, total=steps, description=f"epoch {epoch}/{config.epochs}")
    dialogues, order = _epoch_dialogues(
        train, epoch_order(len(train), config.seed, epoch), config.dami_shuffle_bug
    )
    inputs = EpochInputs(
        dialogues=dialogues,
        order=order,
        batch_size=config.batch_size,
        truncation=run.truncation,
        max_steps=config.max_steps_per_epoch,
        device=run.device,
    )
    record: dict[str, Any] = {"epoch": epoch}
    record.update(_train_epoch(run.model, run.optimizer, inputs, bar.step))
    bar.show("validating")
    validation = evaluate(run.model, run.data.split.validation, run.truncation, config.threshold)
    value = selection_value(validation, run.selection_metric)
    # An epoch that did not train the handoff output is never selected (docs/design/cem.md D20).
    selectable = run.model.selectable_epoch(epoch)
    is_best = selectable and run.selection.offer(epoch, value, run.model, is_last=epoch == config.epochs)
    record.update(
        {
            "validation": validation,
            "selectable": selectable,
            "selection_metric": run.selection_metric,
            "selection_value": value,
            "is_best": is_best,
            "seconds": round(time.perf_counter() - started, 3),
        }
    )
    run.history.append(record)
    _save_epoch(run, epoch, record, is_best)
    val = f"val {run.selection_metric} {value:.4f} (best {run.selection.value:.4f})"
    bar.show(val)
    bar.epoch_done(
        f"epoch {epoch}/{config.epochs}  loss {record['train_loss']:.4f}  {val}  {record['seconds']:.1f} s"
    )


def _run_epochs(run: _Run, progress: bool) -> None:
    """The epochs after the last completed one."""
    config = run.config
    assert config.epochs is not None and config.batch_size is not None
    train = run.data.training_dialogues  # the split's train part, then any extra_train dialogues
    steps = math.ceil(len(train) / config.batch_size)
    if config.max_steps_per_epoch is not None:
        steps = min(steps, config.max_steps_per_epoch)
    line = beyond_slots_line(beyond_slots(run.data.split, run.model, run.data), config.model)
    if progress and line is not None and run.completed_epochs < config.epochs:
        print(line, flush=True)
    with _progress(progress) as progress_bar:
        task = progress_bar.add_task("training", total=steps, loss="", val="")
        bar = _Bar(progress_bar, task, lines=progress and not sys.stdout.isatty())
        for epoch in range(run.completed_epochs + 1, config.epochs + 1):
            _run_epoch(run, train, epoch, steps, bar)


# ---------------------------------------------------------------------------------------
# Finishing


def _finish(run: _Run) -> dict[str, Any]:
    """Test the selected weights and write metrics.json (which marks the run complete).

    ``degenerate`` (test) and ``validation_degenerate`` flag selected weights that mark no
    utterance, or every one, transferable at the run's threshold (see
    :func:`mhch.evaluation.evaluate.degenerate`); ``mhch train`` warns on the latter."""
    selection = run.selection
    if selection.epoch is None or selection.state is None:
        raise RunDirError(f"{run.run_dir}: no epoch was selected; delete the directory and rerun")
    run.model.load_state_dict(selection.state)
    threshold = run.config.threshold
    test = predict(run.model, run.data.split.test, run.truncation)
    metrics: dict[str, Any] = dict(metrics_from_predictions(test, threshold))
    metrics["selected_epoch"] = selection.epoch
    metrics["validation_best"] = selection.value
    metrics["degenerate"] = degenerate(test, threshold)
    validation = predict(run.model, run.data.split.validation, run.truncation)
    metrics["validation_degenerate"] = degenerate(validation, threshold)
    # The metrics above follow the papers' cut at the slot count; what it leaves out, counted.
    counts = beyond_slots(run.data.split, run.model)
    metrics["beyond_slots"] = {k: v for k, v in counts.items() if k != "train"}  # the tested parts
    write_json_atomic(run.run_dir / METRICS, metrics)
    return metrics


def train_run(
    config: RunConfig,
    run_dir: Path,
    *,
    progress: bool = True,
    on_open: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Train (or resume, or return at once if run_dir/metrics.json exists) and return test metrics.

    The whole run holds the directory's writer lock (:func:`mhch.training.rundir.run_lock`): a
    second process on the same directory fails at once instead of mixing its epochs in.
    ``on_open`` is called once the run is under way (its config, data and directory checked), so
    a caller can say where it is without naming a directory that a bad input then never makes."""
    run_dir = Path(run_dir)
    config = config.resolved()
    check_device(config.device)  # before the run directory exists
    _check_out_folder(run_dir)
    created = _topmost_missing(run_dir)
    with run_lock(run_dir):
        try:
            remove_stale_temp_files(run_dir)  # what writes killed mid-way left; safe under the lock
            check_saved_config(run_dir, config)
            _check_saved_identity(run_dir, config)
            if is_complete(run_dir):
                _check_finished_data(run_dir, config)
                if on_open is not None:
                    on_open()
                return read_metrics(run_dir)
            device = torch.device(config.device)
            with _deterministic(device):
                run = _open_run(config, run_dir, device)
                if on_open is not None:
                    on_open()
                _pretrain(run, progress)
                _run_epochs(run, progress)
                return _finish(run)
        except BaseException:
            if created is not None:
                _remove_if_empty(run_dir, created)  # still holding the lock: nobody else is in it
            raise


_RUN_FILES = {
    CONFIG,
    META,
    EPOCHS,
    CHECKPOINT,
    BEST_WEIGHTS,
    METRICS,
    VOCAB,
    THRESHOLD,
    WORD_VECTORS,
    WORD_VECTORS_RECORD,
}


def _check_out_folder(run_dir: Path) -> None:
    """A run trains into a new or empty folder, or into a run directory (its own, or one the
    checks after this refuse by name): not into a folder of other files only (``out="."`` in a
    project), where its files would scatter among them."""
    if not run_dir.is_dir():  # a file there: run_lock says so
        return
    names = {p.name for p in run_dir.iterdir() if not p.name.startswith(".")}
    if names and not names & _RUN_FILES:
        foreign = sorted(names)
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise RunDirError(
            f"{run_dir} holds files that are no run's ({shown}) and no {CONFIG}: train into a new or empty "
            "folder (--out)"
        )


def _topmost_missing(run_dir: Path) -> Path | None:
    """The outermost folder of ``run_dir`` that does not exist yet (run_lock creates it)."""
    missing = None
    for folder in (run_dir, *run_dir.parents):
        if folder.exists():
            break
        missing = folder
    return missing


def _remove_if_empty(run_dir: Path, created: Path) -> None:
    """Take back the folders this run created when it failed before writing anything (a typo
    in --data must not leave run directories behind). Only the lock file may be in run_dir."""
    try:
        if {p.name for p in run_dir.iterdir()} <= {LOCK}:
            (run_dir / LOCK).unlink(missing_ok=True)
            folder = run_dir
            while True:
                folder.rmdir()
                if folder == created:
                    break
                folder = folder.parent
    except OSError:
        pass  # not empty, or not removable here (an open file on Windows): leave it
