"""Utterance encoders shared by the models: a BiLSTM over the batch's flat utterances that
runs on packed sequences, so no LSTM step is computed on padding tokens.

``packed=False`` runs the same weights on the padded tensor (the originals' way, with the
lengths only used to pick outputs); it exists for the packed-vs-padded benchmark and the
equivalence test, not for training.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence


def init_lstm_tf_style(lstm: nn.LSTM, forget_bias: float = 1.0) -> None:
    """Glorot-uniform kernels, zero biases and TF's +1 forget-gate offset (PyTorch gate
    order i, f, g, o). The offset sits in ``bias_ih``; ``bias_hh`` starts at zero."""
    for name, param in lstm.named_parameters():
        if name.startswith("weight"):
            nn.init.xavier_uniform_(param)
        elif name.startswith("bias"):
            nn.init.zeros_(param)
            if name.startswith("bias_ih"):
                hidden = param.shape[0] // 4
                with torch.no_grad():
                    param[hidden : 2 * hidden].fill_(forget_bias)


class PackedBiLSTM(nn.Module):
    """BiLSTM over [N, L, D] inputs with per-row lengths (0 allowed).

    Returns outputs [N, L, 2H] (zero past each length) and the final state
    [N, 2H] = [h_forward_last ; h_backward_first], both zero for empty rows, matching TF's
    ``bidirectional_dynamic_rnn`` with ``sequence_length``.

    ``separate_direction_inputs``: give each direction its own input-dropout mask, like two
    TF ``DropoutWrapper`` cells (RSSN D17); otherwise one shared mask.
    """

    def __init__(
        self,
        input_size: int,
        hidden_size: int,
        input_dropout: float = 0.0,
        output_dropout: float = 0.0,
        separate_direction_inputs: bool = False,
        forget_bias: float = 1.0,
    ) -> None:
        super().__init__()
        self.hidden_size = hidden_size
        self.separate = separate_direction_inputs
        self.input_dropout = nn.Dropout(input_dropout)
        self.output_dropout = nn.Dropout(output_dropout)
        if self.separate:
            self.forward_rnn = nn.LSTM(input_size, hidden_size, batch_first=True)
            self.backward_rnn = nn.LSTM(input_size, hidden_size, batch_first=True)
            init_lstm_tf_style(self.forward_rnn, forget_bias)
            init_lstm_tf_style(self.backward_rnn, forget_bias)
        else:
            self.rnn = nn.LSTM(input_size, hidden_size, batch_first=True, bidirectional=True)
            init_lstm_tf_style(self.rnn, forget_bias)

    def forward(
        self, inputs: torch.Tensor, lengths: torch.Tensor, packed: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor]:
        n, width, _ = inputs.shape
        empty = lengths == 0
        # Packing rejects length 0: run empty rows for one step, then zero them (TF gives zeros).
        run_lengths = lengths.clamp(min=1).cpu()
        if self.separate:
            fw_out, fw_h = self._run(self.forward_rnn, self.input_dropout(inputs), run_lengths, width, packed)
            bw_in = _reverse_padded(self.input_dropout(inputs), run_lengths)
            bw_out, bw_h = self._run(self.backward_rnn, bw_in, run_lengths, width, packed)
            bw_out = _reverse_padded(bw_out, run_lengths)
            outputs = torch.cat([fw_out, bw_out], dim=-1)
            final = torch.cat([fw_h, bw_h], dim=-1)
        else:
            outputs, final = self._run(self.rnn, self.input_dropout(inputs), run_lengths, width, packed)
        keep = (~empty).to(outputs.dtype)
        outputs = self.output_dropout(outputs) * keep[:, None, None]
        final = final * keep[:, None]
        return outputs, final

    def _run(
        self, rnn: nn.LSTM, x: torch.Tensor, lengths: torch.Tensor, width: int, packed: bool
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if packed:
            seq = pack_padded_sequence(x, lengths, batch_first=True, enforce_sorted=False)
            out_packed, (h, _) = rnn(seq)
            out, _ = pad_packed_sequence(out_packed, batch_first=True, total_length=width)
            final = torch.cat([h[0], h[1]], dim=-1) if rnn.bidirectional else h[0]
            return out, final
        return _run_padded(rnn, x, lengths.to(x.device), width)


def _reverse_padded(x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Reverse each row's first ``lengths[i]`` steps, leaving padding in place."""
    width = x.shape[1]
    steps = torch.arange(width, device=x.device)[None, :]
    lens = lengths.to(x.device)[:, None]
    idx = torch.where(steps < lens, lens - 1 - steps, steps)
    return x.gather(1, idx[:, :, None].expand_as(x))


def _run_padded(
    rnn: nn.LSTM, x: torch.Tensor, lengths: torch.Tensor, width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The padded way: step the LSTM over every one of the ``width`` slots and mask.

    The forward direction runs over all slots (outputs past the length are discarded); the
    backward direction must start at each row's last real token, so rows are reversed
    within their lengths first. Same result as packing, more work.
    """
    valid = (torch.arange(width, device=x.device)[None, :] < lengths[:, None]).to(x.dtype)
    hidden = rnn.hidden_size
    if not rnn.bidirectional:
        out, _ = rnn(x)
        out = out * valid[..., None]
        last = out.gather(1, (lengths - 1).clamp(min=0)[:, None, None].expand(-1, 1, hidden)).squeeze(1)
        return out, last
    # Split the bidirectional LSTM into its two directions, with the same weights.
    fw = nn.LSTM(rnn.input_size, hidden, batch_first=True).to(x.device)
    bw = nn.LSTM(rnn.input_size, hidden, batch_first=True).to(x.device)
    for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
        getattr(fw, f"{name}_l0").data = getattr(rnn, f"{name}_l0")
        getattr(bw, f"{name}_l0").data = getattr(rnn, f"{name}_l0_reverse")
    fw_out, _ = fw(x)
    fw_out = fw_out * valid[..., None]
    bw_out, _ = bw(_reverse_padded(x, lengths))
    bw_out = _reverse_padded(bw_out, lengths) * valid[..., None]
    last_idx = (lengths - 1).clamp(min=0)[:, None, None].expand(-1, 1, hidden)
    fw_last = fw_out.gather(1, last_idx).squeeze(1)
    bw_first = bw_out[:, 0]
    return torch.cat([fw_out, bw_out], dim=-1), torch.cat([fw_last, bw_first], dim=-1)
