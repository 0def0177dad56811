"""The agent behind `capa serve`'s endpoints, without HTTP: one adapter session, the clips
seen so far, and the writer that commits observations in groups (`serve.group`)."""

from __future__ import annotations

import tempfile
import threading
from collections import Counter, OrderedDict
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from capa.core.errors import CapaError, InputError
from capa.kb.base import KnowledgeBase
from capa.novelty.matrix import CountsMatrix
from capa.serve.events import Broadcaster
from capa.serve.limits import MIB

MAX_IMAGE_BYTES = 32 * MIB
CLIP_FRAMES = 50  # the newest frames of a clip that its verdict combines


class Service:
    """The agent behind the endpoints: one adapter, one lock, the clips seen so far."""

    def __init__(
        self,
        kb: KnowledgeBase,
        perception: Callable[[], Any] | None = None,
        group_most: int = 64,
        read_only: bool = False,
    ) -> None:
        """`read_only`: `capa dashboard` - the AKB and what a server decided, on a KB that
        need have no policy; observations and feedback are refused."""
        from capa.adapt.session import KBView, ServeSession
        from capa.serve.group import GroupCommit

        self.kb = kb
        self.read_only = read_only
        self.session: Any = KBView(kb) if read_only else ServeSession(kb)
        self.perception = perception
        self.lock = threading.Lock()  # every write of this server; an observation's group holds it
        self.clips: OrderedDict[str, list[list[str]]] = OrderedDict()
        self.writes = GroupCommit(self._observe_all, self.lock, most=group_most)
        self.events = Broadcaster()  # GET /events: each decision once it has committed

    def observe(self, words: Sequence[str] | Mapping[str, int], clip: str | None, source: str) -> dict:
        return self.writes.submit(self._job(words, clip, source))

    async def observe_async(self, words: Sequence[str] | Mapping[str, int], clip: str | None, source: str) -> dict:
        """`observe` on the event loop: no thread of its own waits for the write."""
        return await self.writes.asubmit(self._job(words, clip, source))

    def _writable(self) -> None:
        if self.read_only:
            raise CapaError(
                "this is `capa dashboard`, which only reads the KB; `capa serve` takes observations and feedback"
            )

    def _job(
        self, words: Sequence[str] | Mapping[str, int], clip: str | None, source: str
    ) -> tuple[Counter[str], str | None, str]:
        from capa.kb.records import keyword_counts

        self._writable()
        counts = keyword_counts(words)
        if not counts:
            raise InputError("no keywords left after normalisation (empty, or only stop words)")
        return counts, clip, source

    def _observe_all(self, jobs: Sequence[tuple[Counter[str], str | None, str]]) -> list[dict]:
        """One group's observations in one transaction; then each clip's verdict against the
        counts as its frame left them (the clips in memory change only once the group is stored)."""
        left: list[CountsMatrix] = []
        outs = self.session.observe_many(
            [(counts, f"serve:clip:{clip}" if clip else source) for counts, clip, source in jobs],
            lambda i, m: left.append(m),
        )
        for (counts, clip, _), out, matrix in zip(jobs, outs, left):
            if clip is not None:
                frames = self.clips.setdefault(clip, [])
                frames.append(list(counts))
                del frames[:-CLIP_FRAMES]
                self.clips.move_to_end(clip)
                while len(self.clips) > 1000:
                    self.clips.popitem(last=False)
                out["clip"] = {"id": clip, **self.session.clip_verdict(frames, matrix)}
        for out in outs:  # stored: now the followers may see them
            self.events.publish("detection", {**out, "label": None, "adaptation_correct": None})
        return outs

    def feedback(self, seq: int, task: str) -> dict | None:
        self._writable()
        with self.lock:
            done = self.session.feedback(seq, task)
        if done is not None:
            self.events.publish("feedback", done)
        return done

    def observe_image(self, data: bytes, filename: str, clip: str | None) -> dict:
        from capa.perception.frames import IMAGE_SUFFIXES, decodable

        self._writable()
        if not data:
            raise InputError("the upload is empty")
        if not decodable(data):
            raise InputError("the upload is not an image OpenCV can read (or claims too many pixels)")
        if self.perception is None:
            raise InputError("this server takes keywords only (it was started without perception)")
        from capa.perception.pipeline import perceive_paths

        # Of the client's file name only a known image extension is used: the name itself could
        # be anything (300 characters, a path, controls), and is never stored or shown.
        suffix = filename[filename.rfind(".") :].lower()[:8] if "." in filename else ""
        suffix = suffix if suffix in IMAGE_SUFFIXES else ".png"
        with tempfile.TemporaryDirectory(prefix="capa-serve-") as tmp:
            path = Path(tmp) / f"upload{suffix}"
            path.write_bytes(data)
            seen = perceive_paths([path], self.perception(), strict=True)
        words = [w for s in seen for w in s.keywords]
        return {**self.observe(words, clip, "serve:upload"), "keywords": words}
