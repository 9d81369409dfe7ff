"""The eval-mode stream step's lookup tables (mhch.models.stream_ops.ProjectionCache): the same
outputs as the offline forward in float64 whatever the embeddings hold, rebuilt when the
weights change, and the direct path where a table would be too large."""

from __future__ import annotations

import copy
import pickle

import pytest
import torch

from mhch.catalog import DataInfo, build_model
from mhch.data.batching import collate
from mhch.data.schema import Dialogue, Role, Utterance
from mhch.models import dami as dami_module
from mhch.models import rssn as rssn_module
from mhch.models.stream_ops import ProjectionCache
from mhch.serving.warmup import warm_stream_kernels, warm_up_utterances

TINY_DAMI = {"embedding_dim": 6, "rnn_dim": 4, "dense_dim": 4, "pos_dim": 5, "token_slots": 12}
TINY_RSSN = {
    "embedding_dim": 6,
    "rnn_dim": 4,
    "dense_dim": 8,
    "attention_size": 4,
    "heads": 2,
    "ff_dim": 8,
    "mode": "causal",
    "token_slots": 12,
}
VOCAB = 20


def _dialogue(seed: int, tokens: list[list[int]]) -> Dialogue:
    rng = torch.Generator().manual_seed(seed)
    utterances = []
    for i, ids in enumerate(tokens):
        n = len(ids)
        features = {
            "tf": torch.rand(n, generator=rng, dtype=torch.float64).tolist(),
            "pos": torch.randint(0, 5, (n,), generator=rng).tolist(),
            "sentiment_score": float(torch.rand(1, generator=rng)),
        }
        role = Role.CUSTOMER if i % 2 == 0 else Role.AGENT
        utterances.append(Utterance(role=role, token_ids=ids, features=features))
    return Dialogue(f"d{seed}", utterances)


DIALOGUE = _dialogue(
    0,
    [
        [2, 3, 4],
        [5, 5, 6, 7, 8, 9, 10, 11],
        [12],
        [13, 14, 15, 16, 17],
        [],
        [18, 19, 2, 3, 4, 5, 6],
        list(range(2, 14)),  # exactly token_slots: no padding term in RSSN's word attention
        list(range(3, 19)),  # longer: cut to token_slots
    ],
)


def _model(name: str, params: dict) -> torch.nn.Module:
    info = DataInfo(
        vocab_size=VOCAB, pos_vocab_size=5, has_term_frequency=True, has_pos=True, has_sentiment_score=True
    )
    torch.manual_seed(0)
    model, _ = build_model(name, params, info)
    return model.double().eval()


def _worst_stream_vs_offline(model: torch.nn.Module, dialogue: Dialogue = DIALOGUE) -> float:
    truncation = model.truncation
    with torch.no_grad():
        offline = model(collate([dialogue], truncation)).handoff_probs[0]
        state, worst = model.init_stream(), 0.0
        for t, utterance in enumerate(dialogue.utterances):
            step, state = model.stream_step(state, collate([Dialogue("s", [utterance])], truncation))
            worst = max(worst, float((step.handoff_probs[0, 0] - offline[t]).abs().max()))
    return worst


MODELS = [
    ("dami", TINY_DAMI),
    ("cem-dami-c", {"backbone": TINY_DAMI}),
    ("rssn", TINY_RSSN),
    ("rssn", {**TINY_RSSN, "word_attention_mask": True}),
    ("cem-rssn-c", {"backbone": TINY_RSSN}),
]


def _tables_of(model: torch.nn.Module) -> ProjectionCache:
    inner = getattr(model, "backbone", model)
    return inner._stream_tables if hasattr(inner, "_stream_tables") else inner._stream_gates


@pytest.mark.parametrize(("name", "params"), MODELS)
def test_the_table_path_equals_the_offline_forward(name: str, params: dict) -> None:
    model = _model(name, params)
    assert _worst_stream_vs_offline(model) < 1e-12
    assert _tables_of(model)._table is not None  # the lookups were what ran


def test_dami_tables_follow_the_pe_mask_of_zero_embeddings() -> None:
    """DAMI zeroes PE where the embedding is exactly 0: an all-zero row (out-of-vocabulary
    vectors) uses the table without PE, a partly zero row takes the direct path."""
    model = _model("dami", TINY_DAMI)
    with torch.no_grad():
        model.embedding.weight[5] = 0.0
        model.embedding.weight[7, :3] = 0.0
    assert _worst_stream_vs_offline(model) < 1e-12
    tables = _tables_of(model)._table
    assert float(tables.keeps_pe[5]) == 0.0 and float(tables.keeps_pe[6]) == 1.0
    assert bool(tables.partly_zero[7]) and not bool(tables.partly_zero[5])


@pytest.mark.parametrize(("name", "params"), MODELS)
def test_tables_are_rebuilt_when_the_weights_change(name: str, params: dict) -> None:
    model = _model(name, params)
    _worst_stream_vs_offline(model)  # builds the tables
    inner = getattr(model, "backbone", model)
    encoder = getattr(inner, "utterance_encoder", None) or inner.token_encoder
    with torch.no_grad():  # in place, as an optimiser step does
        inner.embedding.weight.mul_(1.5)
        encoder.backward_rnn.weight_ih_l0.add_(0.3)
        encoder.forward_rnn.bias_hh_l0.sub_(0.2)
    assert _worst_stream_vs_offline(model) < 1e-12
    inner.load_state_dict({k: v * 0.5 for k, v in inner.state_dict().items()})
    assert _worst_stream_vs_offline(model) < 1e-12


@pytest.mark.parametrize("module", [dami_module, rssn_module])
def test_a_vocabulary_too_large_for_a_table_streams_on_the_direct_path(
    module, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(module, "STREAM_TABLE_LIMIT", 10)
    model = _model("dami", TINY_DAMI) if module is dami_module else _model("rssn", TINY_RSSN)
    assert _worst_stream_vs_offline(model) < 1e-12
    assert _tables_of(model)._table is None


def test_training_mode_streams_without_tables() -> None:
    model = _model("rssn", {**TINY_RSSN, "dropout": 0.0}).train()
    _worst_stream_vs_offline(model.eval().train())
    assert _tables_of(model)._table is None


def test_projection_cache_rebuilds_only_on_change_and_is_not_copied() -> None:
    weight = torch.ones(3)
    cache: ProjectionCache[torch.Tensor] = ProjectionCache()
    builds = []

    def build() -> torch.Tensor:
        builds.append(1)
        return weight * 2

    first = cache.get([weight], build)
    assert cache.get([weight], build) is first and len(builds) == 1
    weight.add_(1.0)  # bumps the version counter
    assert float(cache.get([weight], build)[0]) == 4.0 and len(builds) == 2
    assert cache.get([weight.clone()], build) is not None and len(builds) == 3
    for copied in (copy.deepcopy(cache), pickle.loads(pickle.dumps(cache))):
        assert copied._table is None


@pytest.mark.parametrize(("name", "params"), [("dami", TINY_DAMI), ("rssn", TINY_RSSN)])
def test_kernel_warm_up_streams_every_length_and_changes_nothing(name: str, params: dict) -> None:
    model = _model(name, params)
    before = _worst_stream_vs_offline(model)
    truncation = model.truncation
    utterances = warm_up_utterances(truncation, ["tf", "pos", "sentiment_score"])
    assert [len(u.token_ids or []) for u in utterances] == list(range(1, truncation.max_tokens + 1))
    assert {u.role for u in utterances} == {Role.CUSTOMER, Role.AGENT}
    assert warm_stream_kernels(model, truncation, ["tf", "pos", "sentiment_score"]) == truncation.max_tokens
    assert _worst_stream_vs_offline(model) == before
