"""Cost simulator losses and the code's sqrt-weighted NLL against hand-computed numbers."""

from __future__ import annotations

import math

import pytest
import torch
from cem_fakes import dialogue

from mhch.cem.cost import cost_loss, cost_pretrain_loss, predicted_cost, true_cost
from mhch.cem.handoff_loss import sqrt_weighted_nll
from mhch.data.batching import collate


def _batch():
    # dialogue 0: labels 0, 1, 1 (cost 2); dialogue 1: labels 0, 0 (cost 0), padded at t = 2
    return collate(
        [
            dialogue("x", [("c", [1], 0), ("c", [2], 1), ("a", [3], 1)]),
            dialogue("y", [("c", [4], 0), ("a", [5], 0)]),
        ]
    )


def _probs(p_transfer: list[list[float]]) -> torch.Tensor:
    p1 = torch.tensor(p_transfer)
    return torch.stack([1 - p1, p1], dim=-1)


def test_predicted_and_true_cost() -> None:
    batch = _batch()
    probs = _probs([[0.1, 0.6, 0.9], [0.2, 0.3, 0.99]])
    torch.testing.assert_close(predicted_cost(probs, batch.mask), torch.tensor([1.6, 0.5]))
    assert true_cost(batch).tolist() == [2.0, 0.0]


def test_pretrain_loss_dialogue_form() -> None:
    batch = _batch()
    probs = _probs([[0.1, 0.6, 0.9], [0.2, 0.3, 0.99]])  # the padded 0.99 must not count
    expected = (((1.6 - 2.0) / 3) ** 2 + ((0.5 - 0.0) / 2) ** 2) / 2
    assert cost_pretrain_loss(probs, batch, "dialogue").item() == pytest.approx(expected, rel=1e-6)


def test_pretrain_loss_utterance_form_is_a_masked_brier_score() -> None:
    batch = _batch()
    probs = _probs([[0.1, 0.6, 0.9], [0.2, 0.3, 0.99]])
    # per utterance, mean over the two classes of (p_c - y_c)^2 = (p1 - y)^2
    d0 = (0.1**2 + 0.4**2 + 0.1**2) / 3
    d1 = (0.2**2 + 0.3**2) / 2
    assert cost_pretrain_loss(probs, batch, "utterance").item() == pytest.approx((d0 + d1) / 2, rel=1e-6)


def test_cost_loss_is_the_length_normalised_mean_transfer_probability() -> None:
    batch = _batch()
    probs = _probs([[0.1, 0.6, 0.9], [0.2, 0.3, 0.99]])
    expected = ((0.1 + 0.6 + 0.9) / 3 + (0.2 + 0.3) / 2) / 2
    assert cost_loss(probs, batch, "mean").item() == pytest.approx(expected, rel=1e-6)


def test_code_index_cost_is_half_for_any_distribution() -> None:
    batch = _batch()
    logits = torch.randn(2, 3, 2, requires_grad=True)
    value = cost_loss(torch.softmax(logits, dim=-1), batch, "code_index")
    assert value.item() == pytest.approx(0.5, abs=1e-7)
    value.backward()
    assert logits.grad.abs().max().item() < 1e-7  # docs/design/cem.md §0.4: no working cost term
    raw = torch.tensor([[[0.1, 0.2], [0.3, 0.4], [0.0, 0.0]]] * 2)  # unnormalised (code preset)
    assert cost_loss(raw, batch, "code_index").item() == pytest.approx(0.35)


def test_code_index_with_a_single_row_is_zero() -> None:
    batch = collate([dialogue("s", [("c", [1], 1)])])
    assert cost_loss(torch.tensor([[[0.3, 0.7]]]), batch, "code_index").item() == 0.0


def test_sqrt_weighted_nll_by_hand() -> None:
    batch = _batch()
    probs = _probs([[0.1, 0.6, 0.9], [0.2, 0.3, 0.99]])

    def normal(p1: float) -> float:
        return -math.sqrt(1 - p1) * math.log(1 - p1 + 1e-9)

    def transfer(p1: float) -> float:
        return -math.sqrt(1 - p1) * math.log(p1 + 1e-9)  # weight sqrt(p0)

    d0 = (normal(0.1) + transfer(0.6) + transfer(0.9)) / 3
    d1 = (normal(0.2) + normal(0.3)) / 2
    assert sqrt_weighted_nll(probs, batch).item() == pytest.approx((d0 + d1) / 2, rel=1e-5)


def test_sqrt_weighted_nll_at_zero_probabilities_has_finite_gradient() -> None:
    # code_final agent turns give p~ = (0, 0): sqrt at 0 would give 0 * inf = NaN (docs/design/cem.md D6)
    batch = _batch()
    probs = torch.zeros(2, 3, 2, requires_grad=True)
    loss = sqrt_weighted_nll(probs, batch)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(probs.grad).all()
    # What the safe sqrt avoids: p~0 = p0 * 0 on an agent turn, then d sqrt = inf times 0.
    p0 = torch.full((2,), 0.7, requires_grad=True)
    adjusted = p0 * torch.zeros(2)
    (torch.sqrt(adjusted) * torch.log(torch.full((2,), 0.5))).sum().backward()
    assert torch.isnan(p0.grad).all()
    p0.grad = None
    zero = (p0[0] * 0).expand(2, 3, 2)
    safe = sqrt_weighted_nll(zero, _batch())
    safe.backward()
    assert torch.isfinite(p0.grad).all()


def test_sqrt_weighted_nll_on_a_normal_label_peaks_at_e_minus_two() -> None:
    # docs/design/cem.md §5.2: without US the normal-label loss is -sqrt(p0) log p0, non-monotone in p0
    batch = collate([dialogue("n", [("c", [1], 0)])])

    def loss(p0: float) -> float:
        return sqrt_weighted_nll(torch.tensor([[[p0, 1 - p0]]]), batch).item()

    peak = math.exp(-2)
    assert loss(peak) == pytest.approx(2 / math.e, rel=1e-5)
    assert loss(peak) > loss(peak * 0.8) and loss(peak) > loss(peak * 1.2)
    assert loss(1e-6) < loss(0.5)  # a confidently wrong prediction costs less than an unsure one


def test_transfer_weight_scales_only_the_transferable_terms() -> None:
    from mhch.models.base import handoff_nll

    batch = _batch()  # transferable: dialogue 0, utterances 1 and 2
    probs = _probs([[0.1, 0.6, 0.9], [0.2, 0.3, 0.99]])
    for loss in (handoff_nll, sqrt_weighted_nll):
        plain = loss(probs, batch).item()
        assert loss(probs, batch, None).item() == plain == pytest.approx(loss(probs, batch, 1.0).item())
        # only dialogue 0's two transferable terms grow: (3 - 1) x their share of the mean
        probs_d0 = _probs([[0.1, 0.6, 0.9]])
        d0 = collate([dialogue("x", [("c", [1], 0), ("c", [2], 1), ("a", [3], 1)])])
        normal_only = collate([dialogue("x", [("c", [1], 0)])])
        transfer_share = 3 * loss(probs_d0, d0).item() - loss(probs_d0[:, :1], normal_only).item()
        expected = plain + (3.0 - 1.0) * transfer_share / 3 / 2
        assert loss(probs, batch, 3.0).item() == pytest.approx(expected, rel=1e-5)
