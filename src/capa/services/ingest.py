"""`capa ingest`: files and folders -> keyframes -> descriptions -> keywords -> observations.

Each clip is committed in one transaction with its clip record, so `kill -9` at any point
loses nothing committed, and a re-run skips the clips stored for the same content and
pipeline and completes the rest. A file that cannot be read, or whose frames a model could not
describe, gets a warning and a `failed` clip record, and the run goes on (`strict` stops).
Clips are decoded in worker threads while the model requests of other clips are in flight.
"""

from __future__ import annotations

import asyncio
import hashlib
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from capa.core.errors import CapaError, InputError, shown
from capa.kb.base import KnowledgeBase
from capa.kb.clips import clip_status, record_clip
from capa.kb.names import task_name
from capa.kb.records import ObservationRecord
from capa.kb.store import add_observations
from capa.perception.backends.base import BackendError
from capa.perception.backends.http import Unavailable
from capa.perception.frames import MediaError, file_hash, keyframes, walk
from capa.perception.pipeline import Perceived, Perception, PerceptionConfig

if TYPE_CHECKING:
    from collections.abc import Sequence

    from capa.perception.frames import Keyframe


@dataclass(frozen=True)
class Labelling:
    fixed: str | None = None  # --label: every clip is this task
    unlabelled: bool = False  # --unlabelled: no clip has a task

    def __post_init__(self) -> None:
        if self.fixed:
            task_name(self.fixed, "--label")

    def label(self, path: Path, root: Path) -> str | None:
        """The clip's task; an InputError when its folder cannot name one."""
        if self.unlabelled:
            return None
        if self.fixed:
            return self.fixed
        if root.is_dir():
            parts = path.relative_to(root).parts
            # videos/<task>/<clip>
            return task_name(parts[0], f"folder {shown(str(root / parts[0]))}") if len(parts) >= 2 else None
        return None


@dataclass
class ClipOutcome:
    path: str
    label: str | None
    status: str  # done | skipped | failed
    frames: int = 0
    error: str | None = None


@dataclass
class IngestReport:
    clips: list[ClipOutcome] = field(default_factory=list)
    seconds: float = 0.0

    def count(self, status: str) -> int:
        return sum(c.status == status for c in self.clips)

    @property
    def frames(self) -> int:
        return sum(c.frames for c in self.clips if c.status == "done")

    def as_dict(self) -> dict:
        return {
            "clips": len(self.clips),
            "done": self.count("done"),
            "skipped": self.count("skipped"),
            "failed": self.count("failed"),
            "frames": self.frames,
            "seconds": self.seconds,
            "frames_per_second": self.frames / self.seconds if self.seconds else None,
            "files": [c.__dict__ for c in self.clips],
        }


@dataclass
class Hooks:
    """What the CLI wants to hear about: totals, finished clips and frames, warnings."""

    clips_found: Callable[[int], None] = lambda n: None
    clip_done: Callable[[ClipOutcome], None] = lambda c: None
    frames_found: Callable[[int], None] = lambda n: None
    frame_done: Callable[[], None] = lambda: None
    warn: Callable[[str], None] = lambda m: None


def observations(
    clip_hash: str,
    pipeline: str,
    label: str | None,
    perceived: list[Perceived],
    config: PerceptionConfig,
    clip_id: int | None = None,
) -> list[ObservationRecord]:
    records = (
        p.record(config, label=label, content_hash=_frame_hash(clip_hash, pipeline, p.frame.index), clip_id=clip_id)
        for p in perceived
    )
    return [r for r in records if r is not None]


def _frame_hash(clip_hash: str, pipeline: str, index: int) -> str:
    return hashlib.sha256(f"ingest\x1f{clip_hash}\x1f{pipeline}\x1f{index}".encode()).hexdigest()


def ingest(
    kb: KnowledgeBase,
    paths: list[Path],
    config: PerceptionConfig,
    labelling: Labelling = Labelling(),
    *,
    strict: bool = False,
    hooks: Hooks | None = None,
) -> IngestReport:
    return asyncio.run(_ingest(kb, paths, config, labelling, strict, hooks or Hooks()))


async def _ingest(
    kb: KnowledgeBase, paths: Sequence[Path], config: PerceptionConfig, labelling: Labelling, strict: bool, hooks: Hooks
) -> IngestReport:
    files = [(p, root) for root in paths for p in walk([root])]
    hooks.clips_found(len(files))
    pipeline = config.fingerprint()
    report = IngestReport()
    start = time.perf_counter()
    perception = Perception(config)
    try:
        await perception.check()
        # Enough clips in flight to keep every model slot busy while the next clips decode.
        lanes = asyncio.Semaphore(2 * max(config.slots(config.vision), config.slots(config.text)) + 2)

        # Decoding is CPU work, and one clip already keeps two threads busy (PySceneDetect's
        # decoder and its detector): more at once than cores / 2 only thrashes.
        decoders = asyncio.Semaphore(max(1, (os.cpu_count() or 2) // 2))

        async def one(path: Path, root: Path) -> None:
            try:
                label = labelling.label(path, root)
            except InputError as err:  # this folder's clips fail, the others go on
                outcome = ClipOutcome(str(path), None, "failed", error=str(err))
            else:
                async with lanes:
                    outcome = await _clip(kb, path, label, pipeline, perception, config, hooks, decoders)
            report.clips.append(outcome)
            hooks.clip_done(outcome)
            if outcome.status == "failed":
                hooks.warn(f"{shown(str(path), 200)}: {outcome.error}")
                if strict:
                    raise CapaError(f"stopped at the first failed file (--strict): {path}: {outcome.error}")

        try:
            async with asyncio.TaskGroup() as group:
                for path, root in files:
                    group.create_task(one(path, root))
        except BaseExceptionGroup as failed:
            raise failed.exceptions[0] from None
    finally:
        await perception.aclose()
    report.seconds = time.perf_counter() - start
    order = {str(p): i for i, (p, _) in enumerate(files)}
    report.clips.sort(key=lambda c: order.get(c.path, 0))
    return report


def _is_done(kb: KnowledgeBase, content: str, pipeline: str) -> bool:
    with kb.begin() as conn:
        return clip_status(conn, content, pipeline) == "done"


def _store(kb: KnowledgeBase, clip: dict, records_for: Callable[[int], list[ObservationRecord]]) -> int:
    """The clip's record and, when done, its observations: one transaction."""
    with kb.begin() as conn:
        clip_id = record_clip(conn, **clip)
        records = records_for(clip_id)
        if records:
            add_observations(conn, records, "ingest", count=False)
    return len(records)


async def _clip(
    kb: KnowledgeBase,
    path: Path,
    label: str | None,
    pipeline: str,
    perception: Perception,
    config: PerceptionConfig,
    hooks: Hooks,
    decoders: asyncio.Semaphore,
) -> ClipOutcome:
    # Database work runs in a worker thread: the event loop keeps the model requests moving.
    try:
        content = await asyncio.to_thread(file_hash, path)
    except OSError as err:
        return ClipOutcome(str(path), label, "failed", error=f"cannot read: {err.strerror}")
    if await asyncio.to_thread(_is_done, kb, content, pipeline):
        return ClipOutcome(str(path), label, "skipped")
    clip = {
        "path": str(path),
        "content_hash": content,
        "pipeline": pipeline,
        "label": label,
        "vision": config.vision.label,
        "text": config.text.label,
    }

    async def fail(message: str) -> ClipOutcome:
        failed = {**clip, "status": "failed", "error": message, "frames": 0}
        await asyncio.to_thread(_store, kb, failed, lambda clip_id: [])
        return ClipOutcome(str(path), label, "failed", error=message)

    try:
        async with decoders:
            frames = await asyncio.to_thread(keyframes, path, config.keyframes)
    except MediaError as err:
        return await fail(str(err).removeprefix(f"{path}: "))
    hooks.frames_found(len(frames))

    async def tracked(frame: Keyframe) -> Perceived:
        result = await perception.perceive(frame)
        hooks.frame_done()
        return result

    try:
        perceived = await perception.perceive_all(frames, run=tracked)
    except Unavailable:
        raise  # the server is gone: no later clip can succeed either
    except BackendError as err:
        return await fail(str(err))
    done = {**clip, "status": "done", "error": None, "frames": len(perceived)}
    stored = await asyncio.to_thread(
        _store, kb, done, lambda clip_id: observations(content, pipeline, label, perceived, config, clip_id)
    )
    return ClipOutcome(str(path), label, "done", frames=stored)
