"""The AKB as one adapter changes it: the counts in memory (`LiveCounts`), changed as the
adapter changes the store, so an observation does not read the whole AKB back.

Each change is made in the step's transaction and queued for memory; `committed` applies the
queue once the transaction has committed, `rolled_back` drops it (the next step reads the AKB
again). Another process's write is noticed by the revision, and read. The revision the counts
in memory are labelled with is read inside the step's own transaction - the one it started
from (locked at its first write) and the one its writes made - never after the commit, when
another process's write could have come between and been labelled as read (issue 32): a step
that did not start from the revision in memory drops it, and the next reads the AKB again.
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
        self._started: int | None = None  # the revision the step's transaction found, at its first write
        self._made: int | None = None  # the revision its writes made

    def current(self) -> CountsMatrix:
        revision = self.kb.revision()
        if self.matrix is not None and self.matrix.revision == revision:
            return self.matrix
        with self.kb.begin() as conn:  # first use, or another process wrote the KB meanwhile
            self.live = LiveCounts.read(conn)
            self.matrix = CountsMatrix.from_snapshot(self.live.snapshot(get_revision(conn)))
        return self.matrix

    def begin_step(self) -> None:
        self._changes, self._started, self._made = [], None, None

    def committed(self) -> None:
        """The step's transaction committed: make the same changes to the counts in memory."""
        changes, started, made = self._changes, self._started, self._made
        self.begin_step()
        if self.live is None or self.matrix is None or not changes:
            return
        if started != self.matrix.revision or made is None:  # another process wrote first: read it all again
            self.live = self.matrix = None
            return
        for change in changes:
            change(self.live)
        self.matrix = CountsMatrix.from_snapshot(self.live.snapshot(made))

    def rolled_back(self) -> None:
        self.begin_step()
        self.matrix = None

    def _writing(self, conn) -> None:
        if self._started is None:
            self._started = get_revision(conn, lock=True)

    def _wrote(self, conn, change: Callable[[LiveCounts], None]) -> None:
        self._made = get_revision(conn)  # this transaction's own: the revision row is ours until commit
        self._changes.append(change)

    # --- the writes, each mirrored in memory after the commit ----------------------------
    def count(self, conn, tid: int, keywords: Counter[str], sign: int = 1) -> None:
        self._writing(conn)
        ids = store.count(conn, tid, keywords, sign)
        deltas = {ids[w]: sign * n for w, n in keywords.items()}
        words = {ids[w]: w for w in keywords}

        def change(live: LiveCounts) -> None:
            live.words.update(words)
            live.add(tid, deltas)

        self._wrote(conn, change)

    def create_task(self, conn, name: str, origin: str, parent_id: int | None) -> tuple[int, str]:
        self._writing(conn)
        tid, name = store.create_task(conn, name, origin, parent_id)
        self._wrote(conn, lambda live: live.task(tid, name))
        return tid, name

    def rename_task(self, conn, tid: int, name: str) -> None:
        self._writing(conn)
        store.rename_task(conn, tid, name)
        self._wrote(conn, lambda live: live.task(tid, name))

    def delete_task(self, conn, tid: int) -> None:
        self._writing(conn)
        store.delete_task(conn, tid)
        self._wrote(conn, lambda live: live.drop_task(tid))
