"""forward_encoded: a model's forward from its utterance encodings (MHCHModel.encode_utterances)
equals its forward, so a window past the slot count re-encodes no utterance."""

from __future__ import annotations

import random
from typing import Any

import pytest
import torch

from mhch.catalog import DataInfo, build_model
from mhch.data.batching import collate
from mhch.data.schema import Dialogue, Role, Utterance
from mhch.serving.batch import encode_each

VOCAB = 30
INFO = DataInfo(vocab_size=VOCAB, has_term_frequency=True, has_pos=True, has_sentiment_score=True)
DAMI = {"embedding_dim": 8, "rnn_dim": 8, "dense_dim": 8}
RSSN = {"embedding_dim": 8, "rnn_dim": 8, "dense_dim": 8, "attention_size": 8, "heads": 2, "ff_dim": 8}
MODELS = [
    ("dami", DAMI),
    ("dami", {**DAMI, "mode": "faithful"}),
    ("rssn", RSSN),
    ("rssn", {**RSSN, "mode": "causal"}),
    ("rssn-cem-backbone", RSSN),
    ("cem-rssn-full", {"backbone": {**RSSN, "mode": "causal"}, "us_length": "slots"}),
    ("cem-dami-c", {"backbone": DAMI}),
]
IDS = ["dami", "dami-faithful", "rssn", "rssn-causal", "rssn-cem-head", "cem-rssn-full", "cem-dami-c"]


def dialogues() -> list[Dialogue]:
    rng = random.Random(3)
    out = []
    for d, length in enumerate((5, 2, 7)):
        utterances = []
        for t in range(length):
            tokens = [rng.randint(1, VOCAB - 1) for _ in range(rng.randint(0 if t == 1 else 1, 7))]
            utterances.append(
                Utterance(
                    role=Role.CUSTOMER if (t + d) % 2 == 0 else Role.AGENT,
                    token_ids=tokens,
                    features={
                        "tf": [rng.random() for _ in tokens],
                        "pos": [rng.randint(0, 10) for _ in tokens],
                        "sentiment_score": rng.random(),
                    },
                )
            )
        out.append(Dialogue(f"d{d}", utterances))
    return out


def tiny(name: str, params: dict[str, Any]) -> Any:
    torch.manual_seed(0)
    model, _ = build_model(name, params, INFO)
    return model.double().eval()


@pytest.mark.parametrize(("name", "params"), MODELS, ids=IDS)
def test_forward_from_encodings_equals_forward(name: str, params: dict[str, Any]) -> None:
    model = tiny(name, params)
    data = dialogues()
    batch = collate(data, model.truncation)
    with torch.no_grad():
        want = model(batch)
        same = model.forward_encoded(model.encode_utterances(batch), batch)
        # a dialogue's utterances encoded in another batch, as offline windows reuse them
        batched = torch.cat([encode_each(model, d.utterances, model.truncation) for d in data])
        reused = model.forward_encoded(batched, batch)
        # one utterance at a time (the single-row stream kernels), as the live window step
        alone = torch.cat([encode_each(model, [u], model.truncation) for d in data for u in d.utterances])
        live = model.forward_encoded(alone, batch)
    for got in (same, reused, live):
        torch.testing.assert_close(got.handoff_probs, want.handoff_probs, rtol=0, atol=1e-12)
        for key, value in want.extras.items():
            torch.testing.assert_close(got.extras[key], value, rtol=0, atol=1e-12)
        if want.satisfaction_probs is not None:
            torch.testing.assert_close(got.satisfaction_probs, want.satisfaction_probs, rtol=0, atol=1e-12)


def test_wrong_encodings_are_refused_with_the_shape_expected() -> None:
    model = tiny("dami", DAMI)
    batch = collate(dialogues(), model.truncation)
    encoded = model.encode_utterances(batch)
    with pytest.raises(ValueError, match=r"DAMI.forward_encoded: encoded must be \[14, 33\]"):
        model.forward_encoded(encoded[:-1], batch)


def test_a_model_without_the_split_says_so() -> None:
    model = tiny("hrn", {})
    batch = collate(dialogues(), model.truncation)
    assert model.encode_utterances(batch) is None
    assert encode_each(model, dialogues()[0].utterances, model.truncation) is None
    with pytest.raises(NotImplementedError, match="no utterance encodings"):
        model.forward_encoded(torch.zeros(14, 4), batch)


@pytest.mark.parametrize(
    ("name", "params", "holds"),
    [
        ("dami", DAMI, True),
        ("rssn", {**RSSN, "mode": "causal"}, True),
        ("cem-dami-c", {"backbone": DAMI}, True),
        ("cem-rssn-full", {"backbone": {**RSSN, "mode": "causal"}, "us_length": "slots"}, False),
    ],
    ids=["dami", "rssn-causal", "cem-dami-c", "cem-rssn-full-utterance-head"],
)
def test_a_stream_state_holds_the_encodings_of_what_it_has_seen(
    name: str, params: dict[str, Any], holds: bool
) -> None:
    model = tiny(name, params)
    utterances = dialogues()[2].utterances
    state = model.init_stream()
    with torch.no_grad():
        for u in utterances:
            _, state = model.stream_step(state, collate([Dialogue("s", [u])], model.truncation))
        kept = model.stream_encodings(state)
        want = encode_each(model, utterances, model.truncation)
    if not holds:  # CEM's utterance head: the state keeps vectors after it, not the encodings
        assert kept is None
        return
    assert kept is not None and want is not None
    torch.testing.assert_close(kept, want, rtol=0, atol=1e-12)
