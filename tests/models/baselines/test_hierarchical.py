"""The hierarchical baselines (HRN, HAN, HEC, HBLSTM-CRF, CRF-ASN, CASA, LSTMLCA) through the
registry: shapes, training lowers the loss, config errors name the field, causality where claimed,
streaming equals offline."""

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
from mhch.data.schema import Dialogue
from mhch.models.base import ModelOutput, handoff_nll, is_streaming
from mhch.models.baselines.hierarchical import HierarchicalTagger

torch.set_num_threads(1)

TINY = {"embedding_dim": 8, "rnn_dim": 4, "dialogue_dim": 4, "slots": 12, "token_slots": 10}
# (name, extra params, causal)
VARIANTS = [
    ("hrn", {}, True),
    ("han", {"attention_size": 5}, False),
    ("han", {"attention_size": 5, "mode": "causal"}, True),
    ("hec", {}, False),
    ("hec", {"mode": "causal"}, True),
    ("hblstm-crf", {}, False),
    ("hblstm-crf", {"mode": "causal"}, True),
    ("crf-asn", {"attention_size": 5}, False),
    ("crf-asn", {"attention_size": 5, "mode": "causal"}, True),
    ("casa", {"attention_size": 5}, False),
    ("casa", {"attention_size": 5, "mode": "causal"}, True),
    ("lstmlca", {"attention_size": 5, "heads": 2, "window": 2}, False),
    ("lstmlca", {"attention_size": 5, "heads": 2, "window": 2, "mode": "causal"}, True),
    ("lstmlca", {"attention_size": 5, "heads": 2, "window": 1, "layer_norm": True, "mode": "causal"}, True),
]
CRF_MODELS = ("hblstm-crf", "crf-asn", "casa")
IDS = [f"{n}-{'causal' if c else 'faithful'}" for n, _, c in VARIANTS]
CAUSAL = [v for v in VARIANTS if v[2]]
FAITHFUL = [v for v in VARIANTS if not v[2]]


def tiny(name: str, params: dict, seed: int = 0, **overrides: object) -> HierarchicalTagger:
    torch.manual_seed(seed)
    model, _ = build_model(name, {**TINY, **params, **overrides}, DataInfo(vocab_size=VOCAB))
    assert isinstance(model, HierarchicalTagger)
    return model


@pytest.mark.parametrize(("name", "params", "causal"), VARIANTS, ids=IDS)
def test_shapes_probabilities_and_contract(name: str, params: dict, causal: bool) -> None:
    model = tiny(name, params)
    assert model.is_causal == causal
    assert model.truncation == Truncation(max_utterances=12, max_tokens=10)
    assert model.describe()["mode"] == params.get("mode", None if name == "hrn" else "faithful")
    batch = batch_of(model, with_an_empty_dialogue())
    outputs = handoff_outputs(model, batch)
    for out in outputs:
        assert out.sentiment_probs is None and out.satisfaction_probs is None
    if name in CRF_MODELS and not causal:
        viterbi = outputs[1].extras["viterbi"]  # eval mode
        assert viterbi.shape == batch.mask.shape and set(viterbi.unique().tolist()) <= {0, 1}


@pytest.mark.parametrize(("name", "params", "causal"), VARIANTS, ids=IDS)
def test_a_few_adam_steps_lower_the_loss(name: str, params: dict, causal: bool) -> None:
    model = tiny(name, params, seed=7, dropout=0.0)
    batch = batch_of(model, dialogues(30, count=6, min_len=2, max_len=8))

    def losses(out: ModelOutput) -> tuple[float, float]:
        return float(handoff_nll(out.handoff_probs, batch)), float(model.loss(out, batch).total)

    before, after = train_briefly(model, batch, losses)
    assert after[0] < 0.6 * before[0] and after[1] < 0.6 * before[1], (before, after)


@pytest.mark.parametrize(
    ("name", "params", "field"),
    [
        ("hrn", {"rnn_dim": 0}, "rnn_dim"),
        ("hrn", {"pooling": "sum"}, "pooling"),
        ("hrn", {"mode": "causal"}, "mode"),  # HRN is causal as published: no switch
        ("han", {"mode": "online"}, "mode"),
        ("han", {"attention_size": -1}, "attention_size"),
        ("hec", {"dropout": 1.0}, "dropout"),
        ("hblstm-crf", {"slots": 0}, "slots"),
        ("hblstm-crf", {"rnn_dims": 4}, "rnn_dims"),
        ("crf-asn", {"mode": "online"}, "mode"),
        ("crf-asn", {"attention_size": 0}, "attention_size"),
        ("casa", {"attention_size": 0}, "attention_size"),
        ("casa", {"pooling": "max"}, "pooling"),  # CASA's pooling is its context-aware attention
        ("lstmlca", {"window": -1}, "window"),
        ("lstmlca", {"heads": 3}, "heads"),  # 3 does not divide 2 x 128
        ("lstmlca", {"heads": 3, "dialogue_dim": 4, "mode": "causal"}, "heads"),
    ],
)
def test_config_errors_name_the_field(name: str, params: dict, field: str) -> None:
    with pytest.raises(ValidationError, match=field):
        build_model(name, params, DataInfo(vocab_size=VOCAB))


@pytest.mark.parametrize(
    ("name", "params", "causal"), CAUSAL, ids=[i for i, v in zip(IDS, VARIANTS, strict=True) if v[2]]
)
def test_causal_outputs_ignore_later_utterances(name: str, params: dict, causal: bool) -> None:
    check_causal(tiny(name, params, seed=4))


@pytest.mark.parametrize(
    ("name", "params", "causal"), FAITHFUL, ids=[i for i, v in zip(IDS, VARIANTS, strict=True) if not v[2]]
)
def test_faithful_outputs_see_later_utterances_and_refuse_to_stream(
    name: str, params: dict, causal: bool
) -> None:
    check_faithful_sees_later_and_refuses_to_stream(tiny(name, params, seed=4))


@pytest.mark.parametrize(
    ("name", "params", "causal"), CAUSAL, ids=[i for i, v in zip(IDS, VARIANTS, strict=True) if v[2]]
)
def test_streaming_equals_offline(name: str, params: dict, causal: bool) -> None:
    model = tiny(name, params, seed=6)
    assert is_streaming(model)

    def attention_as_offline(
        step: ModelOutput, t: int, b: int, before: object, d: Dialogue, offline: ModelOutput
    ) -> None:
        for key in ("utterance_attention", "structured_attention", "local_attention"):
            if key in offline.extras:
                assert torch.allclose(step.extras[key][0, 0], offline.extras[key][b, t], atol=1e-5), key

    check_streaming_equals_offline(model, step_check=attention_as_offline)


def test_bad_batches_get_clear_errors() -> None:
    check_bad_batches(tiny("hrn", {}))


def test_crf_refuses_a_class_weight_and_scores_partly_labelled_dialogues() -> None:
    model = tiny("hblstm-crf", {})
    ds = dialogues(3, count=3, min_len=3, max_len=5)
    ds[0].utterances[1].label = None
    for u in ds[2].utterances:
        u.label = None  # a dialogue without labels adds nothing
    batch = batch_of(model, ds)
    loss = model.loss(model(batch), batch).total
    loss.backward()
    assert torch.isfinite(loss)
    model.handoff_class_weight = 3.0
    with pytest.raises(ValueError, match="handoff_class_weight has no meaning"):
        model.loss(model(batch), batch)


def test_registry_defaults_and_pretrained_embeddings() -> None:
    expected = {
        "hrn": (7.5e-3, 1e-4, 30, "f1"),
        "han": (7.5e-3, 1e-4, 30, "f1"),
        "hblstm-crf": (7.5e-3, 1e-4, 30, "f1"),
        "hec": (1.5e-3, 3e-5, 80, "macro_f1"),
        "crf-asn": (7.5e-3, 1e-4, 30, "f1"),
        "casa": (7.5e-3, 1e-4, 30, "f1"),
        "lstmlca": (7.5e-3, 1e-4, 30, "f1"),
    }
    for name, (lr, wd, epochs, metric) in expected.items():
        assert training_of(get_spec(name)) == (lr, wd, epochs, 128, metric)
        assert not get_spec(name).is_cem and not get_spec(name).user_network
    model, config = build_model("han", {}, DataInfo(vocab_size=VOCAB))
    assert (config.rnn_dim, config.attention_size, config.embedding_dim) == (50, 100, 200)  # type: ignore[attr-defined]
    assert model.truncation == Truncation(max_utterances=50, max_tokens=64)
    table = torch.randn(VOCAB - 3, 8).numpy()
    model, _ = build_model("hec", {**TINY, "embedding_dim": 8}, DataInfo(vocab_size=VOCAB, embeddings=table))
    weight = model.utterances.embedding.weight.detach()  # type: ignore[union-attr]
    assert torch.equal(weight[0], torch.zeros(8)) and torch.allclose(
        weight[1 : VOCAB - 3], torch.from_numpy(table[1:])
    )


@pytest.mark.parametrize("dataset", ["clothing", "makeup2"])
def test_real_batches_forward_stream_and_loss(dataset: str, request: pytest.FixtureRequest) -> None:
    models = [("hblstm-crf", {"mode": "causal"}), ("han", {"mode": "faithful"}), ("casa", {"mode": "causal"})]
    check_real_batches(request.getfixturevalue(dataset), models)
