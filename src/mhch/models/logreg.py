"""The handoff floor: per-utterance logistic regression, as strong as a linear model gets.

p(transferable at t) = sigmoid(z_t), with z_t a sum of learnt weights over the features of
utterance t and of utterance t-1 only, so the model is causal and streams with a state of one
utterance. Two feature sets (``LogRegConfig.features``):

- ``"tfidf"`` (the default): the L2-normalised TF-IDF vector of utterance t's tokens, the same of
  utterance t-1 (its own weights), the customer/agent role of t and of t-1, and a log2 bucket
  of t's position (1, 2-3, 4-7, ..., 128+). The loss weighs the classes balanced
  (transferable utterances times n_normal / n_transferable of the training labels).
- ``"bow"``: the first baseline, kept to reproduce its results: raw token counts of utterance t
  and its role, unweighted loss.

The idf and the class ratio are statistics of the training part: the trainer hands the model
the training dialogues once (:meth:`LogisticRegression.fit_training_part`), never validation or
test. The idf lives in a buffer, so the saved weights carry it.

TF-IDF as scikit-learn's TfidfVectorizer defaults, with utterances as documents: tf = count,
idf = ln((1 + n) / (1 + df)) + 1, vector L2-normalised. Tokens absent from the training part
get idf 0: like a vocabulary fitted on the training part, they neither score nor dilute the
norm (their weights could never have been trained).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from pydantic import model_validator
from torch import nn

from mhch.data.batching import Batch
from mhch.data.schema import Dialogue, Handoff
from mhch.models.base import MHCHModel, ModelOutput
from mhch.models.layers import check_id_range
from mhch.models.registry import DataInfo, ModelConfig, ModelSpec, TrainingDefaults, register

POSITION_BUCKETS = 8  # log2 buckets of the 0-based position t: {0}, {1,2}, {3..6}, ..., {127, ...}
Features = Literal["tfidf", "bow"]
ClassWeight = Literal["balanced", "none"]


class LogRegConfig(ModelConfig):
    """``features`` picks a preset; ``previous``, ``position`` and ``class_weight`` left unset
    take the preset's value (tfidf: on, on, balanced; bow: off, off, none) and can be set
    either way for ablations. Validation fills them in, so run records show every choice."""

    features: Features = "tfidf"
    use_role: bool = True  # the customer/agent indicator of t (and of t-1 with ``previous``)
    previous: bool | None = None  # features of utterance t-1
    position: bool | None = None  # log2 position bucket of t
    class_weight: ClassWeight | None = None  # "balanced": from the training labels' ratio

    @model_validator(mode="after")
    def _fill_preset(self) -> LogRegConfig:
        strong = self.features == "tfidf"
        if self.previous is None:
            self.previous = strong
        if self.position is None:
            self.position = strong
        if self.class_weight is None:
            self.class_weight = "balanced" if strong else "none"
        return self


@dataclass(frozen=True)
class StreamState:
    """What a live conversation needs besides the new utterance: how many utterances came
    before it, and utterance t-1's contribution to the next logit (None at the start)."""

    position: int = 0
    previous_logit: torch.Tensor | None = None


class LogisticRegression(MHCHModel):
    is_causal = True
    # Present only with the features that use them (see __init__).
    idf: torch.Tensor
    previous_token_weights: nn.EmbeddingBag
    previous_role_weight: nn.Parameter
    position_weights: nn.Parameter

    def input_features(self) -> frozenset[str]:
        return frozenset()  # token ids and roles only

    def __init__(
        self,
        vocab_size: int,
        use_role: bool = True,
        *,
        features: Features = "tfidf",
        previous: bool = True,
        position: bool = True,
        class_weight: ClassWeight = "balanced",
    ) -> None:
        super().__init__()
        if vocab_size < 1:
            raise ValueError(f"vocab_size must be >= 1, got {vocab_size}")
        if features not in ("tfidf", "bow"):
            raise ValueError(f"features must be 'tfidf' or 'bow', got {features!r}")
        if class_weight not in ("balanced", "none"):
            raise ValueError(f"class_weight must be 'balanced' or 'none', got {class_weight!r}")
        self.features = features
        self.use_role = use_role
        self.use_previous = previous
        self.use_position = position
        self.class_weight = class_weight
        self._own_weight: float | None = None  # the weight class_weight gave (fit_training_part)
        # padding_idx=0 keeps pad tokens out of the sums; mode="sum" makes repeated tokens count.
        self.token_weights = nn.EmbeddingBag(vocab_size, 1, mode="sum", padding_idx=0)
        nn.init.zeros_(self.token_weights.weight)
        self.role_weight = nn.Parameter(torch.zeros(1))
        self.bias = nn.Parameter(torch.zeros(1))
        # Only the parts in use exist, so a "bow" model has exactly the first baseline's weights.
        if features == "tfidf":
            # idf 1 for every real token until fit_training_part sets the training part's.
            idf = torch.ones(vocab_size)
            idf[0] = 0.0
            self.register_buffer("idf", idf)
        if previous:
            self.previous_token_weights = nn.EmbeddingBag(vocab_size, 1, mode="sum", padding_idx=0)
            nn.init.zeros_(self.previous_token_weights.weight)
            self.previous_role_weight = nn.Parameter(torch.zeros(1))
        if position:
            self.position_weights = nn.Parameter(torch.zeros(POSITION_BUCKETS))

    # ------------------------------------------------------------------ training statistics

    def fit_training_part(self, dialogues: Sequence[Dialogue]) -> None:
        """The idf (tfidf features) and the balanced class weight from the training dialogues."""
        if self.features == "tfidf":
            self.idf.copy_(_idf(dialogues, self.idf.numel()).to(self.idf))
        if self.class_weight == "balanced":
            self.handoff_class_weight = _balanced_weight(dialogues)
        self._own_weight = self.handoff_class_weight

    def describe(self) -> dict[str, Any]:
        # "given": the trainer replaced the weight class_weight gave (RunConfig.handoff_class_weight)
        own = self.handoff_class_weight == self._own_weight
        return {
            "mode": None,
            "features": self.features,
            "previous": self.use_previous,
            "position": self.use_position,
            "class_weight": self.class_weight if own else "given",
            "handoff_class_weight": self.handoff_class_weight,
        }

    # ------------------------------------------------------------------ scoring

    def _bag_weights(self, token_ids: torch.Tensor) -> torch.Tensor | None:
        """Per-occurrence weights that make the bag sum the L2-normalised TF-IDF vector
        (None: raw counts). A token occurring c times gets idf / norm at each occurrence."""
        if self.features == "bow":
            return None
        idf = self.idf[token_ids]  # [N, L]; the pad id has idf 0
        n, width = token_ids.shape
        rows = torch.arange(n, device=token_ids.device).unsqueeze(1).expand(n, width)
        real = token_ids != 0
        keys = rows[real] * self.idf.numel() + token_ids[real]
        unique, counts = torch.unique(keys, return_counts=True)
        # ||v||^2 = sum over distinct tokens of (count * idf)^2, gathered per utterance.
        values = (counts.to(idf.dtype) * self.idf[unique % self.idf.numel()]) ** 2
        squared = idf.new_zeros(n).index_add_(0, unique // self.idf.numel(), values)
        return idf / squared.sqrt().clamp(min=1e-12).unsqueeze(1)

    def _logits(
        self, batch: Batch, positions: torch.Tensor, first_previous: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Flat logits [N] of the batch's utterances at 0-based ``positions`` [N], and each
        utterance's contribution as the previous one of the next [N] (None without
        ``previous``). The contribution of row i feeds row i + 1 of the same dialogue;
        ``first_previous`` feeds row 0 (streaming), else row 0 and every dialogue start get 0."""
        check_id_range(batch, batch.token_ids, self.token_weights.num_embeddings)
        weights = self._bag_weights(batch.token_ids)
        is_customer = batch.is_customer[batch.mask].to(self.bias.dtype)
        logits = self.token_weights(batch.token_ids, per_sample_weights=weights).squeeze(-1) + self.bias
        if self.use_role:
            logits = logits + self.role_weight * is_customer
        if self.use_position:
            logits = logits + self.position_weights[position_buckets(positions)]
        if not self.use_previous:
            return logits, None
        as_previous = self.previous_token_weights(batch.token_ids, per_sample_weights=weights).squeeze(-1)
        if self.use_role:
            as_previous = as_previous + self.previous_role_weight * is_customer
        start = as_previous.new_zeros(1) if first_previous is None else first_previous.reshape(1)
        shifted = torch.cat([start, as_previous[:-1]])
        # A dialogue's first utterance (position 0) has no previous one, whatever row precedes it.
        logits = logits + torch.where(positions > 0, shifted, torch.zeros_like(shifted))
        return logits, as_previous

    @staticmethod
    def _output(batch: Batch, flat_logits: torch.Tensor) -> ModelOutput:
        logits = flat_logits.new_zeros(batch.mask.shape)
        logits[batch.mask] = flat_logits
        # sigmoid(-z) rather than 1 - sigmoid(z): keeps p(normal) accurate when p(transferable) is near 1.
        probs = torch.stack([torch.sigmoid(-logits), torch.sigmoid(logits)], dim=-1)
        return ModelOutput(handoff_probs=probs)

    def forward(self, batch: Batch) -> ModelOutput:
        grid = torch.arange(batch.mask.shape[1], device=batch.mask.device).expand_as(batch.mask)
        flat_logits, _ = self._logits(batch, grid[batch.mask], None)
        return self._output(batch, flat_logits)

    def init_stream(self) -> StreamState:
        return StreamState()

    def stream_step(self, state: StreamState, utterance: Batch) -> tuple[ModelOutput, StreamState]:
        """Score one new utterance from it, its position and utterance t-1's contribution."""
        if int(utterance.mask.sum()) != 1:
            raise ValueError(f"stream_step takes a batch of one utterance, got {int(utterance.mask.sum())}")
        positions = torch.full((1,), state.position, dtype=torch.long, device=utterance.mask.device)
        flat_logits, as_previous = self._logits(utterance, positions, state.previous_logit)
        following = StreamState(state.position + 1, None if as_previous is None else as_previous.detach())
        return self._output(utterance, flat_logits), following


def position_buckets(positions: torch.Tensor) -> torch.Tensor:
    """floor(log2(t + 1)) of 0-based positions, capped at the last bucket; integer arithmetic."""
    edges = 2 ** torch.arange(1, POSITION_BUCKETS, device=positions.device)
    return (positions.unsqueeze(-1) + 1 >= edges).sum(-1)


def _idf(dialogues: Sequence[Dialogue], vocab_size: int) -> torch.Tensor:
    """Smooth idf over the utterances of ``dialogues``; 0 for the pad id and for tokens that
    occur in none of them."""
    document_frequency = torch.zeros(vocab_size, dtype=torch.float64)
    n = 0
    for dialogue in dialogues:
        for utterance in dialogue.utterances:
            n += 1
            distinct = {t for t in utterance.token_ids or () if 0 < t < vocab_size}
            if distinct:
                document_frequency[torch.tensor(sorted(distinct))] += 1
    idf = torch.log((1.0 + n) / (1.0 + document_frequency)) + 1.0
    idf[document_frequency == 0] = 0.0
    return idf.to(torch.float32)


def _balanced_weight(dialogues: Sequence[Dialogue]) -> float | None:
    """n_normal / n_transferable of the labelled utterances: the ratio of scikit-learn's
    class_weight="balanced" weights. None (unweighted) when either class is missing."""
    labels = [u.label for d in dialogues for u in d.utterances if u.label is not None]
    transferable = sum(1 for label in labels if int(label) == int(Handoff.TRANSFERABLE))
    normal = len(labels) - transferable
    if transferable == 0 or normal == 0:
        return None
    weight = normal / transferable
    return weight if math.isfinite(weight) else None


def build(config: ModelConfig, data: DataInfo) -> LogisticRegression:
    if not isinstance(config, LogRegConfig):
        raise TypeError(f"logistic regression needs a LogRegConfig, got {type(config).__name__}")
    assert config.previous is not None and config.position is not None and config.class_weight is not None
    return LogisticRegression(
        data.vocab_size,
        use_role=config.use_role,
        features=config.features,
        previous=config.previous,
        position=config.position,
        class_weight=config.class_weight,
    )


TRAINING = TrainingDefaults(lr=1e-2, weight_decay=1e-5, epochs=20, batch_size=32, selection_metric="f1")

register(
    ModelSpec(
        name="logreg",
        description=(
            "per-utterance logistic regression (causal floor): TF-IDF of the utterance and the previous "
            "one, roles, position, balanced classes; --param features=bow for raw counts and role only"
        ),
        config_cls=LogRegConfig,
        build=build,
        training=TRAINING,
    )
)
