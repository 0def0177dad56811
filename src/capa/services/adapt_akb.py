"""The AKB as one adapter changes it: the counts in memory (`LiveCounts`), changed as the
adapter changes the store, so an observation does not read the whole AKB back.

Each change is made in the step's transaction and queued for memory; `committed` applies the
queue once the transaction has committed, `rolled_back` drops it (the next step reads the AKB
again). Another process's write is noticed by the revision, and read.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

from capa.kb import adapt_store as store
from capa.kb.base import KnowledgeBase
from capa.kb.live_counts import LiveCounts
from capa.kb.store import get_revision
from capa.novelty.matrix import CountsMatrix


class LiveAKB:
    def __init__(self, kb: KnowledgeBase) -> None:
        self.kb = kb
        self.live: LiveCounts | None = None
        self.matrix: CountsMatrix | None = None
        self._changes: list[Callable[[LiveCounts], None]] = []

    def current(self) -> CountsMatrix:
        revision = self.kb.revision()
        if self.matrix is not None and self.matrix.revision == revision:
            return self.matrix
        with self.kb.begin() as conn:  # first use, or another process wrote the KB meanwhile
            self.live = LiveCounts.read(conn)
            self.matrix = CountsMatrix.from_snapshot(self.live.snapshot(get_revision(conn)))
        return self.matrix

    def begin_step(self) -> None:
        self._changes = []

    def committed(self) -> None:
        """The step's transaction committed: make the same changes to the counts in memory."""
        changes, self._changes = self._changes, []
        if self.live is None or self.matrix is None:
            return
        for change in changes:
            change(self.live)
        self.matrix = CountsMatrix.from_snapshot(self.live.snapshot(self.kb.revision()))

    def rolled_back(self) -> None:
        self._changes, self.matrix = [], None

    # --- the writes, each mirrored in memory after the commit ----------------------------
    def count(self, conn, tid: int, keywords: Counter[str], sign: int = 1) -> None:
        ids = store.count(conn, tid, keywords, sign)
        deltas = {ids[w]: sign * n for w, n in keywords.items()}
        words = {ids[w]: w for w in keywords}

        def change(live: LiveCounts) -> None:
            live.words.update(words)
            live.add(tid, deltas)

        self._changes.append(change)

    def create_task(self, conn, name: str, origin: str, parent_id: int | None) -> tuple[int, str]:
        tid, name = store.create_task(conn, name, origin, parent_id)
        self._changes.append(lambda live: live.task(tid, name))
        return tid, name

    def rename_task(self, conn, tid: int, name: str) -> None:
        store.rename_task(conn, tid, name)
        self._changes.append(lambda live: live.task(tid, name))

    def delete_task(self, conn, tid: int) -> None:
        store.delete_task(conn, tid)
        self._changes.append(lambda live: live.drop_task(tid))
