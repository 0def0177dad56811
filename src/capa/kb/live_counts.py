"""The task counts read in one pass (`LiveCounts.read`, ~100x faster than building rows one
by one) and turned into the detectors' snapshot: what `capa adapt` reads when it first needs the
AKB, or after another process wrote it. Adapt then changes the counts matrix itself in place
(`capa.adapt.akb`); `add` is kept as the rebuild-from-memory path that
`benchmarks/adapt_counts.py` compares that against.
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

    # --- the rebuild-from-memory baseline (benchmarks/adapt_counts.py) --------------------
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
