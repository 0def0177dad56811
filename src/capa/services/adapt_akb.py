"""The AKB as one adapter changes it: the counts in memory (`LiveCounts`), changed as the
adapter changes the store, so an observation does not read the whole AKB back.

A step reads the counts with `current(conn)` inside its own transaction, after taking the KB's
adapt lock (`adapt_store.lock`): the revision it finds there is the latest, and no other
process's write can come between it and the step's commit. When the revision is the one in
memory the counts are used as they are; otherwise another process wrote, and they are read
again. Each change is made in the step's transaction and queued for memory; `committed`
applies the queue once the transaction has committed, labelled with the revision the step's
writes made; `rolled_back` drops the counts (the next step reads them again).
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
        self._started: int | None = None  # the revision the step's transaction found, under the lock
        self._made: int | None = None  # the revision its writes made

    def current(self, conn) -> CountsMatrix:
        """The counts at the revision `conn` sees; call it holding the adapt lock."""
        revision = get_revision(conn)
        self._started = revision
        if self.matrix is None or self.matrix.revision != revision:  # first use, or another process wrote
            self.live = LiveCounts.read(conn)
            self.matrix = CountsMatrix.from_snapshot(self.live.snapshot(revision))
        return self.matrix

    def begin_step(self) -> None:
        self._changes, self._started, self._made = [], None, None

    def committed(self) -> None:
        """The step's transaction committed: make the same changes to the counts in memory."""
        changes, started, made = self._changes, self._started, self._made
        self.begin_step()
        if self.live is None or self.matrix is None or not changes:
            return
        if started != self.matrix.revision or made is None:  # not read under the lock: read it all again
            self.live = self.matrix = None
            return
        for change in changes:
            change(self.live)
        self.matrix = CountsMatrix.from_snapshot(self.live.snapshot(made))

    def rolled_back(self) -> None:
        self.begin_step()
        self.matrix = None

    def _wrote(self, conn, change: Callable[[LiveCounts], None]) -> None:
        self._made = get_revision(conn)  # this transaction's own: the revision row is ours until commit
        self._changes.append(change)

    # --- the writes, each mirrored in memory after the commit ----------------------------
    def count(self, conn, tid: int, keywords: Counter[str], sign: int = 1) -> None:
        ids = store.count(conn, tid, keywords, sign)
        deltas = {ids[w]: sign * n for w, n in keywords.items()}
        words = {ids[w]: w for w in keywords}

        def change(live: LiveCounts) -> None:
            live.words.update(words)
            live.add(tid, deltas)

        self._wrote(conn, change)

    def create_task(self, conn, name: str, origin: str, parent_id: int | None) -> tuple[int, str]:
        tid, name = store.create_task(conn, name, origin, parent_id)
        self._wrote(conn, lambda live: live.task(tid, name))
        return tid, name

    def rename_task(self, conn, tid: int, name: str) -> None:
        store.rename_task(conn, tid, name)
        self._wrote(conn, lambda live: live.task(tid, name))

    def delete_task(self, conn, tid: int) -> None:
        store.delete_task(conn, tid)
        self._wrote(conn, lambda live: live.drop_task(tid))
