"""What the multi-task baselines (MT-ES, JointBiLSTM, DCR-Net: the RSSN paper's multi-task rows)
share: the utterance encoder of the hierarchical baselines, the fixed slot grid, the batch and
stream checks. Each model module adds its dialogue-level layers, heads and auxiliary loss.

The auxiliary task is trained on labels a dataset may lack: the models refuse to be built on
data without them (:func:`mhch.models.registry.require_labels`), because their selection metric
(handoff Macro-F1 plus the auxiliary task's Macro-F1, as RSSN's trainer selects) would be
undefined. A dialogue-level satisfaction output may read the whole dialogue: it is a second
output, never an input of the handoff decision, so it does not bear on ``is_causal``.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from mhch.data.batching import Batch, Truncation
from mhch.models.base import MHCHModel, ModelOutput
from mhch.models.baselines.blocks import Pooling, UtteranceEncoder, slot_mask, to_slot_grid
from mhch.models.baselines.hierarchical import HierarchicalConfig
from mhch.models.layers import check_slot_grid, check_stream_one, require_causal

Mode = Literal["faithful", "causal"]


class MultiTaskConfig(HierarchicalConfig):
    """The hierarchical baselines' sizes (docs/baselines.md), plus the utterance pooling."""

    pooling: Pooling = "last"  # [h→_n ; h←_1] of the utterance BiLSTM, as HEC's


class MultiTaskTagger(MHCHModel):
    """Utterance encoder -> role indicator -> fixed slot grid; subclasses do the rest."""

    name = "multi-task model"  # for messages
    leak = "the model reads later utterances"  # why a faithful model cannot stream

    def input_features(self) -> frozenset[str]:
        return frozenset()  # token ids and roles only

    def __init__(
        self, config: MultiTaskConfig, vocab_size: int, embeddings: np.ndarray | None, mode: Mode | None
    ) -> None:
        super().__init__()
        c = config
        self.config = config
        self.mode = mode
        self.is_causal = mode != "faithful"
        self.utterances = UtteranceEncoder(
            vocab_size,
            c.embedding_dim,
            c.rnn_dim,
            pooling=c.pooling,
            dropout=c.dropout,
            embeddings=embeddings,
            training_layout=c.encoder_training_layout,
        )
        self.utterance_dim = self.utterances.output_dim + (1 if c.use_role else 0)
        self.utterance_dropout = nn.Dropout(c.dropout)
        self.state_dropout = nn.Dropout(c.dropout)

    @property
    def truncation(self) -> Truncation:
        return Truncation(max_utterances=self.config.slots, max_tokens=self.config.token_slots)

    def describe(self) -> dict[str, Any]:
        return {"mode": self.mode, "pooling": self.config.pooling}

    def _check_batch(self, batch: Batch) -> None:
        c = self.config
        check_slot_grid(batch, c.slots, c.token_slots, self.utterances.embedding.num_embeddings, self.name)

    def _utterance_vectors(self, batch: Batch) -> torch.Tensor:
        """[N, utterance_dim], dropped out: the encoder's vector, then the role indicator."""
        vectors = self.utterances(batch.token_ids, batch.token_lengths)
        if self.config.use_role:
            role = batch.is_customer[batch.mask].to(vectors.dtype)
            vectors = torch.cat([vectors, role[:, None]], dim=-1)
        return self.utterance_dropout(vectors)

    def _grid(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(utterance vectors on the slot grid [B, S, D], lengths [B], valid slots [B, S])."""
        self._check_batch(batch)
        slots = self.config.slots
        grid = to_slot_grid(self._utterance_vectors(batch), batch.mask, slots)
        lengths = batch.dialogue_lengths.to(grid.device)
        return grid, lengths, slot_mask(lengths, slots)

    def init_stream(self) -> Any:  # pragma: no cover - each model defines its state
        raise NotImplementedError

    def stream_step(self, state: Any, utterance: Batch) -> tuple[ModelOutput, Any]:  # pragma: no cover
        raise NotImplementedError

    def _stream_vector(self, position: int, utterance: Batch) -> torch.Tensor:
        """The checks of one stream step, then the new utterance's vector [1, D]."""
        require_causal(self, self.leak)
        check_stream_one(position, utterance, self.config.slots, self.name)
        self._check_batch(utterance)
        return self._utterance_vectors(utterance)


def last_states(states: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """[B, S, H] -> [B, H]: each dialogue's state at its last utterance."""
    return states[torch.arange(states.shape[0], device=states.device), lengths - 1]


def final_states(states: torch.Tensor, lengths: torch.Tensor, bidirectional: bool) -> torch.Tensor:
    """A dialogue RNN's summary of each whole dialogue [B, H]: the forward state at the last
    utterance, and for a bidirectional RNN the backward state at the first, [h→_n ; h←_1]."""
    if not bidirectional:
        return last_states(states, lengths)
    half = states.shape[-1] // 2
    return torch.cat([last_states(states[..., :half], lengths), states[:, 0, half:]], dim=-1)
