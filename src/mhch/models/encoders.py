"""Utterance encoders shared by the models: a BiLSTM over the batch's flat utterances that
runs on packed sequences, so no LSTM step is computed on padding tokens.

The originals' padded computation of the same weights lives in :mod:`mhch.models.reference`
(the packed-vs-padded benchmark and the equivalence tests), not here.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import torch
from torch import nn
from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence

from mhch.models.layers import init_lstm_per_matrix_glorot

# (rnn, inputs [N, L, D], lengths [N] >= 1, width L) -> (outputs [N, L, H] zero past each length, last [N, H])
LSTMRunner = Callable[[nn.LSTM, torch.Tensor, torch.Tensor, int], tuple[torch.Tensor, torch.Tensor]]


class PackedBiLSTM(nn.Module):
    """BiLSTM over [N, L, D] inputs with per-row lengths (0 allowed).

    Returns outputs [N, L, 2H] (zero past each length) and the final state
    [N, 2H] = [h_forward_last ; h_backward_first], both zero for empty rows, matching TF's
    ``bidirectional_dynamic_rnn`` with ``sequence_length``.

    The two directions are separate unidirectional LSTMs (the same parameters as one
    bidirectional LSTM). ``separate_direction_inputs`` gives each direction its own
    input-dropout mask, like two TF ``DropoutWrapper`` cells (docs/design/rssn.md D17);
    otherwise one shared mask.

    How padding is kept out of the computation (``training_layout``):
    - inference (no autograd): always packed sequences, no step on padding;
    - training, ``"bucketed"`` (default): rows sorted by length and cut into at most
      ``buckets`` groups, each run only up to its own longest row through the fused (oneDNN)
      kernel; the steps past a row's length (a fraction of the real tokens, against many times
      them for the originals' padding) are discarded. On CPU this is faster than packed
      training (PyTorch's packed-LSTM backward runs per step) and than exact-length buckets
      (per-call overhead); see docs/benchmarks.md;
    - training, ``"packed"``: packed sequences, strictly no step on padding, slower.
    All give the same numbers up to float rounding (tested).
    """

    def __init__(
        self,
        input_size: int,
        hidden_size: int,
        input_dropout: float = 0.0,
        output_dropout: float = 0.0,
        separate_direction_inputs: bool = False,
        forget_bias: float = 1.0,
        buckets: int = 4,
        training_layout: str = "bucketed",
    ) -> None:
        super().__init__()
        if training_layout not in ("bucketed", "packed"):
            raise ValueError(f"training_layout must be 'bucketed' or 'packed', got {training_layout!r}")
        self.training_layout = training_layout
        self.hidden_size = hidden_size
        self.separate = separate_direction_inputs
        self.buckets = buckets
        self.input_dropout = nn.Dropout(input_dropout)
        self.output_dropout = nn.Dropout(output_dropout)
        self.forward_rnn = nn.LSTM(input_size, hidden_size, batch_first=True)
        self.backward_rnn = nn.LSTM(input_size, hidden_size, batch_first=True)
        init_lstm_per_matrix_glorot(self.forward_rnn, forget_bias)
        init_lstm_per_matrix_glorot(self.backward_rnn, forget_bias)

    def forward(self, inputs: torch.Tensor, lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.training and torch.is_grad_enabled() and self.training_layout == "bucketed":
            return self.run_with(partial(_run_bucketed, buckets=self.buckets), inputs, lengths)
        return self.run_with(_run_packed, inputs, lengths)

    def run_with(
        self, run: LSTMRunner, inputs: torch.Tensor, lengths: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Both directions with ``run`` stepping each LSTM; dropout, reversal and the zeroing of
        empty rows are the same whatever the layout."""
        width = inputs.shape[1]
        empty = lengths == 0
        # Packing rejects length 0: run empty rows for one step, then zero them (TF gives zeros).
        run_lengths = lengths.clamp(min=1).to(inputs.device)
        real = valid_steps(lengths.to(inputs.device), width, torch.bool)
        fw_in = dropout_real(self.input_dropout, inputs, real)
        bw_in = dropout_real(self.input_dropout, inputs, real) if self.separate else fw_in
        bw_in = _reverse_padded(bw_in, run_lengths)
        fw_out, fw_h = run(self.forward_rnn, fw_in, run_lengths, width)
        bw_out, bw_h = run(self.backward_rnn, bw_in, run_lengths, width)
        outputs = torch.cat([fw_out, _reverse_padded(bw_out, run_lengths)], dim=-1)
        final = torch.cat([fw_h, bw_h], dim=-1)
        keep = (~empty).to(outputs.dtype)
        outputs = dropout_real(self.output_dropout, outputs, real) * keep[:, None, None]
        final = final * keep[:, None]
        return outputs, final


def dropout_real(dropout: nn.Dropout, x: torch.Tensor, real: torch.Tensor) -> torch.Tensor:
    """Dropout drawn for real token positions only (``real`` [N, L] bool); padding positions
    come out zero. Drawing masks for padding would be most of the work on these tensors."""
    if not dropout.training or dropout.p == 0:
        return x
    out = torch.zeros_like(x)
    out[real] = dropout(x[real])
    return out


def bucket_bounds(sorted_lengths: list[int], max_buckets: int, call_cost: int = 4096) -> list[int]:
    """Split points (exclusive ends) of rows sorted by length into at most ``max_buckets``
    groups, minimising padded steps (rows x longest row, plus ``call_cost`` per group) by
    dynamic programming over the distinct lengths."""
    n = len(sorted_lengths)
    ends = [i + 1 for i in range(n - 1) if sorted_lengths[i] != sorted_lengths[i + 1]] + [n]
    inf = float("inf")
    # best[k][j]: cost of covering rows [0, ends[j]) with k groups
    best = [[inf] * len(ends) for _ in range(max_buckets + 1)]
    back = [[-1] * len(ends) for _ in range(max_buckets + 1)]
    for j, e in enumerate(ends):
        best[1][j] = e * sorted_lengths[e - 1] + call_cost
    for k in range(2, max_buckets + 1):
        for j, e in enumerate(ends):
            for i in range(j):
                c = best[k - 1][i] + (e - ends[i]) * sorted_lengths[e - 1] + call_cost
                if c < best[k][j]:
                    best[k][j], back[k][j] = c, i
    k = min(range(1, max_buckets + 1), key=lambda kk: best[kk][-1])
    cuts, j = [], len(ends) - 1
    while k >= 1 and j >= 0:
        cuts.append(ends[j])
        j, k = back[k][j], k - 1
    return sorted(cuts)


def _reverse_padded(x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Reverse each row's first ``lengths[i]`` steps, leaving padding in place."""
    width = x.shape[1]
    steps = torch.arange(width, device=x.device)[None, :]
    lens = lengths.to(x.device)[:, None]
    idx = torch.where(steps < lens, lens - 1 - steps, steps)
    return x.gather(1, idx[:, :, None].expand_as(x))


def valid_steps(lengths: torch.Tensor, width: int, dtype: torch.dtype) -> torch.Tensor:
    """[N, width] mask of the steps before each row's length, as ``dtype``."""
    return (torch.arange(width, device=lengths.device)[None, :] < lengths[:, None]).to(dtype)


def last_step(outputs: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Each row's output at its last real step (step 0 for length 0), [N, H]."""
    idx = (lengths - 1).clamp(min=0)[:, None, None].expand(-1, 1, outputs.shape[-1])
    return outputs.gather(1, idx).squeeze(1)


def _run_packed(
    rnn: nn.LSTM, x: torch.Tensor, lengths: torch.Tensor, width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    seq = pack_padded_sequence(x, lengths.cpu(), batch_first=True, enforce_sorted=False)
    out_packed, (h, _) = rnn(seq)
    out, _ = pad_packed_sequence(out_packed, batch_first=True, total_length=width)
    return out, h[0]


def _run_bucketed(
    rnn: nn.LSTM, x: torch.Tensor, lengths: torch.Tensor, width: int, buckets: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows sorted by length, cut into at most ``buckets`` groups (:func:`bucket_bounds`),
    each run up to its own longest row; an LSTM is causal in time, so steps past a row's
    length change nothing before it, and those outputs are dropped."""
    order = torch.argsort(lengths, stable=True)
    out = x.new_zeros(x.shape[0], width, rnn.hidden_size)
    final = x.new_zeros(x.shape[0], rnn.hidden_size)
    pieces_out, pieces_final, pieces_idx = [], [], []
    start = 0
    for end in bucket_bounds(lengths[order].tolist(), buckets):
        idx, start = order[start:end], end
        lens = lengths[idx]
        w = int(lens.max())
        o, _ = rnn(x[idx, :w])
        o = o * valid_steps(lens, w, o.dtype)[..., None]
        pieces_out.append(nn.functional.pad(o, (0, 0, 0, width - w)))
        pieces_final.append(last_step(o, lens))
        pieces_idx.append(idx)
    idx = torch.cat(pieces_idx)
    out = out.index_copy(0, idx, torch.cat(pieces_out))
    final = final.index_copy(0, idx, torch.cat(pieces_final))
    return out, final
