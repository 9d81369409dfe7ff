"""Utterance encoders shared by the models: a BiLSTM over the batch's flat utterances that
runs on packed sequences, so no LSTM step is computed on padding tokens, and, for training, the
same BiLSTM on the flat token layout (:mod:`mhch.models.flat`, :meth:`PackedBiLSTM.forward_flat`).

The originals' padded computation of the same weights lives in :mod:`mhch.models.reference`
(the packed-vs-padded benchmark and the equivalence tests), not here.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import torch
from torch import nn
from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence

from mhch.models.flat import FlatTokens
from mhch.models.fused_lstm import fused_lstm_pair
from mhch.models.layers import init_lstm_per_matrix_glorot

# (rnn, inputs [N, L, D], lengths [N] >= 1, width L) -> (outputs [N, L, H] zero past each length, last [N, H])
LSTMRunner = Callable[[nn.LSTM, torch.Tensor, torch.Tensor, int], tuple[torch.Tensor, torch.Tensor]]
# (forward rnn, backward rnn, fw inputs [n, D], mirrored bw inputs [n, D], flat, buckets)
#   -> (fw outputs [n, H], fw final [N, H], bw outputs [n, H] still mirrored, bw final [N, H])
FlatLSTMRunner = Callable[
    [nn.LSTM, nn.LSTM, torch.Tensor, torch.Tensor, FlatTokens, int],
    tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
]
TRAINING_LAYOUTS = ("fused", "flat", "bucketed", "packed")
FLAT_LAYOUTS = ("fused", "flat")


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
    - inference (no autograd, or eval mode): always packed sequences, no step on padding, so
      predictions, validation and streaming do not depend on the training layout;
    - training, ``"fused"`` (default): the flat token layout (the model calls
      :meth:`forward_flat`; token tensors [n_tokens, D], no padded grid) and an exact-length
      BiLSTM, both directions in one step loop with a hand-written backward
      (:mod:`mhch.models.fused_lstm`). CPU only: on other devices it runs as ``"bucketed"``;
    - training, ``"flat"``: the flat layout with the LSTM steps of ``"bucketed"``. CPU only
      likewise;
    - training, ``"bucketed"``: rows sorted by length and cut into at most
      ``buckets`` groups, each run only up to its own longest row through the fused (oneDNN)
      kernel; the steps past a row's length (a fraction of the real tokens, against many times
      them for the originals' padding) are discarded. On CPU this is faster than packed
      training (PyTorch's packed-LSTM backward runs per step) and than exact-length buckets
      (per-call overhead); see docs/benchmarks.md;
    - training, ``"packed"``: packed sequences, strictly no step on padding, slower.
    All give the same numbers up to float rounding and draw the same dropout masks (tested in
    float64 to 1e-9, tests/models/test_flat.py); docs/benchmarks.md has the timings.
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
        training_layout: str = "fused",
    ) -> None:
        super().__init__()
        if training_layout not in TRAINING_LAYOUTS:
            raise ValueError(f"training_layout must be one of {TRAINING_LAYOUTS}, got {training_layout!r}")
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

    def uses_flat_layout(self, device: torch.device) -> bool:
        """Whether a call now (train mode, autograd on) on ``device`` should go through
        :meth:`forward_flat`: a flat layout is configured and the device is the CPU."""
        return (
            self.training
            and torch.is_grad_enabled()
            and self.training_layout in FLAT_LAYOUTS
            and device.type == "cpu"
        )

    def forward(self, inputs: torch.Tensor, lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.training and torch.is_grad_enabled() and self.training_layout != "packed":
            # "fused"/"flat" reach here only off the CPU (or when a caller has no flat inputs)
            return self.run_with(partial(_run_bucketed, buckets=self.buckets), inputs, lengths)
        return self.run_with(_run_packed, inputs, lengths)

    def forward_flat(self, inputs: torch.Tensor, flat: FlatTokens) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward` on flat inputs [n, D] -> (outputs [n, 2H], final [N, 2H]), with the
        same dropout draws in the same order (input mask(s), then the output mask). The LSTM
        steps are the fused exact-length ones for ``"fused"``, the buckets otherwise."""
        run: FlatLSTMRunner = fused_lstm_pair if self.training_layout == "fused" else bucketed_lstm_pair
        fw_in = self.input_dropout(inputs)
        bw_in = self.input_dropout(inputs) if self.separate else fw_in
        fw_out, fw_h, bw_out, bw_h = run(
            self.forward_rnn, self.backward_rnn, fw_in, bw_in[flat.mirror], flat, self.buckets
        )
        outputs = self.output_dropout(torch.cat([fw_out, bw_out[flat.mirror]], dim=-1))
        keep = (flat.lengths > 0).to(outputs.dtype)
        final = torch.cat([fw_h, bw_h], dim=-1) * keep[:, None]
        return outputs, final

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


def bucketed_lstm_pair(
    forward_rnn: nn.LSTM,
    backward_rnn: nn.LSTM,
    fw_in: torch.Tensor,
    bw_in: torch.Tensor,
    flat: FlatTokens,
    buckets: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Both directions over flat inputs [n, D] (``bw_in`` already mirrored per row) with the
    buckets of :func:`_run_bucketed`: rows sorted by run length (at least 1), each bucket gathered
    to [rows, w, D] (padding from an appended zero row), run by the fused kernel, the real steps
    gathered back. Returns the flat outputs [n, H] of each direction (the backward one still
    mirrored) and the final states [N, H] (at step length - 1; empty rows arbitrary)."""
    device = fw_in.device
    run_lengths = flat.lengths.clamp(min=1)
    order = torch.argsort(run_lengths, stable=True)
    sorted_lengths = run_lengths[order]
    n = fw_in.shape[0]
    gathers, pieces_real, pieces_last, pieces_rows = [], [], [], []
    start, offset = 0, 0
    for end in bucket_bounds(sorted_lengths.tolist(), buckets):
        idx = order[start:end]
        lens = sorted_lengths[start:end]
        w = int(lens[-1])
        steps = torch.arange(w, device=device)
        real = steps[None, :] < flat.lengths[idx][:, None]  # true lengths: empty rows have none
        gather = torch.where(real, flat.starts[idx][:, None] + steps[None, :], n)  # n: the zero row
        gathers.append(gather)
        pieces_real.append(real.reshape(-1).nonzero().squeeze(1) + offset)
        pieces_last.append(torch.arange(end - start, device=device) * w + (lens - 1) + offset)
        pieces_rows.append(idx)
        offset += (end - start) * w
        start = end
    real_steps = torch.cat(pieces_real)  # bucket-layout step of each real token, in bucket order
    token_of = torch.cat([g.reshape(-1)[g.reshape(-1) < n] for g in gathers])
    inverse = torch.empty_like(token_of)
    inverse[token_of] = torch.arange(n, device=device)
    rows = torch.cat(pieces_rows)
    row_inverse = torch.empty_like(rows)
    row_inverse[rows] = torch.arange(rows.shape[0], device=device)
    token_steps, final_steps = real_steps[inverse], torch.cat(pieces_last)[row_inverse]

    def run(rnn: nn.LSTM, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        padded = torch.cat([x, x.new_zeros(1, x.shape[1])])
        outs = [rnn(padded[gather])[0].reshape(-1, rnn.hidden_size) for gather in gathers]
        steps = torch.cat(outs)
        return steps[token_steps], steps[final_steps]

    fw_out, fw_h = run(forward_rnn, fw_in)
    bw_out, bw_h = run(backward_rnn, bw_in)
    return fw_out, fw_h, bw_out, bw_h
