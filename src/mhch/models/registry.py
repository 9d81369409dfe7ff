"""Name -> model builder, with validated hyperparameters and documented training defaults.

``--model dami`` etc. resolve here. Each entry pairs a pydantic config (the model's own
hyperparameters, ``mode`` included) with the training defaults from its design doc.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict

from mhch.data.batching import NO_TRUNCATION, Truncation
from mhch.models.base import MHCHModel


@dataclass(frozen=True)
class DataInfo:
    """What a model needs to know about the data, and nothing about files."""

    vocab_size: int  # rows of the embedding table (max token id + 1 at least)
    embeddings: np.ndarray | None = None  # [V, E] pretrained vectors, or None for random
    pos_vocab_size: int = 52
    has_term_frequency: bool = False
    has_pos: bool = False
    has_sentiment_score: bool = False
    has_satisfaction: bool = False
    has_sentiment_labels: bool = False


class ModelConfig(BaseModel):
    """Base of every model's hyperparameters. Unknown keys are errors, not silently ignored."""

    model_config = ConfigDict(extra="forbid")


class TrainingDefaults(BaseModel):
    model_config = ConfigDict(extra="forbid")

    lr: float
    weight_decay: float  # coupled L2 (torch Adam weight_decay), as the originals' l2_loss
    epochs: int
    batch_size: int
    selection_metric: str  # key of the validation metrics dict, maximised strictly
    truncation: tuple[int | None, int | None] = (None, None)  # (max utterances, max tokens)
    shuffle_seed_offset: int = 7  # originals reshuffle with random.seed(epoch + 7)

    def truncation_limits(self) -> Truncation:
        u, t = self.truncation
        return Truncation(max_utterances=u, max_tokens=t) if (u or t) else NO_TRUNCATION


@dataclass(frozen=True)
class ModelSpec:
    name: str
    description: str
    config_cls: type[ModelConfig]
    build: Callable[[ModelConfig, DataInfo], MHCHModel]
    training: TrainingDefaults
    backbone: str | None = None  # the wrapped model's name for a CEM model, else None

    @property
    def is_cem(self) -> bool:
        return self.backbone is not None


_REGISTRY: dict[str, ModelSpec] = {}


def register(spec: ModelSpec) -> ModelSpec:
    if spec.name in _REGISTRY:
        raise ValueError(f"model {spec.name!r} registered twice")
    _REGISTRY[spec.name] = spec
    return spec


def _load_builtin() -> None:
    # Importing the modules registers their models; kept lazy so `import mhch` stays light.
    import importlib

    for module in ("mhch.models.dami", "mhch.models.rssn", "mhch.models.logreg", "mhch.cem.variants"):
        importlib.import_module(module)


def get_spec(name: str) -> ModelSpec:
    _load_builtin()
    try:
        return _REGISTRY[name]
    except KeyError:
        known = ", ".join(sorted(_REGISTRY)) or "(none)"
        raise KeyError(f"unknown model {name!r}; known models: {known}") from None


def model_names() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


def build_model(name: str, params: dict | None, data: DataInfo) -> tuple[MHCHModel, ModelConfig]:
    spec = get_spec(name)
    config = spec.config_cls.model_validate(params or {})
    return spec.build(config, data), config
