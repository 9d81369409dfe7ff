"""Fuzzing the HTTP service with hypothesis (issue 13): arbitrary JSON and near-valid request
bodies never give a 5xx, no 200 answer holds a non-finite or missing number, and on valid
input streaming and /score give the same decisions. Bounded to about 20 s on 2 cores.

The app runs in process (Starlette's TestClient: about 3x faster than uvicorn on loopback
here), both for a raw-text run and for a token-id run trained with the tf feature."""

from __future__ import annotations

import itertools
import json
import math
import warnings
from collections.abc import Iterator
from typing import Any

import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from serving_helpers import TinyCausalModel, TinyRun, make_loaded_run

from mhch.models.registry import DataInfo
from mhch.serving.app import ServiceLimits, create_app
from mhch.serving.predictor import HandoffPredictor

with warnings.catch_warnings():  # starlette deprecates its httpx-based TestClient; it works, and is fast
    warnings.simplefilter("ignore", UserWarning)  # StarletteDeprecationWarning is a UserWarning
    from fastapi.testclient import TestClient

FUZZ = settings(
    max_examples=400,
    deadline=None,
    database=None,  # nothing written into the repository
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
_ids = itertools.count()

# Numbers a careless or hostile client sends: huge, tiny, negative, non-finite, booleans.
NUMBERS = st.one_of(
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, 1, 9, 10, -1, 0.5, 1.0, 1e308, -1e308, 1e-320, True, False]),
)
SCALARS = st.one_of(st.none(), st.booleans(), NUMBERS, st.text(max_size=20))
JSON = st.recursive(
    SCALARS,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)
TEXT = st.text(
    alphabet=st.sampled_from(list("你好在吗快递怎么还没到我要转人工亲的 ,.!?abcXYZ09\u0000\u3000")),
    max_size=30,
)


def _maybe(strategy: st.SearchStrategy[Any]) -> st.SearchStrategy[Any]:
    return st.one_of(st.just(None), strategy, JSON)


UTTERANCE = st.fixed_dictionaries(
    {},
    optional={
        "role": st.one_of(st.sampled_from(["customer", "agent"]), JSON),
        "text": _maybe(TEXT),
        "token_ids": _maybe(st.lists(NUMBERS, max_size=5)),
        "features": _maybe(
            st.dictionaries(
                st.sampled_from(["tf", "pos", "sentiment_score", "raw_length", "x"]),
                st.one_of(NUMBERS, st.lists(NUMBERS, max_size=5)),
                max_size=3,
            )
        ),
        "expected_index": _maybe(NUMBERS),
    },
)


# Near-valid bodies: right shape, some values extreme, so that many reach the model (one_of
# picks its branches about equally often: the repeated branch makes valid values likelier).
_ID = st.one_of(st.integers(0, 9), st.integers(0, 9), st.integers(0, 9), st.integers(0, 9), NUMBERS)
_TF = st.one_of(st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.floats(0.0, 1.0), NUMBERS)
NEAR_VALID = st.integers(min_value=0, max_value=6).flatmap(
    lambda n: st.fixed_dictionaries(
        {
            "role": st.sampled_from(["customer", "agent"]),
            "token_ids": st.lists(_ID, min_size=n, max_size=n),
            "features": st.fixed_dictionaries(
                {"tf": st.lists(_TF, min_size=n, max_size=n)},
                optional={"sentiment_score": NUMBERS, "pos": st.lists(NUMBERS, min_size=n, max_size=n)},
            ),
        },
        optional={"expected_index": st.integers(0, 8)},
    )
) | st.fixed_dictionaries(
    {"role": st.sampled_from(["customer", "agent"]), "text": TEXT | st.text(min_size=35, max_size=60)},
    optional={"features": JSON, "token_ids": st.lists(st.integers(0, 9), max_size=3)},
)
VALID_IDS_EXTREME_TF = st.integers(min_value=1, max_value=6).flatmap(
    lambda n: st.fixed_dictionaries(
        {
            "role": st.sampled_from(["customer", "agent"]),
            "token_ids": st.lists(st.integers(0, 9), min_size=n, max_size=n),
            "features": st.fixed_dictionaries({"tf": st.lists(_TF, min_size=n, max_size=n)}),
        }
    )
)
BODY = st.one_of(VALID_IDS_EXTREME_TF, NEAR_VALID, UTTERANCE, JSON)


@pytest.fixture(scope="module")
def clients(tiny_run: TinyRun, tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, TestClient]]:
    torch.manual_seed(0)
    info = DataInfo(vocab_size=10, has_term_frequency=True)
    ids_run = make_loaded_run(TinyCausalModel(10), None, info, tmp_path_factory.mktemp("fuzz-ids"))
    limits = ServiceLimits(max_text_chars=40, max_score_utterances=6, max_body_bytes=20_000)
    apps = {
        "text": create_app(HandoffPredictor(tiny_run.run, max_conversations=50), limits),
        "ids": create_app(HandoffPredictor(ids_run, max_conversations=50), limits),
    }
    with TestClient(apps["text"]) as text, TestClient(apps["ids"]) as ids:
        yield {"text": text, "ids": ids}


def _no_bad_numbers(value: Any, where: str = "") -> None:
    if isinstance(value, float):
        assert math.isfinite(value), f"non-finite number at {where}"
    elif isinstance(value, dict):
        for key, item in value.items():
            _no_bad_numbers(item, f"{where}.{key}")
    elif isinstance(value, list):
        for i, item in enumerate(value):
            _no_bad_numbers(item, f"{where}[{i}]")


def _refuse_constant(name: str) -> Any:
    raise AssertionError(f"{name} in a response body")


def _check(response: Any) -> None:
    assert response.status_code < 500, response.text
    event(f"HTTP {response.status_code}")  # --hypothesis-show-statistics: how many got through
    body = json.loads(response.content, parse_constant=_refuse_constant)
    if response.status_code != 200:
        assert isinstance(body.get("detail"), str) and body["detail"]
        return
    _no_bad_numbers(body)
    for decision in body.get("decisions", [body]):
        assert isinstance(decision["transfer_probability"], float)
        assert 0.0 <= decision["transfer_probability"] <= 1.0


def _post_raw(client: TestClient, path: str, payload: Any) -> Any:
    content = json.dumps(payload, allow_nan=True)  # NaN/Infinity tokens: Python's parser accepts them
    return client.post(path, content=content, headers={"content-type": "application/json"})


@FUZZ
@given(kind=st.sampled_from(["text", "ids"]), body=BODY)
def test_streaming_never_fails_with_5xx_or_non_finite_numbers(
    clients: dict[str, TestClient], kind: str, body: Any
) -> None:
    cid = f"fuzz-{next(_ids) % 20}"  # few ids, so conversations grow, fill up and evict
    _check(_post_raw(clients[kind], f"/conversations/{cid}/utterances", body))


@FUZZ
@given(
    kind=st.sampled_from(["text", "ids"]),
    body=st.one_of(st.fixed_dictionaries({"utterances": st.lists(BODY, max_size=7)}), JSON),
)
def test_score_never_fails_with_5xx_or_non_finite_numbers(
    clients: dict[str, TestClient], kind: str, body: Any
) -> None:
    _check(_post_raw(clients[kind], "/score", body))


VALID_ID_UTTERANCE = st.integers(min_value=0, max_value=6).flatmap(
    lambda n: st.fixed_dictionaries(
        {
            "role": st.sampled_from(["customer", "agent"]),
            "token_ids": st.lists(st.integers(min_value=0, max_value=9), min_size=n, max_size=n),
            "features": st.fixed_dictionaries(
                {"tf": st.lists(st.floats(min_value=0.0, max_value=1.0), min_size=n, max_size=n)}
            ),
        }
    )
)
VALID_TEXT_UTTERANCE = st.fixed_dictionaries({"role": st.sampled_from(["customer", "agent"]), "text": TEXT})


@settings(FUZZ, max_examples=60)
@given(
    kind=st.sampled_from(["text", "ids"]),
    data=st.data(),
)
def test_streaming_equals_score_on_valid_input(clients: dict[str, TestClient], kind: str, data: Any) -> None:
    utterance = VALID_TEXT_UTTERANCE if kind == "text" else VALID_ID_UTTERANCE
    dialogue = data.draw(st.lists(utterance, min_size=1, max_size=6))
    client = clients[kind]
    cid = f"equal-{next(_ids)}"
    streamed = []
    for i, u in enumerate(dialogue):
        r = client.post(f"/conversations/{cid}/utterances", json={**u, "expected_index": i})
        assert r.status_code == 200, r.text
        streamed.append(r.json())
    client.delete(f"/conversations/{cid}")
    r = client.post("/score", json={"utterances": dialogue})
    assert r.status_code == 200, r.text
    scored = r.json()["decisions"]
    assert [d["index"] for d in streamed] == [d["index"] for d in scored] == list(range(len(dialogue)))
    for s, b in zip(streamed, scored, strict=True):
        assert s["transfer_probability"] == pytest.approx(b["transfer_probability"], abs=1e-6)
        assert s["user_state"] == pytest.approx(b["user_state"], abs=1e-6)
        assert s["transfer"] == b["transfer"] or abs(s["transfer_probability"] - s["threshold"]) < 1e-6
