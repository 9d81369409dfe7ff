"""The real HTTP service: uvicorn on a free loopback port, talked to with httpx."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from serving_helpers import LiveServer, TinyRun

from mhch.serving.app import ServiceLimits, create_app
from mhch.serving.predictor import HandoffPredictor, predict_dialogues


@pytest.fixture(scope="module")
def service(tiny_run: TinyRun) -> Iterator[tuple[httpx.Client, HandoffPredictor]]:
    predictor = HandoffPredictor(tiny_run.run, max_conversations=3)
    limits = ServiceLimits(max_text_chars=50, max_score_utterances=4, max_body_bytes=20_000)
    with LiveServer(create_app(predictor, limits)) as server, httpx.Client(base_url=server.url) as client:
        yield client, predictor


def _post(client: httpx.Client, cid: str, body: dict[str, Any]) -> httpx.Response:
    return client.post(f"/conversations/{cid}/utterances", json=body)


def test_happy_path_matches_offline_predictions(
    service: tuple[httpx.Client, HandoffPredictor], tiny_run: TinyRun
) -> None:
    client, _ = service
    raw, prepared = tiny_run.raw_split.test[0], tiny_run.split.test[0]
    expected = predict_dialogues(tiny_run.run.model, [prepared], tiny_run.run.truncation, 0.5)[0]
    for i, u in enumerate(raw.utterances[: len(expected)]):
        r = _post(client, "happy-1", {"role": u.role.value, "text": u.text})
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["conversation_id"] == "happy-1" and body["index"] == i
        assert body["role"] == u.role.value
        assert body["transfer_probability"] == pytest.approx(expected[i].probability, abs=1e-6)
        assert body["transfer"] == (body["transfer_probability"] > 0.5)
        assert body["threshold"] == 0.5
        assert body["user_state"] == pytest.approx(expected[i].user_state, abs=1e-6)

    got = client.get("/conversations/happy-1").json()
    assert got["utterances"] == len(expected)
    assert [d["index"] for d in got["decisions"]] == list(range(len(expected)))

    scored = client.post(
        "/score", json={"utterances": [{"role": u.role.value, "text": u.text} for u in raw.utterances[:4]]}
    )
    assert scored.status_code == 200, scored.text
    probs = [d["transfer_probability"] for d in scored.json()["decisions"]]
    assert probs == pytest.approx([d.probability for d in expected[:4]], abs=1e-6)

    assert client.delete("/conversations/happy-1").json() == {"conversation_id": "happy-1", "deleted": True}
    assert client.get("/conversations/happy-1").status_code == 404
    assert client.delete("/conversations/happy-1").status_code == 404


def test_health_model_and_openapi(service: tuple[httpx.Client, HandoffPredictor]) -> None:
    client, _ = service
    health = client.get("/health").json()
    assert health["status"] == "ok" and health["max_conversations"] == 3
    info = client.get("/model").json()
    assert info["model"] == "tiny-causal" and info["causal"] is True and info["raw_text"] is True
    assert info["threshold"] == 0.5 and info["max_utterances"] == 6
    assert info["meta"]["note"] == "built by tests"
    schema = client.get("/openapi.json").json()
    assert {"/conversations/{conversation_id}/utterances", "/score", "/health", "/model"} <= set(
        schema["paths"]
    )


@pytest.mark.parametrize(
    ("body", "status", "message"),
    [
        ({"text": "hi"}, 422, "role: Field required"),
        ({"role": "robot", "text": "hi"}, 422, "role: Input should be 'customer' or 'agent'"),
        ({"role": "customer", "text": 5}, 422, "text: Input should be a valid string"),
        ({"role": "customer", "token_ids": "abc"}, 422, "token_ids: Input should be a valid list"),
        ({"role": "customer"}, 422, "give 'text' or 'token_ids'"),
        ({"role": "customer", "text": "hi", "colour": "red"}, 422, "colour: Extra inputs are not permitted"),
        ({"role": "customer", "token_ids": [3]}, 422, "trained on raw text"),
        ({"role": "customer", "text": "x" * 51}, 413, "text has 51 characters; the limit is 50"),
    ],
)
def test_bad_utterances_get_clear_4xx(
    service: tuple[httpx.Client, HandoffPredictor], body: dict[str, Any], status: int, message: str
) -> None:
    client, predictor = service
    before = predictor.conversation_count()
    r = _post(client, "bad-1", body)
    assert r.status_code == status
    assert message in r.json()["detail"]
    assert predictor.conversation_count() == before  # nothing was created


def test_other_bad_requests(service: tuple[httpx.Client, HandoffPredictor]) -> None:
    client, _ = service
    r = client.post(
        "/conversations/x/utterances", content=b"{not json", headers={"content-type": "application/json"}
    )
    assert r.status_code == 422 and "JSON" in r.json()["detail"]
    assert (
        client.post(
            f"/conversations/{'a' * 129}/utterances", json={"role": "agent", "text": "hi"}
        ).status_code
        == 422
    )
    assert client.get("/conversations/has%20space").status_code == 422
    many = {"utterances": [{"role": "customer", "text": "hi"}] * 5}
    r = client.post("/score", json=many)
    assert r.status_code == 413 and "5 utterances; the limit is 4" in r.json()["detail"]
    r = client.post("/score", json={"utterances": []})
    assert r.status_code == 422
    r = client.post("/score", json={"utterances": [{"role": "agent", "text": "ok"}, {"role": "x"}]})
    assert r.status_code == 422 and "utterances.1.role" in r.json()["detail"]
    r = _post(client, "big", {"role": "customer", "text": "x" * 30_000})
    assert r.status_code == 413 and "the limit is 20000" in r.json()["detail"]
    assert client.get("/nowhere").status_code == 404
    # A conversation takes at most the model's 6 utterances: the 7th is a conflict.
    for _ in range(6):
        assert _post(client, "full", {"role": "customer", "text": "快递呢"}).status_code == 200
    r = _post(client, "full", {"role": "customer", "text": "快递呢"})
    assert r.status_code == 409 and "already has 6 utterances" in r.json()["detail"]
    assert client.get("/health").status_code == 200


def test_model_failure_is_a_json_500_and_the_server_survives(
    service: tuple[httpx.Client, HandoffPredictor], monkeypatch: pytest.MonkeyPatch
) -> None:
    client, predictor = service

    def broken(*_: Any) -> Any:
        raise RuntimeError("simulated model failure")

    monkeypatch.setattr(predictor.model, "stream_step", broken)
    r = _post(client, "boom", {"role": "customer", "text": "hi"})
    assert r.status_code == 500
    assert r.json()["detail"] == "internal error: RuntimeError: simulated model failure"
    monkeypatch.undo()
    assert _post(client, "boom", {"role": "customer", "text": "hi"}).json()["index"] == 0


def test_conversation_state_stays_bounded(service: tuple[httpx.Client, HandoffPredictor]) -> None:
    client, predictor = service
    evicted_before = predictor.stats.evicted
    for i in range(8):
        assert _post(client, f"many-{i}", {"role": "customer", "text": "在吗"}).status_code == 200
    health = client.get("/health").json()
    assert health["conversations"] == 3
    assert health["evicted"] - evicted_before >= 5
    assert client.get("/conversations/many-0").status_code == 404  # least recently active: gone
    assert client.get("/conversations/many-7").status_code == 200


def test_idle_conversations_expire_over_http(tiny_run: TinyRun) -> None:
    predictor = HandoffPredictor(tiny_run.run, idle_seconds=0.3)
    with LiveServer(create_app(predictor)) as server, httpx.Client(base_url=server.url) as client:
        assert _post(client, "idle", {"role": "customer", "text": "在吗"}).status_code == 200
        assert client.get("/conversations/idle").status_code == 200
        time.sleep(0.5)
        assert client.get("/conversations/idle").status_code == 404
        assert client.get("/health").json()["expired"] == 1
