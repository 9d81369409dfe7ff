"""The flat token layout of a batch: every token tensor [n_tokens, D], no padded [N, L, D] grid.

On Makeup2 batches 11% of the [N, L] token grid is real tokens (Clothing 30%); zero-filling,
masking, reversing, dropout-scattering and summing the padding is most of a training step on the
padded layout. Flat tensors hold the real tokens in the batch's (utterance, position) order,
which is exactly the element order of ``x[real]`` on the grid: dropout masks drawn on a flat
tensor cover the same elements in the same order as :func:`mhch.models.encoders.dropout_real`,
so the random stream is the same in both layouts.

Sums over an utterance's tokens are ``index_add_`` in float64, front to back: bit-identical to the
grid's front-to-back cumulative sum (a float32 ``cumsum`` accumulates in float64 on CPU) and, like
it, independent of how many padding slots a row has (so a later, longer utterance that widens the
batch never moves a causal output through these sums; tested).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class FlatTokens:
    """Index structure of a batch's real tokens, in (utterance, position) order."""

    lengths: torch.Tensor  # [N] tokens per utterance (0 allowed)
    valid: torch.Tensor  # [N, L] bool: the grid's real positions
    row: torch.Tensor  # [n] utterance of each token
    position: torch.Tensor  # [n] position of each token in its utterance
    starts: torch.Tensor  # [N] flat index of each utterance's first token
    mirror: torch.Tensor  # [n] flat index of the token at the mirrored position of the same row

    @property
    def n_rows(self) -> int:
        return int(self.lengths.shape[0])

    @property
    def n_tokens(self) -> int:
        return int(self.row.shape[0])

    @classmethod
    def from_lengths(cls, lengths: torch.Tensor, width: int) -> FlatTokens:
        """From per-utterance token counts [N] (each <= ``width``) on the grid [N, width]."""
        lengths = lengths.long()
        valid = torch.arange(width, device=lengths.device)[None, :] < lengths[:, None]
        row, position = valid.nonzero(as_tuple=True)
        starts = torch.cumsum(lengths, 0) - lengths
        mirror = starts[row] + lengths[row] - 1 - position
        return cls(lengths, valid, row, position, starts, mirror)


def segment_sum(x: torch.Tensor, flat: FlatTokens, exact: bool = True) -> torch.Tensor:
    """Per-utterance sum of [n, ...] -> [N, ...], front to back; with ``exact`` a float32 input
    accumulates in float64 (bit-identical to ``cumsum(...)[-1]`` on the grid, on CPU)."""
    if exact and x.dtype == torch.float32:
        out = x.new_zeros((flat.n_rows, *x.shape[1:]), dtype=torch.float64)
        return out.index_add_(0, flat.row, x.double()).float()
    return x.new_zeros((flat.n_rows, *x.shape[1:])).index_add_(0, flat.row, x)


def segment_max(x: torch.Tensor, flat: FlatTokens) -> torch.Tensor:
    """Per-utterance max of [n] -> [N], -inf for empty rows. Differentiable like ``amax`` (RSSN's
    word attention lets gradient through the shift of its padding term, so this must too)."""
    out = x.new_full((flat.n_rows,), -torch.inf)
    return out.scatter_reduce(0, flat.row, x, reduce="amax", include_self=True)
