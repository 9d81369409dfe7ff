"""An exact-length BiLSTM for the flat token layout: no step on padding, both directions in one
loop, and a hand-written backward, so the cost is the arithmetic plus a few kernels per step.

The work is split so that most FLOPs are in large matrix products:
- the input projection of every real token and both directions, x W_ihᵀ + b_ih + b_hh: one
  batched GEMM over [2, n, D] (autograd does its backward: two more GEMMs);
- the recurrence (this module's autograd Function): rows sorted by length (longest first), in
  PackedSequence's time-major order, so the rows active at step t are a prefix; per step one
  bmm h W_hhᵀ for both directions and the gate arithmetic. Its backward runs the steps in
  reverse for dh/dc and leaves the weight gradient to one GEMM over all steps at the end.

PyTorch gate order (i, f, g, o), as nn.LSTM; the results equal nn.LSTM's up to float rounding
(the sums are ordered differently): float64 outputs and gradients agree to ~1e-13, float32 ones
by rounding only (tests/models/test_flat.py; docs/benchmarks.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import torch
from torch import nn

from mhch.models.flat import FlatTokens


@dataclass
class PackedPlan:
    """Where each real token sits in the time-major packed order (rows by length, longest first)."""

    order: torch.Tensor  # [n] flat index of the token at each packed position
    inverse: torch.Tensor  # [n] packed position of each flat token
    batch_sizes: list[int]  # rows active at each step
    offsets: list[int]  # packed position of each step's first token
    last: torch.Tensor  # [N] packed position of each utterance's last token (empty ones: any)
    nonempty: torch.Tensor  # [N] bool

    @classmethod
    def build(cls, flat: FlatTokens) -> PackedPlan:
        lengths = flat.lengths
        rows = torch.argsort(-lengths, stable=True)
        sorted_lengths = lengths[rows]
        longest = int(sorted_lengths[0]) if len(rows) else 0
        counts = torch.bincount(sorted_lengths, minlength=longest + 1)  # rows of each length
        batch_sizes = (counts.flip(0).cumsum(0).flip(0)[1:]).tolist()  # rows with length > t
        offsets = [0]
        for b in batch_sizes[:-1]:
            offsets.append(offsets[-1] + b)
        # token (t, j) of the packed order: row rows[j], position t
        steps = torch.repeat_interleave(torch.arange(longest), torch.tensor(batch_sizes, dtype=torch.long))
        ranks = torch.cat([torch.arange(b) for b in batch_sizes]) if batch_sizes else steps
        order = flat.starts[rows[ranks]] + steps
        inverse = torch.empty_like(order)
        inverse[order] = torch.arange(order.shape[0])
        rank = torch.empty_like(rows)
        rank[rows] = torch.arange(rows.shape[0])
        starts_of_step = torch.tensor(offsets, dtype=torch.long)
        last = starts_of_step[(lengths - 1).clamp(min=0)] + rank
        last = torch.where(lengths > 0, last, 0)  # empty rows: masked by the caller
        return cls(order, inverse, batch_sizes, offsets, last, lengths > 0)


def _forward_steps(
    gates_in: torch.Tensor, w_hh_t: torch.Tensor, plan: PackedPlan
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """gates_in [K, n, 4H] (K directions), w_hh_t [K, H, 4H] -> (outputs h, gate activations,
    cells c, tanh(c)), all in packed order. Every step writes straight into its slice of these
    buffers (``out=``): the state at step t - 1 of the rows active at t is the first rows of the
    previous step's slice, so no separate state tensor and no copies."""
    k, n, four_h = gates_in.shape
    hidden = four_h // 4
    acts = gates_in.new_empty(k, n, four_h)
    cells = gates_in.new_empty(k, n, hidden)
    tanh_cells = gates_in.new_empty(k, n, hidden)
    out = gates_in.new_empty(k, n, hidden)
    prev = -1
    for b, off in zip(plan.batch_sizes, plan.offsets, strict=True):
        sl = slice(off, off + b)
        # the first step has no h_{t-1}: its gates are the input projection alone
        g = gates_in[:, sl] if prev < 0 else torch.baddbmm(gates_in[:, sl], out[:, prev : prev + b], w_hh_t)
        a = acts[:, sl]
        torch.sigmoid(g, out=a)
        torch.tanh(g[..., 2 * hidden : 3 * hidden], out=a[..., 2 * hidden : 3 * hidden])
        i, f, gg, o = a.chunk(4, dim=-1)
        c = cells[:, sl]
        torch.mul(i, gg, out=c)
        if prev >= 0:
            c.addcmul_(f, cells[:, prev : prev + b])
        tc = tanh_cells[:, sl]
        torch.tanh(c, out=tc)
        torch.mul(o, tc, out=out[:, sl])
        prev = off
    return out, acts, cells, tanh_cells


class _Recurrence(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, gates_in: torch.Tensor, w_hh: torch.Tensor, plan: PackedPlan) -> torch.Tensor:
        out, acts, cells, tanh_cells = _forward_steps(gates_in, w_hh.transpose(1, 2), plan)
        ctx.plan = plan
        ctx.save_for_backward(w_hh, out, acts, cells, tanh_cells)
        return out

    @staticmethod
    def backward(ctx: Any, d_out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, None]:
        w_hh, out, acts, cells, tanh_cells = ctx.saved_tensors
        plan: PackedPlan = ctx.plan
        k, n, hidden = out.shape
        rows = plan.batch_sizes[0]
        d_gates = acts.new_empty(acts.shape)
        dh = out.new_zeros(k, rows, hidden)  # gradient reaching h_{t-1} through the recurrence
        dc = out.new_zeros(k, rows, hidden)
        steps = list(zip(plan.batch_sizes, plan.offsets, strict=True))
        for t in range(len(steps) - 1, -1, -1):
            b, off = steps[t]
            sl = slice(off, off + b)
            a = acts[:, sl]
            i, f, gg, o = a.chunk(4, dim=-1)
            tc = tanh_cells[:, sl]
            dh_t = dh[:, :b].add_(d_out[:, sl])
            dc_t = dc[:, :b]
            dc_t.addcmul_(dh_t * o, 1 - tc * tc)
            dg = d_gates[:, sl]
            di, df, dgg, do = dg.chunk(4, dim=-1)
            torch.mul(dc_t, gg, out=di)
            if t > 0:
                prev = steps[t - 1][1]
                torch.mul(dc_t, cells[:, prev : prev + b], out=df)
            else:
                df.zero_()
            torch.mul(dc_t, i, out=dgg)
            torch.mul(dh_t, tc, out=do)
            # activation derivatives: a(1 - a) for the sigmoid gates, 1 - g^2 for the tanh gate
            deriv = a - a * a
            deriv[..., 2 * hidden : 3 * hidden] = 1 - gg * gg
            dg.mul_(deriv)
            dc_t.mul_(f)
            if t > 0:
                dh[:, :b] = torch.bmm(dg, w_hh)
        # dW_hh = sum over steps of d_gates_tᵀ h_{t-1}: one GEMM over every packed token.
        h_prev = out.new_zeros(out.shape)
        for t in range(1, len(steps)):
            b, off = steps[t]
            prev = steps[t - 1][1]
            h_prev[:, off : off + b] = out[:, prev : prev + b]
        d_w_hh = torch.bmm(d_gates.transpose(1, 2), h_prev)
        return d_gates, d_w_hh, None


def fused_lstm_pair(
    forward_rnn: nn.LSTM,
    backward_rnn: nn.LSTM,
    fw_in: torch.Tensor,
    bw_in: torch.Tensor,
    flat: FlatTokens,
    buckets: int = 0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Both directions of a BiLSTM over flat inputs, exact length: a drop-in for
    :func:`mhch.models.encoders.bucketed_lstm_pair` (``buckets`` unused). CPU only (a Python
    step loop; on CUDA the cuDNN kernel of the bucketed runner is the fast one)."""
    plan = PackedPlan.build(flat)
    if not plan.batch_sizes:  # no token at all: every row is empty
        zeros = fw_in.new_zeros(flat.n_rows, forward_rnn.hidden_size)
        return (
            fw_in.new_zeros(0, forward_rnn.hidden_size),
            zeros,
            fw_in.new_zeros(0, forward_rnn.hidden_size),
            zeros,
        )
    # nn.LSTM's per-layer attributes are untyped (Tensor | Module to mypy): take them as tensors
    params = [cast(list[torch.Tensor], r._flat_weights) for r in (forward_rnn, backward_rnn)]
    w_ih = torch.stack([p[0] for p in params])  # [2, 4H, D]  (weight_ih_l0)
    w_hh = torch.stack([p[1] for p in params])  # [2, 4H, H]  (weight_hh_l0)
    bias = torch.stack([p[2] + p[3] for p in params])  # [2, 4H]  (bias_ih_l0 + bias_hh_l0)
    x = torch.stack([fw_in[plan.order], bw_in[plan.order]])  # [2, n, D] packed order
    gates_in = torch.baddbmm(bias[:, None, :], x, w_ih.transpose(1, 2))
    if torch.is_grad_enabled() and (gates_in.requires_grad or w_hh.requires_grad):
        out = _Recurrence.apply(gates_in, w_hh, plan)
    else:
        out = _forward_steps(gates_in, w_hh.transpose(1, 2), plan)[0]
    flat_out = out[:, plan.inverse]  # [2, n, H] flat order
    final = out[:, plan.last] * plan.nonempty[None, :, None].to(out.dtype)  # h at each row's last step
    return flat_out[0], final[0], flat_out[1], final[1]
