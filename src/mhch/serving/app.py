"""The HTTP service around a :class:`HandoffPredictor` (FastAPI; run it with uvicorn).

Endpoints: POST /conversations/{id}/utterances, GET and DELETE /conversations/{id},
POST /score, GET /health, GET /model, and the OpenAPI schema at /openapi.json.
Errors are JSON ``{"detail": "..."}``: 422 malformed request or input the model cannot
take, 404 unknown conversation, 409 conversation full, 413 a size limit, 500 a model
failure (the server keeps running). Endpoints are plain ``def`` functions, so FastAPI runs
them in its threadpool; the predictor's lock serialises model calls.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import FastAPI, Path, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from mhch.serving.decisions import UtteranceDecision
from mhch.serving.errors import (
    ConversationLimitError,
    InvalidUtteranceError,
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

log = logging.getLogger("mhch.serving")

ConversationId = Annotated[
    str, Path(pattern=CONVERSATION_ID_PATTERN, description="1-128 of A-Z a-z 0-9 _ . : -")
]


@dataclass(frozen=True)
class ServiceLimits:
    max_text_chars: int = 2000
    max_token_ids: int = 2000
    max_score_utterances: int = 500  # per POST /score
    max_body_bytes: int = 1_000_000

    def __post_init__(self) -> None:
        for name in ("max_text_chars", "max_token_ids", "max_score_utterances", "max_body_bytes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")


class RequestTooLarge(Exception):
    def __init__(self, detail: str) -> None:
        super().__init__(detail)
        self.detail = detail


_STATUS = {
    UnknownConversationError: 404,
    ConversationLimitError: 409,
    InvalidUtteranceError: 422,
    NotServableError: 422,
}
_ERRORS: dict[int | str, dict[str, Any]] = {code: {"model": ErrorOut} for code in (404, 409, 413, 422, 500)}


def _decision(d: UtteranceDecision) -> DecisionOut:
    return DecisionOut(**d.to_dict())


def _validation_message(err: RequestValidationError) -> str:
    parts = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e.get("loc", ()) if x not in ("body", "path"))
        parts.append(f"{loc or 'body'}: {e.get('msg', 'invalid')}")
    return "invalid request: " + "; ".join(parts)


def create_app(predictor: HandoffPredictor, limits: ServiceLimits | None = None) -> FastAPI:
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

    @app.middleware("http")
    async def guard(request: Request, call_next: Any) -> Any:
        """Refuse oversized bodies before reading them, and turn any unexpected failure into
        a JSON 500 answered here (an exception handler on Exception would re-raise after
        answering, and the server would drop the keep-alive connection)."""
        length = request.headers.get("content-length")
        if length is not None and length.isdigit() and int(length) > limits.max_body_bytes:
            return JSONResponse(
                status_code=413,
                content={"detail": f"request body of {length} bytes; the limit is {limits.max_body_bytes}"},
            )
        try:
            return await call_next(request)
        except Exception as err:
            log.exception("request failed")
            return JSONResponse(
                status_code=500, content={"detail": f"internal error: {type(err).__name__}: {err}"}
            )

    @app.exception_handler(RequestValidationError)
    async def on_validation(_: Request, err: RequestValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": _validation_message(err)})

    @app.exception_handler(RequestTooLarge)
    async def on_too_large(_: Request, err: RequestTooLarge) -> JSONResponse:
        return JSONResponse(status_code=413, content={"detail": err.detail})

    @app.exception_handler(StarletteHTTPException)
    async def on_http(_: Request, err: StarletteHTTPException) -> JSONResponse:
        return JSONResponse(status_code=err.status_code, content={"detail": str(err.detail)})

    for error_class, status in _STATUS.items():

        async def on_predictor_error(_: Request, err: Exception, status: int = status) -> JSONResponse:
            return JSONResponse(status_code=status, content={"detail": str(err)})

        app.add_exception_handler(error_class, on_predictor_error)

    @app.post(
        "/conversations/{conversation_id}/utterances",
        response_model=UtteranceDecisionOut,
        responses=_ERRORS,
        summary="Add the next utterance of a conversation and get the handoff decision for it",
    )
    def add_utterance(body: UtteranceIn, conversation_id: ConversationId) -> UtteranceDecisionOut:
        check_size(body)
        decision = predictor.add_utterance(
            conversation_id, body.role, text=body.text, token_ids=body.token_ids, features=body.features
        )
        return UtteranceDecisionOut(conversation_id=conversation_id, **decision.to_dict())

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
        decisions = predictor.score_dialogue([u.model_dump() for u in body.utterances])
        return ScoreOut(decisions=[_decision(d) for d in decisions])

    @app.get("/health", response_model=HealthOut)
    def health() -> HealthOut:
        stats = predictor.stats
        return HealthOut(
            status="ok",
            conversations=predictor.conversation_count(),
            max_conversations=predictor.max_conversations,
            evicted=stats.evicted,
            expired=stats.expired,
            utterances_scored=stats.utterances,
        )

    @app.get("/model")
    def model_info() -> dict[str, Any]:
        run = predictor.run
        return {
            **predictor.describe(),
            "run_dir": str(run.run_dir),
            "meta": run.meta,
            "limits": {
                "max_text_chars": limits.max_text_chars,
                "max_token_ids": limits.max_token_ids,
                "max_score_utterances": limits.max_score_utterances,
                "max_body_bytes": limits.max_body_bytes,
            },
        }

    return app
