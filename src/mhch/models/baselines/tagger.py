"""What every baseline that labels utterances from an utterance encoder shares, whatever runs
above the encoder (a dialogue RNN, DialogueRNN's party states, CESTa's Transformer): the common
config fields, the batch checks, the utterance vectors on the fixed slot grid, the CRF loss and
output (offline and one streamed step), and the checks of a streaming step.
:class:`~mhch.models.baselines.hierarchical.HierarchicalTagger` (and through it CRF-ASN, CASA and
LSTMLCA), DialogueRNN and CESTa build on it.

The CRF loss is the negative log-likelihood of the whole dialogue, divided by its labelled
utterances and averaged over dialogues (the scale of :func:`mhch.models.base.handoff_nll`).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from pydantic import Field
from torch import nn

from mhch.data.batching import IGNORE, Batch, Truncation
from mhch.models.base import LossTerms, MHCHModel, ModelOutput
from mhch.models.baselines.blocks import Cell, Pooling, UtteranceEncoder, to_slot_grid
from mhch.models.baselines.crf import CRFHead
from mhch.models.layers import check_slot_grid, check_stream_one
from mhch.models.registry import ModelConfig


class UtteranceConfig(ModelConfig):
    """The utterance-level fields every tagger shares; the defaults are recorded, with their
    sources, in docs/baselines.md."""

    embedding_dim: int = Field(200, gt=0)
    rnn_dim: int = Field(128, gt=0)  # utterance RNN, per direction
    dropout: float = Field(0.25, ge=0.0, lt=1.0)  # embeddings, utterance vectors, dialogue states
    slots: int = Field(50, gt=0)  # utterances kept per dialogue (the model's truncation)
    token_slots: int = Field(64, gt=0)  # tokens kept per utterance
    use_role: bool = True  # append the customer/agent indicator to the utterance vector
    # how training keeps the token BiLSTM off padding (mhch.models.encoders.PackedBiLSTM)
    encoder_training_layout: Literal["fused", "flat", "bucketed", "packed"] = "fused"


class UtteranceTagger(MHCHModel):
    """Utterance encoder (+ role indicator) and, with ``crf``, a CRF head; subclasses add what
    runs over the utterance vectors and set ``is_causal``."""

    def input_features(self) -> frozenset[str]:
        return frozenset()  # token ids and roles only

    def __init__(
        self,
        config: UtteranceConfig,
        name: str,
        vocab_size: int,
        embeddings: np.ndarray | None,
        *,
        pooling: Pooling,
        cell: Cell = "lstm",
        attention_size: int = 64,
        crf: bool = False,
    ) -> None:
        super().__init__()
        self.config = config
        self.name = name  # for messages: "HRN", "CESTa", ...
        self.utterances = UtteranceEncoder(
            vocab_size,
            config.embedding_dim,
            config.rnn_dim,
            pooling=pooling,
            cell=cell,
            dropout=config.dropout,
            attention_size=attention_size,
            embeddings=embeddings,
            training_layout=config.encoder_training_layout,
        )
        self.utterance_dim = self.utterances.output_dim + (1 if config.use_role else 0)
        self.utterance_dropout = nn.Dropout(config.dropout)
        self.crf = CRFHead(2) if crf else None

    @property
    def truncation(self) -> Truncation:
        return Truncation(max_utterances=self.config.slots, max_tokens=self.config.token_slots)

    # ------------------------------------------------------------------ inputs

    def _check_batch(self, batch: Batch) -> None:
        c = self.config
        check_slot_grid(batch, c.slots, c.token_slots, self.utterances.embedding.num_embeddings, self.name)

    def _utterance_vectors(self, batch: Batch) -> torch.Tensor:
        """[N, utterance_dim]: the encoder's vector, then the role indicator."""
        vectors = self.utterances(batch.token_ids, batch.token_lengths)
        return self._with_role(vectors, batch.is_customer[batch.mask])

    def _with_role(self, vectors: torch.Tensor, is_customer: torch.Tensor) -> torch.Tensor:
        """Utterance vectors [N, D] and their roles [N] -> [N, utterance_dim]; for a model that
        pools the tokens itself (CASA)."""
        if self.config.use_role:
            vectors = torch.cat([vectors, is_customer[:, None].to(vectors.dtype)], dim=-1)
        return vectors

    def _utterance_grid(self, batch: Batch) -> torch.Tensor:
        """[B, slots, utterance_dim] (zero past each dialogue's end), after dropout."""
        grid = to_slot_grid(self._utterance_vectors(batch), batch.mask, self.config.slots)
        return self.utterance_dropout(grid)

    def _check_stream_step(self, position: int, utterance: Batch) -> None:
        check_stream_one(position, utterance, self.config.slots, self.name)
        self._check_batch(utterance)

    # ------------------------------------------------------------------ CRF output and loss

    def _crf_output(
        self, logits: torch.Tensor, batch: Batch, extras: dict[str, torch.Tensor]
    ) -> torch.Tensor:
        """Per-utterance probabilities [B, T, 2] from emissions [B, T, 2]: the filtered marginal
        when causal, else the forward-backward marginal (and, in eval mode, the Viterbi path in
        ``extras["viterbi"]``). The emissions go to ``extras["emissions"]`` for the loss."""
        assert self.crf is not None
        extras["emissions"] = logits
        if self.is_causal:
            return self.crf.filtered(logits, batch.mask)
        if not self.training:
            extras["viterbi"] = self.crf.decode(logits.detach(), batch.mask)
        return self.crf.marginals(logits, batch.mask)

    def _crf_step(
        self, logits: torch.Tensor, alpha: torch.Tensor | None, extras: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One streamed utterance's emissions [1, 2] and the CRF's log α_{t-1} (None at the start)
        -> (the filtered marginal [1, 2], log α_t); the emissions go to ``extras["emissions"]``
        [1, 1, 2], as the offline forward's."""
        assert self.crf is not None
        alpha = self.crf.filter_step(alpha, logits)
        extras["emissions"] = logits[None]
        return torch.softmax(alpha, dim=-1), alpha

    def loss(self, output: ModelOutput, batch: Batch) -> LossTerms:
        if self.crf is None:
            return super().loss(output, batch)
        if self.handoff_class_weight is not None:
            raise ValueError(
                f"{self.name} scores whole label sequences with a CRF: a per-utterance "
                "handoff_class_weight has no meaning there; leave handoff_class_weight unset"
            )
        nll = self.crf.nll(output.extras["emissions"], batch.labels, batch.mask)
        counts = (batch.mask & (batch.labels != IGNORE)).sum(dim=1)
        has = counts > 0
        # per dialogue, divided by its labelled utterances, then the mean over dialogues
        total = (nll[has] / counts[has].to(nll.dtype)).mean() if bool(has.any()) else nll.sum() * 0.0
        return LossTerms(total=total, parts={"handoff": float(total.detach())})
