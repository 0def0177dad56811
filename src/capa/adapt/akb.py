"""The AKB as one adapter changes it: the counts matrix in memory, changed as the adapter
changes the store, so an observation neither reads the whole AKB back nor rebuilds the matrix.

A step reads the counts with `current(conn)` inside its own transaction, after taking the KB's
adapt lock (`adapt_store.lock`): the revision it finds there is the latest, and no other
process's write can come between it and the step's commit. When the revision is the one in
memory the matrix is used as it is; otherwise another process wrote, and it is read again.
Each change is made in the step's transaction and noted; `committed` applies the notes to the
matrix once the transaction has committed (`CountsMatrix.with_tasks`, `with_columns`,
`with_counts`: what a fresh read would give, touching only what changed), labelled with the
revision the step's writes made; `rolled_back` drops the matrix (the next step reads it again).
Several steps in one transaction (a server's group commit) apply each step's notes before the
next (`applied`), so each reads what a commit in between would have left.
A change the in-place path does not cover - a task deleted, a word whose last count went -
also drops it, and the next step reads the store.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from capa.adapt.steps import parent_tid
from capa.kb import adapt_store as store
from capa.kb.base import KnowledgeBase
from capa.kb.live_counts import LiveCounts
from capa.kb.store import bump_revision, get_revision
from capa.novelty.matrix import CountsMatrix

if TYPE_CHECKING:
    from sqlalchemy import Connection


class LiveAKB:
    def __init__(self, kb: KnowledgeBase) -> None:
        self.kb = kb
        self.matrix: CountsMatrix | None = None
        self.word_ids = np.zeros(0, dtype=np.int64)  # keyword id of each column, ascending (as a read orders them)
        self._started: int | None = None  # the revision the step's transaction found, under the lock
        self.reads = 0  # whole reads of the store: the first, and each after a change memory could not follow
        # Task -> the task it was derived from: fixed when a task is made, so read once; forgotten
        # with the matrix (another process's write) and when a task is deleted (its id may return).
        self._parents: dict[int, int | None] = {}
        self.begin_step()

    def current(self, conn: Connection) -> CountsMatrix:
        """The counts at the revision `conn` sees; call it holding the adapt lock."""
        revision = get_revision(conn)
        self._started = revision
        if self.matrix is None or self.matrix.revision != revision:  # first use, or another process wrote
            snapshot = LiveCounts.read(conn).snapshot(revision)
            self.reads += 1
            self._parents.clear()
            assert snapshot.word_ids is not None
            self.matrix, self.word_ids = CountsMatrix.from_snapshot(snapshot), snapshot.word_ids
        return self.matrix

    def begin_step(self) -> None:
        self._increments: Counter[tuple[int, int]] = Counter()  # (task id, keyword id) -> delta
        self._words: dict[int, str] = {}
        self._tasks: dict[int, str] = {}  # made or renamed
        self._dropped = False
        self._dirty = False  # written, not yet given a revision
        self._made: int | None = None  # the revision the step's writes made
        self._group_dirty = False  # an earlier step of this transaction wrote (its revision comes at the end)

    def committed(self) -> None:
        """The step's transaction committed: make the same changes to the matrix in memory."""
        made = self._made
        if self.matrix is None or made is None:  # nothing written, or nothing held
            self.begin_step()
            return
        if self._dropped or self._started != self.matrix.revision:
            self.matrix = None
        else:
            self.matrix = self._changed(self.matrix, made)
        self.begin_step()

    def rolled_back(self) -> None:
        self.begin_step()
        self.matrix = None

    def _changed(self, m: CountsMatrix, made: int) -> CountsMatrix | None:
        if self._tasks:  # made or renamed (most steps neither)
            rows_of = {int(t): i for i, t in enumerate(m.task_ids)}
            new = sorted(t for t in self._tasks if t not in rows_of)
            if new and len(m.task_ids) and new[0] < int(m.task_ids[-1]):
                return None  # a task id below the newest: not where a read would put it
            m = m.with_tasks(
                new,
                [self._tasks[t] for t in new],
                {rows_of[t]: n for t, n in self._tasks.items() if t in rows_of},
                made,
            )
        pairs = [(t, k, d) for (t, k), d in self._increments.items() if d != 0]
        if not pairs:
            return replace(m, revision=made)
        tasks, kids, deltas = (np.array(x, dtype=np.int64) for x in zip(*pairs))
        at = np.minimum(np.searchsorted(self.word_ids, kids), max(len(self.word_ids) - 1, 0))
        present = set(kids[self.word_ids[at] == kids].tolist()) if len(self.word_ids) else set()
        fresh = sorted({int(k) for k, d in zip(kids, deltas) if d > 0} - present)  # words no task had
        if fresh:
            at = np.searchsorted(self.word_ids, fresh)
            m = m.with_columns(at, [self._words[k] for k in fresh])
            self.word_ids = np.insert(self.word_ids, at, fresh)
        cols = np.searchsorted(self.word_ids, kids)
        if (cols >= len(self.word_ids)).any() or (
            self.word_ids[np.minimum(cols, len(self.word_ids) - 1)] != kids
        ).any():
            return None  # a count taken from a word no task has: the store holds what memory cannot say
        m = m.with_counts(np.searchsorted(m.task_ids, tasks), cols, deltas, made)
        if (np.diff(m.indptr)[cols] == 0).any():
            return None  # a word lost its last count: a read leaves its column out
        return m

    def _wrote(self, conn: Connection) -> None:
        self._dirty = True

    def finish(self, conn: Connection) -> None:
        """The step's writes are made: advance the revision once for all of them (detectors'
        caches and other processes key on it), inside the step's transaction."""
        if self._dirty or self._group_dirty:
            self._made = bump_revision(conn)

    def applied(self, conn: Connection) -> CountsMatrix:
        """The step's writes applied to the matrix in memory, inside the transaction: the next
        step of a group (`Adapter.steps`) reads the counts this one left, as it would after a
        commit. The revision advances once, when the group's transaction ends (`finish`); till
        then the matrix keeps the one the group found. A rollback still drops the matrix."""
        wrote = self._dirty or self._group_dirty
        if self._dirty:
            held = self.matrix is not None and not self._dropped and self._started == self.matrix.revision
            assert self._started is not None  # a step reads the counts (`current`) before it writes
            self.matrix = self._changed(self.matrix, self._started) if held and self.matrix is not None else None
        self.begin_step()
        self._group_dirty = wrote
        return self.matrix if self.matrix is not None else self.current(conn)

    def tasks_changed(self) -> bool:
        """This step made, renamed or deleted a task."""
        return bool(self._tasks) or self._dropped

    def parent(self, conn: Connection, tid: int | None) -> int | None:
        """The task `tid` was derived from (None: none, or no task)."""
        if tid is None:
            return None
        if tid not in self._parents:
            self._parents[tid] = parent_tid(conn, tid)
        return self._parents[tid]

    def named(self, tid: int) -> str | None:
        """The name of a task this step made or renamed."""
        return self._tasks.get(tid)

    def named_ids(self) -> dict[str, int]:
        return {name: tid for tid, name in self._tasks.items()}

    def _ids_held(self, keywords: Counter[str]) -> dict[str, int] | None:
        """The keyword ids of `keywords` when the matrix in memory has them all (it holds every
        word some task has counted); None if one is new to it, and the store says."""
        m = self.matrix
        if m is None or self._started != m.revision or self._dropped:
            return None
        cols = [m.vocab.get(w) for w in keywords]
        if any(c is None for c in cols):
            return None
        return {w: int(self.word_ids[c]) for w, c in zip(keywords, cols)}

    # --- the writes, each noted for the matrix after the commit --------------------------
    def count(self, conn: Connection, tid: int, keywords: Counter[str], sign: int = 1) -> None:
        ids = store.count(conn, tid, keywords, sign, bump=False, known=self._ids_held(keywords))
        for word, n in keywords.items():
            self._increments[(tid, ids[word])] += sign * n
            self._words[ids[word]] = word
        self._wrote(conn)

    def create_task(self, conn: Connection, name: str, origin: str, parent_id: int | None) -> tuple[int, str]:
        tid, name = store.create_task(conn, name, origin, parent_id)
        self._tasks[tid] = name
        self._wrote(conn)
        return tid, name

    def rename_task(self, conn: Connection, tid: int, name: str) -> None:
        store.rename_task(conn, tid, name, bump=False)
        self._tasks[tid] = name
        self._wrote(conn)

    def delete_task(self, conn: Connection, tid: int) -> None:
        store.delete_task(conn, tid, bump=False)
        self._parents.clear()
        self._dropped = True
        self._wrote(conn)
