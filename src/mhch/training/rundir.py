"""Run directories: what is in one, whether it is complete, and loading a trained model back.

```
RUN/config.json       the resolved RunConfig
RUN/meta.json         seed, data fingerprint, code version, protocol, fold, mode/preset, torch version,
                      DataInfo (so the model can be rebuilt without the dataset), selection metric
RUN/epochs.jsonl      one line per completed epoch
RUN/checkpoint.pt     resume state after the last completed epoch
RUN/best.safetensors  weights of the selected epoch
RUN/metrics.json      test metrics + selected_epoch + validation_best; presence = complete
RUN/vocab.json        vocabulary of raw-text runs
RUN/threshold.json    optional {"threshold": p} chosen after training; overrides config.threshold
```
"""

from __future__ import annotations

import json
import subprocess
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

from pydantic import ValidationError

import mhch
from mhch.catalog import DataInfo, ModelConfig, build_model
from mhch.data.batching import Truncation
from mhch.models.base import MHCHModel
from mhch.training.checkpoint import load_weights, read_json
from mhch.training.config import RunConfig
from mhch.training.data import data_info_from_dict

__all__ = [
    "BEST_WEIGHTS",
    "CHECKPOINT",
    "CONFIG",
    "EPOCHS",
    "META",
    "METRICS",
    "THRESHOLD",
    "VOCAB",
    "LoadedRun",
    "RunDirError",
    "code_version",
    "is_complete",
    "load_run",
]

CONFIG = "config.json"
META = "meta.json"
EPOCHS = "epochs.jsonl"
CHECKPOINT = "checkpoint.pt"
BEST_WEIGHTS = "best.safetensors"
METRICS = "metrics.json"
VOCAB = "vocab.json"
THRESHOLD = "threshold.json"


class RunDirError(ValueError):
    """A run directory that is missing, incomplete or inconsistent."""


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


@cache
def code_version() -> str:
    """The git commit of the mhch checkout (with "-dirty" for uncommitted changes), or the
    package version when mhch is not running from a git checkout."""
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
        return out.stdout.strip()

    try:
        sha = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return fallback
    return f"{sha}-dirty" if dirty else sha


def is_complete(run_dir: Path) -> bool:
    """True when ``metrics.json`` exists and holds a finished run's metrics."""
    path = Path(run_dir) / METRICS
    try:
        metrics = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(metrics, dict) and "selected_epoch" in metrics


def read_config(run_dir: Path) -> RunConfig:
    path = Path(run_dir) / CONFIG
    raw = read_json(path, "run config")
    try:
        return RunConfig.model_validate(raw)
    except ValidationError as err:
        raise RunDirError(f"{path}: invalid run config: {err}") from None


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


def load_run(run_dir: Path) -> LoadedRun:
    """Rebuild the model of a run directory with its selected (best) weights, in eval mode."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunDirError(f"{run_dir}: no such run directory")
    try:
        config = read_config(run_dir)
        meta = read_json(run_dir / META, "run metadata")
        if not isinstance(meta, dict) or "data_info" not in meta:
            raise RunDirError(f"{run_dir / META}: no data_info recorded; was this written by mhch train?")
        data_info = data_info_from_dict(meta["data_info"])
        model, model_config = build_model(config.model, config.model_params, data_info)
        weights_path = run_dir / BEST_WEIGHTS
        if not weights_path.exists():
            raise RunDirError(f"{weights_path}: no selected weights yet (the run has not finished an epoch)")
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
        vocab = load_vocab(run_dir / VOCAB) if (run_dir / VOCAB).exists() else None
        threshold = read_threshold(run_dir, config.threshold)
        metrics = read_json(run_dir / METRICS, "test metrics") if is_complete(run_dir) else None
    except KeyError as err:  # unknown model name from the registry
        raise RunDirError(f"{run_dir}: {err.args[0]}") from None
    truncation = model.truncation
    return LoadedRun(
        run_dir=run_dir,
        config=config,
        model=model,
        model_config=model_config,
        data_info=data_info,
        vocab=vocab,
        threshold=threshold,
        meta=meta,
        truncation=truncation,
        metrics=metrics,
    )
