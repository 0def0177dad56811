"""An observation as it arrives, checked by one model with one set of limits.

`Observation` is a frame's keywords (and the clip it belongs to): the body of serve's
`POST /observations`. `ObservationLine` is one line of a JSONL file - the same, with the task
label and where the frame came from - read by `kb build`, `detect --observations`, `adapt` and
`calibrate`. Both check their fields before pydantic's types do, so a bad value gets one line
that says what a good one is (`one_line` gives it); the types and limits below make the same
rules the OpenAPI schema a client reads.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, ValidationError, field_validator, model_validator
from pydantic_core import PydanticCustomError

from capa.core.limits import MAX_COUNT

# What one observation may hold: a vision model's frame names tens of things, a phrase a few
# words; counts ({"cup": 600}) may give a task's whole vocabulary at once. Beyond these it is not
# an observation (a pasted document, an attack).
MAX_PHRASES = 1000
MAX_COUNTED_WORDS = 100_000
MAX_PHRASE_CHARS = 200
MAX_CLIP_CHARS = 200

Phrase = Annotated[str, StringConstraints(max_length=MAX_PHRASE_CHARS)]
_KIND = "observation"  # the error type of the rules below: its message is the whole line


def _refuse(message: str) -> PydanticCustomError:
    # The message goes in as context: pydantic formats the template, and a {brace} in a user's
    # keyword must stay text.
    return PydanticCustomError(_KIND, "{message}", {"message": message})


def _whole(n: object, high: int = MAX_COUNT) -> bool:
    return isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= high


class Observation(BaseModel):
    """A frame's keywords: raw phrases, normalised as the KB's are, or {word: count}."""

    model_config = ConfigDict(frozen=True)

    keywords: (
        Annotated[list[Phrase], Field(min_length=1, max_length=MAX_PHRASES)]
        | Annotated[dict[Phrase, Annotated[int, Field(ge=0, le=MAX_COUNT)]], Field(max_length=MAX_COUNTED_WORDS)]
    ) = Field(description="Raw phrases, or {word: count}; normalised like the KB's.")
    clip: str | None = Field(
        None, max_length=MAX_CLIP_CHARS, description="Frames sharing a clip are also decided together."
    )

    @model_validator(mode="before")
    @classmethod
    def _has_keywords(cls, data: object) -> object:
        if isinstance(data, dict) and "keywords" not in data:
            raise _refuse("'keywords' must be a list of strings or a {word: count} object")
        return data

    @field_validator("keywords", mode="before")
    @classmethod
    def _keywords(cls, value: object) -> object:
        if isinstance(value, dict):
            if not all(_whole(n) for n in value.values()):
                raise _refuse("keyword counts must be whole numbers from 0 to 2**53")
            if len(value) > MAX_COUNTED_WORDS:
                raise _refuse(f"at most {MAX_COUNTED_WORDS} counted keywords in one observation")
            phrases: list = list(value)
        elif isinstance(value, list) and all(isinstance(k, str) for k in value):
            if not value:
                raise _refuse("'keywords' must have at least 1 item")
            if len(value) > MAX_PHRASES:
                raise _refuse(f"'keywords' must have at most {MAX_PHRASES} items ({len(value)} given)")
            phrases = value
        else:
            raise _refuse("'keywords' must be a list of strings or a {word: count} object")
        long = next((p for p in phrases if len(p) > MAX_PHRASE_CHARS), None)
        if long is not None:
            raise _refuse(
                f"a keyword of {len(long)} characters ({long[:40]!r}...; at most {MAX_PHRASE_CHARS} characters)"
            )
        return value

    @field_validator("clip", mode="before")
    @classmethod
    def _clip(cls, value: object) -> object:
        if value is not None and not (isinstance(value, str) and len(value) <= MAX_CLIP_CHARS):
            raise _refuse(f"'clip' must be a string of at most {MAX_CLIP_CHARS} characters")
        return value

    @property
    def zero_counts(self) -> tuple[str, ...]:
        """{"cup": 0}: words seen 0 times, which are not observed."""
        return tuple(k for k, n in self.keywords.items() if n == 0) if isinstance(self.keywords, dict) else ()

    def observed(self) -> list[str] | dict[str, int]:
        """The keywords without those of count 0; a refusal when nothing is left."""
        if not isinstance(self.keywords, dict):
            return self.keywords
        kept = {k: n for k, n in self.keywords.items() if n != 0}
        if not kept:
            raise ValueError("every keyword has count 0; nothing was observed")
        return kept


class ObservationLine(Observation):
    """One JSONL line: an observation, its task label when known, and where it came from.
    Other fields ride along unread (`similar_to` in a labelled stream)."""

    model_config = ConfigDict(frozen=True, extra="allow")

    task: str | None = Field(None, min_length=1, description="The task this observation is of (a label).")
    frame: int | None = Field(None, ge=0, le=MAX_COUNT)
    time: float | None = Field(None, ge=0, description="Seconds into the source.")
    source: str | None = None
    description: str | None = None

    @field_validator("task", mode="before")
    @classmethod
    def _task(cls, value: object) -> object:
        if value is not None and (not isinstance(value, str) or not value.strip()):
            raise _refuse("'task' must be a non-empty string")
        return value

    @field_validator("frame", mode="before")
    @classmethod
    def _frame(cls, value: object) -> object:
        if value is not None and not _whole(value):
            raise _refuse("'frame' must be a whole number from 0 to 2**53")
        return value

    @field_validator("time", mode="before")
    @classmethod
    def _time(cls, value: object) -> object:
        if value is not None and (
            not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) or value < 0
        ):
            raise _refuse("'time' must be a finite number of seconds >= 0")
        return value

    @field_validator("source", mode="before")
    @classmethod
    def _source(cls, value: object) -> object:
        return None if value is None else str(value)  # a camera's number names it as well as a path

    @field_validator("description", mode="before")
    @classmethod
    def _description(cls, value: object) -> object:
        return value if isinstance(value, str) else None  # a model's text, or nothing: never a refusal


def one_line(err: ValidationError | list[Any]) -> str:
    """One line for pydantic's errors: a rule's own message, or where and what."""
    errors = err.errors() if isinstance(err, ValidationError) else err
    if not errors:
        return 'expected JSON {"keywords": [...]}'
    first = errors[0]
    if first.get("type") == _KIND:
        return str(first["msg"])
    where = ".".join(str(p) for p in first.get("loc", ()) if p != "body")
    return f"{where}: {first.get('msg', 'invalid')}" if where else str(first.get("msg", "invalid"))
