"""DAMI (Liu et al., AAAI-21): difficulty-assisted matching inference for handoff prediction.

Layer by layer as in docs/design/dami.md §2 (WeijiaLau/MHCH-DAMI @ 0bc253c):
word input [embedding ; positional encoding ; POS one-hot] -> BiLSTM -> role-specific,
term-frequency-weighted word attention -> utterance vector z_t = [attended ; final state ;
sentiment] -> matching features against earlier utterances -> unidirectional dialogue LSTM ->
bilinear context attention -> 2-way softmax.

Decision points of docs/design/dami.md §6 as resolved here:
  D1  ``mode="causal"`` (default) sends future context-attention slots to the finite fill;
      ``mode="faithful"`` gives them logit 0 like the original, which leaks the future.
  D2  tokens and utterances beyond ``token_slots`` / ``slots`` (50 / 30) must be cut by the
      caller (collate with ``model.truncation``); wider batches are rejected.
  D3  empty utterances give zero BiLSTM outputs and state (``PackedBiLSTM`` handles them).
  D4  masked softmaxes use the original finite fill, so the branch that does not match the
      role stays uniform over all 50 token slots and adds (sum of outputs) / 50;
      ``single_branch_attention=True`` keeps only the role's branch.
  D5  ReLU on the agent branch only, u = ones, W_d ~ N(0, 1), PE zeroed where the dropped-out
      embedding is exactly 0, no dropout on the term frequency.
  D6  pos_dim = 52.
  D7  loss: -log(p + 1e-9), mean per dialogue then over the batch (``handoff_nll``); L2 is the
      trainer's coupled Adam weight decay; ``padding_idx=0`` keeps the pad row at zero.

Batches without DAMI's features (formats other than the DAMI pickles) get zeros: tau = 0 (every
word fully "difficult"), POS one-hot at class 0 (what the original feeds for padding) and
sentiment 0. ``use_term_frequency`` / ``use_pos`` / ``use_sentiment = False`` ignore a feature
the same way, so the layer sizes never change.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field
from torch import nn
from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence

from mhch.data.batching import Batch, Truncation
from mhch.data.schema import FEATURE_POS, FEATURE_SENTIMENT_SCORE, FEATURE_TERM_FREQUENCY
from mhch.models.base import (
    MASK_FILL,
    MHCHModel,
    ModelOutput,
    check_encoded,
    masked_softmax,
    one_live_utterance,
)
from mhch.models.encoders import PackedBiLSTM, dropout_real
from mhch.models.flat import FlatTokens, segment_sum
from mhch.models.layers import (
    check_id_range,
    check_stream_many,
    check_stream_one,
    init_embedding,
    init_lstm_per_matrix_glorot,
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

SENTIMENT_DIM = 1  # one scalar per utterance
CAUSAL_LEAK = "DAMI's context attention sees later utterances"  # why faithful mode cannot stream


class DamiConfig(ModelConfig):
    embedding_dim: int = Field(200, gt=0)
    rnn_dim: int = Field(128, gt=0)
    dense_dim: int = Field(128, gt=0)
    dropout: float = Field(0.25, ge=0.0, lt=1.0)  # the original's keep_prob 0.75
    slots: int = Field(30, gt=0)  # dia_max_len: fixed width of the matching features
    token_slots: int = Field(50, gt=0)  # sent_max_len: the inactive branch's uniform width
    pos_dim: int = Field(52, gt=0)
    mode: Literal["faithful", "causal"] = "causal"
    single_branch_attention: bool = False
    # how training keeps the utterance BiLSTM off padding (mhch.models.encoders.PackedBiLSTM); eval
    # always runs packed. "fused"/"flat" are CPU layouts (elsewhere they run as "bucketed").
    encoder_training_layout: Literal["fused", "flat", "bucketed", "packed"] = "fused"
    use_term_frequency: bool = True
    use_pos: bool = True
    use_sentiment: bool = True


@dataclass(frozen=True)
class DamiStreamState:
    """What later utterances of one live conversation need from the earlier ones.

    utterance_vectors: [t, Z] the z_j (matching features M_t are dot products with them).
    dialogue_states: [t, H] the dialogue-LSTM outputs h_j (context-attention keys and values).
    lstm_state: the dialogue LSTM's (h, c), each [1, H], or None before the first utterance.
    """

    utterance_vectors: torch.Tensor
    dialogue_states: torch.Tensor
    lstm_state: tuple[torch.Tensor, torch.Tensor] | None

    @property
    def position(self) -> int:
        return int(self.utterance_vectors.shape[0])


@dataclass(frozen=True)
class _StreamTables:
    """Every linear map of the word input x = [e ; PE ; POS one-hot] that the stream step needs
    (both directions' input gates, then the customer and agent attention keys: K rows), split
    by x's three parts so that a token's projection is three lookups (eval mode only):
    tokens [V, K] (the bias folded in), positions [token_slots, K], pos [pos_dim, K].
    PE is zeroed wherever a token's embedding is exactly 0 (``_word_inputs``): ``keeps_pe``
    [V] is 1 for an embedding with no zero and 0 for an all-zero one (out-of-vocabulary rows
    of shipped vectors); ``partly_zero`` [V] marks the rest, which take the direct path."""

    tokens: torch.Tensor
    positions: torch.Tensor
    pos: torch.Tensor
    keeps_pe: torch.Tensor
    partly_zero: torch.Tensor


def sinusoidal_positions(width: int, dim: int) -> torch.Tensor:
    """Kyubyong's ``positional_encoding`` table [width, dim]: angle p / 10000^((k - k mod 2) / dim),
    sine on even k, cosine on odd k (computed in float64 like the NumPy original)."""
    pos = np.arange(width, dtype=np.float64)[:, None]
    k = np.arange(dim)
    angles = pos / np.power(10000.0, (k - k % 2) / dim)[None, :]
    table = np.where(k % 2 == 0, np.sin(angles), np.cos(angles))
    return torch.from_numpy(table).float()


@dataclass
class _UtteranceInputs:
    """Per-utterance tensors in one layout: flat (N real utterances) or slotted (B * slots)."""

    token_ids: torch.Tensor  # [R, L]
    lengths: torch.Tensor  # [R]
    term_frequency: torch.Tensor  # [R, L]
    pos_ids: torch.Tensor  # [R, L]
    is_customer: torch.Tensor  # [R] bool
    sentiment: torch.Tensor  # [R]


class DAMI(MHCHModel):
    """DAMI on a :class:`Batch`: utterances are encoded flat and packed, so no step runs on
    padding. The original's padded computation of the same weights is
    :class:`mhch.models.reference.PaddedDAMI` (benchmark and equivalence tests only)."""

    positions: torch.Tensor  # buffer registered in __init__

    def __init__(self, config: DamiConfig, vocab_size: int, embeddings: np.ndarray | None = None) -> None:
        super().__init__()
        self.config = config
        self.is_causal = config.mode == "causal"
        e, h, d, p = config.embedding_dim, config.rnn_dim, config.dense_dim, config.dropout
        word_dim = 2 * e + config.pos_dim
        self.utterance_dim = 2 * h + 2 * h + SENTIMENT_DIM

        self.embedding = nn.Embedding(vocab_size, e, padding_idx=0)
        init_embedding(self.embedding, embeddings)
        self.register_buffer("positions", sinusoidal_positions(config.token_slots, e), persistent=False)
        self.embedding_dropout = nn.Dropout(p)
        self.utterance_encoder = PackedBiLSTM(
            word_dim,
            h,
            input_dropout=p,
            output_dropout=p,
            training_layout=config.encoder_training_layout,
        )

        # Difficulty-assisted word attention: one branch per role, u initialised to ones.
        self.agent_attention = nn.Linear(word_dim, 2 * h)
        self.customer_attention = nn.Linear(word_dim, 2 * h)
        self.agent_query = nn.Parameter(torch.ones(2 * h))
        self.customer_query = nn.Parameter(torch.ones(2 * h))
        for layer in (self.agent_attention, self.customer_attention):
            nn.init.normal_(layer.weight, std=0.1)
            nn.init.zeros_(layer.bias)
        self.utterance_dropout = nn.Dropout(p)

        self.matching = nn.Linear(self.utterance_dim + config.slots, d)
        self.matching_dropout = nn.Dropout(p)
        self.dialogue_rnn = nn.LSTM(d, h, batch_first=True)
        init_lstm_per_matrix_glorot(self.dialogue_rnn)
        self.dialogue_dropout = nn.Dropout(p)
        self.context_weight = nn.Parameter(torch.randn(h, h))  # W_d ~ N(0, 1), no bias
        self.combine = nn.Linear(2 * h, d)
        self.combine_dropout = nn.Dropout(p)
        self.output_layer = nn.Linear(d, 2)
        for layer in (self.matching, self.combine, self.output_layer):
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)
        self._stream_tables: ProjectionCache[_StreamTables | None] = ProjectionCache()

    # ------------------------------------------------------------------ offline forward

    def forward(self, batch: Batch) -> ModelOutput:
        self._check_batch(batch)
        return self._output_of_grid(self._utterance_grid(batch), batch)

    def encode_utterances(self, batch: Batch) -> torch.Tensor:
        self._check_batch(batch)
        if one_live_utterance(self, batch):
            return self._stream_utterance_vector(batch)
        return self._encode_batch(batch)

    def forward_encoded(self, encoded: torch.Tensor, batch: Batch) -> ModelOutput:
        self._check_batch(batch)
        check_encoded(encoded, batch, self.utterance_dim, "DAMI")
        return self._output_of_grid(self._slot_grid(encoded, batch), batch)

    def stream_encodings(self, state: DamiStreamState) -> torch.Tensor | None:
        # the z_j, as encode_utterances gives them (in training mode they were dropped out)
        return None if self.training else state.utterance_vectors

    def utterance_vectors(self, batch: Batch) -> torch.Tensor:
        """z_t for every real utterance of the batch, flat [N, 4H + 1], after dropout (streaming
        uses it too)."""
        self._check_batch(batch)
        return self._encode(self._flat_inputs(batch))

    def _output_of_grid(self, z: torch.Tensor, batch: Batch) -> ModelOutput:
        tmax = batch.max_dialogue_length
        probs, attention = self._dialogue_forward(z, batch.dialogue_lengths)
        return ModelOutput(
            handoff_probs=probs[:, :tmax],
            extras={"context_attention": attention[:, :tmax]},
        )

    def _utterance_grid(self, batch: Batch) -> torch.Tensor:
        """z on the fixed slot grid [B, slots, 4H + 1]; slots past a dialogue's end are zero."""
        return self._slot_grid(self._encode_batch(batch), batch)

    def _slot_grid(self, flat: torch.Tensor, batch: Batch) -> torch.Tensor:
        z = flat.new_zeros(batch.batch_size, self.config.slots, flat.shape[-1])
        z[:, : batch.max_dialogue_length][batch.mask] = flat
        return z

    def _encode_batch(self, batch: Batch) -> torch.Tensor:
        """z of every real utterance, flat [R, 4H + 1], in the layout the encoder trains with."""
        inputs = self._flat_inputs(batch)
        flat_layout = self.utterance_encoder.uses_flat_layout(batch.token_ids.device)
        return self._encode_flat(inputs) if flat_layout else self._encode(inputs)

    def input_features(self) -> frozenset[str]:
        cfg = self.config
        return frozenset(
            name
            for name, used in (
                (FEATURE_TERM_FREQUENCY, cfg.use_term_frequency),
                (FEATURE_POS, cfg.use_pos),
                (FEATURE_SENTIMENT_SCORE, cfg.use_sentiment),
            )
            if used
        )

    def _check_batch(self, batch: Batch) -> None:
        cfg = self.config
        if batch.max_dialogue_length > cfg.slots or batch.token_ids.shape[1] > cfg.token_slots:
            raise ValueError(
                f"batch has {batch.max_dialogue_length} utterances x {batch.token_ids.shape[1]} tokens but "
                f"DAMI has {cfg.slots} x {cfg.token_slots} slots; collate with the model's truncation "
                f"({self.truncation})"
            )
        check_id_range(batch, batch.token_ids, self.embedding.num_embeddings, "token id", "vocab_size")
        if batch.pos_ids is not None and cfg.use_pos:
            check_id_range(batch, batch.pos_ids, cfg.pos_dim, "POS id", "pos_dim")

    def _flat_inputs(self, batch: Batch) -> _UtteranceInputs:
        cfg = self.config
        ids = batch.token_ids
        tf = batch.term_frequency if cfg.use_term_frequency else None
        pos = batch.pos_ids if cfg.use_pos else None
        score = batch.sentiment_score if cfg.use_sentiment else None
        n = ids.shape[0]
        return _UtteranceInputs(
            token_ids=ids,
            lengths=batch.token_lengths,
            term_frequency=ids.new_zeros(ids.shape, dtype=torch.float32) if tf is None else tf.float(),
            pos_ids=torch.zeros_like(ids) if pos is None else pos,
            is_customer=batch.is_customer[batch.mask],
            sentiment=ids.new_zeros(n, dtype=torch.float32) if score is None else score[batch.mask].float(),
        )

    def _encode(self, inputs: _UtteranceInputs) -> torch.Tensor:
        """Word input -> BiLSTM -> word attention -> z = [v ; s ; sentiment], [R, 4H + 1]."""
        width = inputs.token_ids.shape[1]
        words = self._word_inputs(inputs.token_ids, inputs.pos_ids)
        outputs, final = self.utterance_encoder(words, inputs.lengths)
        valid = torch.arange(width, device=words.device)[None, :] < inputs.lengths[:, None]
        attended = self._attend_real_tokens(words, outputs, valid, inputs)
        return self._utterance_vector(attended, final, inputs.sentiment)

    def _encode_flat(self, inputs: _UtteranceInputs) -> torch.Tensor:
        """:meth:`_encode` on the flat token layout (training, ``encoder_training_layout``
        "fused"/"flat"): the same dropout draws and numbers up to rounding, no [R, L, D] grid."""
        flat = FlatTokens.from_lengths(inputs.lengths, inputs.token_ids.shape[1])
        ids = inputs.token_ids[flat.valid]
        emb = self.embedding(ids)
        # dropout where token_ids != 0, as _word_inputs (a real token may have id 0)
        nonzero = ids != 0
        if bool(nonzero.all()):
            emb = self.embedding_dropout(emb)
        elif self.embedding_dropout.training and self.embedding_dropout.p > 0:
            dropped = torch.zeros_like(emb)
            dropped[nonzero] = self.embedding_dropout(emb[nonzero])
            emb = dropped
        pe = self.positions[flat.position] * (emb != 0).to(emb.dtype)
        pos = F.one_hot(inputs.pos_ids[flat.valid], self.config.pos_dim).to(emb.dtype)
        words = torch.cat([emb, pe, pos], dim=-1)
        outputs, final = self.utterance_encoder.forward_flat(words, flat)

        difficulty = 1.0 - inputs.term_frequency[flat.valid]
        token_customer = inputs.is_customer[flat.row]
        scores = words.new_empty(words.shape[0])
        for customer in (True, False):
            pick = token_customer if customer else ~token_customer
            scores[pick] = self._branch_scores(words[pick], difficulty[pick], customer)
        # the grid's [R, L] softmax as _attend_real_tokens (padding gets exactly 0), read back flat
        logits = torch.full(flat.valid.shape, MASK_FILL, dtype=words.dtype, device=words.device)
        logits[flat.valid] = scores
        weights = torch.softmax(logits, dim=-1)[flat.valid]
        attended = segment_sum(weights[:, None] * outputs, flat, exact=False)
        if not self.config.single_branch_attention:
            attended = attended + segment_sum(outputs, flat, exact=False) / self.config.token_slots
        return self._utterance_vector(attended, final, inputs.sentiment)

    def _utterance_vector(
        self, attended: torch.Tensor, final: torch.Tensor, sentiment: torch.Tensor
    ) -> torch.Tensor:
        """z = dropout([v ; s ; sentiment])."""
        z = torch.cat([attended, final, sentiment[:, None].to(final.dtype)], dim=-1)
        return self.utterance_dropout(z)

    def _word_inputs(self, token_ids: torch.Tensor, pos_ids: torch.Tensor) -> torch.Tensor:
        """x_i = [e_i ; PE_i ; POS one-hot_i], [R, L, 2E + pos_dim]."""
        emb = dropout_real(self.embedding_dropout, self.embedding(token_ids), token_ids != 0)
        # PE is zeroed wherever the (dropped-out) embedding element is exactly 0, as in the original.
        pe = self.positions[: token_ids.shape[1]] * (emb != 0).to(emb.dtype)
        pos = F.one_hot(pos_ids, self.config.pos_dim).to(emb.dtype)
        return torch.cat([emb, pe, pos], dim=-1)

    def _branch_scores(self, words: torch.Tensor, difficulty: torch.Tensor, customer: bool) -> torch.Tensor:
        branch = self.customer_attention if customer else self.agent_attention
        return self._scores_of_keys(branch(words), difficulty, customer)

    def _scores_of_keys(
        self, projected: torch.Tensor, difficulty: torch.Tensor, customer: bool
    ) -> torch.Tensor:
        """Word-attention logits from the role's projection W x + b of each token."""
        keys = torch.tanh(projected) * difficulty[..., None]
        if customer:
            return keys @ self.customer_query
        return torch.relu(keys @ self.agent_query)

    def _attend_real_tokens(
        self, words: torch.Tensor, outputs: torch.Tensor, valid: torch.Tensor, inputs: _UtteranceInputs
    ) -> torch.Tensor:
        """Word attention computed only on real tokens, each with its role's branch.

        Masked logits (padding) are the finite fill, so their softmax weight is exactly 0; the
        other role's branch, masked everywhere, is uniform 1 / token_slots over all slots, and
        only real tokens have nonzero outputs, so it adds sum(o) / token_slots analytically.
        """
        token_words, difficulty = words[valid], 1.0 - inputs.term_frequency[valid]
        token_customer = inputs.is_customer[:, None].expand_as(valid)[valid]
        scores = token_words.new_empty(token_words.shape[0])
        for customer in (True, False):
            pick = token_customer if customer else ~token_customer
            scores[pick] = self._branch_scores(token_words[pick], difficulty[pick], customer)
        logits = torch.full(valid.shape, MASK_FILL, dtype=words.dtype, device=words.device)
        logits[valid] = scores
        weights = torch.softmax(logits, dim=-1)
        attended = torch.bmm(weights[:, None, :], outputs).squeeze(1)
        if not self.config.single_branch_attention:
            attended = attended + outputs.sum(dim=1) / self.config.token_slots
        return attended

    def _matching_features(self, z: torch.Tensor) -> torch.Tensor:
        """g_t = ReLU(W_g [z_t ; M_t]) with M_t[j] = z_t . z_j for j < t only, [B, slots, D]."""
        slots = z.shape[1]
        similarity = torch.bmm(z, z.transpose(1, 2))
        earlier = torch.ones(slots, slots, dtype=torch.bool, device=z.device).tril(diagonal=-1)
        similarity = similarity.masked_fill(~earlier, 0.0)
        return self.matching_dropout(torch.relu(self.matching(torch.cat([z, similarity], dim=-1))))

    def _dialogue_forward(
        self, z: torch.Tensor, dialogue_lengths: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        slots = z.shape[1]
        g = self._matching_features(z)
        lengths = dialogue_lengths.to(z.device)
        states = self._dialogue_states(g, lengths)
        in_dialogue = torch.arange(slots, device=z.device)[None, :] < lengths[:, None]
        states = self.dialogue_dropout(states * in_dialogue[..., None].to(states.dtype))

        logits = states @ self.context_weight @ states.transpose(1, 2)  # e[t, j] = h_t W_d h_j
        logits = logits.masked_fill(~in_dialogue[:, :, None], MASK_FILL)  # query rows past the end
        future = torch.ones(slots, slots, dtype=torch.bool, device=z.device).triu(diagonal=1)
        # The original zeroes j > t instead of masking it: future states still get weight
        # (docs/design/dami.md D1).
        logits = logits.masked_fill(future, 0.0 if self.config.mode == "faithful" else MASK_FILL)
        attention = torch.softmax(logits, dim=-1)
        context = torch.bmm(attention, states)
        return self._output(context, states), attention

    def _dialogue_states(self, g: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """Dialogue-LSTM outputs [B, slots, H], packed: no step past a dialogue's end (zero there)."""
        seq = pack_padded_sequence(g, lengths.cpu(), batch_first=True, enforce_sorted=False)
        states, _ = pad_packed_sequence(self.dialogue_rnn(seq)[0], batch_first=True, total_length=g.shape[1])
        return states

    def _output(self, context: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        q = self.combine_dropout(torch.relu(self.combine(torch.cat([context, states], dim=-1))))
        return torch.softmax(self.output_layer(q), dim=-1)

    # ------------------------------------------------------------------ live streaming

    def init_stream(self) -> DamiStreamState:
        require_causal(self, CAUSAL_LEAK)
        device = self.context_weight.device
        return DamiStreamState(
            utterance_vectors=torch.zeros(0, self.utterance_dim, device=device),
            dialogue_states=torch.zeros(0, self.config.rnn_dim, device=device),
            lstm_state=None,
        )

    @torch.inference_mode()
    def stream_step(self, state: DamiStreamState, utterance: Batch) -> tuple[ModelOutput, DamiStreamState]:
        """Score one new utterance given the cached earlier ones; nothing earlier is re-encoded.

        ``utterance`` is ``collate([Dialogue(id, [u])], model.truncation)``. Equals the offline
        forward at this position (causal mode only). Only the new utterance's row is computed:
        its tokens unpadded through one bidirectional LSTM call, its matching features as dot
        products with the cached z_j, one dialogue-LSTM cell step (:mod:`mhch.models.stream_ops`).
        """
        require_causal(self, CAUSAL_LEAK)
        t, slots = state.position, self.config.slots
        check_stream_one(t, utterance, slots, "DAMI")
        self._check_batch(utterance)
        z = self._stream_utterance_vector(utterance)  # [1, Z]
        similarity = z.new_zeros(1, slots)
        if t:
            similarity[:, :t] = z @ state.utterance_vectors.T
        g = self.matching_dropout(torch.relu(self.matching(torch.cat([z, similarity], dim=-1))))
        lstm_state = lstm_cell_step(self.dialogue_rnn, g, state.lstm_state)
        h = self.dialogue_dropout(lstm_state[0])  # [1, H]
        keys = torch.cat([state.dialogue_states, h], dim=0)  # h_0 .. h_t
        weights = torch.softmax(h @ self.context_weight @ keys.T, dim=-1)  # [1, t + 1]
        probs = self._output(weights @ keys, h)
        attention = weights.new_zeros(1, 1, slots)
        attention[0, 0, : t + 1] = weights[0]
        output = ModelOutput(handoff_probs=probs[:, None, :], extras={"context_attention": attention})
        new_state = DamiStreamState(
            utterance_vectors=torch.cat([state.utterance_vectors, z], dim=0),
            dialogue_states=keys,
            lstm_state=lstm_state,
        )
        return output, new_state

    @torch.inference_mode()
    def stream_step_many(
        self, states: Sequence[DamiStreamState], utterances: Batch
    ) -> tuple[ModelOutput, list[DamiStreamState]]:
        """:meth:`stream_step` for B conversations in one pass (the service batches concurrent
        requests). ``utterances`` is ``collate([Dialogue(id_b, [u_b]) for each b], truncation)``
        ([B, 1]) and ``states[b]`` conversation b's state. Row b of the output ([B, 1, ...]) and
        the b-th new state equal ``stream_step(states[b], row b)`` up to float rounding; the
        given states are not changed. The utterances are encoded as the offline path encodes
        them; the cached histories are padded to the longest and masked."""
        require_causal(self, CAUSAL_LEAK)
        positions = [s.position for s in states]
        check_stream_many(positions, utterances, self.config.slots, "DAMI")
        bsz, slots = len(states), self.config.slots
        z = self.utterance_vectors(utterances)  # [B, Z], checks the batch
        new_vectors = [torch.cat([s.utterance_vectors, z[b : b + 1]]) for b, s in enumerate(states)]
        vectors, _ = padded(new_vectors)  # [B, W, Z]; row b holds z_0 .. z_t, then zeros
        width = vectors.shape[1]
        earlier = torch.arange(width)[None, :] < torch.tensor(positions)[:, None]  # j < t
        similarity = z.new_zeros(bsz, slots)
        similarity[:, :width] = torch.bmm(vectors, z[:, :, None])[..., 0].masked_fill(~earlier, 0.0)
        g = self.matching_dropout(torch.relu(self.matching(torch.cat([z, similarity], dim=-1))))
        h_raw, c = lstm_cell_steps(self.dialogue_rnn, g, [s.lstm_state for s in states])
        h = self.dialogue_dropout(h_raw)  # [B, H]
        new_keys = [torch.cat([s.dialogue_states, h[b : b + 1]]) for b, s in enumerate(states)]
        keys, keep = padded(new_keys)  # [B, W, H]: h_0 .. h_t per row
        logits = torch.bmm((h @ self.context_weight)[:, None, :], keys.transpose(1, 2))[:, 0]
        weights = masked_softmax(logits, keep)  # padding: exactly 0
        probs = self._output(torch.bmm(weights[:, None, :], keys)[:, 0], h)
        attention = weights.new_zeros(bsz, 1, slots)
        attention[:, 0, :width] = weights
        output = ModelOutput(handoff_probs=probs[:, None, :], extras={"context_attention": attention})
        hs, cs = own_rows(h_raw), own_rows(c)
        new_states = [
            DamiStreamState(
                utterance_vectors=new_vectors[b], dialogue_states=new_keys[b], lstm_state=(hs[b], cs[b])
            )
            for b in range(bsz)
        ]
        return output, new_states

    def _stream_utterance_vector(self, utterance: Batch) -> torch.Tensor:
        """z [1, Z] of a one-utterance batch, as :meth:`utterance_vectors` computes it, on the
        unpadded token row and with the role's attention branch only."""
        cfg = self.config
        inputs = self._flat_inputs(utterance)
        n = int(inputs.lengths[0])
        sentiment = inputs.sentiment
        if n == 0:  # D3: zero BiLSTM outputs and state, so a zero attended vector
            empty = self.context_weight.new_zeros(1, 2 * cfg.rnn_dim)  # the model's dtype, not the input's
            return self._utterance_vector(empty, empty, sentiment)
        token_ids, pos_ids = inputs.token_ids[0, :n], inputs.pos_ids[0, :n]
        difficulty = 1.0 - inputs.term_frequency[0, :n]
        customer = bool(inputs.is_customer[0])
        tables = None if self.training else self._stream_tables.get(self._table_sources(), self._build_tables)
        if tables is not None and not bool(tables.partly_zero[token_ids].any()):
            # x's projections as lookups: the encoder never reads W_ih (docs/serving.md)
            pe = tables.positions[:n] * tables.keeps_pe.index_select(0, token_ids)[:, None]
            projected = tables.tokens.index_select(0, token_ids) + pe + tables.pos.index_select(0, pos_ids)
            gates = 4 * cfg.rnn_dim
            columns = projected[:, : 2 * gates].T.contiguous()  # [8H, n]: one W_ih per direction
            outputs, final = bilstm_row_from_gates(self.utterance_encoder, columns[:gates], columns[gates:])
            keys = projected[:, 2 * gates :].chunk(2, dim=1)[0 if customer else 1]  # [n, 2H]
            scores = self._scores_of_keys(keys, difficulty, customer)
        else:
            words = self._word_inputs(token_ids[None], pos_ids[None])[0]  # [n, W]
            outputs, final = bilstm_row(self.utterance_encoder, words)
            scores = self._branch_scores(words, difficulty, customer)
        # Padding's finite-fill logits get softmax weight exactly 0 offline: the real tokens suffice.
        attended = torch.softmax(scores, dim=-1) @ outputs
        if not cfg.single_branch_attention:
            attended = attended + outputs.sum(dim=0) / cfg.token_slots
        return self._utterance_vector(attended[None], final[None], sentiment)

    def _table_sources(self) -> list[torch.Tensor]:
        enc = self.utterance_encoder
        return [
            self.embedding.weight,
            self.positions,
            *enc.forward_rnn._flat_weights,  # type: ignore[list-item]
            *enc.backward_rnn._flat_weights,  # type: ignore[list-item]
            self.customer_attention.weight,
            self.customer_attention.bias,
            self.agent_attention.weight,
            self.agent_attention.bias,
        ]

    def _build_tables(self) -> _StreamTables | None:
        gate_weight, gate_bias = input_gate_weights(self.utterance_encoder)
        weight = torch.cat([gate_weight, self.customer_attention.weight, self.agent_attention.weight])
        bias = torch.cat([gate_bias, self.customer_attention.bias, self.agent_attention.bias])
        embeddings, e = self.embedding.weight, self.config.embedding_dim
        if embeddings.shape[0] * weight.shape[0] > STREAM_TABLE_LIMIT:
            return None  # a vocabulary this large streams on the direct path
        return _StreamTables(
            tokens=torch.addmm(bias, embeddings, weight[:, :e].T),
            positions=self.positions @ weight[:, e : 2 * e].T,
            pos=weight[:, 2 * e :].T.contiguous(),
            keeps_pe=(embeddings != 0).all(dim=1).to(embeddings.dtype),
            partly_zero=(embeddings == 0).any(dim=1) & (embeddings != 0).any(dim=1),
        )

    @property
    def truncation(self) -> Truncation:
        """How batches for this model must be collated (the original's 30 x 50 by default)."""
        return Truncation(max_utterances=self.config.slots, max_tokens=self.config.token_slots)

    def describe(self) -> dict[str, Any]:
        return {"mode": self.config.mode}


def build(config: ModelConfig, data: DataInfo) -> DAMI:
    if not isinstance(config, DamiConfig):
        raise TypeError(f"DAMI needs a DamiConfig, got {type(config).__name__}")
    if data.has_pos and data.pos_vocab_size > config.pos_dim:
        raise ValueError(
            f"data has {data.pos_vocab_size} POS tags (its largest tag id is {data.pos_vocab_size - 1}) but "
            f"DAMI's pos_dim is {config.pos_dim}: give pos_dim={data.pos_vocab_size} or more as a model "
            f"parameter, or tag ids below {config.pos_dim} (the jieba tag set Clothing and mhch use has 52)"
        )
    return DAMI(config, vocab_size=data.vocab_size, embeddings=data.embeddings)


TRAINING = TrainingDefaults(
    lr=7.5e-3,
    weight_decay=1e-4,
    epochs=30,
    batch_size=128,
    selection_metric="f1",
)

register(
    ModelSpec(
        name="dami",
        description="DAMI (Liu et al., AAAI-21): difficulty-assisted matching inference; causal by default",
        config_cls=DamiConfig,
        build=build,
        training=TRAINING,
    )
)

__all__ = ["DAMI", "DamiConfig", "DamiStreamState", "build", "sinusoidal_positions", "TRAINING"]
