"""Request and response bodies of the HTTP service (pydantic; they make /openapi.json).

Sizes that are configurable per server (text length, number of utterances) are checked
by the app against its ``ServiceLimits`` and answered with 413, not fixed here.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, StrictInt, model_validator


def _lower(value: Any) -> Any:
    return value.lower() if isinstance(value, str) else value


RoleName = Literal["customer", "agent"]
# read case-insensitively, as dialogue files are ("Customer"); answered in lower case
RoleIn = Annotated[RoleName, BeforeValidator(_lower)]
CONVERSATION_ID_PATTERN = r"^[A-Za-z0-9_.:\-]{1,128}$"


class UtteranceIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    role: RoleIn
    text: str | None = Field(default=None, description="raw text (runs trained on raw text)")
    # StrictInt: JSON true is not id 1, and 3.0 or "3" are not ids either.
    token_ids: list[StrictInt] | None = Field(default=None, description="token ids (runs trained on ids)")
    features: dict[str, Any] | None = Field(
        default=None,
        description="per-token tf (in [0, 1]) / pos lists and sentiment_score (in [0, 1]), exactly the "
        "features an id-trained run was trained with (GET /model: required_features); others are refused",
    )
    expected_index: StrictInt | None = Field(
        default=None,
        ge=0,
        description="streaming only: the index this utterance should get. If the service holds a different "
        "number of utterances for the conversation (evicted, expired, server restarted), the answer is "
        "409 and nothing is recorded. Ignored by /score.",
    )

    @model_validator(mode="after")
    def _needs_content(self) -> UtteranceIn:
        if self.text is None and self.token_ids is None:
            raise ValueError("give 'text' or 'token_ids'")
        return self


class DecisionOut(BaseModel):
    index: int
    role: RoleName
    transfer_probability: float
    transfer: bool
    threshold: float
    user_state: list[float] | None


class UtteranceDecisionOut(DecisionOut):
    conversation_id: str
    restarted: Literal["evicted", "expired"] | None = Field(
        default=None,
        description="set when an earlier conversation of this id was dropped (LRU eviction or idle expiry) "
        "and this utterance started it again at index 0",
    )
    restart_detail: str | None = None


class ConversationOut(BaseModel):
    conversation_id: str
    utterances: int
    idle_seconds: float
    decisions: list[DecisionOut]


class DeletedOut(BaseModel):
    conversation_id: str
    deleted: bool


class ScoredUtteranceIn(UtteranceIn):
    """An utterance of /score: also a line of a dialogue file as it stands, gold annotations and all."""

    label: Any = Field(default=None, description="ignored: a dialogue file's gold handoff label")
    sentiment: Any = Field(default=None, description="ignored: a dialogue file's gold sentiment label")


class ScoreIn(BaseModel):
    """A whole dialogue: a record of an mhch dialogue file (`mhch data schema`) is one as it stands."""

    model_config = ConfigDict(extra="forbid")

    utterances: list[ScoredUtteranceIn] = Field(min_length=1)
    id: str | None = Field(default=None, description="the dialogue's id, echoed in the answer")
    mhch: Literal[1] | None = Field(default=None, description="ignored: a dialogue file's format marker")
    satisfaction: Any = Field(default=None, description="ignored: a dialogue file's gold satisfaction label")


class ScoreOut(BaseModel):
    id: str | None = None
    decisions: list[DecisionOut]


class HealthOut(BaseModel):
    status: Literal["ok"]
    conversations: int
    max_conversations: int
    evicted: int
    expired: int
    utterances_scored: int
    # utterances_scored / model_steps: the mean number of conversations batched into one step
    model_steps: int = Field(description="model steps run for streamed utterances")


class ErrorOut(BaseModel):
    detail: str
