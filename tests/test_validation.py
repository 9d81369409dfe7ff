"""Pydantic errors as mhch's one-line messages: a validator's own words, without pydantic's prefix."""

from __future__ import annotations

import pytest
from pydantic import BaseModel, ConfigDict, ValidationError, field_validator, model_validator

from mhch.validation import describe_errors, error_location, error_message


class _Inner(BaseModel):
    model_config = ConfigDict(extra="forbid")
    epochs: int

    @field_validator("epochs")
    @classmethod
    def _positive(cls, value: int) -> int:
        if value < 1:
            raise ValueError("epochs must be at least 1")
        return value


class _Outer(BaseModel):
    inner: _Inner
    items: list[int] = []

    @model_validator(mode="after")
    def _whole(self) -> _Outer:
        if self.inner.epochs == 7:
            raise ValueError("seven epochs is not allowed")
        return self


def _errors(data: object) -> list:
    with pytest.raises(ValidationError) as caught:
        _Outer.model_validate(data)
    return caught.value.errors()


def test_a_validators_message_is_shown_as_it_wrote_it() -> None:
    (error,) = _errors({"inner": {"epochs": 0}})
    assert error["msg"].startswith("Value error, ")  # what pydantic itself says
    assert error_message(error) == "epochs must be at least 1"
    assert describe_errors([error]) == "inner.epochs: epochs must be at least 1"


def test_pydantics_own_messages_and_locations_are_kept() -> None:
    errors = _errors({"inner": {"epochs": "x", "epoch": 1}, "items": [1, "y"]})
    assert describe_errors(errors) == (
        "inner.epochs: Input should be a valid integer, unable to parse string as an integer; "
        "inner.epoch: Extra inputs are not permitted; "
        "items.1: Input should be a valid integer, unable to parse string as an integer"
    )
    assert error_location(errors[2], skip=("items",)) == "1"


def test_an_error_of_the_whole_value_is_named_or_stands_alone() -> None:
    errors = _errors({"inner": {"epochs": 7}})
    assert describe_errors(errors) == "seven epochs is not allowed"
    assert describe_errors(errors, unnamed="config") == "config: seven epochs is not allowed"


def test_a_caller_may_word_some_errors_itself() -> None:
    errors = _errors({"inner": {"epochs": "x", "epoch": 1}})
    special = describe_errors(
        errors, describe=lambda e: "unknown key" if e["type"] == "extra_forbidden" else None
    )
    assert special.endswith("; unknown key") and special.startswith("inner.epochs: Input should be")
