"""What every MHCH model returns, and the loss pieces shared by models and CEM."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeGuard, runtime_checkable

import torch

from mhch.data.batching import IGNORE, NO_TRUNCATION, Batch, Truncation
from mhch.data.schema import Dialogue

LOG_EPS = 1e-9  # the originals' log(p + 1e-9)
MASK_FILL = -(2.0**32 - 1)  # the originals' finite "minus infinity": fully masked rows stay uniform


@dataclass
class ModelOutput:
    """Outputs on the batch's [B, T] grid (T = batch.max_dialogue_length).

    handoff_probs: [B, T, 2] probabilities (normal, transferable); rows outside the mask are
        arbitrary and must be ignored.
    sentiment_probs: [B, T, 3] local sentiment from a user network (negative, neutral,
        positive), or None for models without one (DAMI, baselines).
    satisfaction_probs: [B, 3] dialogue satisfaction, or None.
    pooling_weights: [B, T] satisfaction pooling weights over utterances, or None.
    extras: anything else a model wants to expose (attention maps, user state, ...).
    """

    handoff_probs: torch.Tensor
    sentiment_probs: torch.Tensor | None = None
    satisfaction_probs: torch.Tensor | None = None
    pooling_weights: torch.Tensor | None = None
    extras: dict[str, torch.Tensor] = field(default_factory=dict)

    @property
    def transfer_probability(self) -> torch.Tensor:
        return self.handoff_probs[..., 1]


@dataclass
class LossTerms:
    total: torch.Tensor
    parts: dict[str, float] = field(default_factory=dict)


def dialogue_mean(per_utterance: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Masked mean over each dialogue's utterances, then mean over dialogues (the
    reduction of both original trainers). Dialogues with no scored utterance are skipped."""
    m = mask.to(per_utterance.dtype)
    counts = m.sum(dim=1)
    per_dialogue = (per_utterance * m).sum(dim=1) / counts.clamp(min=1)
    has_any = counts > 0
    if not bool(has_any.any()):
        return per_utterance.sum() * 0.0
    return per_dialogue[has_any].mean()


def transfer_weighted(
    per_utterance: torch.Tensor, batch: Batch, transfer_weight: float | None
) -> torch.Tensor:
    """``per_utterance`` with transferable utterances' terms times ``transfer_weight`` (None:
    unchanged, the papers' loss). The dialogue mean still divides by the utterance count."""
    if transfer_weight is None:
        return per_utterance
    weights = torch.where(batch.labels == 1, float(transfer_weight), 1.0).to(per_utterance.dtype)
    return per_utterance * weights


def handoff_nll(probs: torch.Tensor, batch: Batch, transfer_weight: float | None = None) -> torch.Tensor:
    """-log(p[gold] + 1e-9) averaged per dialogue then over the batch (DAMI and RSSN);
    ``transfer_weight`` scales the transferable utterances' terms (see :func:`transfer_weighted`)."""
    scored = batch.mask & (batch.labels != IGNORE)
    gold = batch.labels.clamp(min=0)
    p_gold = probs.gather(-1, gold.unsqueeze(-1)).squeeze(-1)
    return dialogue_mean(transfer_weighted(-torch.log(p_gold + LOG_EPS), batch, transfer_weight), scored)


def satisfaction_nll(probs: torch.Tensor, batch: Batch) -> torch.Tensor:
    """-log(z[gold] + 1e-9) over dialogues that carry a satisfaction label."""
    has = batch.satisfaction != IGNORE
    if not bool(has.any()):
        return probs.sum() * 0.0
    gold = batch.satisfaction[has]
    return -torch.log(probs[has].gather(-1, gold.unsqueeze(-1)).squeeze(-1) + LOG_EPS).mean()


def customer_sentiment_nll(probs: torch.Tensor, batch: Batch) -> torch.Tensor:
    """-log(ℓ_t[gold] + 1e-9) over labelled customer utterances, per dialogue then batch: RSSN's
    optional local-sentiment term (docs/design/rssn.md D12), which CEM adds the same way."""
    scored = batch.mask & batch.is_customer & (batch.sentiment != IGNORE)
    gold = batch.sentiment.clamp(min=0)
    p_gold = probs.gather(-1, gold.unsqueeze(-1)).squeeze(-1)
    return dialogue_mean(-torch.log(p_gold + LOG_EPS), scored)


def masked_softmax(scores: torch.Tensor, keep: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Softmax with excluded entries set to the originals' finite fill, so a row with
    nothing kept comes out uniform instead of NaN."""
    return torch.softmax(scores.masked_fill(~keep, MASK_FILL), dim=dim)


def check_encoded(encoded: torch.Tensor, batch: Batch, width: int, model: str) -> None:
    """``forward_encoded``'s input: one row of ``width`` per real utterance of ``batch``."""
    rows = int(batch.mask.sum())
    if encoded.shape != (rows, width):
        raise ValueError(
            f"{model}.forward_encoded: encoded must be [{rows}, {width}] (one row per real "
            f"utterance of the batch), got {list(encoded.shape)}"
        )


def one_live_utterance(model: torch.nn.Module, batch: Batch) -> bool:
    """Whether ``encode_utterances`` may use the model's single-row stream kernels: one
    utterance, eval mode, no autograd (their lookup tables are inference tensors)."""
    return not (model.training or torch.is_grad_enabled()) and batch.mask.shape == (1, 1)


class MHCHModel(torch.nn.Module):
    """Base class: ``forward(batch) -> ModelOutput`` and ``loss(output, batch) -> LossTerms``.

    The contract every caller (trainer, predictor, report) relies on, so none of them probes:
    - ``is_causal``: True when the handoff output (and any user state) at utterance t depends
      only on utterances 1..t; only such models may be served live.
    - ``truncation``: how batches for this model must be collated, derived from the model's
      own config (the one home of a model's utterance/token limits).
    - ``describe()``: what configuration produced this model's outputs, for run records:
      always ``mode`` ("faithful" / "causal", None where the model has no such switch),
      plus whatever the model adds (a CEM model its ``preset`` and ``variant``).
    - ``on_epoch_start(epoch)``: called by the trainer before each epoch (1-based); returning
      True asks the trainer to clear the optimiser's state (moments, step count) before the
      epoch, e.g. when a training phase changes (docs/design/cem.md D19).
    - ``selectable_epoch(epoch)``: whether the weights after that epoch may be selected on
      validation; False for an epoch that does not train the handoff output (CEM's cost
      pretraining, docs/design/cem.md D20).
    - ``fit_training_part(dialogues)``: called by the trainer once per run, after building and
      before the first epoch (and before a resumed run reloads its weights), with the dialogues
      of the training part only, never validation or test. A model that needs statistics of
      its training data (logreg's idf and class ratio) takes them here; what its forward uses
      must live in buffers, so that saved weights carry it.
    - A model that also implements :class:`MaskedLMModel` (``bert``, ``bert-lstm``) is pretrained
      by the trainer with masked language modelling before its first epoch.
    """

    is_causal: bool = False
    # Weight of transferable utterances in the handoff loss, for corpora where transfers are
    # rare; set by the trainer from RunConfig.handoff_class_weight when that is given (else a
    # model may set its own in fit_training_part, as logreg's balanced default). None: the
    # papers' loss.
    handoff_class_weight: float | None = None

    @property
    def truncation(self) -> Truncation:
        return NO_TRUNCATION

    def describe(self) -> dict[str, Any]:
        return {"mode": None}

    def input_features(self) -> frozenset[str] | None:
        """The per-utterance features beyond token ids (``mhch.data.schema.FEATURE_*``) this
        model reads, so that a service requires only these; None (the default, for a model that
        does not say): every feature the run was trained with."""
        return None

    def on_epoch_start(self, epoch: int) -> bool:
        """No-op by default (keep the optimiser state); CEM switches between its pretraining
        and main phases here."""
        return False

    def selectable_epoch(self, epoch: int) -> bool:
        """Every epoch trains the handoff output unless a model says otherwise."""
        return True

    def fit_training_part(self, dialogues: Sequence[Dialogue]) -> None:
        """No statistics by default."""
        return None

    def forward(self, batch: Batch) -> ModelOutput:  # pragma: no cover - abstract
        raise NotImplementedError

    def encode_utterances(self, batch: Batch) -> torch.Tensor | None:
        """Each real utterance's own encoding, flat [R, d] in ``batch.mask`` order, for a model
        whose forward is an utterance encoder (reading one utterance only) followed by a
        dialogue part that reads only those encodings: then
        ``forward(batch) == forward_encoded(encode_utterances(batch), batch)``, and a sliding
        window past the slot count re-encodes no utterance (docs/design/general.md D1). None
        (the default): the model has no such split."""
        return None

    def forward_encoded(self, encoded: torch.Tensor, batch: Batch) -> ModelOutput:
        """:meth:`forward` from :meth:`encode_utterances`' rows (of this batch's utterances, or
        of the same utterances encoded in another batch)."""
        raise NotImplementedError(f"{type(self).__name__} has no utterance encodings")

    def stream_encodings(self, state: Any) -> torch.Tensor | None:
        """The :meth:`encode_utterances` rows [t, d] of the t utterances a stream state has seen,
        where the state holds them (so a conversation's first window past the slot count encodes
        only its new utterance); None (the default) where it does not."""
        return None

    def loss(self, output: ModelOutput, batch: Batch) -> LossTerms:
        h = handoff_nll(output.handoff_probs, batch, self.handoff_class_weight)
        return LossTerms(total=h, parts={"handoff": float(h.detach())})


@runtime_checkable
class StreamingModel(Protocol):
    """A model that scores a live conversation one utterance at a time.

    ``stream_step(state, utterance)`` takes the state from ``init_stream()`` (or the previous
    step) and a one-utterance batch collated with the model's ``truncation``; it returns the
    output for that utterance ([1, 1, ...] grids) and the new state, leaving the old state
    untouched. Its output equals the offline forward's at that position (tested per model).
    """

    is_causal: bool

    @property
    def truncation(self) -> Truncation: ...

    def init_stream(self) -> Any: ...

    def stream_step(self, state: Any, utterance: Batch) -> tuple[ModelOutput, Any]: ...


def is_streaming(model: torch.nn.Module) -> TypeGuard[StreamingModel]:
    """True for a model that implements the :class:`StreamingModel` protocol."""
    return isinstance(model, StreamingModel)


@runtime_checkable
class BatchStreamingModel(StreamingModel, Protocol):
    """A streaming model that also steps several conversations at once (the service batches
    concurrent requests into one model step).

    ``stream_step_many(states, utterances)``: ``utterances`` is ``collate`` of B one-utterance
    dialogues ([B, 1]), ``states[b]`` conversation b's state. Row b of the output ([B, 1, ...])
    and the b-th of the returned states equal ``stream_step(states[b], row b)`` up to float
    rounding (tested per model); the given states are not changed.
    """

    def stream_step_many(self, states: Sequence[Any], utterances: Batch) -> tuple[ModelOutput, list[Any]]: ...


def is_batch_streaming(model: object) -> TypeGuard[BatchStreamingModel]:
    """True for a model that implements :class:`BatchStreamingModel`."""
    return isinstance(model, BatchStreamingModel)


@dataclass(frozen=True)
class MaskedLMSettings:
    """How the trainer pretrains a :class:`MaskedLMModel` before its first epoch (from the
    model's own config): passes over the corpus, utterances per step, Adam's lr and coupled L2,
    and an optional cap on the steps of each pass (tiny runs)."""

    epochs: int
    batch_size: int
    lr: float
    weight_decay: float = 0.0
    max_steps_per_epoch: int | None = None


@runtime_checkable
class MaskedLMModel(Protocol):
    """A model the trainer pretrains with masked language modelling on unlabelled utterances
    (mhch.training.pretraining) before fine-tuning it on handoff labels.

    ``masked_lm_loss(token_ids, token_lengths, generator)`` takes utterance rows [N, L] (0 =
    padding past each length, every length >= 1), masks some real tokens with randomness drawn
    from ``generator`` only (so a seeded run repeats), and returns the mean loss of predicting
    them. The model knows nothing of where the utterances come from.
    """

    def masked_lm_settings(self) -> MaskedLMSettings: ...

    def masked_lm_loss(
        self, token_ids: torch.Tensor, token_lengths: torch.Tensor, generator: torch.Generator
    ) -> torch.Tensor: ...


def is_masked_lm(model: object) -> TypeGuard[MaskedLMModel]:
    """True for a model that implements :class:`MaskedLMModel`."""
    return isinstance(model, MaskedLMModel)
