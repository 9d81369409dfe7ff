"""The causality check every live model's tests share: outputs at utterances 0..t of two dialogues
that differ only after t.

- **Same shapes** (later utterances get other token ids or roles, with the same lengths and count):
  the batches have the same shapes, so the same kernels run on the same numbers for 0..t and the
  outputs must be bit-identical. Any difference is a dependence on the later utterances, however
  small.
- **Other shapes** (other lengths, more or fewer utterances): equal up to float rounding. A BLAS
  may round one row of a matrix product differently when the rows beside it change (MKL on an AMD
  EPYC did in December 2026, moving RSSN's sentiment outputs at 0..t by up to 6e-7 when the
  dialogue was cut after t, where an Intel CPU gave identical bits). A leak from the changed
  utterances moves an output by far more than ROUNDING (the faithful-mode tests check that).
"""

from __future__ import annotations

import torch

ROUNDING = 1e-5  # absolute, on probabilities in [0, 1]


def prefix_gap(new: torch.Tensor, ref: torch.Tensor, t: int) -> float:
    """The largest absolute difference between the outputs at utterances 0..t."""
    a, b = new[:, : t + 1], ref[:, : t + 1]
    return float((a - b).abs().max()) if a.numel() else 0.0


def assert_prefix_unchanged(
    new: torch.Tensor, ref: torch.Tensor, t: int, what: str, *, same_shapes: bool
) -> None:
    """``new[:, :t + 1]`` equals ``ref[:, :t + 1]``: bit for bit when the two batches had the same
    shapes, else to ROUNDING."""
    a, b = new[:, : t + 1], ref[:, : t + 1]
    if same_shapes:
        assert torch.equal(a, b), f"{what}: outputs up to utterance {t} are not bit-identical"
    else:
        gap = prefix_gap(new, ref, t)
        assert a.shape == b.shape and gap <= ROUNDING, (
            f"{what}: outputs up to utterance {t} moved by {gap:.2e}"
        )
