"""Single-utterance kernels for the models' ``stream_step``: one live utterance is one row of
known length, so the batch machinery of the offline path (packing, padded grids, per-row
masks) is pure overhead there. Each function computes what its batched counterpart computes
for that one row, through fewer and larger operators.

Only the streaming paths use this module; the offline forward never does.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Generic, TypeVar, cast

import torch
from torch import nn
from torch.nn.utils.rnn import pad_sequence

from mhch.models.encoders import PackedBiLSTM


def bilstm_row(encoder: PackedBiLSTM, inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``encoder`` on one utterance of exact length: inputs [L, D], L >= 1, all real.

    Returns (outputs [L, 2H], final [2H]) as ``encoder(inputs[None], tensor([L]))`` would: the
    two directions run as one bidirectional LSTM call on the unpadded row (reversing a row
    without padding is what packing does for it), with the encoder's dropouts applied the same
    way (a row with no padding is all "real" positions).
    """
    dropout = encoder.input_dropout
    separate = encoder.separate and dropout.training and dropout.p > 0
    fw_in = dropout(inputs)
    bw_in = dropout(inputs) if separate else fw_in
    h = encoder.hidden_size
    fw_weights, bw_weights = _weights(encoder.forward_rnn), _weights(encoder.backward_rnn)
    if not separate:
        outputs, last = _lstm(fw_in, [*fw_weights, *bw_weights], h, bidirectional=True)
        final = last.reshape(2 * h)  # [h_forward_last ; h_backward_first]
    else:  # separate input-dropout masks (training-mode streaming only): the two directions apart
        fw_out, fw_h = _lstm(fw_in, fw_weights, h, bidirectional=False)
        bw_out, bw_h = _lstm(bw_in.flip(0), bw_weights, h, bidirectional=False)
        outputs = torch.cat([fw_out, bw_out.flip(0)], dim=-1)
        final = torch.cat([fw_h[0], bw_h[0]])
    return encoder.output_dropout(outputs), final


def bilstm_row_from_gates(
    encoder: PackedBiLSTM, forward_gates: torch.Tensor, backward_gates: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`bilstm_row` in eval mode when each token's input gates are already known:
    ``forward_gates`` / ``backward_gates`` [4H, L] (contiguous) hold W_ih x_k + b_ih + b_hh of
    each direction for token k (:class:`ProjectionCache` tables make them a lookup).

    The LSTM kernel then never reads W_ih. It still computes an input projection, so it is
    given one that is exact: inputs e_k (the identity [L, L]) and the gates as its W_ih, and
    W_ih e_k is exactly column k. For a 452-wide input this halves the call (docs/serving.md).
    """
    length = forward_gates.shape[1]
    identity = torch.eye(length, dtype=forward_gates.dtype, device=forward_gates.device)[:, None, :]
    h = encoder.hidden_size
    recurrent = [_weights(encoder.forward_rnn)[1], _weights(encoder.backward_rnn)[1]]  # W_hh of each
    weights = [forward_gates, recurrent[0], backward_gates, recurrent[1]]
    zeros = forward_gates.new_zeros(2, 1, h)
    outputs, last, _ = torch.lstm(identity, (zeros, zeros), weights, False, 1, 0.0, False, True, False)
    return outputs[:, 0], last[:, 0].reshape(2 * h)


def input_gate_weights(encoder: PackedBiLSTM) -> tuple[torch.Tensor, torch.Tensor]:
    """(W_ih of both directions stacked [8H, D], their b_ih + b_hh [8H]): the linear map from a
    token's encoder input to its :func:`bilstm_row_from_gates` gates."""
    (fw_ih, _, fw_bih, fw_bhh), (bw_ih, _, bw_bih, bw_bhh) = (
        _weights(encoder.forward_rnn),
        _weights(encoder.backward_rnn),
    )
    weight = torch.cat([fw_ih, bw_ih])
    bias = torch.cat([fw_bih + fw_bhh, bw_bih + bw_bhh])
    return weight, bias


Table = TypeVar("Table")

# Most entries (vocabulary x projected width) a ProjectionCache table may hold: 256 MB of float32.
STREAM_TABLE_LIMIT = 1 << 26


class ProjectionCache(Generic[Table]):
    """Tables of linear maps of per-token inputs (a vocabulary's input gates, say) that a
    model's eval-mode stream step looks up instead of multiplying, rebuilt whenever a
    parameter they derive from changed: another tensor, device or dtype, or an in-place update
    (an optimiser step bumps a tensor's version counter). Kept outside the state dict.
    """

    def __init__(self) -> None:
        self._key: tuple[object, ...] | None = None
        self._table: Table | None = None

    def get(self, sources: Sequence[torch.Tensor], build: Callable[[], Table]) -> Table:
        key = tuple((t.data_ptr(), t.device, t.dtype, _version(t)) for t in sources)
        if self._table is None or key != self._key:
            with torch.inference_mode():
                self._table = build()
            self._key = key
        return self._table

    def __getstate__(self) -> dict[str, object]:
        return {}  # a copied or pickled model rebuilds its tables on first use

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__init__()  # type: ignore[misc]


def _version(t: torch.Tensor) -> int:
    # inference tensors have no version counter; they cannot change outside inference mode
    return -1 if t.is_inference() else t._version


def _weights(lstm: nn.LSTM) -> list[torch.Tensor]:
    """The LSTM's flat weight list; torch types it with optional entries, but a one-layer LSTM
    with biases (every LSTM of these models) has none missing."""
    return cast(list[torch.Tensor], lstm._flat_weights)


def _lstm(
    inputs: torch.Tensor, weights: list[torch.Tensor], hidden: int, bidirectional: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """One-layer LSTM over [L, D] from a zero state -> (outputs [L, dirs * H], last h [dirs, H])."""
    directions = 2 if bidirectional else 1
    zeros = inputs.new_zeros(directions, 1, hidden)
    # aten's lstm (what nn.LSTM calls) without nn.LSTM's per-call argument checks
    outputs, last, _ = torch.lstm(inputs[:, None, :], (zeros, zeros), weights, True, 1, 0.0, False,
                                  bidirectional, False)  # fmt: skip
    return outputs[:, 0], last[:, 0]


def lstm_cell_step(
    lstm: nn.LSTM, inputs: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """One step of a one-layer unidirectional ``lstm`` for one row: inputs [1, D], state (h, c)
    each [1, H] or None (zeros). Returns (h, c), h being the step's output."""
    if state is None:
        zeros = inputs.new_zeros(1, lstm.hidden_size)
        state = (zeros, zeros)
    w_ih, w_hh, b_ih, b_hh = _weights(lstm)
    h, c = torch.lstm_cell(inputs, state, w_ih, w_hh, b_ih, b_hh)
    return h, c


# ---- several conversations in one step (``stream_step_many``) --------------------------------
# Each live conversation has its own history length, so the per-conversation tensors are padded
# to the longest and masked; masked attention logits get the finite fill, whose softmax weight is
# exactly 0, so every row equals its single-conversation step up to float rounding.


def padded(rows: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """[t_b, ...] tensors (same trailing shape) -> (zero-padded [B, T, ...], keep mask [B, T]),
    T the longest t_b."""
    lengths = torch.tensor([r.shape[0] for r in rows], device=rows[0].device)
    out = pad_sequence(rows, batch_first=True)
    keep = torch.arange(out.shape[1], device=out.device)[None, :] < lengths[:, None]
    return out, keep


def lstm_cell_steps(
    lstm: nn.LSTM, inputs: torch.Tensor, states: list[tuple[torch.Tensor, torch.Tensor] | None]
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`lstm_cell_step` for B conversations at once: inputs [B, D], ``states[b]`` (h, c)
    each [1, H] or None (zeros). Returns (h, c), each [B, H]."""
    zeros = inputs.new_zeros(1, lstm.hidden_size)
    h = torch.cat([zeros if s is None else s[0] for s in states])
    c = torch.cat([zeros if s is None else s[1] for s in states])
    w_ih, w_hh, b_ih, b_hh = _weights(lstm)
    return torch.lstm_cell(inputs, (h, c), w_ih, w_hh, b_ih, b_hh)


def own_rows(x: torch.Tensor) -> list[torch.Tensor]:
    """[B, ...] -> B tensors [1, ...] with storage of their own (a view would keep the whole
    batch's tensor alive in every conversation's state)."""
    return [row.clone() for row in x.split(1)]
