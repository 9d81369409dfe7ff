"""The HTTP service around a :class:`HandoffPredictor` (FastAPI; run it with uvicorn).

Endpoints: POST /conversations/{id}/utterances, GET and DELETE /conversations/{id},
POST /score, GET /health, GET /model, and the OpenAPI schema at /openapi.json.
Errors are JSON ``{"detail": "..."}``: 422 malformed request (unparseable, invalid UTF-8,
nested too deeply, out-of-range values), input the model cannot take, or a non-finite model
output; 404 unknown conversation (saying whether it was evicted, expired or never seen); 409
conversation full or not at the client's ``expected_index``; 413 a size or time limit; 500 an
unexpected failure (the server keeps running). The limits are in :class:`ServiceLimits` and
docs/serving.md ("Limits and failure behaviour").

The body is read by :class:`_Guard` (plain ASGI, before FastAPI sees it), counting bytes as they
arrive, so a body without Content-Length (chunked) is cut off at the limit too. Model endpoints
are plain ``def`` functions run in FastAPI's threadpool, except the streaming one: it is
``async``, checks token ids on the event loop (text goes to a worker thread, under the time
budget) and awaits the predictor's model thread, which scores the utterances of concurrent
conversations in one step (mhch.serving.stepper), so no request holds a worker thread while it
waits for the model. ``/health`` is ``async`` and never touches the model lock, so it answers
even while every worker thread is busy.
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import FastAPI, Path, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from mhch.data.format_schema import LONG_TEXT_CHARS
from mhch.serving.decisions import UtteranceDecision
from mhch.serving.errors import (
    BudgetError,
    ConversationGoneError,
    ConversationLimitError,
    InvalidUtteranceError,
    ModelOutputError,
    NotServableError,
    UnknownConversationError,
)
from mhch.serving.predictor import HandoffPredictor
from mhch.serving.schemas import (
    CONVERSATION_ID_PATTERN,
    ConversationOut,
    DecisionOut,
    DeletedOut,
    ErrorOut,
    HealthOut,
    ScoreIn,
    ScoreOut,
    UtteranceDecisionOut,
    UtteranceIn,
)
from mhch.validation import error_location, error_message

log = logging.getLogger("mhch.serving")

ConversationId = Annotated[
    str, Path(pattern=CONVERSATION_ID_PATTERN, description="1-128 of A-Z a-z 0-9 _ . : -")
]


@dataclass(frozen=True)
class ServiceLimits:
    max_text_chars: int = LONG_TEXT_CHARS
    max_token_ids: int = 2000
    max_score_utterances: int = 500  # per POST /score
    max_body_bytes: int = 1_000_000  # counted as the body arrives, with or without Content-Length
    max_prepare_seconds: float = 2.0  # wall clock for tokenising/featurising one request's text
    max_json_depth: int = 32  # the request schemas nest 5 deep

    def __post_init__(self) -> None:
        for name in ("max_text_chars", "max_token_ids", "max_score_utterances", "max_body_bytes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if not 0 < self.max_prepare_seconds <= 600:
            raise ValueError(f"max_prepare_seconds must be in (0, 600], got {self.max_prepare_seconds}")
        if self.max_json_depth < 5:
            raise ValueError(f"max_json_depth must be >= 5 (the schemas need it), got {self.max_json_depth}")

    def as_dict(self) -> dict[str, Any]:
        return dict(vars(self))


class RequestTooLarge(Exception):
    def __init__(self, detail: str) -> None:
        super().__init__(detail)
        self.detail = detail


_STATUS = {
    UnknownConversationError: 404,
    ConversationLimitError: 409,
    ConversationGoneError: 409,
    InvalidUtteranceError: 422,
    NotServableError: 422,
    ModelOutputError: 422,
    BudgetError: 413,
}
# POST /conversations/{id}/utterances, the id as its route parameter's pattern allows it
_STREAM_PATH = re.compile(f"^/conversations/({CONVERSATION_ID_PATTERN.strip('^$')})/utterances$")
FastHandler = Callable[[dict[str, Any], bytes, Any], Awaitable[bool]]
_PARSE_FAILED = "There was an error parsing the body"  # FastAPI's 400 text for an unreadable body


def _json_content(scope: dict[str, Any]) -> bool:
    """The request says its body is plain JSON (what the fast path takes)."""
    for name, value in scope.get("headers", ()):
        if name == b"content-type":
            return value.split(b";", 1)[0].strip().lower() == b"application/json"
    return False


def _json_depth(text: str, limit: int) -> int:
    """Nesting depth of a JSON text, counting brackets outside strings; stops past ``limit``."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > limit:
                    return deepest
        elif ch in "]}":
            depth -= 1
    return deepest


def _json_answer(status: int, detail: str) -> tuple[dict[str, Any], dict[str, Any]]:
    body = json.dumps({"detail": detail}).encode()
    start = {
        "type": "http.response.start",
        "status": status,
        "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())],
    }
    return start, {"type": "http.response.body", "body": body}


class _Guard:
    """Plain ASGI middleware in front of the app: reads the request body itself, counting bytes
    as they arrive, and answers 413 at ``max_body_bytes`` (a Content-Length over the limit is
    refused before reading anything); answers 422 for a body that is not UTF-8 or nests deeper
    than ``max_json_depth``; then replays the body to the app. It also turns any unexpected
    failure into a JSON 500 (an exception handler on Exception would re-raise after answering,
    and the server would drop the keep-alive connection)."""

    def __init__(self, app: Any, limits: ServiceLimits, fast: FastHandler | None = None) -> None:
        self.app = app
        self.limits = limits
        self.fast = fast

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def send_tracked(message: dict[str, Any]) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        async def answer(status: int, detail: str) -> None:
            for message in _json_answer(status, detail):
                await send_tracked(message)

        refusal = await self._read_body(scope, receive)
        if isinstance(refusal, tuple):
            await answer(*refusal)
            return
        body = refusal
        try:
            if self.fast is not None and await self.fast(scope, body, send_tracked):
                return
        except Exception as err:
            log.exception("request failed")
            if not started:
                await answer(500, f"internal error: {type(err).__name__}: {err}")
            return
        replayed = False

        async def replay() -> dict[str, Any]:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()  # after the body: wait for the disconnect, as the server would

        try:
            await self.app(scope, replay, send_tracked)
        except Exception as err:
            log.exception("request failed")
            if not started:
                await answer(500, f"internal error: {type(err).__name__}: {err}")

    async def _read_body(self, scope: dict[str, Any], receive: Any) -> bytes | tuple[int, str]:
        cap = self.limits.max_body_bytes
        for name, value in scope.get("headers", ()):
            if name == b"content-length" and value.isdigit() and int(value) > cap:
                return 413, f"request body of {int(value)} bytes; the limit is {cap}"
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return b"".join(chunks)
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > cap:
                return 413, f"request body of more than {cap} bytes; the limit is {cap}"
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        if not body:
            return body
        try:
            text = body.decode("utf-8")
        except UnicodeDecodeError as err:
            return 422, f"invalid request: the body is not valid UTF-8 (byte {err.start}: {err.reason})"
        depth = _json_depth(text, self.limits.max_json_depth)
        if depth > self.limits.max_json_depth:
            return 422, (
                f"invalid request: the body nests deeper than {self.limits.max_json_depth} levels "
                "(the request schemas need 5)"
            )
        return body


_ERRORS: dict[int | str, dict[str, Any]] = {code: {"model": ErrorOut} for code in (404, 409, 413, 422, 500)}


def _decision(d: UtteranceDecision) -> DecisionOut:
    return DecisionOut(**d.to_dict())


def _validation_message(err: RequestValidationError) -> str:
    parts = []
    for e in err.errors():
        where = e.get("loc", ())
        if e.get("type") == "json_invalid":  # FastAPI puts the character offset in the location
            offset = next((x for x in where if isinstance(x, int)), None)
            at = f" at character {offset}" if offset is not None else ""
            reason = (e.get("ctx") or {}).get("error")
            parts.append(f"body: not valid JSON{at}" + (f" ({reason})" if reason else ""))
            continue
        loc = error_location({"loc": where[1:] if where and where[0] in ("body", "path") else where})
        message = f"{loc or 'body'}: {error_message(e)}"
        if not loc and isinstance(e.get("input"), str | bytes):  # a JSON body sent as form or text
            message += " (send the JSON with the header Content-Type: application/json)"
        parts.append(message)
    return "invalid request: " + "; ".join(parts)


def create_app(
    predictor: HandoffPredictor, limits: ServiceLimits | None = None, fast_path: bool = True
) -> FastAPI:
    """The service; ``fast_path`` False sends every request through FastAPI (the tests compare)."""
    limits = limits or ServiceLimits()
    app = FastAPI(
        title="mhch handoff service",
        description="Machine-human chatting handoff: per-utterance transfer decisions for live chats.",
        version="1",
    )

    def check_size(utterance: UtteranceIn, where: str = "") -> None:
        if utterance.text is not None and len(utterance.text) > limits.max_text_chars:
            raise RequestTooLarge(
                f"{where}text has {len(utterance.text)} characters; the limit is {limits.max_text_chars}"
            )
        if utterance.token_ids is not None and len(utterance.token_ids) > limits.max_token_ids:
            raise RequestTooLarge(
                f"{where}token_ids has {len(utterance.token_ids)} ids; the limit is {limits.max_token_ids}"
            )

    @app.exception_handler(RequestValidationError)
    async def on_validation(_: Request, err: RequestValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": _validation_message(err)})

    @app.exception_handler(RequestTooLarge)
    async def on_too_large(_: Request, err: RequestTooLarge) -> JSONResponse:
        return JSONResponse(status_code=413, content={"detail": err.detail})

    @app.exception_handler(StarletteHTTPException)
    async def on_http(_: Request, err: StarletteHTTPException) -> JSONResponse:
        if err.status_code == 400 and err.detail == _PARSE_FAILED:  # the docs promise 422 with a message
            return JSONResponse(
                status_code=422, content={"detail": "invalid request: the body is not valid JSON"}
            )
        return JSONResponse(status_code=err.status_code, content={"detail": str(err.detail)})

    for error_class, status in _STATUS.items():

        async def on_predictor_error(_: Request, err: Exception, status: int = status) -> JSONResponse:
            return JSONResponse(status_code=status, content={"detail": str(err)})

        app.add_exception_handler(error_class, on_predictor_error)

    async def stream(conversation_id: str, body: UtteranceIn) -> UtteranceDecisionOut:
        """POST /conversations/{id}/utterances, for the FastAPI route and the fast path alike."""
        check_size(body)
        if body.text is None:  # token ids: checking them is bounded by max_token_ids, on the loop
            utterance = predictor.make_utterance(body.role, token_ids=body.token_ids, features=body.features)
        else:  # tokenising text can be slow: a worker thread, under the time budget
            utterance = await run_in_threadpool(
                predictor.prepare,
                body.role,
                body.text,
                body.token_ids,
                body.features,
                limits.max_prepare_seconds,
            )
        # Queued for the model thread, which scores concurrent conversations together; awaiting
        # its future keeps the event loop free meanwhile.
        decision = await asyncio.wrap_future(
            predictor.submit(conversation_id, utterance, body.expected_index)
        )
        return UtteranceDecisionOut(
            conversation_id=conversation_id,
            restarted=decision.restarted,
            restart_detail=decision.restart_detail,
            **decision.to_dict(),
        )

    async def fast_stream(scope: dict[str, Any], body: bytes, send: Any) -> bool:
        """The streaming endpoint without FastAPI's per-request machinery (about 0.4 ms of CPU
        per request, docs/serving.md "HTTP load"), for well-formed requests only:
        anything that does not parse and validate as an UtteranceIn, or is not plain JSON, is
        left to the FastAPI route (False), which gives the same answer to what this takes and
        the documented error to the rest (tests/serving/test_app.py compares the two)."""
        if scope["method"] != "POST":
            return False
        match = _STREAM_PATH.match(scope["path"])
        if match is None or scope.get("query_string") or not _json_content(scope):
            return False
        try:
            request = UtteranceIn.model_validate_json(body)
        except ValueError:  # pydantic's ValidationError: FastAPI words the 422
            return False
        status, payload = 200, b""
        try:
            payload = (await stream(match.group(1), request)).model_dump_json().encode()
        except RequestTooLarge as err:
            status, payload = 413, json.dumps({"detail": err.detail}).encode()
        except tuple(_STATUS) as err:
            status, payload = _STATUS[type(err)], json.dumps({"detail": str(err)}).encode()
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(payload)).encode())]
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": payload})
        return True

    @app.post(
        "/conversations/{conversation_id}/utterances",
        response_model=UtteranceDecisionOut,
        responses=_ERRORS,
        summary="Add the next utterance of a conversation and get the handoff decision for it",
    )
    async def add_utterance(body: UtteranceIn, conversation_id: ConversationId) -> UtteranceDecisionOut:
        return await stream(conversation_id, body)

    @app.get("/conversations/{conversation_id}", response_model=ConversationOut, responses=_ERRORS)
    def get_conversation(conversation_id: ConversationId) -> ConversationOut:
        snapshot = predictor.get(conversation_id)
        return ConversationOut(
            conversation_id=conversation_id,
            utterances=len(snapshot.decisions),
            idle_seconds=snapshot.idle_seconds,
            decisions=[_decision(d) for d in snapshot.decisions],
        )

    @app.delete("/conversations/{conversation_id}", response_model=DeletedOut, responses=_ERRORS)
    def delete_conversation(conversation_id: ConversationId) -> DeletedOut:
        predictor.delete(conversation_id)
        return DeletedOut(conversation_id=conversation_id, deleted=True)

    @app.post("/score", response_model=ScoreOut, responses=_ERRORS, summary="Score a whole dialogue at once")
    def score(body: ScoreIn) -> ScoreOut:
        if len(body.utterances) > limits.max_score_utterances:
            raise RequestTooLarge(
                f"{len(body.utterances)} utterances; the limit is {limits.max_score_utterances} per request"
            )
        for i, utterance in enumerate(body.utterances):
            check_size(utterance, f"utterances.{i}: ")
        decisions = predictor.score_dialogue(
            [u.model_dump(exclude={"expected_index", "label", "sentiment"}) for u in body.utterances],
            budget_seconds=limits.max_prepare_seconds,
        )
        return ScoreOut(id=body.id, decisions=[_decision(d) for d in decisions])

    @app.get("/health", response_model=HealthOut)
    async def health() -> HealthOut:  # async: on the event loop, never queued behind model work
        stats = predictor.stats
        return HealthOut(
            status="ok",
            conversations=predictor.conversation_count(),
            max_conversations=predictor.max_conversations,
            evicted=stats.evicted,
            expired=stats.expired,
            utterances_scored=stats.utterances,
            model_steps=predictor.model_steps,
        )

    @app.get("/model")
    def model_info() -> dict[str, Any]:
        run = predictor.run
        return {
            **predictor.describe(),
            "run_dir": str(run.run_dir),
            "meta": run.meta,
            "limits": limits.as_dict(),
        }

    app.add_middleware(_Guard, limits=limits, fast=fast_stream if fast_path else None)
    return app
