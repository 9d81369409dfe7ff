"""Batched model steps in the live predictor and the HTTP service: conversations scored
together give exactly what each gives alone on the offline path (within and past the slot
count), one conversation's utterances are never reordered or mixed up with another's, and a
failing utterance fails alone. The fast path of the streaming endpoint answers what the
FastAPI route answers."""

from __future__ import annotations

import asyncio
import dataclasses
import random
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import httpx
import pytest
import torch
from serving_helpers import LiveServer, make_loaded_run

from mhch.catalog import DataInfo, build_model
from mhch.data.schema import Dialogue, Role, Utterance
from mhch.models.base import MHCHModel
from mhch.serving.app import create_app
from mhch.serving.errors import ConversationGoneError, ModelOutputError
from mhch.serving.predictor import HandoffPredictor, StreamedDecision, predict_dialogues
from mhch.training.config import RunConfig

VOCAB = 40
SLOTS = 4  # small, so that conversations run past it and windowed rows get batched too
INFO = DataInfo(vocab_size=VOCAB, has_term_frequency=True, has_pos=True, has_sentiment_score=True)
TINY_DAMI = {"embedding_dim": 8, "rnn_dim": 8, "dense_dim": 8, "slots": SLOTS}
TINY_RSSN = {"embedding_dim": 8, "rnn_dim": 8, "dense_dim": 8, "attention_size": 8, "heads": 2, "ff_dim": 8}
MODELS = [
    ("dami", TINY_DAMI),
    ("rssn", {**TINY_RSSN, "mode": "causal", "slots": SLOTS}),
    ("cem-rssn-full", {"backbone": {**TINY_RSSN, "mode": "causal", "slots": SLOTS}, "us_length": "slots"}),
]


def dialogue(length: int, seed: int) -> Dialogue:
    rng = random.Random(seed)
    utterances = []
    for t in range(length):
        tokens = [rng.randint(1, VOCAB - 1) for _ in range(rng.randint(0 if t == 2 else 1, 6))]
        features = {
            "tf": [round(rng.random(), 4) for _ in tokens],
            "pos": [rng.randint(0, 10) for _ in tokens],
            "sentiment_score": round(rng.random(), 4),
        }
        role = Role.CUSTOMER if rng.random() < 0.6 else Role.AGENT
        utterances.append(Utterance(role=role, token_ids=tokens, features=features))
    return Dialogue(f"d{seed}", utterances)


def predictor_for(name: str, params: dict[str, Any], tmp_path: Path, **options: Any) -> HandoffPredictor:
    torch.manual_seed(0)
    model, _ = build_model(name, params, INFO)
    model.eval()
    config = RunConfig(model=name, data="x", text={})
    run = make_loaded_run(model, None, INFO, tmp_path, config=config, truncation=model.truncation)
    return HandoffPredictor(run, **options)


def offline(predictor: HandoffPredictor, dialogues: list[Dialogue]) -> list[list[Any]]:
    model: MHCHModel = predictor.model
    return predict_dialogues(model, dialogues, predictor.truncation, predictor.threshold)


@pytest.mark.parametrize(("name", "params"), MODELS, ids=[m[0] for m in MODELS])
def test_interleaved_conversations_get_their_offline_decisions(
    name: str, params: dict[str, Any], tmp_path: Path
) -> None:
    """Every utterance of six conversations is submitted at once: each step takes one
    utterance of each conversation still going, so batches mix first utterances, later
    ones and windowed ones (past the 4 slots)."""
    # the wait lets every submission below queue up before the first step
    predictor = predictor_for(name, params, tmp_path, max_batch=8, batch_wait_ms=50.0)
    dialogues = [dialogue(length, seed) for seed, length in enumerate((1, 3, 4, 5, 9, 12))]
    futures: dict[str, list[Future[StreamedDecision]]] = {d.id: [] for d in dialogues}
    for t in range(max(len(d) for d in dialogues)):
        for d in reversed(dialogues):  # not in conversation order either
            if t < len(d):
                futures[d.id].append(predictor.submit(d.id, d.utterances[t]))
    for d, expected in zip(dialogues, offline(predictor, dialogues), strict=True):
        got = [f.result(timeout=60) for f in futures[d.id]]
        assert [g.index for g in got] == list(range(len(d)))
        assert [g.role for g in got] == [u.role for u in d.utterances]
        for g, e in zip(got, expected, strict=True):
            assert g.probability == pytest.approx(e.probability, abs=1e-6)
            assert g.transfer == e.transfer
            if e.user_state is not None:
                assert g.user_state == pytest.approx(e.user_state, abs=1e-6)
        assert [x.index for x in predictor.get(d.id).decisions] == list(range(len(d)))
    assert predictor.mean_batch is not None and predictor.mean_batch > 2  # they were batched


def test_one_bad_utterance_fails_alone(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # a full batch of 4 steps at once; the wait makes the four below one step
    predictor = predictor_for("dami", TINY_DAMI, tmp_path, max_batch=4, batch_wait_ms=500.0)
    dialogues = [dialogue(3, seed) for seed in range(4)]
    for d in dialogues:
        predictor.submit(d.id, d.utterances[0]).result(timeout=60)
    expected = offline(predictor, [Dialogue(d.id, d.utterances[:2]) for d in dialogues])

    # One step: a stale expected_index, a non-finite output in one row, two good rows.
    original = predictor.model.stream_step_many

    def nan_in_row_2(states: Any, batch: Any) -> Any:
        output, new_states = original(states, batch)
        probs = output.handoff_probs.clone()  # an inference tensor: not changed in place here
        probs[2] = float("nan")
        return dataclasses.replace(output, handoff_probs=probs), new_states

    monkeypatch.setattr(predictor.model, "stream_step_many", nan_in_row_2)
    jobs = [
        predictor.submit(dialogues[0].id, dialogues[0].utterances[1], expected_index=5),
        predictor.submit(dialogues[1].id, dialogues[1].utterances[1]),
        predictor.submit(dialogues[2].id, dialogues[2].utterances[1]),
        predictor.submit(dialogues[3].id, dialogues[3].utterances[1]),
    ]
    with pytest.raises(ConversationGoneError, match="expects index 5"):
        jobs[0].result(timeout=60)
    with pytest.raises(ModelOutputError, match="non-finite"):  # row 2 of the step: the last job
        jobs[3].result(timeout=60)
    for d, job, e in zip(dialogues[1:3], jobs[1:3], expected[1:3], strict=True):
        assert job.result(timeout=60).probability == pytest.approx(e[1].probability, abs=1e-6)
        assert len(predictor.get(d.id).decisions) == 2
    assert len(predictor.get(dialogues[0].id).decisions) == 1  # the failed ones recorded nothing
    assert len(predictor.get(dialogues[3].id).decisions) == 1

    # A batched step that raises: every row is retried alone and still gets its decision.
    def broken(states: Any, batch: Any) -> Any:
        raise RuntimeError("simulated batch failure")

    monkeypatch.setattr(predictor.model, "stream_step_many", broken)
    ids = [dialogues[0].id, dialogues[1].id]
    retried = [predictor.submit(cid, dialogue(1, 99).utterances[0]) for cid in ids]
    assert [f.result(timeout=60).index for f in retried] == [1, 2]


def test_one_conversation_sent_concurrently_over_http_stays_in_order(tmp_path: Path) -> None:
    """Many clients at once, each streaming its own conversation over its own connection, on a
    real server: every answer is the offline decision at that index."""
    predictor = predictor_for("dami", TINY_DAMI, tmp_path, batch_wait_ms=5.0)
    dialogues = [dialogue(length, 10 + seed) for seed, length in enumerate((2, 5, 7, 8, 6, 3, 9, 4))]
    expected = {d.id: e for d, e in zip(dialogues, offline(predictor, dialogues), strict=True)}

    async def client(url: str, d: Dialogue) -> list[dict[str, Any]]:
        async with httpx.AsyncClient(base_url=url) as http:
            answers = []
            for u in d.utterances:
                body = {"role": u.role.value, "token_ids": u.token_ids, "features": u.features}
                r = await http.post(f"/conversations/{d.id}/utterances", json=body)
                assert r.status_code == 200, r.text
                answers.append(r.json())
            return answers

    async def everyone(url: str) -> list[list[dict[str, Any]]]:
        return await asyncio.gather(*(client(url, d) for d in dialogues))

    with LiveServer(create_app(predictor)) as server:
        results = asyncio.run(everyone(server.url))
    for d, answers in zip(dialogues, results, strict=True):
        assert [a["conversation_id"] for a in answers] == [d.id] * len(d)
        assert [a["index"] for a in answers] == list(range(len(d)))
        got = [a["transfer_probability"] for a in answers]
        assert got == pytest.approx([e.probability for e in expected[d.id]], abs=1e-6)
        assert [a["transfer"] for a in answers] == [e.transfer for e in expected[d.id]]
    assert predictor.mean_batch is not None and predictor.mean_batch > 1


ONE = {"tf": [0.2], "pos": [0], "sentiment_score": 0.9}
BODIES: list[Any] = [
    {"role": "customer", "token_ids": [1, 2], "features": {**ONE, "tf": [0.5, 0.1], "pos": [1, 2]}},
    {"role": "agent", "token_ids": [3], "features": ONE},
    {"role": "agent", "token_ids": [3], "features": ONE, "expected_index": 7},
    {"role": "customer", "token_ids": [VOCAB + 5], "features": ONE},
    {"role": "customer", "token_ids": [1], "features": {**ONE, "tf": [2.0]}},
    {"role": "customer", "token_ids": [1]},
    {"role": "customer", "token_ids": [True], "features": ONE},
    {"role": "boss", "token_ids": [1], "features": ONE},
    {"role": "customer", "text": "hello"},
    {"role": "customer", "token_ids": list(range(1, 30)) * 100},
    {"role": "customer"},
    {"role": "customer", "token_ids": [1], "extra": 1},
    [1, 2],
    "not json",
]  # fmt: skip


def test_the_fast_path_answers_what_the_fastapi_route_answers(tmp_path: Path) -> None:
    """The same requests, in the same order, to a service with and one without the fast
    path: the same status and body every time (fresh predictors of one model)."""
    answers: list[list[tuple[int, Any]]] = []
    for fast in (True, False):
        predictor = predictor_for("dami", TINY_DAMI, tmp_path, max_conversations=2)
        with (
            LiveServer(create_app(predictor, fast_path=fast)) as server,
            httpx.Client(base_url=server.url) as http,
        ):
            got = []
            for i, body in enumerate([*BODIES, *BODIES[:2], *BODIES[:2]]):
                cid = f"c{i % 3}"
                if body == "not json":
                    r = http.post(f"/conversations/{cid}/utterances", content=b"{not json",
                                  headers={"content-type": "application/json"})  # fmt: skip
                else:
                    r = http.post(f"/conversations/{cid}/utterances", json=body)
                got.append((r.status_code, r.json()))
            r = http.post("/conversations/bad id!/utterances", json=BODIES[0])
            got.append((r.status_code, r.json()))
            r = http.post("/conversations/c9/utterances", content=b"role=customer",
                          headers={"content-type": "application/x-www-form-urlencoded"})  # fmt: skip
            got.append((r.status_code, r.json()))
        answers.append(got)
    fast_answers, route_answers = answers
    assert [s for s, _ in fast_answers] == [s for s, _ in route_answers]
    for (status, a), (_, b) in zip(fast_answers, route_answers, strict=True):
        if status == 200:
            assert a.keys() == b.keys()
            assert a.pop("transfer_probability") == pytest.approx(b.pop("transfer_probability"), abs=1e-6)
        assert a == b
    assert {200, 409, 413, 422} <= {s for s, _ in fast_answers}


def test_a_failing_window_fails_only_its_row(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A conversation past the slots (scored on its window by the offline forward) whose
    forward fails, in one step with two conversations within the slots."""
    predictor = predictor_for("dami", TINY_DAMI, tmp_path, max_batch=3, batch_wait_ms=500.0)
    long, short_a, short_b = dialogue(SLOTS + 1, 1), dialogue(2, 2), dialogue(2, 3)
    for u in long.utterances[:SLOTS]:
        predictor.submit(long.id, u).result(timeout=60)
    expected = offline(predictor, [short_a, short_b])

    def broken(*args: Any) -> Any:
        raise RuntimeError("simulated window failure")

    monkeypatch.setattr(predictor.model, "forward", broken)
    monkeypatch.setattr(predictor.model, "forward_encoded", broken)  # the window's dialogue part
    jobs = [
        predictor.submit(long.id, long.utterances[SLOTS]),
        predictor.submit(short_a.id, short_a.utterances[0]),
        predictor.submit(short_b.id, short_b.utterances[0]),
    ]
    with pytest.raises(RuntimeError, match="simulated window failure"):
        jobs[0].result(timeout=60)
    assert jobs[1].result().probability == pytest.approx(expected[0][0].probability, abs=1e-6)
    assert jobs[2].result().probability == pytest.approx(expected[1][0].probability, abs=1e-6)
    assert len(predictor.get(long.id).decisions) == SLOTS
