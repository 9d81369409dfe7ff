"""bert and bert-lstm: the masking, the MLM loss, shapes, config errors, causality where claimed,
streaming equals offline. The trainer's MLM phase is tested in tests/training/test_pretraining.py."""

from __future__ import annotations

import pytest
import torch
from pydantic import ValidationError
from tagging_checks import (
    batch_of,
    check_bad_batches,
    check_causal,
    check_faithful_sees_later_and_refuses_to_stream,
    check_real_batches,
    check_streaming_equals_offline,
    handoff_outputs,
    train_briefly,
    training_of,
)
from tagging_data import VOCAB, dialogues, with_an_empty_dialogue

from mhch.catalog import DataInfo, build_model, get_spec
from mhch.data.batching import Truncation
from mhch.models.base import is_masked_lm, is_streaming
from mhch.models.baselines.bert import IGNORE_TARGET, BertTagger, bucket_width, mask_tokens

torch.set_num_threads(1)

TINY = {"hidden_dim": 8, "heads": 2, "ff_dim": 16, "slots": 12, "token_slots": 10}
# (name, extra params, causal)
VARIANTS = [
    ("bert", {}, True),
    ("bert-lstm", {"dialogue_dim": 4}, False),
    ("bert-lstm", {"dialogue_dim": 4, "mode": "causal"}, True),
]
IDS = ["bert", "bert-lstm-faithful", "bert-lstm-causal"]
CAUSAL = [v for v in VARIANTS if v[2]]
CAUSAL_IDS = [i for i, v in zip(IDS, VARIANTS, strict=True) if v[2]]


def tiny(name: str, params: dict, seed: int = 0, **overrides: object) -> BertTagger:
    torch.manual_seed(seed)
    model, _ = build_model(name, {**TINY, **params, **overrides}, DataInfo(vocab_size=VOCAB))
    assert isinstance(model, BertTagger)
    return model


def rows(seed: int, n: int = 64, width: int = 12) -> tuple[torch.Tensor, torch.Tensor]:
    """Padded token rows [n, width] of random lengths 1..width, ids in [1, VOCAB)."""
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(1, width + 1, (n,), generator=g)
    ids = torch.randint(1, VOCAB, (n, width), generator=g)
    ids[torch.arange(width)[None, :] >= lengths[:, None]] = 0
    return ids, lengths


# ------------------------------------------------------------------ masking and MLM


def test_masking_never_touches_padding_and_follows_80_10_10() -> None:
    ids, lengths = rows(0, n=4000)
    real = torch.arange(ids.shape[1])[None, :] < lengths[:, None]
    inputs, targets = mask_tokens(
        ids, lengths, mask_id=VOCAB, vocab_size=VOCAB, rate=0.15, generator=torch.Generator().manual_seed(1)
    )
    chosen = targets != IGNORE_TARGET
    assert torch.equal(inputs[~real], ids[~real]) and not bool(chosen[~real].any())  # padding as it was
    assert torch.equal(targets[chosen], ids[chosen])  # the loss predicts the original token
    assert torch.equal(inputs[~chosen], ids[~chosen])  # nothing else is corrupted
    share = float(chosen.sum()) / float(real.sum())
    assert 0.14 < share < 0.16
    masked = inputs[chosen] == VOCAB
    kept = inputs[chosen] == ids[chosen]
    swapped = ~masked & ~kept
    assert 0.77 < float(masked.float().mean()) < 0.83
    assert 0.07 < float(kept.float().mean()) < 0.13  # 10% kept, plus random ids that drew the same
    assert 0.07 < float(swapped.float().mean()) < 0.12
    assert bool(
        ((inputs[chosen][swapped] >= 1) & (inputs[chosen][swapped] < VOCAB)).all()
    )  # never 0 nor [MASK]
    # the generator alone decides: the same seed, the same masks
    again = mask_tokens(
        ids, lengths, mask_id=VOCAB, vocab_size=VOCAB, rate=0.15, generator=torch.Generator().manual_seed(1)
    )
    assert torch.equal(again[0], inputs) and torch.equal(again[1], targets)


def test_a_batch_always_has_a_masked_token() -> None:
    ids = torch.tensor([[5, 0, 0]])
    inputs, targets = mask_tokens(
        ids, torch.tensor([1]), mask_id=VOCAB, vocab_size=VOCAB, rate=1e-9, generator=torch.Generator()
    )
    assert targets.tolist() == [[5, IGNORE_TARGET, IGNORE_TARGET]]
    assert inputs[0, 1:].tolist() == [0, 0]


def test_mlm_loss_falls_over_a_few_steps() -> None:
    model = tiny("bert", {}, seed=3, dropout=0.0)
    assert is_masked_lm(model)
    ids, lengths = rows(5, n=32, width=8)
    # a learnable corpus: every row repeats one pattern, so the masked tokens can be predicted
    pattern = torch.arange(1, 9).repeat(32, 1)
    ids = torch.where(ids > 0, pattern, ids)

    def loss_at(seed: int) -> float:
        model.eval()
        with torch.no_grad():
            return float(model.masked_lm_loss(ids, lengths, torch.Generator().manual_seed(seed)))

    before = sum(loss_at(s) for s in range(3))
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-2)
    generator = torch.Generator().manual_seed(0)
    model.train()
    for _ in range(40):
        optimiser.zero_grad()
        model.masked_lm_loss(ids, lengths, generator).backward()
        optimiser.step()
    after = sum(loss_at(s) for s in range(3))
    assert after < 0.5 * before, (before, after)


def test_mlm_refuses_ids_outside_the_vocabulary_and_empty_rows() -> None:
    model = tiny("bert", {})
    g = torch.Generator()
    with pytest.raises(ValueError, match=f"outside \\[0, {VOCAB}\\).*id {VOCAB} is the model's \\[MASK\\]"):
        model.masked_lm_loss(torch.tensor([[3, VOCAB]]), torch.tensor([2]), g)
    with pytest.raises(ValueError, match="at least one token"):
        model.masked_lm_loss(torch.tensor([[3, 0]]), torch.tensor([0]), g)
    with pytest.raises(ValueError, match="up to 11 tokens but the encoder has 10 token_slots"):
        model.masked_lm_loss(torch.ones(1, 11, dtype=torch.long), torch.tensor([11]), g)


def test_bucket_widths_depend_on_the_length_alone() -> None:
    assert [bucket_width(n, 10) for n in (1, 2, 3, 4, 5, 8, 9, 10)] == [1, 2, 4, 4, 8, 8, 10, 10]


def test_an_utterance_vector_ignores_its_batch_neighbours_bit_for_bit() -> None:
    model = tiny("bert", {}, seed=2).eval()
    ids, lengths = rows(7, n=10, width=10)
    with torch.no_grad():
        alone = torch.cat(
            [model.encoder(ids[i : i + 1, : int(lengths[i])], lengths[i : i + 1]) for i in range(10)]
        )
        together = model.encoder(ids, lengths)
        assert torch.equal(alone, together)
        states = model.encoder.token_states(ids, lengths)
        padding = torch.arange(10)[None, :] >= lengths[:, None]
        assert bool((states[padding] == 0).all()) and bool((states[~padding] != 0).any(dim=-1).all())


# ------------------------------------------------------------------ the fine-tuned models


@pytest.mark.parametrize(("name", "params", "causal"), VARIANTS, ids=IDS)
def test_shapes_probabilities_and_contract(name: str, params: dict, causal: bool) -> None:
    model = tiny(name, params)
    assert model.is_causal == causal
    assert model.truncation == Truncation(max_utterances=12, max_tokens=10)
    assert model.describe() == {
        "mode": params.get("mode", None if name == "bert" else "faithful"),
        "pooling": "mean",
        "pretraining": "mlm",
        "mlm_epochs": 3,
    }
    settings = model.masked_lm_settings()
    assert (settings.epochs, settings.batch_size, settings.lr, settings.max_steps_per_epoch) == (
        3,
        128,
        5e-4,
        None,
    )
    # the extra [MASK] row past the vocabulary; row 0 (padding) zero
    assert model.encoder.token_embedding.weight.shape == (VOCAB + 1, 8) and model.encoder.mask_id == VOCAB
    assert torch.equal(model.encoder.token_embedding.weight[0], torch.zeros(8))
    for out in handoff_outputs(model, batch_of(model, with_an_empty_dialogue())):
        assert out.sentiment_probs is None and out.satisfaction_probs is None


@pytest.mark.parametrize(("name", "params", "causal"), VARIANTS, ids=IDS)
def test_a_few_adam_steps_lower_the_handoff_loss(name: str, params: dict, causal: bool) -> None:
    model = tiny(name, params, seed=7, dropout=0.0)
    batch = batch_of(model, dialogues(30, count=6, min_len=2, max_len=8))
    before, after = train_briefly(model, batch, lambda out: [float(model.loss(out, batch).total)])
    assert after[0] < 0.7 * before[0], (before, after)


@pytest.mark.parametrize(
    ("name", "params", "message"),
    [
        ("bert", {"hidden_dim": 0}, "hidden_dim"),
        ("bert", {"hidden_dim": 10, "heads": 4}, "hidden_dim \\(10\\) must be divisible by heads \\(4\\)"),
        ("bert", {"layers": 0}, "layers"),
        ("bert", {"mode": "causal"}, "mode"),  # context-free: no switch
        ("bert", {"dialogue_dim": 4}, "dialogue_dim"),  # bert has no dialogue LSTM
        ("bert", {"mlm_mask_rate": 0.0}, "mlm_mask_rate"),
        ("bert", {"mlm_epochs": -1}, "mlm_epochs"),
        ("bert-lstm", {"mode": "online"}, "mode"),
        ("bert-lstm", {"dropout": 1.0}, "dropout"),
        ("bert-lstm", {"mlm_max_steps": 0}, "mlm_max_steps"),
    ],
)
def test_config_errors_name_the_field(name: str, params: dict, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        build_model(name, params, DataInfo(vocab_size=VOCAB))


@pytest.mark.parametrize(("name", "params", "causal"), CAUSAL, ids=CAUSAL_IDS)
def test_causal_outputs_ignore_later_utterances(name: str, params: dict, causal: bool) -> None:
    check_causal(tiny(name, params, seed=4))


def test_faithful_bert_lstm_sees_later_utterances_and_refuses_to_stream() -> None:
    check_faithful_sees_later_and_refuses_to_stream(tiny("bert-lstm", {"dialogue_dim": 4}, seed=4))


@pytest.mark.parametrize(("name", "params", "causal"), CAUSAL, ids=CAUSAL_IDS)
def test_streaming_equals_offline(name: str, params: dict, causal: bool) -> None:
    model = tiny(name, params, seed=6)
    assert is_streaming(model)
    check_streaming_equals_offline(model)


def test_bad_batches_get_clear_errors() -> None:
    check_bad_batches(tiny("bert", {}), bad_id=VOCAB)  # the [MASK] id is not an input id


def test_registry_defaults() -> None:
    expected = {"bert": (3e-4, 1e-4, 30, "f1"), "bert-lstm": (3e-4, 3e-5, 80, "macro_f1")}
    for name, (lr, wd, epochs, metric) in expected.items():
        spec = get_spec(name)
        assert training_of(spec) == (lr, wd, epochs, 128, metric)
        assert spec.masked_lm and not spec.user_network and not spec.is_cem
    model, config = build_model("bert-lstm", {}, DataInfo(vocab_size=VOCAB))
    assert (config.hidden_dim, config.layers, config.heads, config.ff_dim, config.dialogue_dim) == (  # type: ignore[attr-defined]
        128,
        2,
        2,
        512,
        128,
    )
    assert model.truncation == Truncation(max_utterances=50, max_tokens=64) and not model.is_causal


@pytest.mark.parametrize("dataset", ["clothing", "makeup2"])
def test_real_batches_forward_stream_and_mlm(dataset: str, request: pytest.FixtureRequest) -> None:
    data = request.getfixturevalue(dataset)
    [(model, _, batch)] = check_real_batches(data, [("bert-lstm", {"mode": "causal"})])
    assert isinstance(model, BertTagger) and model.is_causal
    with torch.no_grad():
        real = batch.token_lengths > 0
        mlm = model.masked_lm_loss(batch.token_ids[real], batch.token_lengths[real], torch.Generator())
        assert (
            0.5 * torch.log(torch.tensor(float(data.vocab_size)))
            < mlm
            < 2 * torch.log(torch.tensor(float(data.vocab_size)))
        )
