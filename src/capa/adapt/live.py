"""`capa adapt` on live input: a folder watched for new files, or a stream OpenCV opens.

Both feed keyframes through perception to the same `Adapter` step as a JSONL stream, one
committed transaction per observation, and stop cleanly when `stop()` says so (Ctrl-C in the
CLI) between two observations.

- `watch`: every video or image that appears under the folder is processed once, also across
  restarts: a file is done when all its keyframes' steps have committed (a `clips` row under
  the pipeline "watch:<fingerprint>"), and a keyframe already stepped in this run is not
  stepped again, so a kill in the middle of a file repeats nothing. A file is taken only once
  its size and time stamp have not changed for `settle` seconds (a camera still writing it
  is waited for); one that then cannot be read is recorded as failed, named, and skipped.
- `stream`: keyframes cut on the fly (`capa.perception.live`); a run per source, continued by
  the next run over the same source.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from capa.adapt.adapter import AdaptConfig, Adapter
from capa.adapt.run import open_run
from capa.adapt.streams import Item
from capa.core.errors import CapaError
from capa.kb import adapt_store as store
from capa.kb.base import KnowledgeBase
from capa.kb.clips import clip_status, record_clip
from capa.perception.frames import Keyframe, MediaError, file_hash, keyframes, walk
from capa.perception.pipeline import Perception, PerceptionConfig
from capa.services.ingest import Labelling

if TYPE_CHECKING:
    from capa.perception.live import LiveOptions

log = logging.getLogger(__name__)
Report = Callable[[dict], None]


class _Feeder:
    """Perceives keyframes and steps the adapter, one observation at a time."""

    def __init__(
        self, kb: KnowledgeBase, adapter: Adapter, position: int, perception: PerceptionConfig, report: Report
    ) -> None:
        self.kb, self.adapter, self.position, self.config, self.report = kb, adapter, position, perception, report

    async def feed(
        self,
        perception: Perception,
        frames: Iterator[Keyframe] | list[Keyframe],
        label: str | None,
        stop: Callable[[], bool],
    ) -> int:
        done = 0
        for frame in frames:
            if stop():
                break
            (seen,) = await perception.perceive_all([frame])
            record = seen.record(self.config, label=label)
            if record is None:
                log.info("%s frame %d: no keywords left after normalisation", frame.source, frame.index)
                continue
            with self.kb.begin() as conn:
                if store.stepped(conn, self.adapter.run_id, record.identity("adapt")):
                    continue  # a restart after a kill in the middle of this file
            row = self.adapter.step(self.position, Item(record.keywords, label, None, None, record))
            self.position += 1
            done += 1
            self.report({**row, "source": str(frame.source), "frame": frame.index})
        return done


def watch(
    kb: KnowledgeBase,
    folder: Path,
    config: AdaptConfig,
    perception: PerceptionConfig,
    *,
    stop: Callable[[], bool],
    poll: float = 1.0,
    settle: float = 1.0,
    report: Report = lambda row: None,
    warn: Callable[[str], None] = lambda message: None,
) -> int:
    """Process files as they appear under `folder` until `stop()`; returns the run id."""
    if not folder.is_dir():
        raise CapaError(f"--watch {folder}: no such folder")
    folder = folder.resolve()
    pipeline = f"watch:{perception.fingerprint()}"[:64]
    adapter, position = open_run(
        kb, f"watch:{folder}", {f"watch:{folder}:{perception.fingerprint()}"[:64]: None}, config
    )
    feeder = _Feeder(kb, adapter, position, perception, report)
    seen_sizes: dict[Path, tuple[int, float, float]] = {}  # path -> (size, mtime, first seen unchanged)

    async def loop() -> None:
        session = Perception(perception)
        try:
            await session.check()
            while not stop():
                for path in _ready(folder, seen_sizes, settle):
                    if stop():
                        return
                    digest = file_hash(path)
                    with kb.begin() as conn:
                        if clip_status(conn, digest, pipeline) in ("done", "failed"):
                            continue
                    try:
                        frames = await asyncio.to_thread(keyframes, path, perception.keyframes)
                    except MediaError as err:
                        warn(f"skipped {err}")
                        _record(kb, path, digest, pipeline, perception, "failed", str(err), 0)
                        continue
                    label = Labelling().label(path, folder)
                    n = await feeder.feed(session, frames, label, stop)
                    if not stop():  # whole: every keyframe stepped
                        _record(kb, path, digest, pipeline, perception, "done", None, n)
                await _sleep(poll, stop)
        finally:
            await session.aclose()

    asyncio.run(loop())
    return adapter.run_id


def stream(
    kb: KnowledgeBase,
    source: str,
    config: AdaptConfig,
    perception: PerceptionConfig,
    *,
    stop: Callable[[], bool],
    options: LiveOptions | None = None,
    report: Report = lambda row: None,
) -> int:
    """Adapt over a live stream until it ends or `stop()`; returns the run id."""
    from capa.perception.live import LiveOptions, live_keyframes

    adapter, position = open_run(kb, source, {f"live:{source}"[:64]: None}, config)
    feeder = _Feeder(kb, adapter, position, perception, report)
    frames = live_keyframes(source, options or LiveOptions(), stop)

    async def loop() -> None:
        session = Perception(perception)
        try:
            await session.check()
            await feeder.feed(session, frames, None, stop)
        finally:
            await session.aclose()

    asyncio.run(loop())
    return adapter.run_id


def _ready(folder: Path, sizes: dict[Path, tuple[int, float, float]], settle: float) -> list[Path]:
    """Files whose size and time stamp have not changed for `settle` seconds."""
    now, out = time.monotonic(), []
    for path in walk([folder]):
        try:
            st = path.stat()
        except OSError:
            continue
        before = sizes.get(path)
        if before is None or before[:2] != (st.st_size, st.st_mtime):
            sizes[path] = (st.st_size, st.st_mtime, now)
        elif st.st_size > 0 and now - before[2] >= settle:
            out.append(path)
    return out


def _record(
    kb: KnowledgeBase,
    path: Path,
    digest: str,
    pipeline: str,
    perception: PerceptionConfig,
    status: str,
    error: str | None,
    frames: int,
) -> None:
    with kb.begin() as conn:
        record_clip(
            conn,
            path=str(path),
            content_hash=digest,
            pipeline=pipeline,
            label=None,
            status=status,
            error=error,
            frames=frames,
            vision=perception.vision.label,
            text=perception.text.label,
        )


async def _sleep(seconds: float, stop: Callable[[], bool]) -> None:
    end = time.monotonic() + seconds
    while not stop() and time.monotonic() < end:
        await asyncio.sleep(min(0.1, seconds))
