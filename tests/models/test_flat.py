"""The flat token layout and the fused BiLSTM (``encoder_training_layout`` "flat" / "fused") compute
what the bucketed, packed and padded layouts do: in float64 the same training outputs and every
gradient to 1e-9 with dropout on (so the dropout stream is the same), on synthetic batches with
edge cases (empty and length-1 utterances, agent-only dialogues) and on real batches of both
datasets; causal outputs stay unchanged under later changes (tests/causality.py); steps are deterministic."""

from __future__ import annotations

import copy

import pytest
import test_dami
import test_rssn
import torch
from causality import assert_prefix_unchanged
from torch import nn

from mhch.catalog import DataInfo, build_model
from mhch.cem.config import CEMConfig
from mhch.cem.module import CEM
from mhch.data.batching import Batch, Truncation, collate
from mhch.data.schema import Dialogue, Role, Utterance
from mhch.models.base import MHCHModel
from mhch.models.encoders import PackedBiLSTM
from mhch.models.flat import FlatTokens, segment_max, segment_sum
from mhch.models.reference import padded_twin

torch.set_num_threads(1)

RSSN_TRUNCATION = test_rssn.RSSN_TRUNCATION
DAMI_TRUNCATION = test_dami.DAMI_TRUNCATION
FAST = ("fused", "flat")
TOLERANCE = 1e-9  # relative to each tensor's scale (some CEM gradients are ~1e7 at init)


def _cut(u: Utterance, n: int, role: Role) -> Utterance:
    """``u`` with its first ``n`` tokens (and per-token features), as ``role``."""
    features = {k: (v[:n] if isinstance(v, list) else v) for k, v in u.features.items()}
    return Utterance(role, u.token_ids[:n], label=u.label, sentiment=u.sentiment, features=features)


def _with_length_one(dialogues: list[Dialogue]) -> list[Dialogue]:
    """Adds a dialogue of a length-1 and an empty utterance (bucket and step edges at once)."""
    first = next(u for d in dialogues for u in d.utterances if u.token_ids)
    short = [_cut(first, 1, Role.CUSTOMER), _cut(first, 0, Role.AGENT)]
    return [*dialogues, Dialogue("short", short, dialogues[0].satisfaction)]


def _rssn_data() -> list[Dialogue]:
    return _with_length_one(
        [*test_rssn.edge_dialogues(), *(test_rssn.dialogue(10 + i, 3 + 2 * i) for i in range(5))]
    )


def _dami_data() -> list[Dialogue]:
    return _with_length_one(test_dami.dialogues(3, count=8) + test_dami.edge_case_dialogues())


def _synthetic(name: str) -> tuple[MHCHModel, list[Dialogue], Truncation]:
    if name == "rssn":
        return test_rssn.tiny_model(dropout=0.3), _rssn_data(), RSSN_TRUNCATION
    if name == "rssn-cem-causal":
        model = test_rssn.tiny_model(dropout=0.3, utterance_vector="cem", mode="causal")
        return model, _rssn_data(), RSSN_TRUNCATION
    if name == "rssn-masked-attention":
        return test_rssn.tiny_model(dropout=0.3, word_attention_mask=True), _rssn_data(), RSSN_TRUNCATION
    if name == "cem-rssn-full":
        model = CEM(test_rssn.tiny_model(dropout=0.3, utterance_vector="cem"), CEMConfig(variant="full"))
        return model, _rssn_data(), RSSN_TRUNCATION
    if name == "dami":
        return test_dami.tiny(dropout=0.3), _dami_data(), DAMI_TRUNCATION
    if name == "dami-single-branch-faithful":
        model = test_dami.tiny(dropout=0.3, single_branch_attention=True, mode="faithful")
        return model, _dami_data(), DAMI_TRUNCATION
    raise KeyError(name)


def with_layout(model: MHCHModel, layout: str) -> MHCHModel:
    """A copy of ``model`` (same weights) whose BiLSTMs train with ``layout``."""
    twin = copy.deepcopy(model)
    for module in twin.modules():
        if isinstance(module, PackedBiLSTM):
            module.training_layout = layout
    return twin


def double_batch(batch: Batch) -> Batch:
    if batch.term_frequency is not None:
        batch.term_frequency = batch.term_frequency.double()
    return batch


def training_step(model: MHCHModel, batch: Batch, seed: int = 7) -> dict[str, torch.Tensor]:
    """Outputs and every gradient of one training forward/backward with dropout on, ``seed``."""
    torch.manual_seed(seed)
    model.train()
    model.zero_grad(set_to_none=True)
    out = model(batch)
    results = {"handoff": out.handoff_probs[batch.mask]}
    if out.satisfaction_probs is not None:
        results["satisfaction"] = out.satisfaction_probs
    loss = model.loss(out, batch).total
    results["loss"] = loss
    loss.backward()
    results.update({n: p.grad for n, p in model.named_parameters() if p.grad is not None})
    results["rng"] = torch.random.get_rng_state().double()  # the draws consumed, too
    return {k: v.detach() for k, v in results.items()}


def assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], what: str) -> None:
    assert a.keys() == b.keys(), what
    for key in a:
        if not a[key].numel():
            continue
        diff = float((a[key] - b[key]).abs().max())
        assert diff <= TOLERANCE * max(1.0, float(a[key].abs().max())), (what, key, diff)


# ---------------------------------------------------------------- synthetic batches (always run)


SYNTHETIC = [
    "rssn",
    "rssn-cem-causal",
    "rssn-masked-attention",
    "cem-rssn-full",
    "dami",
    "dami-single-branch-faithful",
]


@pytest.mark.parametrize("layout", FAST)
@pytest.mark.parametrize("name", SYNTHETIC)
def test_fast_layouts_equal_bucketed_and_packed_in_float64(name: str, layout: str) -> None:
    model, dialogues, truncation = _synthetic(name)
    model = model.double()
    batch = double_batch(collate(dialogues, truncation))
    fast = training_step(with_layout(model, layout), batch)
    for reference in ("bucketed", "packed"):
        assert_same(training_step(with_layout(model, reference), batch), fast, f"{name} {layout} {reference}")


@pytest.mark.parametrize("name", ["rssn-masked-attention", "dami"])
def test_fast_layout_equals_the_padded_reference_in_float64(name: str) -> None:
    """models/reference.py's original computation (every slot and token position padded), outputs
    and gradients. DAMI's padded twin draws its utterance-vector dropout over all slots, so it is
    compared without dropout; RSSN draws the same masks in both layouts.

    RSSN with the original's unmasked word attention is compared on the outputs only: the packed
    layouts' analytic padding term lets gradient through the softmax shift (``WordAttention``'s
    ``pad_mass`` uses ``top`` before it is detached), so their word-attention and encoder gradients
    differ from the padded softmax's by ~1e-4 in every packed layout alike (see
    test_unmasked_word_attention_outputs_equal_the_padded_reference)."""
    model, dialogues, truncation = _synthetic(name)
    if name == "dami":
        model = test_dami.tiny(dropout=0.0)
    model = model.double()
    batch = double_batch(collate(dialogues, truncation))
    fast = training_step(with_layout(model, "fused"), batch)
    padded = training_step(padded_twin(model).double(), batch)
    assert_same(padded, fast, name)


@pytest.mark.parametrize("name", ["rssn", "rssn-cem-causal"])
def test_unmasked_word_attention_outputs_equal_the_padded_reference(name: str) -> None:
    model, dialogues, truncation = _synthetic(name)
    model = model.double()
    batch = double_batch(collate(dialogues, truncation))
    fast = training_step(with_layout(model, "fused"), batch)
    padded = training_step(padded_twin(model).double(), batch)
    outputs = ("handoff", "satisfaction", "loss", "rng")
    assert_same({k: padded[k] for k in outputs}, {k: fast[k] for k in outputs}, name)


def test_eval_mode_and_no_grad_use_the_packed_path() -> None:
    """Predictions, validation and streaming do not depend on the training layout."""
    model, dialogues, truncation = _synthetic("rssn")
    batch = collate(dialogues, truncation)
    fused, bucketed = with_layout(model, "fused"), with_layout(model, "bucketed")
    with torch.no_grad():
        a, b = fused.eval()(batch), bucketed.eval()(batch)
        assert torch.equal(a.handoff_probs, b.handoff_probs)
        torch.manual_seed(1)
        c = fused.train()(batch)
        torch.manual_seed(1)
        d = bucketed.train()(batch)
        assert torch.equal(c.handoff_probs, d.handoff_probs)


def test_config_selects_the_layout_and_fused_is_the_default() -> None:
    info = DataInfo(vocab_size=test_rssn.VOCAB)
    for name, attribute in (("rssn", "token_encoder"), ("dami", "utterance_encoder")):
        default, _ = build_model(name, {}, info)
        assert getattr(default, attribute).training_layout == "fused"
        for layout in ("flat", "bucketed", "packed"):
            model, config = build_model(name, {"encoder_training_layout": layout}, info)
            assert getattr(model, attribute).training_layout == layout
            assert config.encoder_training_layout == layout


def test_fused_falls_back_to_bucketed_off_the_cpu() -> None:
    encoder = PackedBiLSTM(4, 3).train()
    assert encoder.uses_flat_layout(torch.device("cpu"))
    assert not encoder.uses_flat_layout(torch.device("meta"))
    assert not encoder.eval().uses_flat_layout(torch.device("cpu"))


# ---------------------------------------------------------------- the flat primitives


def test_segment_sum_is_the_grid_cumulative_sum_bit_for_bit() -> None:
    g = torch.Generator().manual_seed(0)
    lengths = torch.tensor([3, 0, 7, 1, 5])
    flat = FlatTokens.from_lengths(lengths, 7)
    x = torch.randn(int(lengths.sum()), 4, generator=g)
    grid = x.new_zeros(5, 7, 4)
    grid[flat.valid] = x
    assert torch.equal(segment_sum(x, flat), grid.cumsum(dim=1)[:, -1])
    assert torch.equal(x[flat.mirror], grid.flip(1)[grid.flip(1).abs().sum(-1) > 0])  # row reversal
    top = segment_max(x[:, 0], flat)
    assert top[1] == -torch.inf and torch.equal(
        top[[0, 2, 3, 4]],
        grid[[0, 2, 3, 4], :, 0].masked_fill(~flat.valid[[0, 2, 3, 4]], -torch.inf).amax(dim=1),
    )


def test_fused_bilstm_handles_a_batch_of_empty_utterances_only() -> None:
    encoder = PackedBiLSTM(4, 3, training_layout="fused").train()
    flat = FlatTokens.from_lengths(torch.tensor([0, 0]), 1)
    outputs, final = encoder.forward_flat(torch.zeros(0, 4, requires_grad=True), flat)
    assert outputs.shape == (0, 6) and torch.equal(final, torch.zeros(2, 6))


# ---------------------------------------------------------------- causality and determinism


@pytest.mark.parametrize("layout", FAST)
@pytest.mark.parametrize("vector", ["rssn", "cem"])
def test_fast_causal_training_outputs_ignore_later_utterances(vector: str, layout: str) -> None:
    """The property the in-order sums exist for holds on the training path too (dropout off, so
    the outputs are comparable across dialogues)."""
    model = with_layout(test_rssn.tiny_model(mode="causal", utterance_vector=vector, dropout=0.0), layout)
    base = test_rssn.dialogue(11, 14)
    t = 6

    def outputs(d: Dialogue):
        with torch.enable_grad():
            return model.train()(collate([d], RSSN_TRUNCATION))

    ref = outputs(base)
    for name, (variant, same_shapes) in test_rssn._variants(base, t).items():
        out = outputs(variant)
        for field in ("handoff_probs", "sentiment_probs"):
            assert_prefix_unchanged(
                getattr(out, field).detach(),
                getattr(ref, field).detach(),
                t,
                f"{name}: {field}",
                same_shapes=same_shapes,
            )


@pytest.mark.parametrize("name", ["rssn", "dami"])
def test_fused_step_is_deterministic(name: str) -> None:
    model, dialogues, truncation = _synthetic(name)
    model = with_layout(model, "fused")
    batch = collate(dialogues, truncation)
    first, second = (training_step(model, batch) for _ in range(2))
    assert all(torch.equal(first[k], second[k]) for k in first)


# ---------------------------------------------------------------- real batches


def _real(name: str, dataset) -> tuple[MHCHModel, Batch]:
    info = DataInfo(vocab_size=dataset.vocab_size, embeddings=dataset.embeddings)
    torch.manual_seed(0)
    layout = {"encoder_training_layout": "bucketed"}
    model, _ = build_model(name, {"backbone": layout} if name.startswith("cem") else layout, info)
    part = next(iter(dataset.parts.values()))
    truncation = model.truncation
    batch = double_batch(collate(part[:3], truncation))
    return model.double(), batch


@pytest.mark.parametrize("name", ["dami", "cem-dami-c"])
def test_fast_layouts_equal_the_reference_on_real_clothing_batches(name: str, clothing) -> None:
    model, batch = _real(name, clothing)
    reference = training_step(model, batch)
    for layout in FAST:
        assert_same(reference, training_step(with_layout(model, layout), batch), f"{name} {layout}")


@pytest.mark.parametrize("name", ["rssn", "cem-rssn-full"])
def test_fast_layouts_equal_the_reference_on_real_makeup2_batches(name: str, makeup2) -> None:
    model, batch = _real(name, makeup2)
    reference = training_step(model, batch)
    for layout in FAST:
        assert_same(reference, training_step(with_layout(model, layout), batch), f"{name} {layout}")


def test_nn_lstm_is_untouched_by_the_fused_path() -> None:
    """The fused BiLSTM reads the nn.LSTM parameters, so saved weights keep their keys."""
    encoder = PackedBiLSTM(4, 3, training_layout="fused")
    assert isinstance(encoder.forward_rnn, nn.LSTM)
    assert sorted(encoder.state_dict()) == sorted(PackedBiLSTM(4, 3, training_layout="bucketed").state_dict())
