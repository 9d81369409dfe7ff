"""Long dialogues (docs/design/general.md D1): a causal model scores every utterance of a
dialogue of any length, past its slot count N on a sliding window of the last N utterances,
and the live predictor gives the offline decisions; a model that is not causal keeps the
original's cut and says so, with counts."""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Any

import pytest
import torch
from serving_helpers import make_loaded_run

from mhch.catalog import DataInfo, build_model
from mhch.data.batching import collate
from mhch.data.schema import Dialogue, Handoff, Role, Utterance
from mhch.models.base import MHCHModel
from mhch.serving.batch import predict_dialogues, predict_file, unscored_reason, window_size
from mhch.serving.errors import NotServableError
from mhch.serving.predictor import HandoffPredictor
from mhch.training.config import RunConfig

VOCAB = 40
LENGTH = 200
TINY_DAMI = {"embedding_dim": 8, "rnn_dim": 8, "dense_dim": 8}
TINY_RSSN = {"embedding_dim": 8, "rnn_dim": 8, "dense_dim": 8, "attention_size": 8, "heads": 2, "ff_dim": 8}
INFO = DataInfo(vocab_size=VOCAB, has_term_frequency=True, has_pos=True, has_sentiment_score=True)


def long_dialogue(length: int = LENGTH, seed: int = 0, name: str = "long") -> Dialogue:
    rng = random.Random(seed)
    utterances = []
    for t in range(length):
        tokens = [rng.randint(1, VOCAB - 1) for _ in range(rng.randint(1, 6))]
        utterances.append(
            Utterance(
                role=Role.CUSTOMER if t % 2 == 0 else Role.AGENT,
                token_ids=tokens,
                label=Handoff.TRANSFERABLE if rng.random() < 0.2 else Handoff.NORMAL,
                features={
                    "tf": [round(rng.random(), 4) for _ in tokens],
                    "pos": [rng.randint(0, 10) for _ in tokens],
                    "sentiment_score": round(rng.random(), 4),
                },
            )
        )
    return Dialogue(name, utterances)


@pytest.fixture(autouse=True)
def _one_thread() -> Any:
    """Small forwards: more threads only wait on each other on a shared machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def tiny(name: str, params: dict[str, Any]) -> MHCHModel:
    torch.manual_seed(0)
    model, _ = build_model(name, params, INFO)
    return model.eval()


CAUSAL = [
    ("dami", TINY_DAMI),
    ("rssn", {**TINY_RSSN, "mode": "causal"}),
    ("cem-rssn-full", {"backbone": {**TINY_RSSN, "mode": "causal"}, "us_length": "slots"}),
    ("cem-dami-c", {"backbone": TINY_DAMI}),
]


@pytest.mark.parametrize(("name", "params"), CAUSAL, ids=[c[0] for c in CAUSAL])
def test_streaming_equals_offline_on_a_200_utterance_dialogue(
    name: str, params: dict[str, Any], tmp_path: Path
) -> None:
    model = tiny(name, params)
    assert model.is_causal
    n = model.truncation.max_utterances
    assert n is not None and n < LENGTH
    dialogue = long_dialogue()
    short = long_dialogue(n - 3, seed=1, name="short")  # batched with the long one: no window
    offline, offline_short = predict_dialogues(model, [dialogue, short], model.truncation, 0.5, batch_size=16)
    assert [d.index for d in offline] == list(range(LENGTH))  # every utterance scored
    assert [d.index for d in offline_short] == list(range(len(short)))

    # The rule itself: utterance t > N is the output at the last position of t-N+1..t alone.
    with torch.no_grad():
        for t in (n, n + 1, LENGTH - 1):  # 0-based: utterances N+1, N+2 and the last
            window = Dialogue("w", dialogue.utterances[t - n + 1 : t + 1])
            alone = model(collate([window], model.truncation)).transfer_probability[0, n - 1]
            assert offline[t].probability == pytest.approx(float(alone), abs=1e-6)
        # Up to N, the dialogue is scored as before (one forward over its first N utterances).
        head = model(collate([dialogue], model.truncation)).transfer_probability[0]
    assert [d.probability for d in offline[:n]] == pytest.approx(head.tolist(), abs=1e-6)

    run = make_loaded_run(
        model,
        None,
        INFO,
        tmp_path,
        config=RunConfig(model=name, data="x", text={}),
        truncation=model.truncation,
    )
    predictor = HandoffPredictor(run)
    assert predictor.window == n and predictor.max_utterances >= LENGTH
    required = predictor.describe()["required_features"]
    encoded_rows: list[int] = []  # utterances encoded per windowed step
    encode = model.encode_utterances

    def counting(batch: Any) -> Any:
        encoded_rows.append(int(batch.mask.sum()))
        return encode(batch)

    model.encode_utterances = counting  # type: ignore[method-assign]
    for u, want in zip(dialogue.utterances, offline, strict=True):
        got = predictor.add_utterance("c", u.role, token_ids=u.token_ids,
                                      features={k: u.features[k] for k in required})  # fmt: skip
        assert got.index == want.index
        assert got.probability == pytest.approx(want.probability, abs=1e-5)
        assert got.transfer == want.transfer
        if want.user_state is not None:
            assert got.user_state == pytest.approx(want.user_state, abs=1e-5)
    assert len(predictor.get("c").decisions) == LENGTH
    held = predictor._conversations._conversations["c"]
    assert len(held.recent) == n  # past N: only the window is kept, with its encodings
    assert held.state.rows.shape[0] == n
    # every step past N encodes only its new utterance; the first takes the other N - 1 from the
    # stream state where that holds them (not with CEM-RSSN's utterance head), else encodes its window
    first = n if name.startswith("cem-rssn") else 1
    assert encoded_rows == [first] + [1] * (LENGTH - n - 1)


def test_a_faithful_model_keeps_the_cut_and_says_so(tmp_path: Path) -> None:
    model = tiny("dami", {**TINY_DAMI, "mode": "faithful"})
    n = model.truncation.max_utterances
    assert window_size(model, model.truncation) is None
    reason = unscored_reason(model, model.truncation)
    assert reason is not None and "mode 'faithful'" in reason and f"past utterance {n}" in reason
    dialogue = long_dialogue(n + 7)
    decisions = predict_dialogues(model, [dialogue], model.truncation, 0.5)[0]
    assert len(decisions) == n

    run = make_loaded_run(
        model,
        None,
        INFO,
        tmp_path,
        config=RunConfig(model="dami", data="x", text={}),
        truncation=model.truncation,
    )
    with pytest.raises(NotServableError, match="not causal"):
        HandoffPredictor(run)

    source = tmp_path / "in.jsonl"

    def record(d: Dialogue) -> dict[str, Any]:
        utterances = [
            {
                "role": u.role.value,
                "token_ids": u.token_ids,
                "label": u.label.name.lower(),
                "features": u.features,
            }
            for u in d.utterances
            if u.label is not None
        ]
        return {"mhch": 1, "id": d.id, "utterances": utterances}

    records = [record(d) for d in (dialogue, long_dialogue(5, seed=3, name="short"))]
    source.write_text("".join(json.dumps(r) + "\n" for r in records), encoding="utf-8")
    summary = predict_file(run, source, tmp_path / "out.jsonl")
    assert (summary.rows, summary.scored) == (n + 7 + 5, n + 5)
    assert (summary.beyond.dialogues, summary.beyond.utterances, summary.window) == (1, 7, None)
    assert summary.beyond.labelled == sum(u.label is not None for u in dialogue.utterances[n:])
    note = summary.note()
    assert note is not None and f"1 of 2 dialogues are longer than the model's {n}" in note
    rows = [json.loads(line) for line in (tmp_path / "out.jsonl").read_text(encoding="utf-8").splitlines()]
    past = [r for r in rows if not r["scored"]]
    assert [r["index"] for r in past] == list(range(n, n + 7))
    assert all(r["reason"] == reason and r["transfer_probability"] is None for r in past)
    assert all(r["reason"] is None for r in rows if r["scored"])


def test_the_service_answers_past_the_slot_count(tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    from mhch.serving.app import create_app

    model = tiny("dami", TINY_DAMI)
    n = model.truncation.max_utterances
    assert n == 30
    dialogue = long_dialogue(n + 10)
    expected = predict_dialogues(model, [dialogue], model.truncation, 0.5)[0]
    run = make_loaded_run(
        model,
        None,
        INFO,
        tmp_path,
        config=RunConfig(model="dami", data="x", text={}),
        truncation=model.truncation,
    )
    predictor = HandoffPredictor(run, max_utterances=n + 10)  # the service's guard, set low here
    with TestClient(create_app(predictor)) as client:
        assert client.get("/model").json()["window"] == n
        for u, want in zip(dialogue.utterances, expected, strict=True):
            body = {"role": u.role.value, "token_ids": u.token_ids, "features": u.features}
            r = client.post("/conversations/long/utterances", json=body)
            assert r.status_code == 200, r.text
            assert r.json()["index"] == want.index
            assert r.json()["transfer_probability"] == pytest.approx(want.probability, abs=1e-5)
        r = client.post("/conversations/long/utterances", json=body)
        assert r.status_code == 409 and f"--max-utterances {n + 10}" in r.json()["detail"]
        items = [
            {"role": u.role.value, "token_ids": u.token_ids, "features": u.features}
            for u in dialogue.utterances
        ]
        scored = client.post("/score", json={"utterances": items})
        assert scored.status_code == 200
        got = [d["transfer_probability"] for d in scored.json()["decisions"]]
        assert got == pytest.approx([d.probability for d in expected], abs=1e-6)


def test_windows_of_several_long_dialogues_reuse_each_ones_encodings() -> None:
    """Offline windows past N from kept encodings, dialogue after dialogue, with batches of
    windows spanning two dialogues: each equals the model run on its window alone."""
    model = tiny("dami", TINY_DAMI)
    n = model.truncation.max_utterances
    assert n is not None
    dialogues = [long_dialogue(n + 9, seed=s, name=f"d{s}") for s in (4, 5, 6)]
    decisions = predict_dialogues(model, dialogues, model.truncation, 0.5, batch_size=7)
    with torch.no_grad():
        for dialogue, got in zip(dialogues, decisions, strict=True):
            assert len(got) == len(dialogue)
            for t in (n, n + 4, len(dialogue) - 1):
                window = Dialogue("w", dialogue.utterances[t - n + 1 : t + 1])
                alone = model(collate([window], model.truncation)).transfer_probability[0, n - 1]
                assert got[t].probability == pytest.approx(float(alone), abs=1e-6)
