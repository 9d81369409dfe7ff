"""`mhch serve`, `mhch predict` and `mhch threshold`: argument parsing and printing only;
the work is in :mod:`mhch.serving`. The commands are declared on this module's own
``commands`` app, which cli/main.py merges into ``mhch``."""

from __future__ import annotations

import gc
from pathlib import Path
from typing import TYPE_CHECKING

import typer
from rich.console import Console

if TYPE_CHECKING:
    from mhch.training.rundir import LoadedRun

from mhch.cli.output import fail, warn
from mhch.data.format_schema import LONG_TEXT_CHARS
from mhch.data.label_checks import FEW_TRANSFERS

commands = typer.Typer()

LIBRARY_ERRORS = (ValueError, KeyError, OSError, NotImplementedError)

_err = Console(stderr=True)
_out = Console()


def _fail(err: BaseException) -> typer.Exit:
    message = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
    message = " ".join(line.strip() for line in message.strip().splitlines()) or type(err).__name__
    return fail(message)


def _check_threshold(threshold: float | None) -> None:
    if threshold is not None and not 0.0 <= threshold <= 1.0:
        raise ValueError(f"--threshold must be in [0, 1], got {threshold}")


def _recorded_degenerate(run: LoadedRun, threshold: float) -> str | None:
    """What the run's files say about the served threshold on validation, without data:
    threshold.json's flag (mhch threshold) or metrics.json's (training), whichever was
    recorded for this threshold; None when neither was (a --threshold of one's own)."""
    from mhch.training.checkpoint import read_json
    from mhch.training.rundir import THRESHOLD

    path = run.run_dir / THRESHOLD
    if path.exists():
        record = read_json(path, "threshold file")
        if isinstance(record, dict) and record.get("threshold") == threshold:
            return record.get("degenerate")
    if run.metrics is not None and threshold == run.config.threshold:
        return run.metrics.get("validation_degenerate")
    return None


@commands.command("serve")
def serve(
    run: Path = typer.Argument(..., help="Run directory of a causal model (written by `mhch train`)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address to listen on."),
    port: int = typer.Option(8000, "--port", min=1, max=65535, help="TCP port (1-65535)."),
    threshold: float | None = typer.Option(None, "--threshold", help="Override the run's threshold."),
    max_conversations: int = typer.Option(10000, "--max-conversations", help="Live conversations kept."),
    idle_seconds: float = typer.Option(3600.0, "--idle-seconds", help="Drop a conversation idle this long."),
    max_utterances: int | None = typer.Option(
        None, "--max-utterances", help="Utterances per conversation, a memory guard (default 1000)."
    ),
    max_text_chars: int = typer.Option(
        LONG_TEXT_CHARS, "--max-text-chars", help="Longest utterance text accepted."
    ),
    max_score_utterances: int = typer.Option(500, "--max-score-utterances", help="Utterances per /score."),
    # None: the predictor's defaults (mhch.serving.stepper; importing it here would load torch
    # for every command)
    max_batch: int | None = typer.Option(
        None,
        "--max-batch",
        help="Concurrent conversations scored in one model step (default 32; 1: one by one).",
    ),
    batch_wait_ms: float | None = typer.Option(
        None, "--batch-wait-ms", help="How long a model step that is not full waits for more (default 0 ms)."
    ),
) -> None:
    """Serve live handoff decisions over HTTP (FastAPI + uvicorn); OpenAPI at /openapi.json."""
    import uvicorn

    from mhch.serving.app import ServiceLimits, create_app
    from mhch.serving.predictor import HandoffPredictor
    from mhch.serving.stepper import DEFAULT_BATCH_WAIT_MS, DEFAULT_MAX_BATCH

    try:
        _check_threshold(threshold)
        _check_port_free(host, port)  # before the model loads and "serving ..." is printed
        predictor = HandoffPredictor(
            run,
            threshold=threshold,
            max_conversations=max_conversations,
            idle_seconds=idle_seconds,
            max_utterances=max_utterances,
            max_batch=DEFAULT_MAX_BATCH if max_batch is None else max_batch,
            batch_wait_ms=DEFAULT_BATCH_WAIT_MS if batch_wait_ms is None else batch_wait_ms,
        )
        limits = ServiceLimits(max_text_chars=max_text_chars, max_score_utterances=max_score_utterances)
        predictor.warm_up()
        kind = _recorded_degenerate(predictor.run, predictor.threshold)
    except LIBRARY_ERRORS as err:
        raise _fail(err) from None
    if kind in ("never_transfers", "always_transfers"):
        from mhch.evaluation.evaluate import degenerate_warning
        from mhch.training.rundir import THRESHOLD

        chosen = threshold is None and (Path(run) / THRESHOLD).is_file()
        warn(degenerate_warning(kind, "the validation split", predictor.threshold, run, chosen=chosen))
    _err.print(
        f"serving {predictor.model_name} from {run} on http://{host}:{port} "
        f"(threshold {predictor.threshold:.4g}; up to {predictor.max_batch} conversations per model step)",
        highlight=False,
    )
    service = create_app(predictor, limits)
    # The interpreter's full collections walked every object loaded so far (torch, FastAPI, jieba:
    # about 340 000) and stalled every request for 250-300 ms every few seconds under load
    # (docs/serving.md "HTTP load"); what exists now lives as long as the server, so they skip it.
    gc.collect()
    gc.freeze()
    uvicorn.run(service, host=host, port=port, log_level="info")


def _check_port_free(host: str, port: int) -> None:
    """Refuse a host:port that cannot be bound (in use, or not this machine's address), binding
    it as uvicorn will: IPv6 where the host has a ':', else IPv4."""
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn binds
        try:
            probe.bind((host, port))
        except socket.gaierror as err:
            raise ValueError(f"--host {host!r}: not an address of this machine ({err.strerror})") from None
        except OSError as err:
            raise ValueError(
                f"cannot listen on {host}:{port}: {err.strerror} (another server on that port? choose --port)"
            ) from None


@commands.command("predict")
def predict(
    run: Path = typer.Argument(..., help="Run directory written by `mhch train`."),
    input_file: Path = typer.Argument(..., help="Dialogues: raw RSSN-schema JSON/JSONL or mhch JSONL."),
    out: Path | None = typer.Option(
        None, "--out", help="Output JSONL (default: INPUT.predictions.jsonl next to the input)."
    ),
    threshold: float | None = typer.Option(None, "--threshold", help="Override the run's threshold."),
    batch_size: int = typer.Option(32, "--batch-size", help="Dialogues per batch."),
) -> None:
    """Write per-utterance transfer probabilities, decisions and (CEM models) user state."""
    from mhch.serving.batch import predict_file

    target = out if out is not None else input_file.with_name(f"{input_file.stem}.predictions.jsonl")
    try:
        if target.is_dir():
            raise ValueError(f"--out {target} is a directory; give a file path")
        _check_threshold(threshold)
        if batch_size < 1:
            raise ValueError(f"--batch-size must be >= 1, got {batch_size}")
        summary = predict_file(run, input_file, target, threshold=threshold, batch_size=batch_size)
    except LIBRARY_ERRORS as err:
        raise _fail(err) from None
    unscored = "" if summary.scored == summary.rows else f", {summary.rows - summary.scored} unscored"
    _out.print(f"wrote {summary.rows} utterance rows to {target}{unscored}", highlight=False)
    note = summary.note()
    if note is not None:  # docs/design/general.md D1: no utterance is dropped without saying so
        _err.print(f"note: {note}", highlight=False, soft_wrap=True)
    vocabulary_note = summary.vocabulary_note()
    if vocabulary_note is not None:
        _err.print(f"note: {vocabulary_note}", highlight=False, soft_wrap=True)


@commands.command("threshold")
def threshold_command(
    run: Path = typer.Argument(..., help="Run directory written by `mhch train`."),
    target: str = typer.Option(
        ..., "--target", help="f1, max_ic=V (invalid cost <= V) or min_recall=V, on the validation split."
    ),
    data: str | None = typer.Option(
        None,
        "--data",
        help="The run's data file where it is now, if not at the path the run names (same data).",
    ),
    data_dir: str | None = typer.Option(None, "--data-dir", help="Where datasets live."),
) -> None:
    """Choose the decision threshold on validation data and record it in RUN/threshold.json."""
    from mhch.serving.threshold import calibrate_run, parse_target
    from mhch.training.rundir import THRESHOLD, RunDirError, run_lock

    try:
        name, value = parse_target(target)
        if not run.is_dir():
            raise RunDirError(f"{run}: no such run directory")
        with run_lock(run):  # it writes RUN/threshold.json: not while a training writes the run
            choice = calibrate_run(run, name, value, data_dir=data_dir, data=data)
    except LIBRARY_ERRORS as err:
        raise _fail(err) from None
    m = choice.metrics
    if choice.n_transferable < FEW_TRANSFERS:
        warn(
            f"warning: the validation split has only {choice.n_transferable} transferable utterance(s): a "
            "threshold chosen on so few moves a lot from one split to another; treat it as rough"
        )
    if choice.degenerate is not None:
        what = (
            "no validation utterance"
            if choice.degenerate == "never_transfers"
            else "every validation utterance"
        )
        warn(
            f"warning: even the chosen threshold marks {what} transferable ({choice.degenerate}): the model "
            "has not learnt to tell transfers apart; retrain (more epochs, or handoff_class_weight when "
            "transfers are rare)"
        )
    _out.print(
        f"threshold {choice.threshold:.6g} for {target} on {choice.n_utterances} validation utterances: "
        f"F1 {m['f1']:.4f}, precision {m['precision']:.4f}, recall {m['recall']:.4f}, IC {m['ic']:.4f}; "
        f"recorded in {run / THRESHOLD}",
        highlight=False,
    )
    beyond = choice.beyond_slots
    if beyond and beyond["dialogues"]:  # docs/design/general.md D1: the papers' cut, said with counts
        _err.print(
            f"note: {beyond['dialogues']} of {beyond['total_dialogues']} validation dialogues are longer "
            f"than the model's {beyond['limit']} utterance slots; the threshold was chosen on their first "
            f"{beyond['limit']} utterances, leaving out {beyond['utterances']} utterances "
            f"({beyond['labelled']} labelled)",
            highlight=False,
            soft_wrap=True,
        )
