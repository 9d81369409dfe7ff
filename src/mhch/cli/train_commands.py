"""`mhch train` and `mhch evaluate`: argument parsing and printing only; the work is in
:mod:`mhch.training` and :mod:`mhch.evaluation`."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer
from pydantic import ValidationError
from rich.console import Console
from rich.table import Table

from mhch.atomic import dumps_json
from mhch.cli.output import EXIT_INTERRUPTED, fail, warn
from mhch.validation import describe_errors

if TYPE_CHECKING:
    from mhch.training.config import RunConfig

commands = typer.Typer()  # merged into the `mhch` app by mhch.cli.main


COUNT_KEYS = {"n_dialogues", "n_utterances", "selected_epoch"}
# Shown first, in the papers' order; every other metric follows alphabetically.
HEADLINE_KEYS = (
    "f1",
    "macro_f1",
    "macro_f1_dami",
    "precision",
    "recall",
    "accuracy",
    "gt_1",
    "gt_2",
    "gt_3",
    "ic",
    "auc",
    "satisfaction_accuracy",
    "satisfaction_macro_f1",
    "sentiment_accuracy",
    "sentiment_macro_f1",
)
_err = Console(stderr=True)
_out = Console()


def _library_error(err: BaseException) -> typer.Exit:
    if isinstance(err, ValidationError):
        return fail(f"invalid {err.title}: {describe_errors(err.errors(), unnamed='value')}")
    if isinstance(err, KeyError) and err.args:
        return fail(str(err.args[0]))
    text = str(err).strip().splitlines()
    return fail(" ".join(line.strip() for line in text) or type(err).__name__)


LIBRARY_ERRORS = (ValueError, KeyError, OSError, FloatingPointError, NotImplementedError)


def parse_params(items: list[str] | None, option: str = "--param") -> dict[str, Any]:
    """``key=value`` pairs of ``option``; values are JSON when they parse as JSON, else plain strings."""
    params: dict[str, Any] = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"{option} expects key=value, got {item!r}")
        try:
            params[key] = json.loads(raw)
        except json.JSONDecodeError:
            params[key] = raw
    return params


def check_out_file(path: Path, option: str) -> None:
    """An output file option must not name a directory (the atomic rename would fail with a
    message about its temp file)."""
    if path.is_dir():
        raise ValueError(f"{option} {path} is a directory; give a file path")


def default_out_dir(config: RunConfig) -> Path:
    """runs/ plus the name a grid gives the run (:func:`run_id`): a changed setting trains into a
    directory of its own instead of being refused by the one its default twin left behind. A run
    that an earlier version trained into plain runs/MODEL-DATA-foldK-seedS with this very config
    stays there, so the same command still resumes (or reports) it."""
    from mhch.training.identity import run_id
    from mhch.training.trainer import RunConfigMismatch, check_saved_config

    named = Path("runs") / run_id(config)
    legacy = Path("runs") / f"{config.model}-{Path(config.data).stem}-fold{config.fold}-seed{config.seed}"
    if legacy != named and (legacy / "config.json").is_file():
        try:
            check_saved_config(legacy, config.resolved())
        except (RunConfigMismatch, ValueError, OSError):
            return named  # another setting's, or unreadable: not this run
        return legacy
    return named


def _format_value(key: str, value: Any) -> str:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return str(value)
    if key in COUNT_KEYS:
        return str(int(value))
    if isinstance(value, float) and math.isnan(value):
        return "n/a"
    return f"{100.0 * value:.2f}"


def metrics_table(metrics: dict[str, Any], title: str) -> Table:
    table = Table(title=title, show_lines=False)
    table.add_column("metric")
    table.add_column("value (%)", justify="right")
    ordered = [k for k in HEADLINE_KEYS if k in metrics]
    ordered += sorted(k for k in metrics if k not in HEADLINE_KEYS)
    for key in ordered:
        if isinstance(metrics[key], dict | list):  # a record such as beyond_slots, not a metric
            continue
        table.add_row(key, _format_value(key, metrics[key]))
    return table


def _text_epilog() -> str:
    """The --text keys for `mhch train --help`, one paragraph each (rich help joins single lines)."""
    from mhch.text.prepare import text_options_help

    lines = text_options_help().splitlines()
    return "\n\n".join(
        ["--text options for raw-text data (key=value, value as JSON or a plain word):", *lines]
    )


@commands.command(epilog=_text_epilog())
def train(
    model: str = typer.Option(
        ...,
        "--model",
        help="Registry model name (dami, rssn, logreg, cem-rssn-u, ...; `mhch models` lists them).",
    ),
    data: str = typer.Option(..., "--data", help="Registry dataset name, or a .json/.jsonl dialogue file."),
    data_dir: str | None = typer.Option(
        None, "--data-dir", help="Where datasets live (else $MHCH_DATA_DIR)."
    ),
    fold: int = typer.Option(0, "--fold", help="Test fold of the public-subset protocol."),
    n_folds: int = typer.Option(5, "--n-folds", help="Number of folds of the public-subset protocol."),
    seed: int = typer.Option(0, "--seed", help="Seed of initialisation, dropout and the epoch order."),
    epochs: int | None = typer.Option(
        None, "--epochs", help="Epochs (default: the model's documented value)."
    ),
    batch_size: int | None = typer.Option(None, "--batch-size", help="Dialogues per batch."),
    lr: float | None = typer.Option(None, "--lr", help="Adam learning rate."),
    weight_decay: float | None = typer.Option(None, "--weight-decay", help="Coupled L2 (Adam weight_decay)."),
    max_steps: int | None = typer.Option(None, "--max-steps", help="At most this many steps per epoch."),
    threshold: float = typer.Option(0.5, "--threshold", help="Transferable iff p(transferable) > threshold."),
    handoff_class_weight: float | None = typer.Option(
        None,
        "--handoff-class-weight",
        help="Weight of transferable utterances in the handoff loss, for rare transfers (default: none).",
    ),
    param: list[str] | None = typer.Option(
        None,
        "--param",
        help="Model hyperparameter key=value (JSON value), repeatable; `mhch models NAME` lists the keys.",
    ),
    text: list[str] | None = typer.Option(
        None,
        "--text",
        help="Raw-text option key=value, repeatable (e.g. language=en); the keys are listed below.",
    ),
    dami_shuffle_bug: bool = typer.Option(
        False,
        "--dami-shuffle-bug",
        help="Reproduce the original DAMI TF/sentiment mis-pairing (docs/design/dami.md D13).",
    ),
    word_vectors: str = typer.Option(
        "dataset",
        "--word-vectors",
        help="Embedding init: dataset (its own vectors, else random), word2vec (its own, else word2vec "
        "trained on this run's training part) or word2vec-only (always that word2vec).",
    ),
    extra_train: str | None = typer.Option(
        None,
        "--extra-train",
        help="Add this dataset's dialogues to the training part only (ssa-makeup-train for makeup2; "
        "models with a user network or masked-LM pretraining, or any model with silver labels).",
    ),
    extra_train_labels: str | None = typer.Option(
        None,
        "--extra-train-labels",
        help="'silver': label them by the sentiment rule (docs/data.md §11.3); default: no handoff labels.",
    ),
    word2vec_extra_text: str | None = typer.Option(
        None,
        "--word2vec-extra-text",
        help="Add this dataset's utterances to word2vec's corpus only, with --word-vectors word2vec[-only] "
        "(ssa-makeup-train for makeup2; never trained on, validated or tested).",
    ),
    word2vec_epochs: int | None = typer.Option(
        None,
        "--word2vec-epochs",
        help="word2vec passes over its corpus, with --word-vectors word2vec[-only] (default: gensim's 5; "
        "small corpora want more, docs/data.md §10).",
    ),
    device: str = typer.Option("cpu", "--device", help="torch device."),
    out: Path | None = typer.Option(
        None,
        "--out",
        help="Run directory (default runs/MODEL-DATA-foldK-seedS, plus -HASH of any non-default setting).",
    ),
    no_progress: bool = typer.Option(False, "--no-progress", help="No progress bar."),
) -> None:
    """Train one model on one split; rerunning the same command resumes an interrupted run."""
    from mhch.training.config import RunConfig
    from mhch.training.trainer import train_run

    try:
        config = RunConfig(
            model=model,
            model_params=parse_params(param),
            data=data,
            data_dir=data_dir,
            fold=fold,
            n_folds=n_folds,
            seed=seed,
            epochs=epochs,
            batch_size=batch_size,
            lr=lr,
            weight_decay=weight_decay,
            max_steps_per_epoch=max_steps,
            threshold=threshold,
            handoff_class_weight=handoff_class_weight,
            dami_shuffle_bug=dami_shuffle_bug,
            text=parse_params(text, "--text"),
            word_vectors=word_vectors,
            extra_train=extra_train,
            extra_train_labels=extra_train_labels,
            word2vec_extra_text=word2vec_extra_text,
            word2vec_epochs=word2vec_epochs,
            device=device,
        )
        run_dir = out if out is not None else default_out_dir(config)

        def say_where() -> None:  # first, so a user knows where to look (or resume) while it trains
            _out.print(f"run directory: {run_dir}", highlight=False)

        from mhch.training.rundir import is_complete

        finished_before = is_complete(Path(run_dir))
        metrics = train_run(config, run_dir, progress=not no_progress, on_open=say_where)
        if finished_before:
            warn(
                f"note: {run_dir} was already complete: these are its recorded test metrics, nothing was "
                "trained (choose another --out, or delete it, to train again)"
            )
    except KeyboardInterrupt:
        _err.print("interrupted: run the same command again to resume from the last completed epoch")
        raise typer.Exit(EXIT_INTERRUPTED) from None
    except LIBRARY_ERRORS as err:
        raise _library_error(err) from None
    _out.print(metrics_table(metrics, f"test metrics — {run_dir}"))
    from mhch.training.run_notes import extra_train_lines, run_warnings
    from mhch.training.rundir import META, read_json

    meta = read_json(Path(run_dir) / META, "run metadata")
    for line in extra_train_lines(meta):
        if not line.startswith("note:"):
            _out.print(line, highlight=False)
    for message in run_warnings(meta, metrics, config.text, threshold, run_dir):
        warn(message)


@commands.command("evaluate")
def evaluate_command(
    run: Path = typer.Argument(..., help="Run directory written by `mhch train`."),
    data: str | None = typer.Option(None, "--data", help="Evaluate on this dataset instead of the run's."),
    data_dir: str | None = typer.Option(None, "--data-dir", help="Where datasets live."),
    split: str = typer.Option("test", "--split", help="test, validation or train."),
    threshold: float | None = typer.Option(
        None, "--threshold", help="Override the run's decision threshold."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the metrics as JSON."),
    predictions: Path | None = typer.Option(
        None, "--predictions", help="Also write per-utterance predictions (JSONL) here."
    ),
) -> None:
    """Evaluate a trained run's selected weights on a split part."""
    from mhch.evaluation.evaluate import (
        degenerate,
        degenerate_warning,
        metrics_from_predictions,
        predict,
        write_predictions,
    )
    from mhch.training.data import split_part_of_run
    from mhch.training.rundir import load_run

    try:
        if predictions is not None:
            check_out_file(predictions, "--predictions")
        loaded = load_run(run)
        cut = loaded.threshold if threshold is None else threshold
        if not 0.0 <= cut <= 1.0:
            raise ValueError(f"--threshold must be in [0, 1], got {cut}")
        dialogues = split_part_of_run(loaded, split, data, data_dir)
        preds = predict(loaded.model, dialogues, loaded.truncation)
        metrics: dict[str, Any] = dict(metrics_from_predictions(preds, cut))
        metrics["degenerate"] = kind = degenerate(preds, cut)
        if predictions is not None:
            write_predictions(preds, predictions, cut)
    except LIBRARY_ERRORS as err:
        raise _library_error(err) from None
    if kind is not None:
        from mhch.training.rundir import THRESHOLD

        chosen = threshold is None and (run / THRESHOLD).is_file()
        warn(degenerate_warning(kind, f"the {split} split", cut, run, chosen=chosen))
    from mhch.data.batching import beyond_limit

    beyond = beyond_limit(dialogues, loaded.truncation.max_utterances)
    if beyond.dialogues:  # docs/design/general.md D1: the papers' cut, said with counts
        _err.print(
            f"note: {beyond.dialogues} of {beyond.total_dialogues} {split} dialogues are longer than the "
            f"model's {beyond.limit} utterance slots; these metrics use their first {beyond.limit} "
            f"utterances (the papers' cut), leaving out {beyond.utterances} utterances "
            f"({beyond.labelled} labelled)",
            highlight=False,
            soft_wrap=True,
        )
    if as_json:
        typer.echo(dumps_json({**metrics, "threshold": cut}, indent=2))  # the one these metrics are at
    else:
        _out.print(metrics_table(metrics, f"{split} metrics — {run} (threshold {cut:g})"))
