"""The register() mechanism: name -> model builder, with validated hyperparameters and documented
training defaults.

Each model family module registers its names when imported (``register(ModelSpec(...))``); the
lookups here see only the families imported so far. Use :mod:`mhch.catalog`, which imports every
family, to resolve ``--model dami`` etc. This layer imports no model family (and never CEM).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict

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


class MissingLabelsError(ValueError):
    """A model's auxiliary task needs labels the run's data do not carry (e.g. satisfaction on
    Clothing). Raised by a model's ``build``; the trainer adds the dataset's name."""


def require_labels(
    data: DataInfo, model: str, *, satisfaction: bool = False, sentiment: bool = False
) -> None:
    """Refuse to build ``model`` on data without the auxiliary labels it trains on."""
    missing = [
        what
        for what, needed, has in (
            ("dialogue satisfaction", satisfaction, data.has_satisfaction),
            ("utterance sentiment", sentiment, data.has_sentiment_labels),
        )
        if needed and not has
    ]
    if missing:
        raise MissingLabelsError(
            f"{model} trains on {' and '.join(missing)} labels and the data carry none; use a dataset "
            "with them (makeup2, whose dialogues have satisfaction and utterance sentiment)"
        )


class ModelConfig(BaseModel):
    """Base of every model's hyperparameters. Unknown keys are errors, not silently ignored."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class TrainingDefaults(BaseModel):
    """A model's documented optimiser settings. How batches are truncated is not here: it is the
    built model's own ``truncation`` (from its config, e.g. ``slots``)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    lr: float
    weight_decay: float  # coupled L2 (torch Adam weight_decay), as the originals' l2_loss
    epochs: int
    batch_size: int
    selection_metric: str  # key of the validation metrics dict, maximised strictly
    shuffle_seed_offset: int = 7  # originals reshuffle with random.seed(epoch + 7)


@dataclass(frozen=True)
class ModelSpec:
    name: str
    description: str
    config_cls: type[ModelConfig]
    build: Callable[[ModelConfig, DataInfo], MHCHModel]
    training: TrainingDefaults
    backbone: str | None = None  # the wrapped model's name for a CEM model, else None
    # CEM models: the registered backbone run that differs from this one only by CEM (same
    # utterance vector, selection metric, batch, epochs, lr); docs/design/cem.md D21.
    like_for_like: str | None = None
    # True for a model with a user network (sentiment/satisfaction heads trained by their own
    # losses): only such a model learns from dialogues without handoff labels (RunConfig.extra_train).
    user_network: bool = False
    # True for a model the trainer pretrains with masked language modelling (models/base.py
    # MaskedLMModel) on the training part's utterances, and on extra_train dialogues if a run
    # names them: such a model learns from dialogues without handoff labels too.
    masked_lm: bool = False

    @property
    def is_cem(self) -> bool:
        return self.backbone is not None


_REGISTRY: dict[str, ModelSpec] = {}


def register(spec: ModelSpec) -> ModelSpec:
    if spec.name in _REGISTRY:
        raise ValueError(f"model {spec.name!r} registered twice")
    _REGISTRY[spec.name] = spec
    return spec


class UnknownModelError(KeyError, ValueError):
    """A model name nothing registered: a KeyError for lookups, a ValueError for a bad argument."""

    def __str__(self) -> str:  # KeyError's str() would quote the whole message
        return str(self.args[0]) if self.args else ""


def get_spec(name: str) -> ModelSpec:
    """The spec registered under ``name`` (by a family module already imported)."""
    try:
        return _REGISTRY[name]
    except KeyError:
        import difflib

        known = ", ".join(sorted(_REGISTRY)) or "(none)"
        close = difflib.get_close_matches(str(name), list(_REGISTRY), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise UnknownModelError(f"unknown model {name!r}{hint} (known models: {known})") from None


def model_names() -> list[str]:
    """Registered names, sorted."""
    return sorted(_REGISTRY)


def build_model(name: str, params: dict | None, data: DataInfo) -> tuple[MHCHModel, ModelConfig]:
    """Validate ``params`` with the model's config class and build it for ``data``."""
    spec = get_spec(name)
    config = spec.config_cls.model_validate(params or {})
    return spec.build(config, data), config
