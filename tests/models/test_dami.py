"""DAMI: shapes, edge cases, packed == padded, causality, streaming, training, sizes, real data."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from mhch.catalog import DataInfo, build_model, get_spec
from mhch.data.batching import Batch, Truncation, collate
from mhch.data.schema import Dialogue, Handoff, Role, Utterance
from mhch.models.base import handoff_nll
from mhch.models.dami import DAMI, DamiConfig, sinusoidal_positions
from mhch.models.reference import PaddedDAMI, padded_twin

torch.set_num_threads(1)

VOCAB = 60
DAMI_TRUNCATION = Truncation(max_utterances=30, max_tokens=50)  # the default model's own truncation
TINY = {"embedding_dim": 16, "rnn_dim": 8, "dense_dim": 8}


def tiny(seed: int = 0, packed: bool = True, **overrides: object) -> DAMI:
    """The production model, or (``packed=False``) the padded reference with the same init."""
    torch.manual_seed(seed)
    return (DAMI if packed else PaddedDAMI)(DamiConfig(**{**TINY, **overrides}), VOCAB)


def utterance(rng: random.Random, length: int | None = None, role: Role | None = None) -> Utterance:
    n = rng.randint(0, 12) if length is None else length
    ids = [rng.randint(1, VOCAB - 1) for _ in range(n)]
    return Utterance(
        role=role or rng.choice([Role.CUSTOMER, Role.AGENT]),
        token_ids=ids,
        label=Handoff(rng.randint(0, 1)),
        features={
            "tf": [rng.random() for _ in ids],
            "pos": [rng.randint(0, 51) for _ in ids],
            "sentiment_score": rng.gauss(0.0, 1.0),
        },
    )


def dialogues(seed: int, count: int = 4, min_len: int = 1, max_len: int = 9) -> list[Dialogue]:
    rng = random.Random(seed)
    return [
        Dialogue(f"d{i}", [utterance(rng) for _ in range(rng.randint(min_len, max_len))])
        for i in range(count)
    ]


def batch_of(ds: list[Dialogue]) -> Batch:
    return collate(ds, DAMI_TRUNCATION)


def copy_weights(src: DAMI, packed: bool) -> DAMI:
    dst = (DAMI if packed else PaddedDAMI)(src.config, VOCAB)
    dst.load_state_dict(src.state_dict())
    return dst.eval()


# ---------------------------------------------------------------- shapes and edge cases


@pytest.mark.parametrize("mode", ["causal", "faithful"])
def test_output_shapes_and_probabilities(mode: str) -> None:
    model = tiny(mode=mode).eval()
    batch = batch_of(dialogues(1))
    out = model(batch)
    bsz, tmax = batch.mask.shape
    assert out.handoff_probs.shape == (bsz, tmax, 2)
    assert out.extras["context_attention"].shape == (bsz, tmax, 30)
    assert out.sentiment_probs is None and out.satisfaction_probs is None
    assert torch.allclose(out.handoff_probs.sum(-1), torch.ones(bsz, tmax))
    assert torch.allclose(out.extras["context_attention"].sum(-1), torch.ones(bsz, tmax))
    assert model.is_causal == (mode == "causal")


def edge_case_dialogues() -> list[Dialogue]:
    rng = random.Random(3)
    return [
        Dialogue("empty-utterances", [utterance(rng, 0), utterance(rng, 3), utterance(rng, 0)]),
        Dialogue("all-empty", [utterance(rng, 0, Role.AGENT), utterance(rng, 0, Role.CUSTOMER)]),
        Dialogue("single", [utterance(rng, 5)]),
        Dialogue("all-agent", [utterance(rng, 4, Role.AGENT) for _ in range(4)]),
        Dialogue("all-customer", [utterance(rng, 2, Role.CUSTOMER) for _ in range(3)]),
    ]


@pytest.mark.parametrize("mode", ["causal", "faithful"])
@pytest.mark.parametrize("packed", [True, False])
def test_edge_cases_are_finite_in_train_and_eval(mode: str, packed: bool) -> None:
    model = tiny(mode=mode, packed=packed)
    batch = batch_of(edge_case_dialogues())
    for train in (True, False):
        model.train(train)
        out = model(batch)
        assert torch.isfinite(out.handoff_probs).all()
        assert torch.allclose(out.handoff_probs.sum(-1), torch.ones(batch.mask.shape))
    model.train()
    model.zero_grad()
    loss = model.loss(model(batch), batch).total
    loss.backward()
    assert torch.isfinite(loss)
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    assert float(model.embedding.weight.grad[0].abs().sum()) == 0.0  # padding row never learns


def test_empty_utterance_vector_is_zero_except_sentiment() -> None:
    model = tiny().eval()
    batch = batch_of(edge_case_dialogues()[:2])
    z = model.utterance_vectors(batch)
    empty = batch.token_lengths == 0
    assert int(empty.sum()) == 4
    assert torch.equal(z[empty, :-1], torch.zeros(4, z.shape[1] - 1))
    assert torch.equal(z[:, -1], batch.sentiment_score[batch.mask])


# ---------------------------------------------------------------- packed == padded


@pytest.mark.parametrize("mode", ["causal", "faithful"])
@pytest.mark.parametrize("single_branch", [False, True])
def test_packed_equals_padded_in_eval(mode: str, single_branch: bool) -> None:
    packed = tiny(seed=5, mode=mode, single_branch_attention=single_branch).eval()
    padded = copy_weights(packed, packed=False)
    for batch in (batch_of(dialogues(2, count=5)), batch_of(edge_case_dialogues())):
        a, b = packed(batch), padded(batch)
        assert torch.allclose(a.handoff_probs, b.handoff_probs, atol=1e-6, rtol=0)
        assert torch.allclose(a.extras["context_attention"], b.extras["context_attention"], atol=1e-6, rtol=0)
        assert torch.equal(padded.utterance_vectors(batch), packed.utterance_vectors(batch))
    if mode == "causal":  # a padded model streams like the packed one
        with torch.no_grad():
            assert_stream_matches_offline(padded, dialogues(2, count=2))


# ---------------------------------------------------------------- hand-computed pieces


def test_positional_encoding_table() -> None:
    pe = sinusoidal_positions(50, 200)
    assert pe.shape == (50, 200)
    assert torch.equal(pe[0, 0::2], torch.zeros(100)) and torch.equal(pe[0, 1::2], torch.ones(100))
    assert math.isclose(float(pe[1, 0]), math.sin(1.0), abs_tol=1e-7)
    assert math.isclose(float(pe[1, 1]), math.cos(1.0), abs_tol=1e-7)
    assert math.isclose(float(pe[3, 2]), math.sin(3 / 10000 ** (2 / 200)), abs_tol=1e-7)
    assert math.isclose(float(pe[7, 5]), math.cos(7 / 10000 ** (4 / 200)), abs_tol=1e-7)


def test_inactive_branch_adds_uniform_one_over_fifty() -> None:
    """With tau = 1 every real token's score is 0, so the role's branch is uniform 1/n; the
    other branch adds 1/50 per slot, so v = (1/n + 1/50) sum(o) against (1/n) sum(o)."""
    rng = random.Random(8)
    ds = [Dialogue("d", [utterance(rng, n, role) for n, role in ((4, Role.AGENT), (10, Role.CUSTOMER))])]
    for u in ds[0].utterances:
        u.features["tf"] = [1.0] * len(u.token_ids)
    batch = batch_of(ds)
    both = tiny(seed=2).eval()
    single = tiny(seed=2, single_branch_attention=True).eval()
    z_both, z_single = both.utterance_vectors(batch), single.utterance_vectors(batch)
    hidden = 2 * TINY["rnn_dim"]
    for row, n in enumerate((4, 10)):
        expected = z_single[row, :hidden] * (1 + n / 50)
        assert torch.allclose(z_both[row, :hidden], expected, atol=1e-6)
    assert torch.equal(z_both[:, hidden:], z_single[:, hidden:])  # final state and sentiment


def test_word_input_zeroes_positional_encoding_where_embedding_is_zero() -> None:
    model = tiny(seed=2)
    with torch.no_grad():
        model.embedding.weight[3] = 0.0  # like <unk> before training
        model.embedding.weight[4, :5] = 0.0
    model.train()  # dropout zeros embedding elements too; PE must follow them
    ids = torch.tensor([[4, 3, 5, 5, 5, 5, 5, 5, 5, 5, 5, 5]])
    x = model._word_inputs(ids, torch.tensor([[2] * 12]))
    emb, pe, pos = x[0, :, :16], x[0, :, 16:32], x[0, :, 32:]
    assert x.shape == (1, 12, 16 + 16 + 52)
    table = sinusoidal_positions(50, 16)[:12]
    assert torch.equal(pe[1], torch.zeros(16)) and torch.equal(pe[0, :5], torch.zeros(5))
    assert torch.equal(pe[0, 5:], table[0, 5:])
    dropped = emb == 0
    assert int(dropped[2:].sum()) > 0  # dropout hit some elements of the ordinary tokens
    assert torch.equal(pe[2:], torch.where(dropped[2:], 0.0, table[2:]))
    assert torch.equal(pos, torch.nn.functional.one_hot(torch.full((12,), 2), 52).float())


def test_relu_only_on_agent_branch() -> None:
    """Make every word score -(2H)(1 - tau) (tanh saturated at 1, u = -1): the agent's ReLU cuts
    it to 0 (uniform attention whatever tau), the customer's scores follow tau."""
    model = tiny(seed=2).eval()
    with torch.no_grad():
        for layer, query in (
            (model.agent_attention, model.agent_query),
            (model.customer_attention, model.customer_query),
        ):
            layer.weight.zero_()
            layer.bias.fill_(20.0)
            query.fill_(-1.0)
    rng = random.Random(4)
    ds = [Dialogue("d", [utterance(rng, 6, Role.AGENT), utterance(rng, 6, Role.CUSTOMER)])]
    varied = model.utterance_vectors(batch_of(ds))
    for u in ds[0].utterances:
        u.features["tf"] = [1.0] * 6
    uniform = model.utterance_vectors(batch_of(ds))
    assert torch.allclose(varied[0], uniform[0], atol=1e-6)  # agent
    assert not torch.allclose(varied[1], uniform[1], atol=1e-4)  # customer


def test_context_attention_masking_per_mode() -> None:
    batch = batch_of(dialogues(4, count=2, min_len=5, max_len=5))
    with torch.no_grad():
        causal = tiny(seed=1).eval()(batch).extras["context_attention"]
        faithful = tiny(seed=1, mode="faithful").eval()(batch).extras["context_attention"]
    assert torch.equal(causal[:, 0, 0], torch.ones(2))  # utterance 0 can only attend to itself
    future = torch.ones(5, 30, dtype=torch.bool).triu(1)
    assert float(causal[:, future].abs().max()) == 0.0
    # Faithful: every future slot has logit 0, so all of them share one nonzero weight beta_0.
    for t in range(5):
        row = faithful[:, t, t + 1 :]
        assert float(row.min()) > 0.0
        assert torch.allclose(row, row[:, :1].expand_as(row), rtol=1e-6, atol=0)


def test_missing_features_are_zeros() -> None:
    with_features = dialogues(6, count=3)
    zeros, stripped = [], []
    for d in with_features:
        zeros.append(Dialogue(d.id, [_with_features(u, tf=0.0, pos=0, score=0.0) for u in d.utterances]))
        stripped.append(Dialogue(d.id, [_with_features(u) for u in d.utterances]))
    model = tiny(seed=3).eval()
    bare = batch_of(stripped)
    assert bare.term_frequency is None and bare.pos_ids is None and bare.sentiment_score is None
    expected = model(batch_of(zeros)).handoff_probs
    assert torch.equal(model(bare).handoff_probs, expected)
    # Switched-off features are ignored the same way.
    off = tiny(seed=3, use_term_frequency=False, use_pos=False, use_sentiment=False).eval()
    assert torch.equal(off(batch_of(with_features)).handoff_probs, expected)
    assert not torch.equal(model(batch_of(with_features)).handoff_probs, expected)


def _with_features(u: Utterance, tf: float | None = None, pos: int | None = None, score: float | None = None):
    features = {}
    if tf is not None:
        features = {"tf": [tf] * len(u.token_ids), "pos": [pos] * len(u.token_ids), "sentiment_score": score}
    return Utterance(role=u.role, token_ids=list(u.token_ids), label=u.label, features=features)


# ---------------------------------------------------------------- causality


def changed_after(ds: list[Dialogue], t: int, seed: int) -> list[Dialogue]:
    """Each dialogue keeps utterances 0..t; later ones get new tokens, roles and features, and
    extra utterances are appended."""
    rng = random.Random(seed)
    out = []
    for d in ds:
        later = [utterance(rng) for _ in d.utterances[t + 1 :]]
        extra = [utterance(rng, rng.randint(0, 14)) for _ in range(rng.randint(1, 5))]
        out.append(Dialogue(d.id, list(d.utterances[: t + 1]) + later + extra))
    return out


@pytest.mark.parametrize("packed", [True, False])
def test_causal_mode_future_changes_leave_past_bit_identical(packed: bool) -> None:
    model = tiny(seed=4, packed=packed).eval()
    for seed in range(3):
        ds = dialogues(10 + seed, count=4, min_len=3, max_len=12)
        base = batch_of(ds)
        out = model(base)
        for t in (0, 1, 2):
            changed = batch_of(changed_after(ds, t, seed=100 + seed * 10 + t))
            new = model(changed)
            assert torch.equal(new.handoff_probs[:, : t + 1], out.handoff_probs[:, : t + 1])
            past = new.extras["context_attention"][:, : t + 1]
            assert torch.equal(past, out.extras["context_attention"][:, : t + 1])


def test_faithful_mode_leaks_the_future() -> None:
    model = tiny(seed=4, mode="faithful").eval()
    ds = dialogues(10, count=4, min_len=3, max_len=12)
    with torch.no_grad():
        out = model(batch_of(ds))
        for t in (0, 1, 2):
            new = model(batch_of(changed_after(ds, t, seed=100 + t)))
            diff = (new.handoff_probs[:, : t + 1] - out.handoff_probs[:, : t + 1]).abs().max()
            assert float(diff) > 1e-5


# ---------------------------------------------------------------- streaming


def assert_stream_matches_offline(model: DAMI, ds: list[Dialogue]) -> None:
    offline = model(batch_of(ds))
    for b, d in enumerate(ds):
        state = model.init_stream()
        for t, u in enumerate(d.utterances[: model.config.slots]):
            step, state = model.stream_step(state, collate([Dialogue("x", [u])], DAMI_TRUNCATION))
            assert step.handoff_probs.shape == (1, 1, 2)
            assert torch.allclose(step.handoff_probs[0, 0], offline.handoff_probs[b, t], atol=1e-5, rtol=0)
            attention = step.extras["context_attention"][0, 0]
            assert torch.allclose(attention, offline.extras["context_attention"][b, t], atol=1e-5, rtol=0)
        assert state.position == min(len(d), model.config.slots)


def test_streaming_matches_offline_synthetic() -> None:
    model = tiny(seed=6).eval()
    with torch.no_grad():
        assert_stream_matches_offline(
            model, dialogues(20, count=3, min_len=1, max_len=10) + edge_case_dialogues()
        )


def test_streaming_refuses_faithful_mode_and_wrong_shapes() -> None:
    with pytest.raises(NotImplementedError, match="faithful mode is not causal; train with mode=causal"):
        tiny(mode="faithful").init_stream()
    model = tiny().eval()
    with pytest.raises(ValueError, match="one utterance"):
        model.stream_step(model.init_stream(), batch_of(dialogues(1, count=2)))


# ---------------------------------------------------------------- training, registry, errors


def test_a_few_adam_steps_lower_the_loss() -> None:
    model = tiny(seed=7, dropout=0.0)  # no dropout: the tiny batch should be learnt quickly
    batch = batch_of(dialogues(30, count=6, min_len=2, max_len=8))

    def eval_loss() -> float:
        model.eval()
        with torch.no_grad():
            return float(handoff_nll(model(batch).handoff_probs, batch))

    before = eval_loss()
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-2, weight_decay=1e-4)
    model.train()
    for _ in range(25):
        optimiser.zero_grad()
        model.loss(model(batch), batch).total.backward()
        optimiser.step()
    after = eval_loss()
    assert after < 0.3 * before, (before, after)


TF_OTHERS = 1_078_146  # docs/design/dami.md §2: every non-embedding parameter of the TF graph
TORCH_EXTRA_BIAS = 2 * 4 * 128 + 4 * 128  # bias_hh of the BiLSTM (2 directions) and the dialogue LSTM


def count(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def test_parameter_count_clothing() -> None:
    # The table has V + 1 = 2298 rows (min(V=2297, nb_words=8850) + 1): 459,600 in docs/design/dami.md §2.
    model, _ = build_model("dami", {}, DataInfo(vocab_size=2298, has_term_frequency=True, has_pos=True))
    assert model.embedding.weight.numel() == 459_600
    assert TF_OTHERS == 594_944 + 232_448 + 69_632 + 131_584 + 16_384 + 32_896 + 258
    assert count(model) == 459_600 + TF_OTHERS + TORCH_EXTRA_BIAS == 1_539_282
    assert count(model.utterance_encoder) == 594_944 + 1024
    assert count(model.dialogue_rnn) == 131_584 + 512


def test_parameter_count_makeup2() -> None:
    # makeup2: nb_words 10054, so 10055 rows; DAMI's other layers do not depend on the data.
    model, _ = build_model("dami", {}, DataInfo(vocab_size=10055))
    assert count(model) == 10055 * 200 + TF_OTHERS + TORCH_EXTRA_BIAS


def test_registry_build_and_training_defaults() -> None:
    spec = get_spec("dami")
    t = spec.training
    assert (t.lr, t.weight_decay, t.epochs, t.batch_size, t.selection_metric) == (7.5e-3, 1e-4, 30, 128, "f1")
    table = np.random.default_rng(0).normal(size=(VOCAB - 5, 16))
    table[0] = 1.0  # must still come out zero: it is the padding row
    model, config = build_model("dami", TINY, DataInfo(vocab_size=VOCAB, embeddings=table))
    assert isinstance(model, DAMI) and config.mode == "causal" and model.is_causal
    assert model.truncation == DAMI_TRUNCATION  # the original's 30 x 50, from the model's config
    wider, _ = build_model("dami", {**TINY, "slots": 40, "token_slots": 60}, DataInfo(vocab_size=VOCAB))
    assert wider.truncation == Truncation(max_utterances=40, max_tokens=60)
    weight = model.embedding.weight.detach()
    assert torch.equal(weight[0], torch.zeros(16))
    assert torch.allclose(weight[1 : VOCAB - 5], torch.from_numpy(table[1:]).float())
    assert float(weight[VOCAB - 5 :].std()) == pytest.approx(0.1, rel=0.5)  # rows beyond the table: random
    with pytest.raises(ValidationError):
        build_model("dami", {"rnn_dims": 8}, DataInfo(vocab_size=VOCAB))
    with pytest.raises(ValueError, match="expected \\[V, 200\\]"):
        build_model("dami", {}, DataInfo(vocab_size=VOCAB, embeddings=table))


def test_bad_batches_get_clear_errors() -> None:
    rng = random.Random(9)
    model = tiny().eval()
    long_dialogue = Dialogue("long", [utterance(rng, 2) for _ in range(31)])
    with pytest.raises(ValueError, match="31 utterances .* DAMI has 30 x 50 slots; collate with"):
        model(collate([long_dialogue]))
    model(collate([long_dialogue], DAMI_TRUNCATION))  # truncated: fine
    bad = dialogues(1, count=2, min_len=2, max_len=2)
    bad[1].utterances[1].token_ids = [3, VOCAB + 4]
    bad[1].utterances[1].features["tf"] = [0.5, 0.5]
    bad[1].utterances[1].features["pos"] = [1, 1]
    with pytest.raises(ValueError, match=f"dialogue 'd1', utterance 1: token id {VOCAB + 4} outside"):
        model(batch_of(bad))
    bad[1].utterances[1].token_ids = [3, 4]
    bad[1].utterances[1].features["pos"] = [1, 77]
    with pytest.raises(ValueError, match="dialogue 'd1', utterance 1: POS id 77 outside \\[0, 52\\)"):
        model(batch_of(bad))


# ---------------------------------------------------------------- real data


def load_real(name: str, data_dir):
    registry = pytest.importorskip("mhch.data.registry")
    return registry.load_dataset(name, data_dir)


def test_real_clothing_forward_and_streaming(data_dir) -> None:
    data = load_real("clothing", data_dir)
    ds = data.parts["eval"][:12]
    info = DataInfo(
        vocab_size=data.vocab_size, embeddings=data.embeddings, has_term_frequency=True, has_pos=True
    )
    torch.manual_seed(0)
    model, _ = build_model("dami", {}, info)
    model.eval()
    assert torch.equal(model.embedding.weight[1:5].detach(), torch.from_numpy(data.embeddings[1:5]).float())
    batch = batch_of(ds)
    assert batch.term_frequency is not None and batch.pos_ids is not None
    with torch.no_grad():
        out = model(batch)
        assert torch.isfinite(out.handoff_probs).all()
        assert torch.allclose(out.handoff_probs.sum(-1), torch.ones(batch.mask.shape))
        loss = float(model.loss(out, batch).total)
        assert 0.0 < loss < 5.0
        assert_stream_matches_offline(model, ds[:3])
        padded = padded_twin(model).eval()
        assert torch.allclose(padded(batch).handoff_probs, out.handoff_probs, atol=1e-5, rtol=0)


def test_real_makeup2_forward_without_dami_features(data_dir) -> None:
    data = load_real("makeup2", data_dir)
    ds = data.parts["eval"][:4]
    model = DAMI(DamiConfig(**TINY), data.vocab_size).eval()
    batch = batch_of(ds)
    assert batch.term_frequency is None and batch.max_dialogue_length == 30
    with torch.no_grad():
        out = model(batch)
        assert torch.isfinite(out.handoff_probs).all()
        assert torch.allclose(out.handoff_probs.sum(-1), torch.ones(batch.mask.shape))
        # Streaming fills all 30 slots of a long dialogue, then refuses the 31st utterance.
        long = next(d for d in ds if len(d) > 30)
        assert_stream_matches_offline(model, [long])
        state = model.init_stream()
        for u in long.utterances[:30]:
            _, state = model.stream_step(state, collate([Dialogue("x", [u])], DAMI_TRUNCATION))
        with pytest.raises(ValueError, match="reached DAMI's 30 utterance slots"):
            model.stream_step(state, collate([Dialogue("x", [long.utterances[30]])], DAMI_TRUNCATION))
