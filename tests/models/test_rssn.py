"""RSSN: shapes, edge cases, packed == padded, causality, streaming, loss, sizes, real data."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
import torch
from causality import ROUNDING, assert_prefix_unchanged, prefix_gap

from mhch.catalog import DataInfo, build_model, get_spec
from mhch.data.batching import Truncation, collate
from mhch.data.schema import Dialogue, Handoff, Role, Satisfaction, Sentiment, Utterance
from mhch.models.base import LOG_EPS
from mhch.models.reference import PaddedRSSN
from mhch.models.rssn import RSSN, FusedUtteranceHead, RSSNConfig, WordAttention

torch.set_num_threads(1)

TINY = {"embedding_dim": 16, "rnn_dim": 8, "dense_dim": 16, "attention_size": 8, "heads": 2, "ff_dim": 16}
VOCAB = 60
RSSN_TRUNCATION = Truncation(max_utterances=50, max_tokens=64)  # the default model's own truncation
TF_PARAMETERS = 1_449_477  # docs/design/rssn.md §3, without the embedding
EXTRA_LSTM_BIASES = 3 * 4 * 128  # bias_hh of the two BiLSTM directions and the MHCH LSTM


def tiny_model(seed: int = 0, packed: bool = True, vocab: int = VOCAB, **overrides: object) -> RSSN:
    """The production model, or (``packed=False``) the padded reference with the same init."""
    torch.manual_seed(seed)
    return (RSSN if packed else PaddedRSSN)(RSSNConfig(**{**TINY, **overrides}), vocab)


def utterance(rng: random.Random, role: Role | None = None, length: int | None = None) -> Utterance:
    n = rng.randrange(0, 12) if length is None else length
    return Utterance(
        role=role or rng.choice([Role.CUSTOMER, Role.AGENT]),
        token_ids=[rng.randrange(1, VOCAB) for _ in range(n)],
        label=rng.choice(list(Handoff)),
        sentiment=rng.choice(list(Sentiment)),
    )


def dialogue(seed: int, n: int, satisfaction: Satisfaction | None = Satisfaction.MET) -> Dialogue:
    rng = random.Random(seed)
    return Dialogue(f"d{seed}", [utterance(rng) for _ in range(n)], satisfaction)


def edge_dialogues() -> list[Dialogue]:
    rng = random.Random(99)
    with_empty = dialogue(1, 6)
    with_empty.utterances[2] = Utterance(
        Role.CUSTOMER, [], label=Handoff.TRANSFERABLE, sentiment=Sentiment.NEGATIVE
    )
    single = Dialogue("single", [utterance(rng, Role.CUSTOMER, 5)], Satisfaction.UNSATISFIED)
    all_agent = Dialogue(
        "agents", [utterance(rng, Role.AGENT) for _ in range(4)], Satisfaction.WELL_SATISFIED
    )
    return [with_empty, single, all_agent, dialogue(2, 9)]


def outputs_of(model: RSSN, dialogues: list[Dialogue]):
    with torch.no_grad():
        return model.eval()(collate(dialogues, RSSN_TRUNCATION))


# ----------------------------------------------------------------------------- shapes, edges


@pytest.mark.parametrize("mode", ["faithful", "causal"])
@pytest.mark.parametrize("vector", ["rssn", "cem"])
def test_shapes_probabilities_and_edge_cases(mode: str, vector: str) -> None:
    model = tiny_model(mode=mode, utterance_vector=vector)
    dialogues = edge_dialogues()
    batch = collate(dialogues, RSSN_TRUNCATION)
    out = model.train()(batch)  # dropout on: NaN would show up here too
    assert out.handoff_probs.shape == (4, 9, 2)
    assert out.sentiment_probs.shape == (4, 9, 3)
    assert out.satisfaction_probs.shape == (4, 3)
    assert out.pooling_weights.shape == (4, 9)
    for probs in (out.handoff_probs, out.sentiment_probs, out.satisfaction_probs):
        assert torch.isfinite(probs).all()
        torch.testing.assert_close(probs.sum(-1), torch.ones(probs.shape[:-1]))
    loss = model.loss(out, batch)
    loss.total.backward()
    assert math.isfinite(float(loss.total.detach()))
    for name, p in model.named_parameters():
        if p.requires_grad:
            assert p.grad is not None and torch.isfinite(p.grad).all(), name

    out = outputs_of(model, dialogues)
    weights = out.pooling_weights
    for b in (0, 1, 3):  # dialogues with customers: weights on customers only, summing to 1
        customers = batch.is_customer[b] & batch.mask[b]
        assert torch.all(weights[b][~customers] == 0)
        torch.testing.assert_close(weights[b].sum(), torch.tensor(1.0))
    # The all-agent dialogue: faithful pools uniformly over all 50 slots (docs/design/rssn.md D19),
    # causal over its own 4.
    expected = 1 / 50 if mode == "faithful" else 1 / 4
    torch.testing.assert_close(weights[2, :4], torch.full((4,), expected))


def test_word_attention_analytic_padding_matches_full_softmax() -> None:
    torch.manual_seed(3)
    attention = WordAttention(4, 3, masked=False)
    outputs = torch.randn(3, 5, 4)
    lengths = torch.tensor([3, 0, 5])
    outputs[0, 3:] = 0
    outputs[1] = 0
    got = attention(outputs, lengths, token_slots=64)
    # By hand: the original pads every row to 64 positions and softmaxes over all of them.
    full = torch.zeros(3, 64, 4, dtype=torch.float64)
    full[:, :5] = outputs.double()
    w, b, u = (p.detach().double() for p in (attention.weight, attention.bias, attention.context))
    logits = torch.tanh(full @ w + b) @ u
    alpha = torch.exp(logits) / torch.exp(logits).sum(-1, keepdim=True)
    expected = (alpha[..., None] * full).sum(1)
    torch.testing.assert_close(got.double(), expected, atol=1e-6, rtol=1e-6)
    assert torch.all(got[1] == 0)  # an empty utterance attends to nothing
    # Masked variant (docs/design/rssn.md D9): softmax over the real tokens only.
    attention.masked = True
    row = torch.softmax(logits[0, :3], dim=0)
    torch.testing.assert_close(
        attention(outputs, lengths, 64)[0].double(), (row[:, None] * full[0, :3]).sum(0), atol=1e-6, rtol=1e-6
    )


@pytest.mark.parametrize(
    "overrides",
    [
        {"mode": "faithful"},
        {"mode": "causal"},
        {"mode": "faithful", "utterance_vector": "cem"},
        {"mode": "causal", "word_attention_mask": True},
    ],
)
def test_packed_equals_padded_in_eval(overrides: dict) -> None:
    packed = tiny_model(**overrides)
    padded = tiny_model(packed=False, **overrides)
    padded.load_state_dict(packed.state_dict())
    dialogues = [*edge_dialogues(), dialogue(7, 30)]
    a, b = outputs_of(packed, dialogues), outputs_of(padded, dialogues)
    for name in ("handoff_probs", "sentiment_probs", "satisfaction_probs", "pooling_weights"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), atol=1e-6, rtol=1e-5, msg=name)


def test_cem_utterance_vector_on_plain_rssn_is_640_d_with_the_fusion_keys() -> None:
    # The like-for-like baseline for CEM-RSSN: ``rssn --param utterance_vector=cem``.
    model, _ = build_model("rssn", {"utterance_vector": "cem"}, DataInfo(vocab_size=12))
    assert isinstance(model.fusion, FusedUtteranceHead) and model.utterance_dim == 640
    keys = list(model.state_dict())
    assert keys.index("fusion.weight") == keys.index("word_attention.context") + 1  # created after it
    assert "fusion.bias" in keys and model.fusion.weight.shape == (128, 512)
    assert torch.all(model.fusion.bias == 0)
    plain, _ = build_model("rssn", {}, DataInfo(vocab_size=12))
    assert plain.fusion is None and plain.utterance_dim == 512
    assert not any(k.startswith("fusion.") for k in plain.state_dict())


def test_position_weights_are_the_static_softmax_over_50_slots() -> None:
    weights = tiny_model().position_weights
    assert weights.shape == (50,)
    assert round(float(weights[49]), 3) == 0.632 and round(float(weights[48]), 3) == 0.233
    assert float(weights[42]) < 1e-3


# ----------------------------------------------------------------------------- causality


def _variants(base: Dialogue, t: int) -> dict[str, tuple[Dialogue, bool]]:
    """Dialogues equal to ``base`` up to utterance t (0-based) and different after it, each with
    whether its batch keeps ``base``'s shapes (then outputs up to t must keep their bits;
    tests/causality.py)."""
    rng = random.Random(5)
    kept = base.utterances[: t + 1]
    later = base.utterances[t + 1 :]
    retokenised = [
        Utterance(u.role, [rng.randrange(1, VOCAB) for _ in range(rng.randrange(0, 40))]) for u in later
    ]
    same_lengths = [Utterance(u.role, [rng.randrange(1, VOCAB) for _ in u.token_ids]) for u in later]
    flipped = [
        Utterance(Role.AGENT if u.is_customer else Role.CUSTOMER, u.token_ids, u.label, u.sentiment)
        for u in later
    ]
    appended = [*base.utterances, utterance(rng, Role.CUSTOMER, 64), utterance(rng, Role.AGENT, 0)]
    return {
        "same-length tokens": (Dialogue("same", kept + same_lengths, base.satisfaction), True),
        "roles": (Dialogue("roles", kept + flipped, base.satisfaction), True),
        "tokens": (Dialogue("tokens", kept + retokenised, base.satisfaction), False),
        "appended": (
            Dialogue("appended", appended + [utterance(rng) for _ in range(5)], base.satisfaction),
            False,
        ),
        "cut": (Dialogue("cut", kept, base.satisfaction), False),
    }


@pytest.mark.parametrize("vector", ["rssn", "cem"])
def test_causal_outputs_ignore_later_utterances(vector: str) -> None:
    model = tiny_model(mode="causal", utterance_vector=vector)
    assert model.is_causal
    base = dialogue(11, 14)
    t = 6
    ref = outputs_of(model, [base])
    for name, (variant, same_shapes) in _variants(base, t).items():
        out = outputs_of(model, [variant])
        for field in ("handoff_probs", "sentiment_probs"):
            assert_prefix_unchanged(
                getattr(out, field), getattr(ref, field), t, f"{name}: {field}", same_shapes=same_shapes
            )


def test_faithful_mode_leaks_the_future() -> None:
    model = tiny_model(mode="faithful")
    assert not model.is_causal
    base = dialogue(11, 14)
    t = 6
    ref = outputs_of(model, [base])
    for name, (variant, _) in _variants(base, t).items():
        if name == "roles":  # roles only mask query rows, so later roles alone do not leak
            continue
        out = outputs_of(model, [variant])
        for field in ("handoff_probs", "sentiment_probs"):  # more than float rounding
            assert prefix_gap(getattr(out, field), getattr(ref, field), t) > ROUNDING, f"{name}: {field}"
    # Even appending nothing but changing how much padding there is moves earlier outputs.
    short = outputs_of(model, [Dialogue("p", base.utterances[: t + 1])])
    assert not torch.equal(short.sentiment_probs, ref.sentiment_probs[:, : t + 1])


# ----------------------------------------------------------------------------- streaming


def _check_stream(model: RSSN, dialogue_: Dialogue, prefix_every: int = 5) -> None:
    model.eval()
    utterances = dialogue_.utterances[: model.config.slots]
    full = outputs_of(model, [Dialogue("full", utterances)])
    state = model.init_stream()
    for t, u in enumerate(utterances):
        out, next_state = model.stream_step(state, collate([Dialogue("x", [u])], model.truncation))
        assert state.position == t and next_state.position == t + 1  # the old state is untouched
        state = next_state
        torch.testing.assert_close(out.handoff_probs[0, 0], full.handoff_probs[0, t], atol=1e-5, rtol=0)
        torch.testing.assert_close(out.sentiment_probs[0, 0], full.sentiment_probs[0, t], atol=1e-5, rtol=0)
        if t % prefix_every == 0 or t == len(utterances) - 1:
            prefix = outputs_of(model, [Dialogue("prefix", utterances[: t + 1])])
            torch.testing.assert_close(out.satisfaction_probs, prefix.satisfaction_probs, atol=1e-5, rtol=0)
            torch.testing.assert_close(
                out.pooling_weights[0, 0], prefix.pooling_weights[0, t], atol=1e-5, rtol=0
            )


@pytest.mark.parametrize("vector", ["rssn", "cem"])
def test_streaming_equals_offline_on_synthetic_dialogues(vector: str) -> None:
    model = tiny_model(mode="causal", utterance_vector=vector)
    agents_first = Dialogue(
        "a", [utterance(random.Random(t), Role.AGENT) for t in range(3)] + dialogue(4, 5).utterances
    )
    for d in [*edge_dialogues(), agents_first]:
        _check_stream(model, d, prefix_every=1)


def test_streaming_refuses_faithful_mode_and_overflow() -> None:
    with pytest.raises(NotImplementedError, match="mode=causal"):
        tiny_model(mode="faithful").init_stream()
    model = tiny_model(mode="causal", slots=3).eval()
    state = model.init_stream()
    step = collate([Dialogue("x", [utterance(random.Random(0), Role.CUSTOMER, 3)])], model.truncation)
    for _ in range(3):
        _, state = model.stream_step(state, step)
    with pytest.raises(ValueError, match="reached RSSN's 3 utterance slots"):
        model.stream_step(state, step)
    with pytest.raises(ValueError, match=r"takes one utterance \(B=1, T=1\)"):
        model.stream_step(model.init_stream(), collate([dialogue(1, 2)], model.truncation))


# ----------------------------------------------------------------------------- loss, training


def test_loss_parts_by_hand() -> None:
    model = tiny_model(sentiment_loss_weight=0.5)
    dialogues = edge_dialogues()
    dialogues[3].satisfaction = None  # no satisfaction label: left out of L_ssa
    batch = collate(dialogues, RSSN_TRUNCATION)
    out = outputs_of(model, dialogues)
    terms = model.loss(out, batch)

    handoff, sentiment = [], []
    for b, d in enumerate(dialogues):
        h = [
            -math.log(float(out.handoff_probs[b, t, int(u.label)]) + LOG_EPS)
            for t, u in enumerate(d.utterances)
        ]
        handoff.append(sum(h) / len(h))
        s = [
            -math.log(float(out.sentiment_probs[b, t, int(u.sentiment)]) + LOG_EPS)
            for t, u in enumerate(d.utterances)
            if u.is_customer
        ]
        if s:
            sentiment.append(sum(s) / len(s))
    satisfaction = [
        -math.log(float(out.satisfaction_probs[b, int(d.satisfaction)]) + LOG_EPS)
        for b, d in enumerate(dialogues)
        if d.satisfaction is not None
    ]
    expected = {
        "handoff": np.mean(handoff),
        "satisfaction": np.mean(satisfaction),
        "sentiment": np.mean(sentiment),
    }
    assert terms.parts == pytest.approx(expected, rel=1e-5)
    total = expected["handoff"] + 0.3 * expected["satisfaction"] + 0.5 * expected["sentiment"]
    assert float(terms.total) == pytest.approx(total, rel=1e-5)
    assert "sentiment" not in tiny_model().loss(out, batch).parts  # off by default (docs/design/rssn.md D12)


def test_a_few_steps_lower_the_loss() -> None:
    model = tiny_model(mode="causal")
    batch = collate([dialogue(s, 5 + s) for s in range(4)], RSSN_TRUNCATION)

    def eval_loss() -> float:
        with torch.no_grad():
            return float(model.eval().loss(model(batch), batch).total)

    before = eval_loss()
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-2, weight_decay=3e-5)
    for _ in range(25):
        model.train()
        optimiser.zero_grad()
        model.loss(model(batch), batch).total.backward()
        optimiser.step()
    assert eval_loss() < 0.7 * before
    # The frozen forget offset stayed where TF keeps it.
    assert torch.all(model.mhch_lstm.bias_hh_l0[8:16] == 1.0)


# ----------------------------------------------------------------------------- sizes, init, registry


def _counts(model: RSSN) -> tuple[int, int]:
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return trainable, sum(p.numel() for p in model.parameters())


@pytest.mark.parametrize(("dataset", "rows"), [("makeup2", 10_055), ("clothing", 2_298)])
def test_parameter_count_matches_the_tf_graph(dataset: str, rows: int) -> None:
    model, _ = build_model("rssn", {}, DataInfo(vocab_size=rows))
    embedding = rows * 200
    trainable, total = _counts(model)
    assert not model.token_encoder.backward_rnn.bias_hh_l0.requires_grad
    assert trainable - embedding == TF_PARAMETERS
    # PyTorch's second LSTM bias: frozen here, holding TF's constant forget offset.
    assert total - embedding == TF_PARAMETERS + EXTRA_LSTM_BIASES == 1_451_013
    cem, _ = build_model("rssn", {"utterance_vector": "cem"}, DataInfo(vocab_size=rows))
    # CEM adds Dense 512->128 and 128 more inputs to each of the two 256-unit projections.
    assert _counts(cem)[0] - embedding == TF_PARAMETERS + (512 * 128 + 128) + 2 * 128 * 256


def test_initialisation_follows_tf() -> None:
    torch.manual_seed(0)
    model, _ = build_model("rssn", {}, DataInfo(vocab_size=100))
    model.requires_grad_(False)
    lstm = model.token_encoder.forward_rnn
    # Glorot over TF's joint [200 + 128, 512] kernel (docs/design/rssn.md D15)
    bound = math.sqrt(6 / (328 + 512))
    assert (
        float(lstm.weight_ih_l0.abs().max()) <= bound and float(lstm.weight_hh_l0.abs().max()) > 0.95 * bound
    )
    assert torch.all(lstm.bias_ih_l0 == 0)
    assert lstm.bias_hh_l0[128:256].eq(1).all() and lstm.bias_hh_l0[:128].eq(0).all()
    assert float(model.mhch_lstm.weight_ih_l0.abs().max()) <= math.sqrt(6 / (384 + 512))
    assert float(model.pool_weight.std()) == pytest.approx(1.0, abs=0.05)  # docs/design/rssn.md D20: N(0, 1)
    assert float(model.word_attention.weight.std()) == pytest.approx(0.1, abs=0.01)
    assert model.ssa_norm.eps == 1e-8 and model.context_block.ff_norm.eps == 1e-8
    assert torch.all(model.sharing.bias == 0)


def test_registry_entry_and_pretrained_embeddings() -> None:
    spec = get_spec("rssn")
    assert spec.training.lr == 1.5e-3 and spec.training.weight_decay == 3e-5
    assert spec.training.epochs == 80 and spec.training.batch_size == 128
    assert spec.training.selection_metric == "macro_f1+satisfaction_macro_f1"
    assert build_model("rssn", TINY, DataInfo(vocab_size=12))[0].truncation == RSSN_TRUNCATION
    wider, _ = build_model("rssn", {**TINY, "slots": 40}, DataInfo(vocab_size=12))
    assert wider.truncation == Truncation(max_utterances=40, max_tokens=64)  # --param slots=40

    vectors = np.arange(10 * 16, dtype=np.float64).reshape(10, 16) / 100
    model, config = build_model(
        "rssn", {**TINY, "mode": "causal"}, DataInfo(vocab_size=12, embeddings=vectors)
    )
    assert model.is_causal and config.mode == "causal"
    table = model.embedding.weight.detach()
    assert table.shape == (12, 16) and model.embedding.padding_idx == 0
    assert torch.all(table[0] == 0)
    torch.testing.assert_close(table[1:10], torch.from_numpy(vectors[1:]).float())
    with pytest.raises(ValueError, match="pretrained embeddings have shape"):
        build_model("rssn", TINY, DataInfo(vocab_size=12, embeddings=np.zeros((10, 7))))
    with pytest.raises(ValueError, match="divisible"):
        build_model("rssn", {**TINY, "heads": 3}, DataInfo(vocab_size=12))
    with pytest.raises(ValueError):
        build_model("rssn", {"no_such_option": 1}, DataInfo(vocab_size=12))


def test_bad_batches_get_clear_errors() -> None:
    model = tiny_model(slots=4, token_slots=8)
    with pytest.raises(ValueError, match="5 utterances but RSSN has 4 slots; collate with"):
        model(collate([dialogue(1, 5)]))
    long = Dialogue("long", [utterance(random.Random(0), length=9)])
    with pytest.raises(ValueError, match="9 tokens but RSSN has 8 token slots"):
        model(collate([long]))
    model(collate([long], model.truncation))  # truncating fixes it
    with pytest.raises(ValueError, match=r"dialogue 'v', utterance 0: token id 12 outside \[0, 10\)"):
        tiny_model(vocab=10)(collate([Dialogue("v", [Utterance(Role.CUSTOMER, [12])])]))


# ----------------------------------------------------------------------------- real data


def _load(name: str, data_dir):
    try:
        from mhch.data.registry import load_dataset
    except ImportError:
        pytest.skip("mhch.data.registry.load_dataset is not available yet")
    return load_dataset(name, data_dir)


def test_forward_on_real_makeup2_and_clothing(data_dir) -> None:
    makeup = _load("makeup2", data_dir)
    dialogues = makeup.parts["eval"][:4]
    torch.manual_seed(0)
    model, _ = build_model("rssn", {}, DataInfo(vocab_size=makeup.vocab_size, embeddings=makeup.embeddings))
    batch = collate(dialogues, RSSN_TRUNCATION)
    out = outputs_of(model, dialogues)
    assert out.handoff_probs.shape == (4, batch.max_dialogue_length, 2)
    terms = model.loss(out, batch)
    assert math.isfinite(float(terms.total)) and terms.parts["satisfaction"] > 0

    clothing = _load("clothing", data_dir)  # DAMI format: pretrained vectors, no satisfaction
    info = DataInfo(vocab_size=clothing.vocab_size, embeddings=clothing.embeddings)
    model, _ = build_model("rssn", {"mode": "causal"}, info)
    torch.testing.assert_close(
        model.embedding.weight[2:2297].detach(), torch.from_numpy(clothing.embeddings[2:])
    )
    batch = collate(clothing.parts["test"][:4], RSSN_TRUNCATION)
    terms = model.loss(outputs_of(model, clothing.parts["test"][:4]), batch)
    assert math.isfinite(float(terms.total)) and terms.parts["satisfaction"] == 0.0


def test_streaming_equals_offline_on_real_dialogues(data_dir) -> None:
    makeup = _load("makeup2", data_dir)
    model = tiny_model(mode="causal", vocab=makeup.vocab_size)
    # Dialogue 0 has 47 utterances; the longest ones run past the 50 slots and are cut.
    picked = [makeup.parts["eval"][0], max(makeup.parts["test"][:40], key=len)]
    assert len(picked[1]) > 50
    for d in picked:
        _check_stream(model, d, prefix_every=10)


def test_handoff_class_weight_reaches_the_handoff_term() -> None:
    from mhch.models.base import handoff_nll

    model = tiny_model()
    dialogues = edge_dialogues()
    batch = collate(dialogues, RSSN_TRUNCATION)
    out = outputs_of(model, dialogues)
    assert model.handoff_class_weight is None  # off by default: the paper's loss
    plain = model.loss(out, batch).parts["handoff"]
    assert plain == pytest.approx(float(handoff_nll(out.handoff_probs, batch)))
    model.handoff_class_weight = 4.0
    weighted = model.loss(out, batch).parts["handoff"]
    assert weighted == pytest.approx(float(handoff_nll(out.handoff_probs, batch, 4.0)))
    assert weighted > plain  # edge_dialogues has transferable utterances
