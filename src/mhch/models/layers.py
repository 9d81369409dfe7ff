"""Plumbing every model family shares, written once: embedding and LSTM initialisers, the
token-id range check, the batch and stream-step checks of a fixed slot grid and the causal guard.

The two LSTM initialisers are both "TF-like" but differ in two ways that change the random
init and the training, so each model keeps its own (docs/design/dami.md D8, docs/design/rssn.md D15):

- :func:`init_lstm_per_matrix_glorot` (DAMI): Glorot-uniform per PyTorch matrix (``weight_ih``
  and ``weight_hh`` each with their own fan), the +1 forget-gate offset in the trainable
  ``bias_ih``;
- :func:`init_lstm_joint_glorot_frozen_forget` (RSSN): one Glorot bound over TF's joint kernel
  [(input + hidden), 4 hidden], the +1 forget-gate offset in ``bias_hh``, frozen, so Adam's
  coupled L2 never decays it and the trainable parameter count equals TF's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from mhch.data.batching import Batch, Truncation

EMBEDDING_STD = 0.1  # random embedding rows when no pretrained vector covers them (both originals)


def init_embedding(
    embedding: nn.Embedding, pretrained: np.ndarray | None, std: float = EMBEDDING_STD
) -> None:
    """Random N(0, std²) rows, the pretrained vectors copied over the first rows, row 0 (padding)
    zero. Pretrained vectors must be [V, embedding_dim] with V <= vocab_size and finite."""
    weight = embedding.weight
    rows, dim = weight.shape
    with torch.no_grad():
        weight.normal_(0.0, std)
        if pretrained is not None:
            table = np.asarray(pretrained)
            if table.ndim != 2 or table.shape[1] != dim:
                raise ValueError(
                    f"pretrained embeddings have shape {table.shape}, expected [V, {dim}] "
                    f"(embedding_dim={dim})"
                )
            if table.shape[0] > rows:
                raise ValueError(f"pretrained embeddings have {table.shape[0]} rows but vocab_size is {rows}")
            if not np.isfinite(table).all():
                raise ValueError("pretrained embeddings contain NaN or infinite values")
            weight[: table.shape[0]] = torch.from_numpy(table.astype(np.float32))
        weight[0] = 0.0


def check_id_range(
    batch: Batch, ids: torch.Tensor, limit: int, what: str = "token id", name: str = "vocab_size"
) -> None:
    """Refuse ids outside [0, limit) in the flat per-utterance rows ``ids`` [N, L] of ``batch``,
    naming the dialogue and utterance of the first bad one (an index error deep inside an
    embedding says neither)."""
    if ids.numel() == 0:
        return
    low, high = torch.aminmax(ids)  # one pass: this runs on every live utterance
    if int(low) >= 0 and int(high) < limit:
        return
    bad = (ids < 0) | (ids >= limit)
    row = int(bad.any(dim=1).nonzero()[0])
    b, t = (int(i) for i in batch.mask.nonzero()[row])
    value = int(ids[row][bad[row]][0])
    raise ValueError(
        f"dialogue {batch.dialogue_ids[b]!r}, utterance {t}: {what} {value} outside [0, {limit}) "
        f"({name} of the model), i.e. outside the vocabulary of {limit} the model was built for"
    )


def require_causal(model: nn.Module, leak: str) -> None:
    """Refuse to stream a model whose outputs at t see later utterances; ``leak`` says how."""
    if not getattr(model, "is_causal", False):
        raise NotImplementedError(
            f"{leak}: faithful mode is not causal; train with mode=causal to serve live"
        )


def init_lstm_per_matrix_glorot(lstm: nn.LSTM, forget_bias: float = 1.0) -> None:
    """Glorot-uniform per PyTorch weight matrix, zero biases, and TF's +1 forget-gate offset in
    the trainable ``bias_ih`` (``bias_hh`` starts at zero); PyTorch gate order i, f, g, o."""
    for name, param in lstm.named_parameters():
        if name.startswith("weight"):
            nn.init.xavier_uniform_(param)
        elif name.startswith("bias"):
            nn.init.zeros_(param)
            if name.startswith("bias_ih"):
                hidden = param.shape[0] // 4
                with torch.no_grad():
                    param[hidden : 2 * hidden].fill_(forget_bias)


def init_lstm_joint_glorot_frozen_forget(lstm: nn.LSTM, forget_bias: float = 1.0) -> None:
    """TF's LSTM init: one Glorot-uniform bound over the joint kernel [(input + hidden), 4 hidden]
    for every weight, zero trainable ``bias_ih``, and the forget offset as a frozen constant in
    ``bias_hh`` (docs/design/rssn.md D15)."""
    hidden = lstm.hidden_size
    bound = math.sqrt(6.0 / (lstm.input_size + hidden + 4 * hidden))
    with torch.no_grad():
        for name, param in lstm.named_parameters():
            if name.startswith("weight"):
                param.uniform_(-bound, bound)
            elif name.startswith("bias_ih"):
                param.zero_()
            elif name.startswith("bias_hh"):
                param.zero_()
                param[hidden : 2 * hidden].fill_(forget_bias)  # PyTorch gate order i, f, g, o
                param.requires_grad_(False)


def check_slot_grid(batch: Batch, slots: int, token_slots: int, vocab_size: int, model: str) -> None:
    """Refuse a batch that does not fit a model's fixed grid of ``slots`` utterances x
    ``token_slots`` tokens (it was not collated with the model's truncation), or whose token ids
    lie outside [0, vocab_size)."""
    longest = int(batch.token_lengths.max()) if batch.token_lengths.numel() else 0
    if batch.max_dialogue_length > slots or longest > token_slots:
        truncation = Truncation(max_utterances=slots, max_tokens=token_slots)
        raise ValueError(
            f"batch holds {batch.max_dialogue_length} utterances x {longest} tokens but {model} "
            f"keeps {slots} x {token_slots}; collate with the model's truncation ({truncation})"
        )
    check_id_range(batch, batch.token_ids, vocab_size)


def _check_slot_left(dialogue_id: str, position: int, slots: int, model: str) -> None:
    if position >= slots:
        raise ValueError(
            f"conversation {dialogue_id!r} reached {model}'s {slots} utterance slots; the model "
            f"cannot score utterance {position + 1} (start a new stream)"
        )


def check_stream_one(position: int, utterance: Batch, slots: int, model: str) -> None:
    """The checks every ``stream_step`` starts with: one utterance (B=1, T=1), and the
    conversation (``position`` utterances so far) not yet at the model's slot count."""
    if utterance.batch_size != 1 or utterance.max_dialogue_length != 1:
        raise ValueError(
            f"stream_step takes one utterance (B=1, T=1), got B={utterance.batch_size}, "
            f"T={utterance.max_dialogue_length}"
        )
    _check_slot_left(utterance.dialogue_ids[0], position, slots, model)


def check_stream_many(positions: Sequence[int], utterances: Batch, slots: int, model: str) -> None:
    """The checks every ``stream_step_many`` starts with: one utterance per state, and no
    conversation already at the model's slot count."""
    bsz = len(positions)
    if bsz == 0 or utterances.batch_size != bsz or utterances.max_dialogue_length != 1:
        raise ValueError(
            f"stream_step_many takes one utterance per state (B={bsz}, T=1), got "
            f"B={utterances.batch_size}, T={utterances.max_dialogue_length}"
        )
    for b, t in enumerate(positions):
        _check_slot_left(utterances.dialogue_ids[b], t, slots, model)
