"""The utterance BiLSTM: packed, bucketed and padded layouts compute the same function."""

from __future__ import annotations

import pytest
import torch

from mhch.models.encoders import PackedBiLSTM, bucket_bounds
from mhch.models.reference import padded_bilstm


def _inputs(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    lengths = torch.tensor([7, 3, 0, 1, 5, 2, 2, 6, 4, 7, 1])
    x = torch.randn(len(lengths), 7, 6, generator=g)
    x = x * (torch.arange(7)[None, :] < lengths[:, None])[..., None]
    return x, lengths


@pytest.mark.parametrize("separate", [False, True])
def test_bucketed_and_packed_training_agree_in_outputs_and_gradients(separate: bool) -> None:
    torch.manual_seed(0)
    bucketed = PackedBiLSTM(6, 5, separate_direction_inputs=separate, buckets=3, training_layout="bucketed")
    packed = PackedBiLSTM(6, 5, separate_direction_inputs=separate, training_layout="packed")
    packed.load_state_dict(bucketed.state_dict())
    x, lengths = _inputs()
    results = []
    for enc in (bucketed, packed):
        enc.train()  # dropout is 0, so training mode only selects the layout
        xi = x.clone().requires_grad_()
        out, final = enc(xi, lengths)
        (out.square().sum() + final.sum()).backward()
        results.append((out, final, xi.grad, enc.forward_rnn.weight_ih_l0.grad))
    for a, b in zip(*results, strict=True):
        assert torch.allclose(a, b, atol=1e-6)
    out, final, _, _ = results[0]
    assert torch.equal(out[2], torch.zeros_like(out[2])) and torch.equal(final[2], torch.zeros_like(final[2]))
    assert torch.equal(out[1, 3:], torch.zeros_like(out[1, 3:]))  # nothing past the length


def test_inference_is_packed_and_equals_the_padded_reference() -> None:
    enc = PackedBiLSTM(6, 5).eval()
    x, lengths = _inputs(1)
    with torch.no_grad():
        packed_out, packed_final = enc(x, lengths)
        padded_out, padded_final = padded_bilstm(enc, x, lengths)
    assert torch.allclose(packed_out, padded_out, atol=1e-6)
    assert torch.allclose(packed_final, padded_final, atol=1e-6)


def test_bucket_bounds_cover_rows_in_order_and_never_exceed_the_limit() -> None:
    lengths = [1, 1, 2, 3, 3, 3, 10, 10, 64]
    # without a per-call cost the best 3 groups isolate the long row and the 10s
    assert bucket_bounds(lengths, 3, call_cost=0) == [6, 8, 9]
    for limit in (1, 2, 4, 8):
        cuts = bucket_bounds(lengths, limit)
        assert cuts == sorted(cuts) and cuts[-1] == len(lengths) and len(cuts) <= limit
    assert bucket_bounds([5] * 10, 4) == [10]  # equal lengths: one group, no padding


def test_unknown_training_layout_is_refused() -> None:
    with pytest.raises(ValueError, match="training_layout"):
        PackedBiLSTM(4, 3, training_layout="padded")
