"""The real HTTP service: uvicorn on a free loopback port, talked to with httpx."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from serving_helpers import FIXTURE, LiveServer, TinyRun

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
    assert 0 <= health["model_steps"] <= health["utterances_scored"]
    info = client.get("/model").json()
    assert info["model"] == "tiny-causal" and info["causal"] is True and info["raw_text"] is True
    assert info["threshold"] == 0.5 and info["window"] == 6  # the model's slots (TRUNCATION)
    assert info["max_utterances"] == 1000  # the service's guard, not the slot count
    assert info["max_batch"] == 32 and info["batch_wait_ms"] == 0.0  # the defaults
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
        (
            {"role": "customer", "text": "hi", "body": "x"},
            422,
            "invalid request: body: Extra inputs are not permitted",
        ),
        (
            {"role": "customer", "text": "hi", "path": "x"},
            422,
            "invalid request: path: Extra inputs are not permitted",
        ),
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
    assert "Content-Type" not in r.json()["detail"]  # a JSON object was sent: no hint about the header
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
    # Past the model's 6 slots a causal model keeps scoring (docs/design/general.md D1).
    for i in range(8):
        r = _post(client, "full", {"role": "customer", "text": "快递呢"})
        assert r.status_code == 200 and r.json()["index"] == i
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


# ---- issue 13: the failures a probe found ---------------------------------------------------


def _random_cjk(n: int, seed: int = 0) -> str:
    """Random CJK ideographs: almost none form dictionary words, so jieba.posseg's HMM tagger
    runs over every character (about 4 ms each on the 2-core machine)."""
    import random

    rng = random.Random(seed)
    return "".join(chr(rng.randint(0x4E00, 0x9FA5)) for _ in range(n))


@pytest.fixture(scope="module")
def id_service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[httpx.Client, HandoffPredictor]]:
    """A token-id run trained with the tf feature only (vocabulary of 10 ids)."""
    import torch
    from serving_helpers import TinyCausalModel, make_loaded_run

    from mhch.models.registry import DataInfo

    torch.manual_seed(0)
    info = DataInfo(vocab_size=10, has_term_frequency=True)
    run = make_loaded_run(TinyCausalModel(10), None, info, tmp_path_factory.mktemp("ids"))
    predictor = HandoffPredictor(run, max_conversations=2)
    limits = ServiceLimits(max_body_bytes=20_000)
    with LiveServer(create_app(predictor, limits)) as server, httpx.Client(base_url=server.url) as client:
        yield client, predictor


def _ids(ids: list[Any], tf: list[Any] | None = None, **extra: Any) -> dict[str, Any]:
    features = {"tf": [0.5] * len(ids) if tf is None else tf}
    return {"role": "customer", "token_ids": ids, "features": features, **extra}


def test_failure1_slow_text_is_cut_off_and_health_never_waits(tiny_run: TinyRun) -> None:
    """2000 random CJK characters took 42 s inside the model lock, and /health waited as long."""
    import threading

    predictor = HandoffPredictor(tiny_run.run)
    predictor.warm_up()
    limits = ServiceLimits(max_text_chars=2000, max_prepare_seconds=0.5)
    with LiveServer(create_app(predictor, limits)) as server, httpx.Client(base_url=server.url) as client:
        results: dict[str, Any] = {}

        def slow() -> None:
            start = time.perf_counter()
            results["response"] = _post(client, "slow", {"role": "customer", "text": _random_cjk(2000)})
            results["seconds"] = time.perf_counter() - start

        worker = threading.Thread(target=slow)
        worker.start()
        time.sleep(0.1)
        start = time.perf_counter()
        assert client.get("/health", timeout=5).status_code == 200
        health_seconds = time.perf_counter() - start
        ok = _post(client, "other", {"role": "customer", "text": "在吗"})  # another conversation goes on
        worker.join(timeout=30)
        assert health_seconds < 0.4 and ok.status_code == 200
        r = results["response"]
        assert r.status_code == 413 and "took more than 0.5 s" in r.json()["detail"], r.text
        assert results["seconds"] < 2.0
        assert predictor.conversation_count() == 1  # "slow" was not created
        # The interrupted tokeniser left nothing broken: the same text scores as on a fresh predictor.
        fresh = HandoffPredictor(tiny_run.run)
        expected = fresh.add_utterance("fresh", "customer", text="快递呢").probability
        after = _post(client, "after", {"role": "customer", "text": "快递呢"}).json()
        assert after["transfer_probability"] == pytest.approx(expected, abs=1e-6)

        # /health does not wait for a model step in progress either.
        release = threading.Event()
        original = predictor.model.stream_step

        def blocked(*args: Any) -> Any:
            release.wait(10)
            return original(*args)

        predictor.model.stream_step = blocked  # type: ignore[method-assign]
        try:
            worker = threading.Thread(target=_post, args=(client, "held", {"role": "agent", "text": "好的"}))
            worker.start()
            time.sleep(0.2)
            assert client.get("/health", timeout=2).json()["status"] == "ok"
        finally:
            release.set()
            worker.join(timeout=10)
            del predictor.model.stream_step


def test_failure2_huge_features_are_refused_and_state_is_kept(
    id_service: tuple[httpx.Client, HandoffPredictor], monkeypatch: pytest.MonkeyPatch
) -> None:
    """tf 1e300 gave transfer_probability null as a 200, and poisoned the conversation."""
    client, predictor = id_service
    first = _post(client, "huge", _ids([1, 2]))
    assert first.status_code == 200
    for bad, message in (
        (_ids([3], tf=[1e300]), "'tf' must hold scaled term frequencies in [0, 1]"),
        (_ids([3], tf=[-0.1]), "in [0, 1]"),
        (_ids([3], tf=[True]), "finite numbers"),
    ):
        r = _post(client, "huge", bad)
        assert r.status_code == 422 and message in r.json()["detail"], r.text
    # A non-finite model output is a failed request; the conversation stays as it was.
    original = predictor.model.stream_step

    def nan_step(state: Any, batch: Any) -> Any:
        output, new_state = original(state, batch)
        output.handoff_probs.fill_(float("nan"))
        return output, new_state

    monkeypatch.setattr(predictor.model, "stream_step", nan_step)
    r = _post(client, "huge", _ids([3]))
    assert r.status_code == 422 and "non-finite output" in r.json()["detail"], r.text
    monkeypatch.undo()
    second = _post(client, "huge", _ids([3]))
    assert second.status_code == 200 and second.json()["index"] == 1
    reference = HandoffPredictor(predictor.run)
    reference.add_utterance("r", "customer", token_ids=[1, 2], features={"tf": [0.5, 0.5]})
    expected = reference.add_utterance("r", "customer", token_ids=[3], features={"tf": [0.5]})
    assert second.json()["transfer_probability"] == pytest.approx(expected.probability, abs=1e-6)


def test_failure3_features_not_trained_with_are_refused_on_every_endpoint(
    id_service: tuple[httpx.Client, HandoffPredictor],
) -> None:
    """Optional features on some utterances only made streaming and /score disagree, and a
    model trained without a feature used it."""
    client, _ = id_service
    extra = _ids([1, 2])
    extra["features"]["sentiment_score"] = 0.9
    for r in (_post(client, "feat", extra), client.post("/score", json={"utterances": [_ids([1]), extra]})):
        assert r.status_code == 422, r.text
        assert (
            "not trained with the feature(s) 'sentiment_score' (it was trained with: tf)"
            in r.json()["detail"]
        )
    missing = {"role": "agent", "token_ids": [1]}
    for r in (
        _post(client, "feat", missing),
        client.post("/score", json={"utterances": [_ids([1]), missing]}),
    ):
        assert r.status_code == 422 and "missing: tf" in r.json()["detail"], r.text
    dialogue = [_ids([1, 2]), _ids([4], tf=[0.2]), _ids([5, 6, 7], tf=[1.0, 0.0, 0.3])]
    streamed = [_post(client, "feat-ok", u).json()["transfer_probability"] for u in dialogue]
    scored = client.post("/score", json={"utterances": dialogue}).json()["decisions"]
    assert streamed == pytest.approx([d["transfer_probability"] for d in scored], abs=1e-6)


def test_failure4_streamed_bodies_are_capped_as_they_arrive(
    id_service: tuple[httpx.Client, HandoffPredictor],
) -> None:
    """Chunked bodies (no Content-Length) were read and parsed whole before the 413."""
    import asyncio

    client, predictor = id_service
    padded = json.dumps(_ids([1])).encode() + b" " * 30_000  # valid JSON, over the 20 kB cap

    def chunks() -> Iterator[bytes]:
        for i in range(0, len(padded), 1000):
            yield padded[i : i + 1000]

    r = client.post(
        "/conversations/chunked/utterances", content=chunks(), headers={"content-type": "application/json"}
    )
    assert r.status_code == 413 and "the limit is 20000" in r.json()["detail"], r.text
    # At the ASGI level: the app stops reading at the cap, it does not drain the stream.
    app = create_app(predictor, ServiceLimits(max_body_bytes=20_000))
    taken = 0
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        nonlocal taken
        taken += 1
        return {"type": "http.request", "body": b" " * 1000, "more_body": taken < 10_000}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    scope = {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
        "scheme": "http", "path": "/score", "raw_path": b"/score", "query_string": b"",
        "root_path": "", "headers": [(b"content-type", b"application/json")],
        "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 2),
    }  # fmt: skip
    asyncio.run(app(scope, receive, send))
    assert sent[0]["status"] == 413 and taken <= 21


def test_failure5_booleans_are_not_token_ids(id_service: tuple[httpx.Client, HandoffPredictor]) -> None:
    client, predictor = id_service
    for ids, position in (([True], 0), ([1, False], 1), ([1.0], 0), (["1"], 0)):
        r = _post(client, "bools", _ids(ids))
        assert r.status_code == 422 and f"token_ids.{position}" in r.json()["detail"], r.text
    r = client.post("/score", json={"utterances": [_ids([True])]})
    assert r.status_code == 422 and "valid integer" in r.json()["detail"]
    from mhch.serving.errors import InvalidUtteranceError

    with pytest.raises(InvalidUtteranceError, match="token ids must be integers, got True"):
        predictor.add_utterance("bools", "customer", token_ids=[True], features={"tf": [0.5]})


@pytest.mark.parametrize(
    ("body", "message"),
    [
        (b'{"role": "customer", "text": "\xff\xfe"}', "not valid UTF-8"),
        (
            b'{"role": "customer", "text": "hi", "features": ' + b"[" * 5000 + b"]" * 5000 + b"}",
            "nests deeper than 32",
        ),
        (b"[" * 100_000, "the limit is 20000"),
        (b'{"role": "customer", "text": "hi"', "body: not valid JSON at character 33"),
        (b"", "Field required"),
    ],
    ids=["invalid-utf8", "deeply-nested", "over-cap", "truncated-json", "empty"],
)
def test_failure6_unparseable_bodies_get_422_with_a_message(
    service: tuple[httpx.Client, HandoffPredictor], body: bytes, message: str
) -> None:
    client, _ = service
    for path in ("/conversations/parse/utterances", "/score"):
        r = client.post(path, content=body, headers={"content-type": "application/json"})
        assert r.status_code in (413, 422) and message in r.json()["detail"], (path, r.status_code, r.text)
        assert (r.status_code == 413) == ("limit" in message)


def test_a_json_body_sent_without_its_content_type_says_which_header(
    service: tuple[httpx.Client, HandoffPredictor],
) -> None:
    client, _ = service
    r = client.post(
        "/score", content=b'{"utterances": [{"role": "customer", "text": "hi"}]}'
    )  # as curl -d does
    assert r.status_code == 422 and "Content-Type: application/json" in r.json()["detail"], r.text


def test_failure11_dropped_conversations_say_what_happened(tiny_run: TinyRun) -> None:
    """An evicted conversation silently started again at index 0, and the 404 said 'never
    seen, or expired' even when it was evicted."""
    now = [0.0]
    predictor = HandoffPredictor(tiny_run.run, max_conversations=2, idle_seconds=100, clock=lambda: now[0])
    with LiveServer(create_app(predictor)) as server, httpx.Client(base_url=server.url) as client:
        for cid in ("a", "a", "b", "c"):  # c evicts a (2 utterances)
            assert _post(client, cid, {"role": "customer", "text": "在吗"}).status_code == 200
        r = client.get("/conversations/a")
        assert r.status_code == 404 and "evicted after 2 utterances" in r.json()["detail"], r.text
        assert "never seen" in client.get("/conversations/zzz").json()["detail"]
        # The client knew a had 2 utterances: the next one expects index 2 -> 409, nothing recorded.
        r = _post(client, "a", {"role": "customer", "text": "在吗", "expected_index": 2})
        assert (
            r.status_code == 409
            and "expects index 2" in r.json()["detail"]
            and "evicted" in r.json()["detail"]
        )
        assert client.get("/conversations/a").status_code == 404
        # Without expected_index it starts again, and says so.
        body = _post(client, "a", {"role": "customer", "text": "在吗"}).json()
        assert body["index"] == 0 and body["restarted"] == "evicted"
        assert "evicted after 2 utterances" in body["restart_detail"]
        assert _post(client, "a", {"role": "customer", "text": "在吗"}).json()["restarted"] is None
        now[0] = 200.0  # both live ones expire
        r = client.get("/conversations/a")
        assert r.status_code == 404 and "expired after 100 s without an utterance" in r.json()["detail"]
        assert _post(client, "a", {"role": "agent", "text": "好的"}).json()["restarted"] == "expired"
        # A deleted conversation is forgotten: no 'restarted' (the client asked for it).
        assert client.delete("/conversations/a").status_code == 200
        assert _post(client, "a", {"role": "agent", "text": "好的"}).json()["restarted"] is None
        # A server restart: the client's expected_index is the only witness.
        r = _post(client, "never", {"role": "customer", "text": "在吗", "expected_index": 5})
        assert r.status_code == 409 and "server restarted" in r.json()["detail"]


def test_a_line_of_a_dialogue_file_scores_as_it_stands(
    service: tuple[httpx.Client, HandoffPredictor], tiny_run: TinyRun
) -> None:
    """/score took only role and text, so a record of the user's own dialogue file (id, labels,
    satisfaction, the format marker) was a 422; its gold labels are ignored, its id echoed."""
    from mhch.data.readers.jsonl import dialogue_to_record
    from mhch.data.schema import Dialogue

    client, _ = service
    raw = tiny_run.raw_split.test[0]
    record = dialogue_to_record(Dialogue("chat-7", raw.utterances[:4], raw.satisfaction))
    assert record["utterances"][0]["label"] is not None  # the gold labels travel with it
    record["utterances"][0]["role"] = record["utterances"][0]["role"].capitalize()  # "Customer"
    r = client.post("/score", json=record)
    assert r.status_code == 200, r.text
    plain = client.post(
        "/score", json={"utterances": [{"role": u.role.value, "text": u.text} for u in raw.utterances[:4]]}
    )
    assert r.json() == {**plain.json(), "id": "chat-7"}
    assert r.json()["decisions"][0]["role"] == raw.utterances[0].role.value  # answered in lower case
    record["utterances"][0]["lable"] = "normal"  # a typo is still refused
    assert client.post("/score", json=record).status_code == 422
    # A record of the published RSSN schema is refused for its keys (docs/serving.md): predict
    # reads such files, the service takes mhch dialogues only.
    rssn = json.loads(FIXTURE.read_text(encoding="utf-8").splitlines()[0])
    refused = client.post("/score", json=rssn)
    assert refused.status_code == 422 and "session" in refused.text and "utterances" in refused.text


def test_a_409_says_how_to_get_back_in_step(service: tuple[httpx.Client, HandoffPredictor]) -> None:
    """The advice was 'send it without expected_index (or with 0) to start again', which is
    wrong for a conversation the service still holds."""
    client, _ = service
    client.delete("/conversations/step")
    assert _post(client, "step", {"role": "customer", "text": "hi", "expected_index": 0}).status_code == 200
    retried = _post(client, "step", {"role": "customer", "text": "hi", "expected_index": 0})
    assert retried.status_code == 409
    assert "already here (a retried request?)" in retried.json()["detail"]
    assert "continue at expected_index 1" in retried.json()["detail"]
    ahead = _post(client, "step", {"role": "customer", "text": "hi", "expected_index": 3})
    assert ahead.status_code == 409 and "send its utterances from index 1 on" in ahead.json()["detail"]
    gone = _post(client, "unknown-here", {"role": "customer", "text": "hi", "expected_index": 2})
    assert "from its first utterance (expected_index 0)" in gone.json()["detail"]
    client.delete("/conversations/step")
