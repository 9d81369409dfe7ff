"""What one training run is: model, data, split, seed and the optimiser settings.

A run directory stores the resolved config; resuming compares against it, so every field
that changes the result belongs here and nothing else does.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictInt,
    field_validator,
    model_validator,
)

from mhch.catalog import TrainingDefaults, get_spec
from mhch.text.word2vec import Word2VecParams


def _numpy_int(value: Any) -> Any:
    return int(value) if isinstance(value, np.integer) else value


# A count: JSON/TOML true is not 1 epoch, and "3" or 3.0 are typos, not counts; a numpy integer
# (seeds from np.arange) is one.
Count = Annotated[StrictInt, BeforeValidator(_numpy_int)]


class RunConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    model: str  # registry name: dami, rssn, logreg, cem-rssn-u, ...
    model_params: dict[str, Any] = Field(default_factory=dict)  # validated by the model's own config class
    data: str  # registry dataset name, or a path to a .json/.jsonl dialogue file
    data_dir: str | None = None  # where registry datasets live (else $MHCH_DATA_DIR)
    fold: Count = 0  # public-subset fold (ignored with an original split)
    n_folds: Count = 5
    seed: Count = 0
    epochs: Count | None = None  # None = the model's documented default (TrainingDefaults)
    batch_size: Count | None = None
    lr: float | None = None
    weight_decay: float | None = None
    max_steps_per_epoch: Count | None = None  # tiny runs (tests, quick profile)
    threshold: float = 0.5
    # Weight of transferable utterances in the handoff loss (> 0), for corpora where transfers
    # are rare; None (the default) keeps the papers' unweighted loss.
    handoff_class_weight: float | None = None
    dami_shuffle_bug: bool = (
        False  # docs/design/dami.md D13: reproduce the original's TF/sentiment mis-pairing
    )
    text: dict[str, Any] = Field(default_factory=dict)  # raw-text options (tokeniser, vocab limits, ...)
    # Where the embedding table starts (mhch.training.word_vectors): "dataset" = the dataset's own
    # vectors, else random; "word2vec" = the dataset's own, else word2vec trained on this run's
    # training part; "word2vec-only" = always that word2vec, even where the dataset has vectors.
    word_vectors: Literal["dataset", "word2vec", "word2vec-only"] = "dataset"
    # A dataset in ``data``'s word ids whose dialogues join the training part only (never
    # validation or test), e.g. "ssa-makeup-train" for makeup2 (mhch.training.extra_train).
    # Its handoff labels: None = none (sentiment and satisfaction train the user network),
    # "silver" = the gold-sentiment rule's (mhch.data.silver; a proxy, never a default).
    extra_train: str | None = None
    extra_train_labels: Literal["silver"] | None = None
    # A dataset in ``data``'s word ids whose utterances join the word2vec corpus only (with
    # word_vectors "word2vec" / "word2vec-only"; never the epochs, validation or test), e.g.
    # "ssa-makeup-train": more unlabelled text for the vectors (mhch.training.word_vectors).
    word2vec_extra_text: str | None = None
    # Passes of word2vec over its corpus (with word_vectors "word2vec" / "word2vec-only"); None =
    # gensim's 5, which suits large corpora: on a few hundred dialogues most rows stay near their
    # tiny initial values (docs/data.md §10).
    word2vec_epochs: Count | None = None
    device: str = "cpu"

    @field_validator("word2vec_epochs")
    @classmethod
    def _default_passes_are_the_default(cls, value: int | None) -> int | None:
        # an explicit 5 trains the default vectors, so it names the default run and setting
        return None if value == Word2VecParams.epochs else value

    @model_validator(mode="after")
    def _check_ranges(self) -> RunConfig:
        for name in ("epochs", "batch_size", "max_steps_per_epoch", "word2vec_epochs"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        for name in ("lr", "weight_decay"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold must be in [0, 1], got {self.threshold}")
        if self.text:  # checked here, not only where the data turns out to be raw text
            from mhch.text.prepare import parse_text_options

            parse_text_options(dict(self.text))
        if self.extra_train_labels is not None and self.extra_train is None:
            raise ValueError(f"extra_train_labels={self.extra_train_labels!r} needs extra_train (a dataset)")
        if self.word2vec_extra_text is not None and self.word_vectors == "dataset":
            raise ValueError(
                f"word2vec_extra_text={self.word2vec_extra_text!r} adds text to word2vec's corpus, so it "
                "needs word_vectors 'word2vec' or 'word2vec-only' (it is 'dataset')"
            )
        if self.word2vec_epochs is not None and self.word_vectors == "dataset":
            raise ValueError(
                f"word2vec_epochs={self.word2vec_epochs} sets how word2vec trains, so it needs word_vectors "
                "'word2vec' or 'word2vec-only' (it is 'dataset')"
            )
        weight = self.handoff_class_weight
        if weight is not None and not (weight > 0 and math.isfinite(weight)):
            raise ValueError(f"handoff_class_weight must be a finite number > 0, got {weight}")
        return self

    def training_defaults(self) -> TrainingDefaults:
        return get_spec(self.model).training

    def resolved(self) -> RunConfig:
        """A copy with every ``None`` optimiser field filled from the model's TrainingDefaults."""
        defaults = self.training_defaults()
        filled = {
            "epochs": defaults.epochs if self.epochs is None else self.epochs,
            "batch_size": defaults.batch_size if self.batch_size is None else self.batch_size,
            "lr": defaults.lr if self.lr is None else self.lr,
            "weight_decay": defaults.weight_decay if self.weight_decay is None else self.weight_decay,
        }
        return self.model_copy(update=filled)
