"""BERT-style baselines: a small Transformer encoder over the tokens of each utterance, pretrained
by masked language modelling (MLM) on unlabelled utterances before it is fine-tuned on handoff.

- ``bert``: a softmax per utterance on the encoder's utterance vector. Utterance t's output reads
  utterance t only (context-free), so it is causal by construction and streams.
- ``bert-lstm``: the encoder, a dialogue LSTM over the utterance vectors
  (:class:`~mhch.models.baselines.blocks.DialogueEncoder`), a softmax per utterance.
  ``mode="faithful"`` (default): a bidirectional LSTM, as the RSSN paper's BERT+LSTM;
  ``mode="causal"``: a forward LSTM, so it streams.

This is not Google's BERT: the public datasets are word ids without text, so no pretrained
checkpoint applies. mhch pretrains this encoder itself: the trainer runs the MLM phase
(:mod:`mhch.training.pretraining`) through the :class:`~mhch.models.base.MaskedLMModel` methods
below, on the training part's utterances (plus a run's ``extra_train`` dialogues, SSA's for
Makeup2), never on validation or test. The model itself knows nothing of where the text comes from.

The encoder: token embeddings (one extra row past the vocabulary, the [MASK] id; row 0 is padding)
plus learned position embeddings, LayerNorm, then post-LN Transformer layers (BERT's layout) built
on :class:`~mhch.models.baselines.blocks.MaskedSelfAttention`. The utterance vector is the mean of
the last layer's states over the utterance's real tokens (MLM trains no [CLS] state without a
next-sentence task); an empty utterance gives the zero vector. Each utterance is encoded on a grid
as wide as the power of two at or above its length (capped at ``token_slots``), whatever the rest
of the batch holds, so its vector does not depend on its batch neighbours: the causal outputs are
bit-identical when later utterances change. Hyperparameters and their sources: docs/baselines.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from pydantic import Field, model_validator
from torch import nn

from mhch.data.batching import Batch, Truncation
from mhch.models.base import MaskedLMSettings, MHCHModel, ModelOutput
from mhch.models.baselines.blocks import DialogueEncoder, MaskedSelfAttention, dense, to_slot_grid
from mhch.models.layers import check_slot_grid, check_stream_one, require_causal
from mhch.models.registry import DataInfo, ModelConfig, ModelSpec, TrainingDefaults, register

Mode = Literal["faithful", "causal"]
INIT_STD = 0.02  # BERT's truncated-normal initialiser range, for the embeddings
IGNORE_TARGET = -100  # cross_entropy's ignore_index: tokens the MLM loss does not score
MASK_SHARE, RANDOM_SHARE = 0.8, 0.1  # BERT's 80/10/10: [MASK], a random id, the token kept
# CPU matrix products over fewer rows than this take other kernels whose sums round differently
# (measured: up to 15 rows), so a bucket of fewer token rows is padded with empty rows up to it:
# an utterance's vector then has the same bits whatever else its batch holds.
MIN_GEMM_ROWS = 32


class BertConfig(ModelConfig):
    """The encoder, the classifier and the MLM phase (run by the trainer before epoch 1)."""

    # the shape of Google's smallest BERT, BERT-Tiny (L=2, H=128, A=2, feed-forward 4H)
    hidden_dim: int = Field(128, gt=0)
    layers: int = Field(2, gt=0)
    heads: int = Field(2, gt=0)
    ff_dim: int = Field(512, gt=0)
    dropout: float = Field(0.1, ge=0.0, lt=1.0)  # embeddings, attention, feed-forward, utterance vectors
    slots: int = Field(50, gt=0)  # utterances kept per dialogue (the model's truncation)
    token_slots: int = Field(64, gt=0)  # tokens kept per utterance, and the position embeddings
    use_role: bool = True  # append the customer/agent indicator to the utterance vector
    mlm_epochs: int = Field(3, ge=0)  # passes over the MLM corpus; 0 = no pretraining
    mlm_batch_size: int = Field(128, gt=0)  # utterances per MLM step
    mlm_lr: float = Field(5e-4, gt=0.0)
    mlm_weight_decay: float = Field(0.0, ge=0.0)
    mlm_mask_rate: float = Field(0.15, gt=0.0, le=1.0)  # share of real tokens the loss predicts
    mlm_max_steps: int | None = Field(None, gt=0)  # cap on MLM steps per pass (tiny runs)

    @model_validator(mode="after")
    def _heads_divide_hidden(self) -> BertConfig:
        if self.hidden_dim % self.heads:
            raise ValueError(f"hidden_dim ({self.hidden_dim}) must be divisible by heads ({self.heads})")
        return self


class BertLSTMConfig(BertConfig):
    dialogue_dim: int = Field(128, gt=0)  # dialogue LSTM, per direction
    mode: Mode = "faithful"


def bucket_width(length: int, limit: int) -> int:
    """The grid width an utterance of ``length`` tokens is encoded on: the power of two at or
    above it, at most ``limit``. A function of the utterance alone, never of its batch."""
    width = 1
    while width < length:
        width *= 2
    return min(width, limit)


def mask_tokens(
    token_ids: torch.Tensor,
    lengths: torch.Tensor,
    *,
    mask_id: int,
    vocab_size: int,
    rate: float,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:
    """BERT's corruption of utterance rows [N, L] (CPU): each real token (position < its row's
    length; padding never) is chosen with probability ``rate`` (at least one per batch), and a
    chosen token becomes ``mask_id`` (80%), a random real id in [1, vocab_size) (10%) or stays
    (10%). Returns (inputs, targets): targets hold the original id where chosen, else
    IGNORE_TARGET. All randomness comes from ``generator``."""
    n, width = token_ids.shape
    real = torch.arange(width)[None, :] < lengths[:, None]
    chosen = real & (torch.rand(n, width, generator=generator) < rate)
    if not bool(chosen.any()) and bool(real.any()):
        positions = real.flatten().nonzero().squeeze(1)
        pick = positions[torch.randint(len(positions), (1,), generator=generator)]
        chosen = chosen.flatten().index_fill(0, pick, True).view(n, width)
    action = torch.rand(n, width, generator=generator)
    random_ids = torch.randint(1, vocab_size, (n, width), generator=generator)
    inputs = token_ids.clone()
    inputs[chosen & (action < MASK_SHARE)] = mask_id
    swap = chosen & (action >= MASK_SHARE) & (action < MASK_SHARE + RANDOM_SHARE)
    inputs[swap] = random_ids[swap]
    targets = torch.where(chosen, token_ids, torch.full_like(token_ids, IGNORE_TARGET))
    return inputs, targets


class TransformerLayer(nn.Module):
    """A post-LN Transformer layer (BERT's): self-attention with residual and LayerNorm
    (:class:`MaskedSelfAttention`), then a GELU feed-forward with residual and LayerNorm."""

    def __init__(self, size: int, heads: int, ff_dim: int, dropout: float) -> None:
        super().__init__()
        self.attention = MaskedSelfAttention(size, heads, dropout)
        self.ff_in = dense(size, ff_dim)
        self.ff_out = dense(ff_dim, size)
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(size)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        x, _ = self.attention(x, valid, causal=False)
        return self.norm(x + self.dropout(self.ff_out(F.gelu(self.ff_in(x)))))


class TransformerUtteranceEncoder(nn.Module):
    """Token rows [N, L] with lengths [N] -> per-token states and mean-pooled utterance vectors.
    Ids are in [0, vocab_size); ``mask_id`` = vocab_size is the extra [MASK] row."""

    def __init__(
        self,
        vocab_size: int,
        size: int,
        layers: int,
        heads: int,
        ff_dim: int,
        token_slots: int,
        dropout: float,
    ) -> None:
        super().__init__()
        if vocab_size < 2:
            raise ValueError(f"vocab_size must be >= 2 (padding and one real id), got {vocab_size}")
        self.vocab_size = vocab_size
        self.mask_id = vocab_size
        self.token_slots = token_slots
        self.size = size
        self.token_embedding = nn.Embedding(vocab_size + 1, size, padding_idx=0)
        self.position_embedding = nn.Embedding(token_slots, size)
        with torch.no_grad():
            self.token_embedding.weight.normal_(0.0, INIT_STD)
            self.token_embedding.weight[0] = 0.0
            self.position_embedding.weight.normal_(0.0, INIT_STD)
        self.embedding_norm = nn.LayerNorm(size)
        self.embedding_dropout = nn.Dropout(dropout)
        self.layers = nn.ModuleList(TransformerLayer(size, heads, ff_dim, dropout) for _ in range(layers))

    @property
    def output_dim(self) -> int:
        return self.size

    def _buckets(
        self, token_ids: torch.Tensor, lengths: torch.Tensor
    ) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """(row indices, states [M, w, D], valid [M, w]) for each bucket width w; empty rows
        are in no bucket."""
        width = token_ids.shape[1]
        if bool((lengths > self.token_slots).any()):
            raise ValueError(
                f"utterances of up to {int(lengths.max())} tokens but the encoder has {self.token_slots} "
                "token_slots (position embeddings); collate with the model's truncation"
            )
        widths = [
            bucket_width(int(length), self.token_slots) if length > 0 else 0 for length in lengths.tolist()
        ]
        out = []
        for w in sorted(set(widths) - {0}):
            rows = torch.tensor([i for i, x in enumerate(widths) if x == w], device=token_ids.device)
            ids = token_ids[rows, : min(w, width)]
            filler = max(0, -(-MIN_GEMM_ROWS // w) - len(rows))  # empty rows, dropped below
            ids = F.pad(ids, (0, w - ids.shape[1], 0, filler))
            row_lengths = F.pad(lengths[rows], (0, filler))
            valid = torch.arange(w, device=ids.device)[None, :] < row_lengths[:, None]
            positions = self.position_embedding.weight[:w]
            h = self.embedding_dropout(self.embedding_norm(self.token_embedding(ids) + positions))
            for layer in self.layers:
                h = layer(h, valid)
            out.append((rows, h[: len(rows)], valid[: len(rows)]))
        return out

    def token_states(self, token_ids: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """[N, L, D]: the last layer's state of every real token, zero on padding."""
        n, width = token_ids.shape
        states = self.token_embedding.weight.new_zeros(n, width, self.size)
        for rows, h, valid in self._buckets(token_ids, lengths):
            keep = min(width, h.shape[1])  # a bucket is wider than the grid or narrower
            real = (h * valid[..., None].to(h.dtype))[:, :keep]
            states = states.index_copy(0, rows, F.pad(real, (0, 0, 0, width - keep)))
        return states

    def forward(self, token_ids: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """[N, D]: the mean over each utterance's real tokens; zero for an empty one."""
        vectors = self.token_embedding.weight.new_zeros(token_ids.shape[0], self.size)
        for rows, h, valid in self._buckets(token_ids, lengths):
            mask = valid[..., None].to(h.dtype)
            pooled = (h * mask).sum(dim=1) / mask.sum(dim=1)
            vectors = vectors.index_copy(0, rows, pooled)
        return vectors


class MaskedLMHead(nn.Module):
    """BERT's prediction head: dense + GELU + LayerNorm, then the token embedding table
    (tied) and a bias per id."""

    def __init__(self, size: int, rows: int) -> None:
        super().__init__()
        self.transform = dense(size, size)
        self.norm = nn.LayerNorm(size)
        self.bias = nn.Parameter(torch.zeros(rows))

    def forward(self, states: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """states [n, D], the embedding table [rows, D] -> logits [n, rows]."""
        return self.norm(F.gelu(self.transform(states))) @ embedding.t() + self.bias


@dataclass(frozen=True)
class BertStreamState:
    position: int  # index of the next utterance
    rnn_state: Any  # the dialogue LSTM's (h, c), None before the first utterance or without one


class BertTagger(MHCHModel):
    """The encoder, optionally a dialogue LSTM, a dense softmax layer per utterance."""

    def input_features(self) -> frozenset[str]:
        return frozenset()  # token ids and roles only

    def __init__(self, config: BertConfig, name: str, vocab_size: int) -> None:
        super().__init__()
        c = config
        self.config = config
        self.name = name
        self.encoder = TransformerUtteranceEncoder(
            vocab_size, c.hidden_dim, c.layers, c.heads, c.ff_dim, c.token_slots, c.dropout
        )
        self.mlm_head = MaskedLMHead(c.hidden_dim, vocab_size + 1)
        self.utterance_dim = self.encoder.output_dim + (1 if c.use_role else 0)
        self.utterance_dropout = nn.Dropout(c.dropout)
        self.dialogue: DialogueEncoder | None = None
        self.mode: Mode | None = None
        features = self.utterance_dim
        if isinstance(c, BertLSTMConfig):
            self.mode = c.mode
            self.dialogue = DialogueEncoder(
                self.utterance_dim, c.dialogue_dim, bidirectional=c.mode == "faithful"
            )
            features = self.dialogue.output_dim
        self.is_causal = self.dialogue is None or not self.dialogue.bidirectional
        self.state_dropout = nn.Dropout(c.dropout)
        self.output = dense(features, 2)

    @property
    def truncation(self) -> Truncation:
        return Truncation(max_utterances=self.config.slots, max_tokens=self.config.token_slots)

    def describe(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "pooling": "mean",
            "pretraining": "mlm",
            "mlm_epochs": self.config.mlm_epochs,
        }

    # ------------------------------------------------------------------ MLM (models/base.py MaskedLMModel)

    def masked_lm_settings(self) -> MaskedLMSettings:
        c = self.config
        return MaskedLMSettings(
            epochs=c.mlm_epochs,
            batch_size=c.mlm_batch_size,
            lr=c.mlm_lr,
            weight_decay=c.mlm_weight_decay,
            max_steps_per_epoch=c.mlm_max_steps,
        )

    def masked_lm_loss(
        self, token_ids: torch.Tensor, token_lengths: torch.Tensor, generator: torch.Generator
    ) -> torch.Tensor:
        """Cross-entropy of the chosen tokens (:func:`mask_tokens`), over every id of the table."""
        vocab = self.encoder.vocab_size
        if token_ids.numel() and (int(token_ids.min()) < 0 or int(token_ids.max()) >= vocab):
            raise ValueError(
                f"MLM utterances hold token ids outside [0, {vocab}) (vocab_size of the model); "
                f"id {self.encoder.mask_id} is the model's [MASK]"
            )
        if bool((token_lengths < 1).any()):
            raise ValueError("MLM utterances must each have at least one token")
        inputs, targets = mask_tokens(
            token_ids.cpu(),
            token_lengths.cpu(),
            mask_id=self.encoder.mask_id,
            vocab_size=vocab,
            rate=self.config.mlm_mask_rate,
            generator=generator,
        )
        inputs, targets = inputs.to(token_ids.device), targets.to(token_ids.device)
        states = self.encoder.token_states(inputs, token_lengths)
        picked = targets != IGNORE_TARGET
        logits = self.mlm_head(states[picked], self.encoder.token_embedding.weight)
        return F.cross_entropy(logits, targets[picked])

    # ------------------------------------------------------------------ offline

    def _check_batch(self, batch: Batch) -> None:
        c = self.config
        check_slot_grid(batch, c.slots, c.token_slots, self.encoder.vocab_size, self.name)

    def _utterance_vectors(self, batch: Batch) -> torch.Tensor:
        """[N, utterance_dim]: the encoder's vector, then the role indicator."""
        vectors = self.encoder(batch.token_ids, batch.token_lengths)
        if self.config.use_role:
            role = batch.is_customer[batch.mask].to(vectors.dtype)
            vectors = torch.cat([vectors, role[:, None]], dim=-1)
        return vectors

    def forward(self, batch: Batch) -> ModelOutput:
        self._check_batch(batch)
        length = batch.max_dialogue_length
        # the fixed slot grid (blocks.py): the output layer's product has the same shape
        # whatever later utterances a batch holds
        grid = to_slot_grid(self._utterance_vectors(batch), batch.mask, self.config.slots)
        features = self.utterance_dropout(grid)
        if self.dialogue is not None:
            features = self.state_dropout(self.dialogue(features, batch.dialogue_lengths.to(grid.device)))
        return ModelOutput(handoff_probs=torch.softmax(self.output(features)[:, :length], dim=-1))

    # ------------------------------------------------------------------ streaming

    @property
    def leak(self) -> str:
        return f"{self.name}'s bidirectional dialogue LSTM reads later utterances"

    def init_stream(self) -> BertStreamState:
        require_causal(self, self.leak)
        return BertStreamState(position=0, rnn_state=None)

    @torch.inference_mode()
    def stream_step(self, state: BertStreamState, utterance: Batch) -> tuple[ModelOutput, BertStreamState]:
        """Score one new utterance (``collate([Dialogue(id, [u])], model.truncation)``): encode
        it, one dialogue-LSTM step if there is one. Equals the offline forward at this position;
        the old state is unchanged."""
        require_causal(self, self.leak)
        check_stream_one(state.position, utterance, self.config.slots, self.name)
        self._check_batch(utterance)
        features = self.utterance_dropout(self._utterance_vectors(utterance))
        rnn_state = None
        if self.dialogue is not None:
            features, rnn_state = self.dialogue.step(features, state.rnn_state)
        probs = torch.softmax(self.output(self.state_dropout(features)), dim=-1)
        return ModelOutput(handoff_probs=probs[None]), BertStreamState(state.position + 1, rnn_state)


def build_bert(config: ModelConfig, data: DataInfo) -> BertTagger:
    if not isinstance(config, BertConfig) or isinstance(config, BertLSTMConfig):
        raise TypeError(f"bert needs a BertConfig, got {type(config).__name__}")
    return BertTagger(config, "BERT", data.vocab_size)


def build_bert_lstm(config: ModelConfig, data: DataInfo) -> BertTagger:
    if not isinstance(config, BertLSTMConfig):
        raise TypeError(f"bert-lstm needs a BertLSTMConfig, got {type(config).__name__}")
    return BertTagger(config, "BERT+LSTM", data.vocab_size)


# Fine-tuning: DAMI's settings (bert, Table 1) and RSSN's (bert-lstm, Table 3), except the learning
# rate: 3e-4, the top of the fine-tuning grid Google published for its small BERTs (a Transformer
# fine-tuned at the LSTMs' 7.5e-3 or 1.5e-3 diverges easily). docs/baselines.md.
BERT_TRAINING = TrainingDefaults(lr=3e-4, weight_decay=1e-4, epochs=30, batch_size=128, selection_metric="f1")
BERT_LSTM_TRAINING = TrainingDefaults(
    lr=3e-4, weight_decay=3e-5, epochs=80, batch_size=128, selection_metric="macro_f1"
)

register(
    ModelSpec(
        name="bert",
        description=(
            "BERT-style encoder pretrained by mhch with MLM on the training part's utterances (not "
            "Google's BERT), a softmax per utterance; context-free, so causal"
        ),
        config_cls=BertConfig,
        build=build_bert,
        training=BERT_TRAINING,
        masked_lm=True,
    )
)
register(
    ModelSpec(
        name="bert-lstm",
        description=(
            "BERT+LSTM: the MLM-pretrained BERT-style encoder and a dialogue LSTM; faithful "
            "(bidirectional) by default, mode=causal for a forward LSTM"
        ),
        config_cls=BertLSTMConfig,
        build=build_bert_lstm,
        training=BERT_LSTM_TRAINING,
        masked_lm=True,
    )
)
