"""What every backend shares: the two stage interfaces, the prompts, parsing model output."""

from __future__ import annotations

import json
import logging
import re
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Protocol

from capa.core.errors import CapaError, InputError
from capa.perception.budget import KEYWORD_TOKENS, MAX_KEYWORD_CHARS, MAX_KEYWORDS, TokenBudget
from capa.perception.frames import Keyframe

__all__ = ["KEYWORD_TOKENS", "TokenBudget"]  # re-exported: the budgets live where the CLI can read them cheaply

KEYWORDS_SCHEMA = {
    "type": "object",
    "properties": {
        "keywords": {
            "type": "array",
            "minItems": 1,
            "maxItems": MAX_KEYWORDS,
            "uniqueItems": True,
            "items": {"type": "string", "minLength": 1, "maxLength": MAX_KEYWORD_CHARS},
        }
    },
    "required": ["keywords"],
    "additionalProperties": False,
}


# The same answer as a llama.cpp grammar (GBNF), with no white space between its tokens and no
# tab or new line inside a keyword: llama.cpp's own grammar for a JSON schema lets a model
# emit spaces, tabs and new lines without end, and a small model given noise fills the whole
# budget with them (tests/test_real_server.py).
KEYWORDS_GRAMMAR = (
    'root ::= "{\\"keywords\\":[" item ("," item){0,' + str(MAX_KEYWORDS - 1) + '} "]}"\n'
    'item ::= "\\"" char{1,' + str(MAX_KEYWORD_CHARS) + '} "\\""\n'
    'char ::= [^"\\\\\\x00-\\x1f]\n'
)

log = logging.getLogger(__name__)
SCHEMA_WORDS = frozenset({"keyword", "keywords"})


class BackendError(CapaError):
    """A model server failed for good (after retries), or answered something unusable."""


class InvalidOutput(BackendError):
    """The model's answer is not the JSON asked for; the pipeline retries once, nudged."""


class Truncated(InvalidOutput):
    """The answer stopped at the token budget (finish_reason / done_reason "length")."""


CUT_OFF = " [cut off at the token budget]"  # marks a description that stopped at max_tokens


def mark_cut_off(text: str, frame: Keyframe, budget: int) -> str:
    """A description that stopped at the token budget: kept, marked, and said once in the log."""
    log.warning(
        "%s frame %d: the description stopped at %d tokens (--vision-max-tokens)", frame.source, frame.index, budget
    )
    return text.rstrip() + CUT_OFF


@dataclass(frozen=True)
class Prompts:
    vision: str
    text: str  # contains {description}

    @classmethod
    def load(cls, override: Path | None = None) -> Prompts:
        pkg = resources.files("capa.perception.prompts")
        vision = pkg.joinpath("vision.txt").read_text("utf-8").strip()
        text = pkg.joinpath("text.txt").read_text("utf-8").strip()
        if override is not None:
            from capa.core.files import read_small_text

            try:
                data = tomllib.loads(read_small_text(override, "--prompt-file", limit=2**20))
            except tomllib.TOMLDecodeError as err:
                raise InputError(f"--prompt-file {override}: not TOML ({err})") from None
            unknown = set(data) - {"vision", "text"}
            if unknown:
                raise InputError(f"--prompt-file {override}: unknown keys {sorted(unknown)}; use vision and text")
            vision = str(data.get("vision", vision)).strip()
            text = str(data.get("text", text)).strip()
        if "{description}" not in text:
            raise InputError("the text prompt must contain {description}, where the description goes")
        return cls(vision, text)

    def fingerprint(self) -> str:
        import hashlib

        return hashlib.sha256(f"{self.vision}\x00{self.text}".encode()).hexdigest()[:16]


class VisionBackend(Protocol):
    name: str
    model: str

    async def describe(self, frame: Keyframe, prompt: str) -> str: ...

    async def check(self) -> None: ...

    async def aclose(self) -> None: ...


class TextBackend(Protocol):
    name: str
    model: str

    async def keywords(self, description: str, prompt: str, attempt: int = 0) -> str:
        """The model's raw answer; `parse_keywords` makes it a list. `attempt` 1 is the retry
        after an unusable answer: another seed, some temperature, twice the budget - never
        the identical request, which at temperature 0 would give the identical answer."""
        ...

    async def check(self) -> None: ...

    async def aclose(self) -> None: ...


_THINK = re.compile(r"<think>.*?</think>", re.DOTALL | re.IGNORECASE)
_FENCE = re.compile(r"^```(?:json)?\s*(.*?)\s*```$", re.DOTALL)


def strip_reasoning(text: str) -> str:
    """Drop a reasoning model's <think>...</think>, also when only the closing tag came back."""
    text = _THINK.sub("", text)
    closing = text.lower().rfind("</think>")
    if closing >= 0:
        text = text[closing + len("</think>") :]
    text = text.strip()
    fenced = _FENCE.match(text)
    return fenced.group(1) if fenced else text


def words_of(text: str) -> frozenset[str]:
    return frozenset(re.findall(r"[a-z]+", text.lower()))


def parse_keywords(raw: str, instructions: frozenset[str] = frozenset()) -> list[str]:
    """`{"keywords": [...]}` or a bare JSON list of strings, after stripping reasoning.
    `instructions`: words of the prompt that the description does not hold - an answer made of
    those alone repeats the instruction, not the frame, and is no answer."""
    text = strip_reasoning(raw)
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, RecursionError):
        raise InvalidOutput(f"not JSON: {text[:80]!r}") from None
    if isinstance(data, dict):
        data = data.get("keywords")
    if not isinstance(data, list) or not all(isinstance(k, str) for k in data):
        raise InvalidOutput(f"expected a list of keyword strings, got {text[:80]!r}")
    # The schema's own field name is never data: a small model with nothing to say repeats it.
    words = [k.strip() for k in data if k.strip() and k.strip().lower() not in SCHEMA_WORDS]
    if not words:
        raise InvalidOutput("the model returned no keywords")
    if instructions and all(words_of(w) <= instructions for w in words):
        raise InvalidOutput(f"the answer holds only the prompt's own words ({', '.join(words[:5])})")
    return words
