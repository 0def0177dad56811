"""The task counts held in memory, changed as the store is changed: the detectors' snapshot
without reading millions of rows back after every observation.

`capa adapt` writes an observation's counts, tasks and names in one transaction and then
needs the AKB as it now is. Reading `task_keywords` again costs seconds on a large KB (3 s for
1.7 M counts); applying the same changes to these arrays and building the snapshot from them
gives the very same `CountsSnapshot` (same rows, columns and order as `counts_snapshot`).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import chain

import numpy as np
from sqlalchemy import Connection, select

from capa.kb.models import Keyword, Task
from capa.kb.snapshot import CountsSnapshot, check_counts

SHIFT = np.int64(2**32)  # key = task_id * SHIFT + keyword_id: sorted keys are sorted (task, keyword)


@dataclass
class LiveCounts:
    keys: np.ndarray  # (n,) sorted task_id * SHIFT + keyword_id, one per stored row with count != 0
    counts: np.ndarray  # (n,) int64
    tasks: dict[int, str]  # id -> name
    words: dict[int, str]  # keyword id -> word, for every keyword a count may name

    @classmethod
    def read(cls, conn: Connection) -> LiveCounts:
        rows = conn.exec_driver_sql("SELECT task_id, keyword_id, count FROM task_keywords WHERE count > 0").fetchall()
        try:  # np.fromiter over the flattened tuples: ~100x faster than np.array(list of tuples)
            flat = np.fromiter(chain.from_iterable(rows), dtype=np.int64, count=3 * len(rows))
        except (OverflowError, ValueError):
            check_counts(conn)
            raise
        triples = flat.reshape(-1, 3)
        keys = triples[:, 0] * SHIFT + triples[:, 1]
        order = np.argsort(keys, kind="stable")
        tasks = {int(i): n for i, n in conn.execute(select(Task.id, Task.name))}
        words = {int(i): w for i, w in conn.execute(select(Keyword.id, Keyword.word))}
        return cls(keys[order], triples[order, 2], tasks, words)

    # --- the changes the store made ------------------------------------------------------
    def add(self, task_id: int, counts: dict[int, int]) -> None:
        """c(keyword, task) += n for each (keyword id, n), as `store.add_counts` did."""
        if not counts:
            return
        keys = np.int64(task_id) * SHIFT + np.fromiter(counts, dtype=np.int64, count=len(counts))
        deltas = np.fromiter(counts.values(), dtype=np.int64, count=len(counts))
        order = np.argsort(keys)
        keys, deltas = keys[order], deltas[order]
        at = np.searchsorted(self.keys, keys)
        found = np.zeros(len(keys), dtype=bool)
        inside = at < len(self.keys)
        found[inside] = self.keys[at[inside]] == keys[inside]
        self.counts[at[found]] += deltas[found]
        if (~found).any():
            self.keys = np.insert(self.keys, at[~found], keys[~found])
            self.counts = np.insert(self.counts, at[~found], deltas[~found])

    def word(self, keyword_id: int, word: str) -> None:
        self.words[keyword_id] = word

    def task(self, task_id: int, name: str) -> None:
        """A task made, or renamed."""
        self.tasks[task_id] = name

    def drop_task(self, task_id: int) -> None:
        """The task is deleted, and its counts with it."""
        self.tasks.pop(task_id, None)
        keep = (self.keys // SHIFT) != task_id
        self.keys, self.counts = self.keys[keep], self.counts[keep]

    # --- what the detectors read ---------------------------------------------------------
    def snapshot(self, revision: int) -> CountsSnapshot:
        """What `counts_snapshot` reads from the database, built from memory."""
        live = self.counts > 0  # as the query's WHERE count > 0
        keys, counts = self.keys[live], self.counts[live]
        task_col, kw_col = keys // SHIFT, keys % SHIFT
        task_ids = np.array(sorted(self.tasks), dtype=np.int64)
        used = np.unique(kw_col)  # the vocabulary: keywords some task has counted, by id
        return CountsSnapshot(
            revision=revision,
            task_ids=task_ids,
            task_names=[self.tasks[int(t)] for t in task_ids],
            words=[self.words[int(k)] for k in used],
            rows=np.searchsorted(task_ids, task_col),
            cols=np.searchsorted(used, kw_col),
            counts=counts.astype(np.float64),
            word_ids=used,
        )
