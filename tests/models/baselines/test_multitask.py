"""The multi-task baselines (MT-ES, JointBiLSTM, DCR-Net) through the registry: shapes, training
lowers the loss, auxiliary losses that skip IGNORE labels, refusals on data without the labels,
config errors, causality where claimed, streaming equals offline."""

from __future__ import annotations

import random
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from causality import ROUNDING
from pydantic import ValidationError
from tagging_checks import (
    batch_of,
    check_bad_batches,
    check_causal,
    check_faithful_sees_later_and_refuses_to_stream,
    check_real_batches,
    check_streaming_equals_offline,
    first_output_change,
    handoff_outputs,
    train_briefly,
)
from tagging_data import VOCAB, utterance, with_an_empty_dialogue
from tagging_data import dialogues as plain_dialogues

from mhch.catalog import DataInfo, build_model, get_spec
from mhch.data.batching import IGNORE, Batch, Truncation
from mhch.data.readers.jsonl import write_jsonl
from mhch.data.schema import Dialogue
from mhch.models.base import (
    ModelOutput,
    customer_sentiment_nll,
    handoff_nll,
    is_streaming,
    satisfaction_nll,
)
from mhch.models.baselines.jointbilstm import JointBiLSTM
from mhch.models.baselines.multitask import MultiTaskTagger
from mhch.models.registry import MissingLabelsError
from mhch.training.config import RunConfig
from mhch.training.trainer import train_run

torch.set_num_threads(1)

LABELLED = DataInfo(vocab_size=VOCAB, has_satisfaction=True, has_sentiment_labels=True)
TINY = {"embedding_dim": 8, "rnn_dim": 4, "dialogue_dim": 4, "slots": 12, "token_slots": 10}
# (name, extra params, causal, the auxiliary output)
VARIANTS = [
    ("mt-es", {}, True, "satisfaction"),
    ("jointbilstm", {}, False, "satisfaction"),
    ("jointbilstm", {"mode": "causal"}, True, "satisfaction"),
    ("jointbilstm", {"loss_weighting": "fixed"}, False, "satisfaction"),
    ("dcr-net", {}, False, "sentiment"),
    ("dcr-net", {"mode": "causal", "relation_layers": 3}, True, "sentiment"),
]
IDS = [f"{n}-{'causal' if c else 'faithful'}-{i}" for i, (n, _, c, _) in enumerate(VARIANTS)]
CAUSAL = [v for v in VARIANTS if v[2]]
CAUSAL_IDS = [i for i, v in zip(IDS, VARIANTS, strict=True) if v[2]]
FAITHFUL = [v for v in VARIANTS if not v[2]]
FAITHFUL_IDS = [i for i, v in zip(IDS, VARIANTS, strict=True) if not v[2]]


def tiny(name: str, params: dict, seed: int = 0, **overrides: object) -> MultiTaskTagger:
    torch.manual_seed(seed)
    model, _ = build_model(name, {**TINY, **params, **overrides}, LABELLED)
    assert isinstance(model, MultiTaskTagger)
    return model


def dialogues(seed: int, count: int = 4, min_len: int = 1, max_len: int = 9) -> list[Dialogue]:
    """tagging_data's dialogues with utterance sentiment and dialogue satisfaction."""
    return plain_dialogues(seed, count, min_len, max_len, auxiliary=True)


def auxiliary_nll(aux: str, out: object, batch: Batch) -> torch.Tensor:
    if aux == "satisfaction":
        return satisfaction_nll(out.satisfaction_probs, batch)  # type: ignore[attr-defined]
    return customer_sentiment_nll(out.sentiment_probs, batch)  # type: ignore[attr-defined]


@pytest.mark.parametrize(("name", "params", "causal", "aux"), VARIANTS, ids=IDS)
def test_shapes_probabilities_and_contract(name: str, params: dict, causal: bool, aux: str) -> None:
    model = tiny(name, params)
    assert model.is_causal == causal
    assert model.truncation == Truncation(max_utterances=12, max_tokens=10)
    assert model.describe()["mode"] == params.get("mode", None if name == "mt-es" else "faithful")
    assert is_streaming(tiny(name, params))
    batch = batch_of(model, with_an_empty_dialogue(auxiliary=True))
    ones = torch.ones(batch.mask.shape)
    outputs = handoff_outputs(model, batch)
    for out in outputs:
        if aux == "satisfaction":
            assert out.satisfaction_probs is not None and out.sentiment_probs is None
            assert out.satisfaction_probs.shape == (batch.batch_size, 3)
            assert torch.allclose(out.satisfaction_probs.sum(-1), torch.ones(batch.batch_size), atol=1e-6)
        else:
            assert out.sentiment_probs is not None and out.satisfaction_probs is None
            assert out.sentiment_probs.shape == (*batch.mask.shape, 3)
            assert torch.allclose(out.sentiment_probs.sum(-1), ones, atol=1e-6)
        for tensor in (out.satisfaction_probs, out.sentiment_probs):
            assert tensor is None or torch.isfinite(tensor).all()
    if name == "jointbilstm":  # attention pooling over each dialogue's utterances
        weights = outputs[1].pooling_weights  # eval mode
        assert weights is not None and weights.shape == batch.mask.shape
        assert torch.allclose(weights.sum(-1), torch.ones(batch.batch_size), atol=1e-6)
        assert float(weights[~batch.mask].detach().abs().max()) == 0.0


@pytest.mark.parametrize(("name", "params", "causal", "aux"), VARIANTS, ids=IDS)
def test_a_few_adam_steps_lower_both_losses(name: str, params: dict, causal: bool, aux: str) -> None:
    model = tiny(name, params, seed=7, dropout=0.0)
    batch = batch_of(model, dialogues(30, count=6, min_len=2, max_len=8))

    def losses(out: ModelOutput) -> tuple[float, float]:
        return float(handoff_nll(out.handoff_probs, batch)), float(auxiliary_nll(aux, out, batch))

    # 60 steps: the adaptive weights favour the easier satisfaction task at first
    before, after = train_briefly(model, batch, losses, steps=60)
    assert after[0] < 0.75 * before[0] and after[1] < 0.75 * before[1], (before, after)


@pytest.mark.parametrize(("name", "params", "causal", "aux"), VARIANTS, ids=IDS)
def test_loss_parts_and_ignored_auxiliary_labels(name: str, params: dict, causal: bool, aux: str) -> None:
    model = tiny(name, params, seed=3).eval()
    ds = dialogues(5, count=4, min_len=3, max_len=6)
    batch = batch_of(model, ds)
    out = model(batch)
    terms = model.loss(out, batch)
    assert set(terms.parts) == {"handoff", aux}
    assert terms.parts[aux] == pytest.approx(float(auxiliary_nll(aux, out, batch).detach()), rel=1e-6)
    # the default weights: RSSN's 0.3 for satisfaction (MT-ES, fixed JointBiLSTM), DCR-Net's sum
    weight = {"mt-es": 0.3, "dcr-net": 1.0, "jointbilstm": 0.3}[name]
    if params.get("loss_weighting", "fixed" if name != "jointbilstm" else "adaptive") == "fixed":
        expected = terms.parts["handoff"] + weight * terms.parts[aux]
        assert float(terms.total.detach()) == pytest.approx(expected, rel=1e-6)
    else:  # adaptive: both log-variances start at 0, so the weights are 1 and the offset 0
        assert float(terms.total.detach()) == pytest.approx(
            terms.parts["handoff"] + terms.parts[aux], rel=1e-6
        )

    # IGNORE labels count nowhere: unlabelling dialogue 0's auxiliary labels equals dropping it
    if aux == "satisfaction":
        unlabelled = [replace(ds[0], satisfaction=None), *ds[1:]]
    else:
        unlabelled = [
            replace(ds[0], utterances=[replace(u, sentiment=None) for u in ds[0].utterances]),
            *ds[1:],
        ]
    partial = batch_of(model, unlabelled)
    if aux == "satisfaction":
        assert int(partial.satisfaction[0]) == IGNORE
    else:
        assert bool((partial.sentiment[0] == IGNORE).all())
    rest = batch_of(model, ds[1:])
    with torch.no_grad():
        got = model.loss(model(partial), partial).parts[aux]
        want = model.loss(model(rest), rest).parts[aux]
    assert got == pytest.approx(want, rel=1e-5)
    none = batch_of(
        model,
        [
            replace(d, satisfaction=None, utterances=[replace(u, sentiment=None) for u in d.utterances])
            for d in ds
        ],
    )
    terms = model.loss(model(none), none)
    assert terms.parts[aux] == 0.0 and torch.isfinite(terms.total)
    terms.total.backward()  # the graph holds with no auxiliary label at all


def test_adaptive_weights_are_learnt() -> None:
    model = tiny("jointbilstm", {}, seed=2)
    assert isinstance(model, JointBiLSTM) and isinstance(model.log_variances, torch.nn.Parameter)
    assert torch.equal(model.log_variances, torch.zeros(2))
    batch = batch_of(model, dialogues(8, count=4, min_len=2, max_len=6))
    model.loss(model(batch), batch).total.backward()
    assert model.log_variances.grad is not None and bool((model.log_variances.grad != 0).all())
    assert tiny("jointbilstm", {"loss_weighting": "fixed"}).log_variances is None
    assert "log_variances" not in dict(tiny("jointbilstm", {"loss_weighting": "fixed"}).named_parameters())


@pytest.mark.parametrize(
    ("name", "params", "field"),
    [
        ("mt-es", {"mode": "causal"}, "mode"),  # causal as published: no switch
        ("mt-es", {"eta_s": -1}, "eta_s"),
        ("jointbilstm", {"loss_weighting": "uncertainty"}, "loss_weighting"),
        ("jointbilstm", {"attention_size": 0}, "attention_size"),
        ("jointbilstm", {"mode": "online"}, "mode"),
        ("dcr-net", {"relation_layers": 0}, "relation_layers"),
        ("dcr-net", {"sentiment_weight": -0.5}, "sentiment_weight"),
        ("dcr-net", {"dropout": 1.0}, "dropout"),
        ("dcr-net", {"eta_s": 0.3}, "eta_s"),  # no satisfaction task
    ],
)
def test_config_errors_name_the_field(name: str, params: dict, field: str) -> None:
    with pytest.raises(ValidationError, match=field):
        build_model(name, params, LABELLED)


@pytest.mark.parametrize(
    ("name", "info", "missing"),
    [
        ("mt-es", DataInfo(vocab_size=VOCAB, has_sentiment_labels=True), "dialogue satisfaction"),
        ("jointbilstm", DataInfo(vocab_size=VOCAB, has_sentiment_labels=True), "dialogue satisfaction"),
        ("dcr-net", DataInfo(vocab_size=VOCAB, has_satisfaction=True), "utterance sentiment"),
    ],
)
def test_data_without_the_auxiliary_labels_is_refused(name: str, info: DataInfo, missing: str) -> None:
    with pytest.raises(MissingLabelsError, match=f"trains on {missing} labels and the data carry none"):
        build_model(name, {}, info)


def test_the_trainer_names_the_dataset_that_lacks_the_labels(tmp_path: Path) -> None:
    rng = random.Random(0)
    ds = [Dialogue(f"d{i}", [utterance(rng, 3, auxiliary=True) for _ in range(3)]) for i in range(10)]
    path = tmp_path / "nosat.jsonl"
    write_jsonl(ds, path)
    config = RunConfig(model="mt-es", data=str(path), epochs=1, model_params=TINY)
    with pytest.raises(ValueError, match=r"dataset 'nosat': MT-ES trains on dialogue satisfaction labels"):
        train_run(config, tmp_path / "run", progress=False)


@pytest.mark.parametrize(("name", "params", "causal", "aux"), CAUSAL, ids=CAUSAL_IDS)
def test_causal_handoff_ignores_later_utterances(name: str, params: dict, causal: bool, aux: str) -> None:
    # DCR-Net's utterance sentiment is causal too
    outputs = ("handoff_probs", "sentiment_probs") if aux == "sentiment" else ("handoff_probs",)
    check_causal(tiny(name, params, seed=4), auxiliary=True, outputs=outputs)


def test_dcr_net_is_causal_through_its_attention_mask() -> None:
    """Forward encoders alone do not make DCR-Net causal: without the j <= t mask the
    co-attention reads later utterances (the causal test above would fail)."""
    model = tiny("dcr-net", {"mode": "causal"}, seed=4)
    model.is_causal = False  # forward encoders, attention over the whole dialogue
    assert first_output_change(model, auxiliary=True) > ROUNDING  # more than float rounding


@pytest.mark.parametrize(("name", "params", "causal", "aux"), FAITHFUL, ids=FAITHFUL_IDS)
def test_faithful_outputs_see_later_utterances_and_refuse_to_stream(
    name: str, params: dict, causal: bool, aux: str
) -> None:
    check_faithful_sees_later_and_refuses_to_stream(tiny(name, params, seed=4), auxiliary=True)


@pytest.mark.parametrize(("name", "params", "causal", "aux"), CAUSAL, ids=CAUSAL_IDS)
def test_streaming_equals_offline(name: str, params: dict, causal: bool, aux: str) -> None:
    model = tiny(name, params, seed=6)

    def auxiliary_as_offline(
        step: ModelOutput, t: int, b: int, before: object, d: Dialogue, offline: ModelOutput
    ) -> None:
        if aux == "sentiment":
            assert step.sentiment_probs is not None and offline.sentiment_probs is not None
            assert torch.allclose(step.sentiment_probs[0, 0], offline.sentiment_probs[b, t], atol=1e-5)
            return
        # the satisfaction of the conversation so far = offline on the prefix
        prefix = model(batch_of(model, [replace(d, utterances=d.utterances[: t + 1])]))
        assert step.satisfaction_probs is not None and prefix.satisfaction_probs is not None
        assert torch.allclose(step.satisfaction_probs, prefix.satisfaction_probs, atol=1e-5)
        if prefix.pooling_weights is not None:
            assert step.pooling_weights is not None
            assert torch.allclose(step.pooling_weights[0, 0], prefix.pooling_weights[0, t], atol=1e-5)

    check_streaming_equals_offline(model, auxiliary=True, step_check=auxiliary_as_offline)


def test_bad_batches_get_clear_errors() -> None:
    check_bad_batches(tiny("dcr-net", {}))


def test_registry_defaults() -> None:
    expected = {
        "mt-es": "macro_f1+satisfaction_macro_f1",
        "jointbilstm": "macro_f1+satisfaction_macro_f1",
        "dcr-net": "macro_f1+sentiment_macro_f1",
    }
    rssn = get_spec("rssn").training
    for name, metric in expected.items():
        spec = get_spec(name)
        t = spec.training
        assert (t.lr, t.weight_decay, t.epochs, t.batch_size) == (
            rssn.lr,
            rssn.weight_decay,
            rssn.epochs,
            128,
        )
        assert t.selection_metric == metric and spec.user_network and not spec.is_cem
    assert get_spec("rssn").training.selection_metric == expected["mt-es"]


def test_dcr_net_trains_end_to_end_and_selects_on_sentiment(tmp_path: Path) -> None:
    rng = random.Random(1)
    ds = [
        Dialogue(f"d{i}", [utterance(rng, 3, auxiliary=True) for _ in range(rng.randint(2, 5))])
        for i in range(25)
    ]
    path = tmp_path / "sent.jsonl"
    write_jsonl(ds, path)
    config = RunConfig(model="dcr-net", data=str(path), epochs=1, batch_size=8, model_params=TINY)
    metrics = train_run(config, tmp_path / "run", progress=False)
    assert 0.0 <= metrics["sentiment_macro_f1"] <= 1.0 and "satisfaction_macro_f1" not in metrics


@pytest.mark.parametrize("dataset", ["makeup2"])
def test_real_batches_forward_stream_and_loss(dataset: str, request: pytest.FixtureRequest) -> None:
    models = [("mt-es", {}), ("jointbilstm", {"mode": "causal"}), ("dcr-net", {"mode": "causal"})]
    data = request.getfixturevalue(dataset)
    for model, out, batch in check_real_batches(
        data, models, has_satisfaction=True, has_sentiment_labels=True
    ):
        assert model.is_causal  # so check_real_batches streamed it
        with torch.no_grad():
            assert all(v > 0 for v in model.loss(out, batch).parts.values())


def test_clothing_lacks_the_labels(clothing: object) -> None:
    """Why the models refuse Clothing: it has neither satisfaction nor sentiment labels."""
    dialogues_ = [d for part in clothing.parts.values() for d in part]  # type: ignore[attr-defined]
    assert all(d.satisfaction is None for d in dialogues_)
    assert all(u.sentiment is None for d in dialogues_ for u in d.utterances)
