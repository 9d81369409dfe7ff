"""RSSN (Liu et al., EMNLP 2021): a role-selected sharing network that labels handoff per
utterance and pools customer sentiment into a dialogue satisfaction (docs/design/rssn.md §3-§4).

Layer by layer (S = 50 fixed dialogue slots, W = 64 token slots):
  tokens -> embedding + dropout -> BiLSTM (one input-dropout mask per direction) -> word
  attention over all W token slots -> u = dropout([a; s]) (512-d; ``utterance_vector="cem"``
  puts tanh(Dense_128([a; s])) in front, 640-d: :class:`FusedUtteranceHead`) -> universal
  context Z = [U; strictly-lower U Uᵀ] -> M (MHCH) and P (SSA) projections -> SSA->MHCH
  attention -> MHCH LSTM -> handoff y_t; MHCH->SSA attention -> q -> one causal transformer
  block -> local sentiment ℓ_t -> role-selected pooling z = Σ_t ω_t ℓ_t (dialogue satisfaction).

``mode="faithful"`` reproduces the original, whose SSA->MHCH and MHCH->SSA attentions let
utterance t see later utterances and the padding (docs/design/rssn.md D10). ``mode="causal"``
restricts both to keys j <= t (SSA->MHCH: valid customer keys only, agent rows get c_t = 0), so
every per-utterance output depends only on utterances 1..t and the model can be streamed.

PyTorch LSTMs carry two bias vectors where TF has one. Here ``bias_ih`` is TF's trainable
bias (zero-initialised) and ``bias_hh`` holds TF's constant +1 forget-gate offset, frozen, so
Adam's coupled L2 never decays the offset (docs/design/rssn.md D15) and the trainable parameter
count equals TF's; the total count is larger by one frozen 4H vector per LSTM direction (3 × 512).

The original's padded computation of the same weights is :class:`mhch.models.reference.PaddedRSSN`
(benchmark and equivalence tests only).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from pydantic import Field, model_validator
from torch import nn

from mhch.data.batching import Batch, Truncation
from mhch.models.base import (
    LossTerms,
    MHCHModel,
    ModelOutput,
    check_encoded,
    customer_sentiment_nll,
    handoff_nll,
    masked_softmax,
    one_live_utterance,
    satisfaction_nll,
)
from mhch.models.encoders import PackedBiLSTM, dropout_real
from mhch.models.flat import FlatTokens, segment_max, segment_sum
from mhch.models.layers import (
    check_id_range,
    check_stream_many,
    check_stream_one,
    init_embedding,
    init_lstm_joint_glorot_frozen_forget,
    require_causal,
)
from mhch.models.registry import DataInfo, ModelConfig, ModelSpec, TrainingDefaults, register
from mhch.models.stream_ops import (
    STREAM_TABLE_LIMIT,
    ProjectionCache,
    bilstm_row,
    bilstm_row_from_gates,
    input_gate_weights,
    lstm_cell_step,
    lstm_cell_steps,
    own_rows,
    padded,
)

FORGET_BIAS = 1.0  # TF LSTMCell / BasicLSTMCell default
LAYER_NORM_EPS = 1e-8  # the original's hand-written LayerNorm (biased variance)
WORD_ATTENTION_STD = 0.1  # attention.py: W_w, b_w, u_w ~ N(0, 0.1²)
POOLING_STD = 1.0  # RSSN.py: W_p, b_p, u_p ~ N(0, 1) (docs/design/rssn.md D20)
CAUSAL_LEAK = "RSSN's handoff at t attends to later utterances"  # why faithful mode cannot stream


class RSSNConfig(ModelConfig):
    """RSSN hyperparameters; the defaults are the original's (config.rssn.json)."""

    embedding_dim: int = Field(200, gt=0)
    rnn_dim: int = Field(128, gt=0)
    dense_dim: int = Field(256, gt=0)
    attention_size: int = Field(64, gt=0)
    heads: int = Field(4, gt=0)
    ff_dim: int = Field(512, gt=0)
    dropout: float = Field(0.35, ge=0.0, lt=1.0)
    slots: int = Field(50, gt=0)  # dialogue slots; also the width of the similarity features
    token_slots: int = Field(64, gt=0)  # token positions the word-attention softmax runs over
    eta_s: float = Field(0.3, ge=0.0)  # satisfaction loss weight
    sentiment_loss_weight: float = Field(0.0, ge=0.0)  # docs/design/rssn.md D12 option; the original has none
    word_attention_mask: bool = False  # docs/design/rssn.md D9 option: softmax over real tokens only
    # how training keeps the token BiLSTM off padding (mhch.models.encoders.PackedBiLSTM); eval
    # always runs packed. "fused"/"flat" are CPU layouts (elsewhere they run as "bucketed").
    encoder_training_layout: Literal["fused", "flat", "bucketed", "packed"] = "fused"
    # "cem": CEM.py's 640-d vector (FusedUtteranceHead, docs/design/cem.md §3.1), also on plain RSSN
    utterance_vector: Literal["rssn", "cem"] = "rssn"
    mode: Literal["faithful", "causal"] = "faithful"

    @model_validator(mode="after")
    def _heads_divide_dense(self) -> RSSNConfig:
        if self.dense_dim % self.heads:
            raise ValueError(f"dense_dim ({self.dense_dim}) must be divisible by heads ({self.heads})")
        return self


def _dense(in_features: int, out_features: int) -> nn.Linear:
    """Keras/TF default dense layer: Glorot-uniform kernel, zero bias."""
    layer = nn.Linear(in_features, out_features)
    nn.init.xavier_uniform_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


def _layer_norm(size: int) -> nn.LayerNorm:
    return nn.LayerNorm(size, eps=LAYER_NORM_EPS)


class WordAttention(nn.Module):
    """e_k = u·tanh(O_k W + b), α = softmax(e), a = Σ_k α_k O_k (attention.py).

    The original's softmax runs over all ``token_slots`` positions with no mask
    (docs/design/rssn.md D9). A padding position has encoder output 0, hence the constant logit
    c = u·tanh(b); on packed inputs its ``token_slots - n`` copies are added to the denominator
    analytically instead of being computed (they add nothing to the weighted sum).
    """

    def __init__(self, input_size: int, attention_size: int, masked: bool) -> None:
        super().__init__()
        self.masked = masked
        self.weight = nn.Parameter(torch.randn(input_size, attention_size) * WORD_ATTENTION_STD)
        self.bias = nn.Parameter(torch.randn(attention_size) * WORD_ATTENTION_STD)
        self.context = nn.Parameter(torch.randn(attention_size) * WORD_ATTENTION_STD)

    def logits(self, outputs: torch.Tensor) -> torch.Tensor:
        """e [N, L] for encoder outputs [N, L, D]."""
        return torch.tanh(outputs @ self.weight + self.bias) @ self.context

    @staticmethod
    def pool(weights: torch.Tensor, outputs: torch.Tensor) -> torch.Tensor:
        """a = Σ_k α_k O_k, summed front to back (:func:`_sum_in_order`), [N, D]."""
        return _sum_in_order(weights.unsqueeze(-1) * outputs, dim=1)

    def forward(self, outputs: torch.Tensor, lengths: torch.Tensor, token_slots: int) -> torch.Tensor:
        """``outputs`` [N, L, D], zero past each row's length -> attended vectors [N, D]; L may
        be shorter than ``token_slots``, the padding is analytic."""
        width = outputs.shape[1]
        logits = self.logits(outputs)  # [N, L]
        real = torch.arange(width, device=outputs.device)[None, :] < lengths[:, None]
        top = logits.masked_fill(~real, -math.inf).amax(dim=-1)
        if self.masked:
            top = torch.where(torch.isfinite(top), top, torch.zeros_like(top))  # empty rows
            pad_mass = torch.zeros_like(top)
        else:
            pad_logit = torch.tanh(self.bias) @ self.context
            top = torch.maximum(top, pad_logit)
            pad_mass = (token_slots - lengths).to(logits.dtype) * torch.exp(pad_logit - top)
        top = top.detach()  # any shift gives the same softmax; this one avoids overflow
        expo = torch.where(real, torch.exp(logits - top[:, None]), torch.zeros_like(logits))
        denominator = _sum_in_order(expo, dim=1) + pad_mass
        weights = expo / denominator.masked_fill(denominator == 0, 1.0)[:, None]
        return self.pool(weights, outputs)

    def forward_row(self, outputs: torch.Tensor, token_slots: int) -> torch.Tensor:
        """:meth:`forward` for one utterance's encoder outputs [n, D], n >= 1, all real (the
        stream step): [1, D], equal up to rounding, in a few operators. The token_slots - n
        padding logits c enter the softmax as one logit c + log(token_slots - n) (exp of it is
        their summed mass; -inf when there is no padding)."""
        logits = self.logits(outputs)  # [n]
        if not self.masked:
            padding = token_slots - outputs.shape[0]
            pad_logit = torch.tanh(self.bias) @ self.context + (math.log(padding) if padding else -math.inf)
            logits = torch.cat([logits, pad_logit[None]])
        weights = torch.softmax(logits, dim=0)[: outputs.shape[0]]
        return (weights @ outputs)[None]

    def forward_flat(self, outputs: torch.Tensor, flat: FlatTokens, token_slots: int) -> torch.Tensor:
        """:meth:`forward` on flat encoder outputs [n, D] -> [N, D]; the sums are the same
        front-to-back float64 sums (:func:`mhch.models.flat.segment_sum`)."""
        logits = torch.tanh(outputs @ self.weight + self.bias) @ self.context  # [n]
        top = segment_max(logits, flat)
        if self.masked:
            top = torch.where(torch.isfinite(top), top, torch.zeros_like(top))
            pad_mass = torch.zeros_like(top)
        else:
            pad_logit = torch.tanh(self.bias) @ self.context
            top = torch.maximum(top, pad_logit)
            pad_mass = (token_slots - flat.lengths).to(logits.dtype) * torch.exp(pad_logit - top)
        top = top.detach()
        expo = torch.exp(logits - top[flat.row])
        denominator = segment_sum(expo, flat) + pad_mass
        weights = expo / denominator.masked_fill(denominator == 0, 1.0)[flat.row]
        return segment_sum(weights[:, None] * outputs, flat)


class FusedUtteranceHead(nn.Linear):
    """CEM's utterance vector on RSSN's encoder (docs/design/cem.md §3.1, D1): u = [tanh(W c + b); c]
    for c = [a; s], 5H = 640-d at the default sizes instead of RSSN's 4H = 512.

    It is CEM's idea but lives here, chosen by ``RSSNConfig.utterance_vector="cem"``, because
    plain RSSN offers it too (a like-for-like baseline for CEM-RSSN) and the models layer never
    imports CEM. RSSN creates it at the same point of its ``__init__`` as always (the random
    init depends on that order) under the name ``fusion``, with the parameters ``weight`` and
    ``bias`` directly on it, so saved weights keep their keys (``fusion.weight``).
    """

    def __init__(self, in_features: int, fused_features: int) -> None:
        super().__init__(in_features, fused_features)  # draws PyTorch's default init, then ...
        nn.init.xavier_uniform_(self.weight)  # ... Keras' Glorot kernel and zero bias, as _dense
        nn.init.zeros_(self.bias)

    @property
    def output_dim(self) -> int:
        return self.out_features + self.in_features

    def forward(self, vectors: torch.Tensor) -> torch.Tensor:
        return torch.cat([torch.tanh(super().forward(vectors)), vectors], dim=-1)


def _sum_in_order(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Sum along ``dim`` front to back (the last entry of a cumulative sum). A row's sum then
    does not depend on how many zero entries pad it, unlike a vectorised ``sum``, so a later,
    longer utterance that widens the token batch never moves a causal output through it."""
    return x.cumsum(dim=dim).select(dim, -1)


class SentimentContextBlock(nn.Module):
    """The original's single transformer block (Network.py multihead_attention + ff): Q/K/V
    dense with bias, heads of d/h, logits / √(d/h), future keys masked, dropout on the
    attention probabilities, heads concatenated with no output projection, post-LN
    residuals, a ReLU feed-forward without dropout. No positional encoding."""

    def __init__(self, size: int, heads: int, ff_dim: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.head_dim = size // heads
        self.query = _dense(size, size)
        self.key = _dense(size, size)
        self.value = _dense(size, size)
        self.attention_dropout = nn.Dropout(dropout)
        self.attention_norm = _layer_norm(size)
        self.ff_inner = _dense(size, ff_dim)
        self.ff_outer = _dense(ff_dim, size)
        self.ff_norm = _layer_norm(size)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        """[B, S, d] -> [B, heads, S, d/h]; head i takes features i·d/h .. (i+1)·d/h, as TF's split."""
        b, s, _ = x.shape
        return x.view(b, s, self.heads, self.head_dim).transpose(1, 2)

    def _attend(
        self, queries: torch.Tensor, keys: torch.Tensor, values: torch.Tensor, keep: torch.Tensor
    ) -> torch.Tensor:
        logits = queries @ keys.transpose(-1, -2) / math.sqrt(self.head_dim)
        probs = self.attention_dropout(masked_softmax(logits, keep))
        heads = probs @ values  # [B, h, S_q, d/h]
        b, _, s, _ = heads.shape
        return heads.transpose(1, 2).reshape(b, s, self.heads * self.head_dim)

    def _finish(self, q: torch.Tensor, heads: torch.Tensor) -> torch.Tensor:
        r = self.attention_norm(q + heads)
        return self.ff_norm(r + self.ff_outer(torch.relu(self.ff_inner(r))))

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        slots = q.shape[1]
        past_or_now = torch.ones(slots, slots, dtype=torch.bool, device=q.device).tril()
        heads = self._attend(
            self._split(self.query(q)), self._split(self.key(q)), self._split(self.value(q)), past_or_now
        )
        return self._finish(q, heads)

    def step(
        self, q: torch.Tensor, keys: torch.Tensor, values: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One new position q [1, 1, d] against cached keys/values [1, h, t, d/h]."""
        keys = torch.cat([keys, self._split(self.key(q))], dim=2)
        values = torch.cat([values, self._split(self.value(q))], dim=2)
        keep = torch.ones(1, keys.shape[2], dtype=torch.bool, device=q.device)
        heads = self._attend(self._split(self.query(q)), keys, values, keep)
        return self._finish(q, heads), keys, values

    def step_many(
        self, q: torch.Tensor, keys: list[torch.Tensor], values: list[torch.Tensor]
    ) -> tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor]]:
        """:meth:`step` for B conversations: q [B, 1, d], ``keys[b]``/``values[b]`` [1, h, t_b, d/h].
        Returns (features [B, 1, d], the B new key and value caches [1, h, t_b + 1, d/h])."""
        new_k, new_v = self._split(self.key(q)), self._split(self.value(q))  # [B, h, 1, d/h]
        keys = [torch.cat([k, new_k[b : b + 1]], dim=2) for b, k in enumerate(keys)]
        values = [torch.cat([v, new_v[b : b + 1]], dim=2) for b, v in enumerate(values)]
        # [1, h, t, d/h] -> [t, h, d/h] rows, padded along t, back to [B, h, T, d/h]
        padded_keys, keep = padded([k[0].transpose(0, 1) for k in keys])
        padded_values, _ = padded([v[0].transpose(0, 1) for v in values])
        heads = self._attend(
            self._split(self.query(q)),
            padded_keys.transpose(1, 2),
            padded_values.transpose(1, 2),
            keep[:, None, None, :],
        )
        return self._finish(q, heads), keys, values


@dataclass(frozen=True)
class RSSNStreamState:
    """What later utterances of one live conversation need from the earlier ones."""

    position: int  # index of the next utterance
    utterances: torch.Tensor  # [t, d_u] utterance vectors U (similarity features S)
    mhch_keys: torch.Tensor  # [t, D] M rows (MHCH->SSA keys)
    customer_values: torch.Tensor  # [k, D] P rows of customer utterances (SSA->MHCH keys)
    lstm_state: tuple[torch.Tensor, torch.Tensor] | None  # MHCH LSTM (h, c), each [1, H]
    attention_keys: torch.Tensor  # [1, heads, t, D/heads] transformer keys of previous q
    attention_values: torch.Tensor  # [1, heads, t, D/heads]
    pool_logits: torch.Tensor  # [t] satisfaction pooling logits e_t
    local_sentiment: torch.Tensor  # [t, 3] ℓ_t
    is_customer: torch.Tensor  # [t] bool


class RSSN(MHCHModel):
    """RSSN over collated batches; encodes the flat utterances packed and scatters their vectors
    into ``config.slots`` slots."""

    position_weights: torch.Tensor  # buffer registered in __init__

    def input_features(self) -> frozenset[str]:
        return frozenset()  # token ids and roles only

    def __init__(self, config: RSSNConfig, vocab_size: int, embeddings: np.ndarray | None = None) -> None:
        super().__init__()
        if vocab_size < 2:
            raise ValueError(f"vocab_size must be >= 2 (padding and unknown ids), got {vocab_size}")
        c = config
        self.config = config
        self.is_causal = c.mode == "causal"
        hidden, dense = c.rnn_dim, c.dense_dim

        self.embedding = nn.Embedding(vocab_size, c.embedding_dim, padding_idx=0)
        init_embedding(self.embedding, embeddings)
        self.embedding_dropout = nn.Dropout(c.dropout)
        self.token_encoder = PackedBiLSTM(
            c.embedding_dim,
            hidden,
            input_dropout=c.dropout,
            output_dropout=c.dropout,
            separate_direction_inputs=True,
            training_layout=c.encoder_training_layout,
        )
        # Re-initialised the TF way after PackedBiLSTM's own init (the random draws keep this order).
        init_lstm_joint_glorot_frozen_forget(self.token_encoder.forward_rnn, FORGET_BIAS)
        init_lstm_joint_glorot_frozen_forget(self.token_encoder.backward_rnn, FORGET_BIAS)
        self.word_attention = WordAttention(2 * hidden, c.attention_size, masked=c.word_attention_mask)
        self.fusion = FusedUtteranceHead(4 * hidden, hidden) if c.utterance_vector == "cem" else None
        self.utterance_dim = 4 * hidden if self.fusion is None else self.fusion.output_dim
        self.utterance_dropout = nn.Dropout(c.dropout)

        self.mhch_projection = _dense(self.utterance_dim + c.slots, dense)
        self.ssa_projection = _dense(self.utterance_dim + c.slots, dense)
        self.projection_dropout = nn.Dropout(c.dropout)
        self.sharing = _dense(2 * dense, dense)  # W_g on [c_i; m_i]
        self.ssa_norm = _layer_norm(dense)  # q_i = LN(p_i + d_i)

        self.mhch_lstm = nn.LSTM(dense, hidden, batch_first=True)
        init_lstm_joint_glorot_frozen_forget(self.mhch_lstm, FORGET_BIAS)
        self.mhch_dropout = nn.Dropout(c.dropout)
        self.handoff_head = _dense(hidden, 2)

        self.context_block = SentimentContextBlock(dense, c.heads, c.ff_dim, c.dropout)
        self.sentiment_head = _dense(dense, 3)
        self.pool_weight = nn.Parameter(torch.randn(dense, c.attention_size) * POOLING_STD)
        self.pool_bias = nn.Parameter(torch.randn(c.attention_size) * POOLING_STD)
        self.pool_context = nn.Parameter(torch.randn(c.attention_size) * POOLING_STD)
        # π_i = softmax(0..S-1)_i, static over the fixed slots whatever the dialogue length
        # (docs/design/rssn.md D11).
        positions = torch.arange(c.slots, dtype=torch.float32)
        self.register_buffer("position_weights", torch.softmax(positions, dim=0), persistent=False)
        # every token's input gates of both encoder directions [V, 8H], for the eval-mode stream step
        self._stream_gates: ProjectionCache[torch.Tensor | None] = ProjectionCache()

    @property
    def truncation(self) -> Truncation:
        """How batches for this model must be collated (the original's 50 × 64 by default)."""
        return Truncation(max_utterances=self.config.slots, max_tokens=self.config.token_slots)

    def describe(self) -> dict[str, Any]:
        return {"mode": self.config.mode, "utterance_vector": self.config.utterance_vector}

    # ----------------------------------------------------------------- offline

    def forward(self, batch: Batch) -> ModelOutput:
        self._check_batch(batch)
        return self._output_of_grid(self._utterance_grid(batch), batch)

    def encode_utterances(self, batch: Batch) -> torch.Tensor:
        """[a; s] of every real utterance, flat [R, 4H]: the token encoder's part (CEM's
        utterance head, when configured, is applied on the slot grid as offline)."""
        self._check_batch(batch)
        if one_live_utterance(self, batch):
            return self._stream_token_vector(batch)
        return self._encode_batch(batch)

    def forward_encoded(self, encoded: torch.Tensor, batch: Batch) -> ModelOutput:
        self._check_batch(batch)
        check_encoded(encoded, batch, 4 * self.config.rnn_dim, "RSSN")
        return self._output_of_grid(self._slot_grid(encoded, batch), batch)

    def stream_encodings(self, state: RSSNStreamState) -> torch.Tensor | None:
        # the state keeps u; without CEM's utterance head (and in eval, no dropout) u is [a; s]
        return state.utterances if self.fusion is None and not self.training else None

    def _output_of_grid(self, utterances: torch.Tensor, batch: Batch) -> ModelOutput:
        slots = self.config.slots
        bsz, length = batch.mask.shape
        valid = batch.mask.new_zeros(bsz, slots)
        valid[:, :length] = batch.mask
        customer = batch.mask.new_zeros(bsz, slots)
        customer[:, :length] = batch.is_customer & batch.mask

        handoff, sentiment, satisfaction, pooling = self._dialogue(utterances, valid, customer)
        return ModelOutput(
            handoff_probs=handoff[:, :length],
            sentiment_probs=sentiment[:, :length],
            satisfaction_probs=satisfaction,
            pooling_weights=pooling[:, :length],
        )

    def loss(self, output: ModelOutput, batch: Batch) -> LossTerms:
        # RSSN's forward always fills both (narrows the Optional fields for the type checker).
        assert output.satisfaction_probs is not None and output.sentiment_probs is not None
        handoff = handoff_nll(output.handoff_probs, batch, self.handoff_class_weight)
        satisfaction = satisfaction_nll(output.satisfaction_probs, batch)
        total = handoff + self.config.eta_s * satisfaction
        parts = {"handoff": float(handoff.detach()), "satisfaction": float(satisfaction.detach())}
        if self.config.sentiment_loss_weight > 0:
            sentiment = customer_sentiment_nll(output.sentiment_probs, batch)
            total = total + self.config.sentiment_loss_weight * sentiment
            parts["sentiment"] = float(sentiment.detach())
        return LossTerms(total=total, parts=parts)

    def _check_batch(self, batch: Batch) -> None:
        c = self.config
        if batch.max_dialogue_length > c.slots:
            raise ValueError(
                f"batch holds a dialogue of {batch.max_dialogue_length} utterances but RSSN has "
                f"{c.slots} slots; collate with the model's truncation ({self.truncation})"
            )
        longest = int(batch.token_lengths.max()) if batch.token_lengths.numel() else 0
        if longest > c.token_slots:
            raise ValueError(
                f"batch holds an utterance of {longest} tokens but RSSN has {c.token_slots} token "
                f"slots; collate with the model's truncation ({self.truncation})"
            )
        check_id_range(batch, batch.token_ids, self.embedding.num_embeddings)

    def _embed_tokens(self, token_ids: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """Token rows [N, L] -> embeddings [N, L, E], dropout drawn on real tokens only."""
        real = torch.arange(token_ids.shape[1], device=token_ids.device)[None, :] < lengths[:, None]
        return dropout_real(self.embedding_dropout, self.embedding(token_ids), real)

    def _encode_tokens(self, token_ids: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """Token rows [N, L] -> [a; s] [N, 4H]; zero-length rows give zero vectors."""
        outputs, final = self.token_encoder(self._embed_tokens(token_ids, lengths), lengths)
        attended = self.word_attention(outputs, lengths, self.config.token_slots)
        return torch.cat([attended, final], dim=-1)

    def _encode_tokens_flat(self, token_ids: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """:meth:`_encode_tokens` on the flat token layout (training, ``encoder_training_layout``
        "fused"/"flat"): the same draws and numbers up to rounding, no [N, L, D] grid."""
        flat = FlatTokens.from_lengths(lengths, token_ids.shape[1])
        embedded = self.embedding_dropout(self.embedding(token_ids[flat.valid]))
        outputs, final = self.token_encoder.forward_flat(embedded, flat)
        attended = self.word_attention.forward_flat(outputs, flat, self.config.token_slots)
        return torch.cat([attended, final], dim=-1)

    def _finish_utterances(self, vectors: torch.Tensor) -> torch.Tensor:
        """[a; s] -> utterance vector u (RSSN) or [tanh(Dense([a; s])); a; s] (CEM's head), dropped
        out. Applied to the slot grid: with CEM's head a padded slot becomes [tanh(b); 0], as in CEM.py."""
        if self.fusion is not None:
            vectors = self.fusion(vectors)
        return self.utterance_dropout(vectors)

    def _utterance_grid(self, batch: Batch) -> torch.Tensor:
        """Utterance vectors on the fixed slot grid [B, S, d_u]; padded slots hold [a; s] = 0."""
        return self._slot_grid(self._encode_batch(batch), batch)

    def _encode_batch(self, batch: Batch) -> torch.Tensor:
        """[a; s] of every real utterance, flat [R, 4H], in the layout the encoder trains with."""
        encode = (
            self._encode_tokens_flat
            if self.token_encoder.uses_flat_layout(batch.token_ids.device)
            else self._encode_tokens
        )
        return encode(batch.token_ids, batch.token_lengths)

    def _slot_grid(self, flat: torch.Tensor, batch: Batch) -> torch.Tensor:
        grid = flat.new_zeros(batch.batch_size, self.config.slots, flat.shape[-1])
        grid[:, : batch.max_dialogue_length][batch.mask] = flat
        return self._finish_utterances(grid)

    def _dialogue(
        self, utterances: torch.Tensor, valid: torch.Tensor, customer: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Slot grid [B, S, d_u] -> (y [B,S,2], ℓ [B,S,3], z [B,3], ω [B,S])."""
        slots = self.config.slots
        causal = self.is_causal
        past_or_now = torch.ones(slots, slots, dtype=torch.bool, device=utterances.device).tril()

        # Universal context: raw similarities with earlier utterances only (j < i).
        similarity = (utterances @ utterances.transpose(1, 2)).tril(-1)
        context = torch.cat([utterances, similarity], dim=-1)
        mhch = self.projection_dropout(torch.relu(self.mhch_projection(context)))  # M
        ssa = self.projection_dropout(torch.relu(self.ssa_projection(context)))  # P

        # SSA -> MHCH, role-selected. Faithful: only query rows are masked (agent and padded
        # rows come out uniform over all slots). Causal: keys are earlier-or-current customers.
        scores = mhch @ ssa.transpose(1, 2)
        if causal:
            beta = masked_softmax(scores, customer[:, None, :] & past_or_now)
            shared = (beta @ ssa).masked_fill(~customer[..., None], 0.0)
        else:
            beta = masked_softmax(scores, customer[:, :, None])
            shared = beta @ ssa
        fused = torch.relu(self.sharing(torch.cat([shared, mhch], dim=-1)))
        states, _ = self.mhch_lstm(fused)
        states = self.mhch_dropout(states) * valid[..., None].to(states.dtype)  # TF zeroes past n_b
        handoff = torch.softmax(self.handoff_head(states), dim=-1)

        # MHCH -> SSA: rows scaled by the static position weights π_i; no role mask.
        scores = (ssa @ mhch.transpose(1, 2)) * self.position_weights[None, :, None]
        keep = valid[:, :, None] & valid[:, None, :] & past_or_now if causal else valid[:, :, None]
        gamma = masked_softmax(scores, keep)
        queries = self.ssa_norm(ssa + gamma @ mhch)
        features = self.context_block(queries)
        sentiment = torch.softmax(self.sentiment_head(features), dim=-1)

        # Role-selected pooling. Faithful: a dialogue without customers pools uniformly over all
        # slots (docs/design/rssn.md D19); causal pools uniformly over its own utterances, so
        # padding never counts.
        logits = torch.tanh(features @ self.pool_weight + self.pool_bias) @ self.pool_context
        keep = customer
        if causal:
            no_customer = ~customer.any(dim=1, keepdim=True)
            keep = customer | (no_customer & valid)
            logits = logits.masked_fill(no_customer, 0.0)
        pooling = masked_softmax(logits, keep)
        satisfaction = (pooling[..., None] * sentiment).sum(dim=1)
        return handoff, sentiment, satisfaction, pooling

    # --------------------------------------------------------------- streaming

    def init_stream(self) -> RSSNStreamState:
        require_causal(self, CAUSAL_LEAK)
        ref = self.pool_weight
        dense, heads = self.config.dense_dim, self.config.heads
        empty_heads = ref.new_zeros(1, heads, 0, dense // heads)
        return RSSNStreamState(
            position=0,
            utterances=ref.new_zeros(0, self.utterance_dim),
            mhch_keys=ref.new_zeros(0, dense),
            customer_values=ref.new_zeros(0, dense),
            lstm_state=None,
            attention_keys=empty_heads,
            attention_values=empty_heads,
            pool_logits=ref.new_zeros(0),
            local_sentiment=ref.new_zeros(0, 3),
            is_customer=torch.zeros(0, dtype=torch.bool, device=ref.device),
        )

    @torch.inference_mode()
    def stream_step(self, state: RSSNStreamState, utterance: Batch) -> tuple[ModelOutput, RSSNStreamState]:
        """Score one new utterance (``collate([Dialogue(id, [u])], model.truncation)``) without
        re-encoding earlier ones. Outputs equal the offline causal forward at this position;
        the satisfaction and pooling weight are those of the conversation so far. Call
        ``model.eval()`` first (dropout would otherwise apply). The given state is not changed.
        Only the new utterance's row is computed (:meth:`_stream_utterance_vector`, one MHCH-LSTM
        cell step)."""
        require_causal(self, CAUSAL_LEAK)
        t = state.position
        check_stream_one(t, utterance, self.config.slots, "RSSN")
        self._check_batch(utterance)
        is_customer = bool(utterance.is_customer[0, 0])

        u = self._stream_utterance_vector(utterance)
        similarity = u.new_zeros(1, self.config.slots)
        if t:
            similarity[0, :t] = state.utterances @ u[0]
        context = torch.cat([u, similarity], dim=-1)
        m = torch.relu(self.mhch_projection(context))  # [1, D]
        p = torch.relu(self.ssa_projection(context))

        customer_values = torch.cat([state.customer_values, p]) if is_customer else state.customer_values
        if is_customer:
            shared = torch.softmax(m @ customer_values.T, dim=-1) @ customer_values
        else:
            shared = torch.zeros_like(m)
        fused = torch.relu(self.sharing(torch.cat([shared, m], dim=-1)))
        lstm_state = lstm_cell_step(self.mhch_lstm, fused, state.lstm_state)
        handoff = torch.softmax(self.handoff_head(lstm_state[0]), dim=-1)  # [1, 2]

        mhch_keys = torch.cat([state.mhch_keys, m])
        gamma = torch.softmax((p @ mhch_keys.T) * self.position_weights[t], dim=-1)
        q = self.ssa_norm(p + gamma @ mhch_keys)
        features, keys, values = self.context_block.step(
            q[None], state.attention_keys, state.attention_values
        )
        features = features[0]
        sentiment = torch.softmax(self.sentiment_head(features), dim=-1)  # [1, 3]

        logit = torch.tanh(features @ self.pool_weight + self.pool_bias) @ self.pool_context
        pool_logits = torch.cat([state.pool_logits, logit])
        local = torch.cat([state.local_sentiment, sentiment])
        customers = torch.cat([state.is_customer, torch.tensor([is_customer], device=u.device)])
        if bool(customers.any()):
            pooling = masked_softmax(pool_logits, customers)
        else:  # no customer yet: uniform, as the offline causal pooling
            pooling = torch.full_like(pool_logits, 1.0 / len(pool_logits))
        satisfaction = pooling @ local

        output = ModelOutput(
            handoff_probs=handoff.view(1, 1, 2),
            sentiment_probs=sentiment.view(1, 1, 3),
            satisfaction_probs=satisfaction.view(1, 3),
            pooling_weights=pooling[-1:].view(1, 1),
        )
        new_state = RSSNStreamState(
            position=t + 1,
            utterances=torch.cat([state.utterances, u]),
            mhch_keys=mhch_keys,
            customer_values=customer_values,
            lstm_state=lstm_state,
            attention_keys=keys,
            attention_values=values,
            pool_logits=pool_logits,
            local_sentiment=local,
            is_customer=customers,
        )
        return output, new_state

    @torch.inference_mode()
    def stream_step_many(
        self, states: Sequence[RSSNStreamState], utterances: Batch
    ) -> tuple[ModelOutput, list[RSSNStreamState]]:
        """:meth:`stream_step` for B conversations in one pass (the service batches concurrent
        requests). ``utterances`` is ``collate([Dialogue(id_b, [u_b]) for each b], truncation)``
        ([B, 1]) and ``states[b]`` conversation b's state. Row b of the output ([B, 1, ...]) and
        the b-th new state equal ``stream_step(states[b], row b)`` up to float rounding; the
        given states are not changed. The utterances are encoded as the offline path encodes
        them; every cached history is padded to the longest and masked."""
        require_causal(self, CAUSAL_LEAK)
        positions = [s.position for s in states]
        check_stream_many(positions, utterances, self.config.slots, "RSSN")
        bsz, slots = len(states), self.config.slots
        self._check_batch(utterances)
        customer = utterances.is_customer[:, 0]  # [B] bool
        at = torch.tensor(positions)

        u = self._finish_utterances(self._encode_tokens(utterances.token_ids, utterances.token_lengths))
        new_utterances = [torch.cat([s.utterances, u[b : b + 1]]) for b, s in enumerate(states)]
        grid, _ = padded(new_utterances)  # [B, W, d_u]: u_0 .. u_t per row
        width = grid.shape[1]
        earlier = torch.arange(width)[None, :] < at[:, None]
        similarity = u.new_zeros(bsz, slots)
        similarity[:, :width] = torch.bmm(grid, u[:, :, None])[..., 0].masked_fill(~earlier, 0.0)
        context = torch.cat([u, similarity], dim=-1)
        m = torch.relu(self.mhch_projection(context))  # [B, D]
        p = torch.relu(self.ssa_projection(context))

        customer_values = [
            torch.cat([s.customer_values, p[b : b + 1]]) if bool(customer[b]) else s.customer_values
            for b, s in enumerate(states)
        ]
        values, keep = padded(customer_values)
        beta = masked_softmax(torch.bmm(m[:, None, :], values.transpose(1, 2)), keep[:, None, :])
        shared = torch.bmm(beta, values)[:, 0].masked_fill(~customer[:, None], 0.0)
        fused = torch.relu(self.sharing(torch.cat([shared, m], dim=-1)))
        h, c = lstm_cell_steps(self.mhch_lstm, fused, [s.lstm_state for s in states])
        handoff = torch.softmax(self.handoff_head(h), dim=-1)  # [B, 2]

        mhch_keys = [torch.cat([s.mhch_keys, m[b : b + 1]]) for b, s in enumerate(states)]
        keys, keep = padded(mhch_keys)
        scores = torch.bmm(p[:, None, :], keys.transpose(1, 2))[:, 0] * self.position_weights[at][:, None]
        gamma = masked_softmax(scores, keep)
        q = self.ssa_norm(p + torch.bmm(gamma[:, None, :], keys)[:, 0])
        features, attention_keys, attention_values = self.context_block.step_many(
            q[:, None, :], [s.attention_keys for s in states], [s.attention_values for s in states]
        )
        features = features[:, 0]
        sentiment = torch.softmax(self.sentiment_head(features), dim=-1)  # [B, 3]

        logit = torch.tanh(features @ self.pool_weight + self.pool_bias) @ self.pool_context  # [B]
        pool_logits = [torch.cat([s.pool_logits, logit[b : b + 1]]) for b, s in enumerate(states)]
        local = [torch.cat([s.local_sentiment, sentiment[b : b + 1]]) for b, s in enumerate(states)]
        customers = [torch.cat([s.is_customer, customer[b : b + 1]]) for b, s in enumerate(states)]
        logits, valid = padded(pool_logits)
        is_customer, _ = padded(customers)
        no_customer = ~is_customer.any(dim=1, keepdim=True)  # no customer yet: uniform, as offline
        pooling = masked_softmax(logits.masked_fill(no_customer, 0.0), is_customer | (no_customer & valid))
        satisfaction = torch.bmm(pooling[:, None, :], padded(local)[0])[:, 0]

        output = ModelOutput(
            handoff_probs=handoff[:, None, :],
            sentiment_probs=sentiment[:, None, :],
            satisfaction_probs=satisfaction,
            pooling_weights=pooling[torch.arange(bsz), at][:, None],
        )
        hs, cs = own_rows(h), own_rows(c)
        new_states = [
            RSSNStreamState(
                position=positions[b] + 1,
                utterances=new_utterances[b],
                mhch_keys=mhch_keys[b],
                customer_values=customer_values[b],
                lstm_state=(hs[b], cs[b]),
                attention_keys=attention_keys[b],
                attention_values=attention_values[b],
                pool_logits=pool_logits[b],
                local_sentiment=local[b],
                is_customer=customers[b],
            )
            for b in range(bsz)
        ]
        return output, new_states

    def _stream_utterance_vector(self, utterance: Batch) -> torch.Tensor:
        """u [1, d_u] of a one-utterance batch as the offline path computes it."""
        return self._finish_utterances(self._stream_token_vector(utterance))

    def _stream_token_vector(self, utterance: Batch) -> torch.Tensor:
        """[a; s] [1, 4H] of a one-utterance batch, on the unpadded token row (a zero-length
        utterance has zero encoder outputs and state, so [a; s] = 0)."""
        n = int(utterance.token_lengths[0])
        if n == 0:
            vectors = self.pool_weight.new_zeros(1, 4 * self.config.rnn_dim)
        else:
            token_ids = utterance.token_ids[0, :n]
            table = None if self.training else self._stream_gates.get(self._gate_sources(), self._build_gates)
            if table is not None:  # the gates as lookups: the encoder never reads W_ih (docs/serving.md)
                gates = table.index_select(0, token_ids).T.contiguous()  # [8H, n]
                outputs, final = bilstm_row_from_gates(self.token_encoder, *gates.chunk(2))
            else:
                embedded = self.embedding_dropout(self.embedding(token_ids))  # all real
                outputs, final = bilstm_row(self.token_encoder, embedded)
            attended = self.word_attention.forward_row(outputs, self.config.token_slots)
            vectors = torch.cat([attended, final[None]], dim=-1)
        return vectors

    def _gate_sources(self) -> list[torch.Tensor]:
        fw, bw = self.token_encoder.forward_rnn, self.token_encoder.backward_rnn
        return [self.embedding.weight, *fw._flat_weights, *bw._flat_weights]  # type: ignore[list-item]

    def _build_gates(self) -> torch.Tensor | None:
        weight, bias = input_gate_weights(self.token_encoder)
        if self.embedding.weight.shape[0] * weight.shape[0] > STREAM_TABLE_LIMIT:
            return None  # a vocabulary this large streams on the direct path
        return torch.addmm(bias, self.embedding.weight, weight.T)


def build(config: ModelConfig, data: DataInfo) -> RSSN:
    if not isinstance(config, RSSNConfig):
        raise TypeError(f"RSSN needs an RSSNConfig, got {type(config).__name__}")
    return RSSN(config, data.vocab_size, data.embeddings)


TRAINING = TrainingDefaults(
    lr=1.5e-3,
    weight_decay=3e-5,
    epochs=80,
    batch_size=128,
    selection_metric="macro_f1+satisfaction_macro_f1",
)

register(
    ModelSpec(
        name="rssn",
        description=(
            "RSSN (Liu et al. 2021): role-selected sharing network for joint handoff and "
            "satisfaction; mode=causal for live serving, utterance_vector=cem for CEM's backbone"
        ),
        config_cls=RSSNConfig,
        build=build,
        training=TRAINING,
        user_network=True,
    )
)
