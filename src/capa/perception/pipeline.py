"""Keyframe -> description -> keywords, concurrently, with one retry on invalid keyword JSON.

Each stage has its own semaphore of `concurrency` slots: Ollama serves one request per
loaded model at a time unless told otherwise, so its default is 1; an OpenAI-compatible
server such as vLLM batches many.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from capa.kb.records import ObservationRecord, keyword_counts
from capa.perception import backends
from capa.perception.backends.base import BackendError, InvalidOutput, Prompts, TokenBudget, parse_keywords, words_of
from capa.perception.backends.http import HttpOptions
from capa.perception.frames import Keyframe, KeyframeOptions
from capa.perception.limit import AdaptiveLimit

if TYPE_CHECKING:
    from collections.abc import Callable, Coroutine
    from typing import Any

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PerceptionConfig:
    vision: backends.StageConfig
    text: backends.StageConfig
    prompts: Prompts
    keyframes: KeyframeOptions = KeyframeOptions()
    concurrency: int | None = None  # None: what the server says it serves at once, else 1 (ollama) or 4
    seed: int = 0
    http: HttpOptions = HttpOptions()
    tokens: TokenBudget = TokenBudget()
    notes: tuple[str, ...] = ()  # what was decided for the user (a served model taken), said once

    def slots(self, stage: backends.StageConfig, served: int | None = None) -> int:
        if self.concurrency is not None:
            return self.concurrency
        if served is not None:
            return served
        return 1 if stage.backend == "ollama" else 4

    def fingerprint(self) -> str:
        """Everything that changes what a clip's observations would be."""
        parts = (
            self.vision.label,
            self.vision.url,
            self.text.label,
            self.text.url,
            self.prompts.fingerprint(),
            self.keyframes.fingerprint(),
            self.seed,
        )
        return hashlib.sha256("\x1f".join(map(str, parts)).encode()).hexdigest()[:32]

    def stub_note(self) -> str | None:
        stubbed = [s.stage for s in (self.vision, self.text) if s.defaulted]
        if not stubbed:
            return None
        return (
            f"no {' or '.join(stubbed)} model server configured (CAPA_VISION_URL / CAPA_TEXT_URL or "
            f"--vision-url / --text-url): using the offline stub backend"
        )


@dataclass(frozen=True)
class Perceived:
    frame: Keyframe
    description: str
    keywords: list[str]  # as the text model gave them; the KB normalises them

    def record(self, config: PerceptionConfig, **extra: Any) -> ObservationRecord | None:
        """The observation to store, or None when no keyword survives normalisation."""
        counts = keyword_counts(self.keywords, drop_long=True)
        if not counts:
            return None
        return ObservationRecord(
            keywords=counts,
            source=str(self.frame.source),
            frame_index=self.frame.index,
            frame_time=self.frame.time,
            description=self.description,
            backend=f"{config.vision.backend}/{config.text.backend}",
            model=f"{config.vision.model} / {config.text.model}",
            **extra,
        )


class Perception:
    """Open once per run: holds the HTTP clients and the per-stage semaphores."""

    def __init__(self, config: PerceptionConfig) -> None:
        self.config = config
        self.vision = backends.build(config.vision, seed=config.seed, http=config.http, tokens=config.tokens)
        self.text = backends.build(config.text, seed=config.seed, http=config.http, tokens=config.tokens)
        self._vision_slots = AdaptiveLimit(config.slots(config.vision), "vision")
        self._text_slots = AdaptiveLimit(config.slots(config.text), "text")

    async def check(self) -> None:
        """Fail before any work if a model is missing or cannot see images; learn how many
        requests each server serves at once. One server for both stages shares one limit."""
        await self.vision.check(need_vision=True)
        await self.text.check()
        vision = self.config.slots(self.config.vision, getattr(self.vision, "slots", None))
        text = self.config.slots(self.config.text, getattr(self.text, "slots", None))
        self._vision_slots = AdaptiveLimit(vision, "vision")
        same = self.config.vision.url is not None and self.config.vision.url == self.config.text.url
        self._text_slots = (
            self._vision_slots if same and self.config.concurrency is None else AdaptiveLimit(text, "text")
        )

    async def perceive(self, frame: Keyframe) -> Perceived:
        prompts = self.config.prompts
        async with self._vision_slots.slot():
            description = (await self.vision.describe(frame, prompts.vision)).strip()
        if not description:
            raise BackendError(f"{frame.source} frame {frame.index}: {self.vision.model} returned an empty description")
        prompt = prompts.text.replace("{description}", description)
        instructions = words_of(prompts.text.replace("{description}", "")) - words_of(description)
        problem: InvalidOutput | None = None
        for attempt in (0, 1):  # the second try is nudged (seed, temperature, budget): see TextBackend
            try:
                async with self._text_slots.slot():
                    raw = await self.text.keywords(description, prompt, attempt)
                return Perceived(frame, description, parse_keywords(raw, instructions))
            except InvalidOutput as err:
                problem = err
                log.info(
                    "%s frame %d: unusable keyword output (try %d): %s", frame.source, frame.index, attempt + 1, err
                )
        raise BackendError(
            f"{frame.source} frame {frame.index}: {self.text.model} gave no usable keyword JSON "
            f"in two tries ({problem})"
        )

    async def perceive_all(
        self, frames: Sequence[Keyframe], run: Callable[[Keyframe], Coroutine[Any, Any, Perceived]] | None = None
    ) -> list[Perceived]:
        """All frames of a clip, in order; the first failure cancels the rest (the clip fails whole).

        `run` wraps `perceive` (to report progress, say)."""
        run = run or self.perceive
        try:
            async with asyncio.TaskGroup() as group:
                tasks = [group.create_task(run(f)) for f in frames]
        except BaseExceptionGroup as failed:
            raise failed.exceptions[0] from None
        return [t.result() for t in tasks]

    async def aclose(self) -> None:
        await self.vision.aclose()
        await self.text.aclose()


def perceive_paths(
    paths: Sequence,
    config: PerceptionConfig,
    *,
    strict: bool = False,
    warn: Callable[[str], None] = lambda message: None,
) -> list[Perceived]:
    """Keyframes of every file under `paths`, perceived; unreadable files are warned about
    and left out (or stop the run, if strict). For `capa detect IMAGE_OR_VIDEO`."""
    from capa.core.errors import CapaError
    from capa.perception.frames import MediaError, keyframes, walk

    async def run() -> list[Perceived]:
        perception = Perception(config)
        try:
            await perception.check()
            found: list[Perceived] = []
            for path in walk(list(paths)):
                try:
                    frames = await asyncio.to_thread(keyframes, path, config.keyframes)
                except MediaError as err:
                    if strict:
                        raise
                    warn(str(err))
                    continue
                found.extend(await perception.perceive_all(frames))
            if not found:
                raise CapaError("no readable video or image among the inputs")
            return found
        finally:
            await perception.aclose()

    return asyncio.run(run())
