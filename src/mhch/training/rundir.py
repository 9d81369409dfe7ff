"""Run directories: what is in one, whether it is complete, and loading a trained model back.

```
RUN/config.json       the resolved RunConfig
RUN/meta.json         seed, data fingerprint, code version, protocol, fold, mode/preset, torch version,
                      the machine it started on (CPU, threads, Python, platform), DataInfo (so the
                      model can be rebuilt without the dataset), selection metric
RUN/epochs.jsonl      one line per completed epoch
RUN/checkpoint.pt     resume state after the last completed epoch
RUN/best.safetensors  weights of the selected epoch
RUN/metrics.json      test metrics + selected_epoch + validation_best; presence = complete
RUN/vocab.json        vocabulary of raw-text runs
RUN/word_vectors.npy  word2vec vectors the embedding table started from (word_vectors="word2vec..."),
RUN/word_vectors.json and their record (mhch.training.word_vectors); derived data, never committed
RUN/threshold.json    optional {"threshold": p} chosen after training; overrides config.threshold
RUN/.lock             held by the one process writing the run (see :func:`run_lock`)
```

:func:`check_run_dir` checks config, meta, vocabulary and weights against each other before
anything is allocated; ``load_run`` (and so ``mhch evaluate``, ``predict`` and ``serve``) runs
it first, so a damaged or hand-edited run directory is refused with an error naming the file.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import torch
from filelock import FileLock, Timeout
from pydantic import ValidationError
from safetensors import safe_open

import mhch
from mhch.catalog import DataInfo, ModelConfig, build_model
from mhch.data.batching import Truncation
from mhch.models.base import MHCHModel
from mhch.training.checkpoint import load_weights, read_json
from mhch.training.config import RunConfig
from mhch.validation import describe_errors

__all__ = [
    "BEST_WEIGHTS",
    "CHECKPOINT",
    "CONFIG",
    "EPOCHS",
    "META",
    "METRICS",
    "THRESHOLD",
    "VOCAB",
    "WORD_VECTORS",
    "WORD_VECTORS_RECORD",
    "LOCK",
    "CheckedRun",
    "LoadedRun",
    "RunDirError",
    "RunLockedError",
    "check_run_dir",
    "code_version",
    "environment",
    "is_complete",
    "metrics_problem",
    "load_run",
    "read_metrics",
    "run_lock",
]

CONFIG = "config.json"
META = "meta.json"
EPOCHS = "epochs.jsonl"
CHECKPOINT = "checkpoint.pt"
BEST_WEIGHTS = "best.safetensors"
METRICS = "metrics.json"
VOCAB = "vocab.json"
THRESHOLD = "threshold.json"
WORD_VECTORS = "word_vectors.npy"
WORD_VECTORS_RECORD = "word_vectors.json"  # the record beside it (mhch.text.word2vec.record_path)
LOCK = ".lock"  # a dot name: never mistaken for a run file, and not a ``.*.tmp`` temp file


class RunDirError(ValueError):
    """A run directory that is missing, incomplete or inconsistent."""


class RunLockedError(RunDirError):
    """Another process holds the run directory's writer lock."""


@contextmanager
def run_lock(run_dir: Path) -> Iterator[None]:
    """Hold ``RUN/.lock`` exclusively for the block: one writer per run directory. A second
    process fails at once (no waiting: it would only redo what the first one is doing). The
    lock is an OS file lock, so a killed holder releases it; the file itself stays."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise RunDirError(f"{run_dir} is a file, not a run directory")
    run_dir.mkdir(parents=True, exist_ok=True)
    # thread_local=False and is_singleton=False: every call takes its own OS-level lock, so a
    # second train_run in this very process is refused like one in another process.
    lock = FileLock(run_dir / LOCK, timeout=0, thread_local=False, is_singleton=False)
    try:
        lock.acquire()
    except Timeout:
        raise RunLockedError(
            f"{run_dir} is being written by another mhch run (it holds {run_dir / LOCK}); "
            "wait for it to finish, or choose another --out directory"
        ) from None
    try:
        yield
    finally:
        lock.release()


@dataclass
class LoadedRun:
    run_dir: Path
    config: RunConfig
    model: MHCHModel  # eval mode, best weights
    model_config: ModelConfig
    data_info: DataInfo
    vocab: Any | None  # mhch.text Vocabulary for raw-text runs
    threshold: float
    meta: dict[str, Any]
    truncation: Truncation
    metrics: dict[str, Any] | None  # test metrics when the run is complete


_CPUINFO_FIELDS = (("cpu family", "family"), ("model", "model"), ("stepping", "stepping"))


def cpu_model() -> str:
    """The CPU's model name with its vendor, family, model and stepping (Linux: /proc/cpuinfo),
    e.g. "AMD EPYC (AuthenticAMD family 26 model 2 stepping 1)", else what the platform module
    knows. A VM's model name alone can be as vague as "AMD EPYC" for CPUs of different
    generations, 2x and more apart in speed (docs/benchmarks.md), so the numbers tell them apart."""
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    except OSError:
        text = ""
    return describe_cpu(text)


def describe_cpu(cpuinfo: str) -> str:
    """:func:`cpu_model` from the text of /proc/cpuinfo ("" where there is none)."""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        if not line.strip():
            break  # the first processor's block is enough
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    name = fields.get("model name") or platform.processor() or platform.machine()
    ids = [fields["vendor_id"]] if fields.get("vendor_id") else []
    ids += [f"{label} {fields[key]}" for key, label in _CPUINFO_FIELDS if fields.get(key)]
    return f"{name} ({' '.join(ids)})" if ids else name


def environment() -> dict[str, Any]:
    """Where a run started: float32 results can differ in their last digits between CPUs (the
    kernels take other instruction paths) and between thread counts (other summation orders), so
    the same seed gives the same result only where these match."""
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
    }


@cache
def code_version() -> str:
    """The git commit of the mhch checkout, or the package version when mhch is not running
    from a git checkout. Uncommitted changes to tracked files add ``-dirty-`` and the first 12
    hex digits of the sha256 of ``git diff HEAD``: two runs on different uncommitted code never
    share a version, and a kept diff can be matched to the runs it produced."""
    root = Path(__file__).resolve().parents[3]
    fallback = mhch.__version__
    if not (root / ".git").exists() or not (root / "src" / "mhch").is_dir():
        return fallback

    def git(*args: str) -> str:
        # --no-optional-locks: never refresh (write) the index just to read the status.
        out = subprocess.run(
            ["git", "--no-optional-locks", "-C", str(root), *args],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
        return out.stdout

    try:
        sha = git("rev-parse", "HEAD").strip()
        if not git("status", "--porcelain", "--untracked-files=no").strip():
            return sha
        diff = git("diff", "HEAD", "--no-color", "--no-ext-diff")
    except (OSError, subprocess.SubprocessError):
        return fallback
    return f"{sha}-dirty-{hashlib.sha256(diff.encode()).hexdigest()[:12]}"


def metrics_problem(run_dir: Path) -> str | None:
    """Why ``metrics.json`` does not hold a finished run's metrics (missing, unreadable, not JSON,
    not an object, no selected_epoch); None where it does."""
    path = Path(run_dir) / METRICS
    try:
        metrics = json.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        return f"{METRICS} cannot be read ({err.strerror or err})"
    except ValueError as err:
        return f"{METRICS} is not valid JSON ({err})"
    if not isinstance(metrics, dict):
        return f"{METRICS} holds {json.dumps(metrics)[:40]}, not an object of metrics"
    return (
        None
        if "selected_epoch" in metrics
        else f"{METRICS} has no selected_epoch: not a finished run's metrics"
    )


def is_complete(run_dir: Path) -> bool:
    """True when ``metrics.json`` exists and holds a finished run's metrics."""
    return metrics_problem(run_dir) is None


# metrics.json keys whose null says something (not degenerate), unlike a metric's null (undefined)
_NULLABLE_FLAGS = frozenset({"degenerate", "validation_degenerate"})


def read_metrics(run_dir: Path) -> dict[str, Any]:
    """A complete run's metrics.json, with each undefined metric (written null: strict JSON has
    no NaN) back as NaN, so a finished run's metrics read the same as the run returned them."""
    metrics = read_json(Path(run_dir) / METRICS, "test metrics")
    return {k: math.nan if v is None and k not in _NULLABLE_FLAGS else v for k, v in metrics.items()}


def read_config(run_dir: Path) -> RunConfig:
    path = Path(run_dir) / CONFIG
    raw = read_json(path, "run config")
    try:
        return RunConfig.model_validate(raw)
    except ValidationError as err:
        raise RunDirError(f"{path}: invalid run config: {describe_errors(err.errors())}") from None


def read_threshold(run_dir: Path, default: float) -> float:
    path = Path(run_dir) / THRESHOLD
    if not path.exists():
        return default
    raw = read_json(path, "threshold file")
    value = raw.get("threshold") if isinstance(raw, dict) else None
    if not isinstance(value, int | float) or not 0.0 <= float(value) <= 1.0:
        raise RunDirError(f'{path}: expected {{"threshold": p}} with p in [0, 1], got {raw!r}')
    return float(value)


def load_vocab(path: Path) -> Any:
    from mhch.text.vocab import Vocabulary  # raw-text support is optional: import only when used

    return Vocabulary.load(path)


@dataclass
class CheckedRun:
    """What :func:`check_run_dir` read and found consistent; nothing large is allocated."""

    run_dir: Path
    config: RunConfig
    meta: dict[str, Any]
    data_info: DataInfo  # embeddings=None: the pretrained table only initialises weights the file replaces
    vocab: Any | None
    raw_text: bool


_DATA_INFO_INTS = ("vocab_size", "pos_vocab_size")
_MAX_DIM = 2**63 - 1  # a tensor dimension is an int64; anything larger cannot even be described
_DATA_INFO_FLAGS = (
    "has_term_frequency",
    "has_pos",
    "has_sentiment_score",
    "has_satisfaction",
    "has_sentiment_labels",
)


def _whole_number(value: Any) -> int | None:
    """``value`` as an int when it is one (1e9 parsed from JSON is a float), else None."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    if isinstance(value, float) and not (math.isfinite(value) and value.is_integer()):
        return None
    return int(value)


def _check_data_info(raw: Any, path: Path) -> DataInfo:
    """meta.json's data_info, every field type- and range-checked (a hand-edited or damaged
    meta.json must not reach the model builder)."""
    where = f"{path}: data_info"
    if not isinstance(raw, dict):
        raise RunDirError(f"{where} must be a JSON object, got {raw!r}")
    fields: dict[str, Any] = {}
    for name in _DATA_INFO_INTS:
        if name not in raw and name != "vocab_size":
            continue
        value = _whole_number(raw.get(name))
        if value is None or not 1 <= value <= _MAX_DIM:
            raise RunDirError(f"{where}.{name} must be a positive integer, got {raw.get(name)!r}")
        fields[name] = value
    for name in _DATA_INFO_FLAGS:
        if name in raw:
            if not isinstance(raw[name], bool):
                raise RunDirError(f"{where}.{name} must be true or false, got {raw[name]!r}")
            fields[name] = raw[name]
    shape = raw.get("embeddings_shape")
    if shape is not None:
        dims = [_whole_number(d) for d in shape] if isinstance(shape, list) else []
        if len(dims) != 2 or any(d is None or not 1 <= d <= _MAX_DIM for d in dims):
            raise RunDirError(f"{where}.embeddings_shape must be [rows, dim] or null, got {shape!r}")
        if dims[0] > fields["vocab_size"]:
            raise RunDirError(
                f"{where}.embeddings_shape has {dims[0]} rows but vocab_size is {fields['vocab_size']}"
            )
    return DataInfo(**fields)


RAW_TEXT_FORMAT = "rssn-json"  # mhch.data.readers.raw_json.FORMAT_RAW: always text, never token ids


def _is_raw_text(config: RunConfig, meta: dict[str, Any]) -> bool:
    """Whether the run was trained on raw text (and so needs its vocabulary to tokenise). Runs
    record it in meta.json; older runs tell by their text options or their data's format."""
    recorded = meta.get("raw_text")
    if isinstance(recorded, bool):
        return recorded
    return bool(config.text) or meta.get("data_format") == RAW_TEXT_FORMAT


def _weight_shapes(path: Path) -> dict[str, list[int]]:
    """Tensor names and shapes from the safetensors header, without reading any tensor
    (safe_open also checks that the header covers the file exactly)."""
    if not path.exists():
        raise RunDirError(f"{path}: no selected weights yet (the run has not finished an epoch)")
    try:
        with safe_open(str(path), framework="pt") as handle:
            return {name: list(handle.get_slice(name).get_shape()) for name in handle.keys()}  # noqa: SIM118
    except Exception as err:  # safetensors raises its own error types for corrupt headers
        raise RunDirError(f"{path}: cannot read weights ({err})") from None


def _check_weights_fit(checked: CheckedRun, path: Path) -> None:
    """Build the model on the meta device (shapes only, no memory) and compare every
    parameter and buffer with the weights file's header."""
    config = checked.config
    found = _weight_shapes(path)
    try:
        with torch.device("meta"):
            model, _ = build_model(config.model, config.model_params, checked.data_info)
    except KeyError as err:  # unknown model name from the registry
        raise RunDirError(f"{checked.run_dir / CONFIG}: {err.args[0]}") from None
    except ValidationError as err:
        problems = describe_errors(err.errors(), unnamed="params")
        raise RunDirError(f"{checked.run_dir}: cannot build model {config.model!r}: {problems}") from None
    except (ValueError, TypeError, RuntimeError) as err:
        raise RunDirError(f"{checked.run_dir}: cannot build model {config.model!r}: {err}") from None
    expected = {name: list(t.shape) for name, t in model.state_dict().items()}
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    if missing or unexpected:
        raise RunDirError(
            f"{path}: weights do not fit model {config.model!r} "
            f"(missing {missing[:5]}, unexpected {unexpected[:5]})"
        )
    wrong = [name for name in expected if expected[name] != found[name]]
    if wrong:
        vocab_size = checked.data_info.vocab_size
        details = "; ".join(f"{n}: {found[n]} in the file, {expected[n]} expected" for n in wrong[:3])
        raise RunDirError(
            f"{path}: weights do not fit model {config.model!r} as {checked.run_dir / CONFIG} and "
            f"{checked.run_dir / META} describe it (data_info.vocab_size {vocab_size}): {details}"
        )


def check_run_dir(run_dir: Path) -> CheckedRun:
    """Check config, meta, vocabulary and weights of a run directory against each other,
    reading only JSON and the weights' header: a wrong vocab_size, a missing vocab.json of a
    raw-text run or weights of another model are refused here, before a model is built."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunDirError(f"{run_dir}: no such run directory")
    try:
        config = read_config(run_dir)
        meta = read_json(run_dir / META, "run metadata")
    except RunDirError:
        raise
    except ValueError as err:
        raise RunDirError(str(err)) from None
    if not isinstance(meta, dict) or "data_info" not in meta:
        raise RunDirError(f"{run_dir / META}: no data_info recorded; was this written by mhch train?")
    data_info = _check_data_info(meta["data_info"], run_dir / META)
    raw_text = _is_raw_text(config, meta)
    vocab_path = run_dir / VOCAB
    vocab = None
    if vocab_path.exists():
        try:
            vocab = load_vocab(vocab_path)
        except ValueError as err:
            raise RunDirError(str(err)) from None
        if len(vocab) > data_info.vocab_size:
            raise RunDirError(
                f"{vocab_path}: {len(vocab)} tokens, more than the model's "
                f"data_info.vocab_size {data_info.vocab_size} in {run_dir / META}"
            )
    elif raw_text:
        raise RunDirError(
            f"{vocab_path}: missing, but the run was trained on raw text: without its vocabulary "
            "text cannot be tokenised as in training; restore vocab.json or train the run again"
        )
    checked = CheckedRun(run_dir, config, meta, data_info, vocab, raw_text)
    _check_weights_fit(checked, run_dir / BEST_WEIGHTS)
    return checked


def load_run(run_dir: Path) -> LoadedRun:
    """Rebuild the model of a run directory with its selected (best) weights, in eval mode,
    after :func:`check_run_dir` found its files consistent."""
    checked = check_run_dir(run_dir)
    run_dir, config = checked.run_dir, checked.config
    weights_path = run_dir / BEST_WEIGHTS
    try:
        model, model_config = build_model(config.model, config.model_params, checked.data_info)
        state = load_weights(weights_path)
        try:
            missing, unexpected = model.load_state_dict(state, strict=False)
        except RuntimeError as err:  # shape mismatches
            raise RunDirError(f"{weights_path}: weights do not fit model {config.model!r}: {err}") from None
        if missing or unexpected:
            raise RunDirError(
                f"{weights_path}: weights do not fit model {config.model!r} "
                f"(missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]})"
            )
        model.eval()
        threshold = read_threshold(run_dir, config.threshold)
        metrics = read_metrics(run_dir) if is_complete(run_dir) else None
    except KeyError as err:  # unknown model name from the registry
        raise RunDirError(f"{run_dir}: {err.args[0]}") from None
    truncation = model.truncation
    return LoadedRun(
        run_dir=run_dir,
        config=config,
        model=model,
        model_config=model_config,
        data_info=checked.data_info,
        vocab=checked.vocab,
        threshold=threshold,
        meta=checked.meta,
        truncation=truncation,
        metrics=metrics,
    )
