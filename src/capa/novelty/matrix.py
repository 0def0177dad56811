"""The AKB counts as an in-memory sparse matrix, column-major, for fast per-word gathers.

A 20-word observation touches 20 columns; holding c(w,T) by keyword (CSC) makes the gather
a few slices, so detection costs O(entries in those columns), not O(tasks x vocabulary).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from capa.kb.snapshot import CountsSnapshot


@dataclass(frozen=True)
class CountsMatrix:
    revision: int
    task_names: list[str]
    task_ids: np.ndarray  # (K,) database ids
    vocab: dict[str, int]  # keyword -> column
    indptr: np.ndarray  # (V+1,) column starts
    task_index: np.ndarray  # (nnz,) row of each entry, grouped by column
    counts: np.ndarray  # (nnz,) c(w,T) > 0
    log_counts: np.ndarray  # (nnz,) log c(w,T), precomputed: detection reads it per entry
    totals: np.ndarray  # (K,) N_i = sum of c(., T_i)
    log_totals: np.ndarray  # (K,) log N_i (0 for a task with no counts)
    sizes: np.ndarray  # (K,) |V_i|
    word_totals: np.ndarray  # (V,) sum over tasks of c(w, .)
    grand_total: float  # sum of all counts
    # Per-entry arrays that depend on a detector parameter, computed once per value.
    derived: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def n_tasks(self) -> int:
        return len(self.task_names)

    @property
    def n_words(self) -> int:
        return len(self.vocab)

    @classmethod
    def from_snapshot(cls, snap: CountsSnapshot) -> CountsMatrix:
        return cls.from_triples(
            snap.task_names, snap.words, snap.rows, snap.cols, snap.counts,
            revision=snap.revision, task_ids=snap.task_ids,
        )

    @classmethod
    def from_triples(cls, task_names, words, rows, cols, counts, *, revision=0, task_ids=None):
        k, v = len(task_names), len(words)
        rows = np.asarray(rows, dtype=np.int64)
        cols = np.asarray(cols, dtype=np.int64)
        counts = np.asarray(counts, dtype=np.float64)
        order = np.lexsort((rows, cols))
        rows, cols, counts = rows[order], cols[order], counts[order]
        indptr = np.zeros(v + 1, dtype=np.int64)
        np.cumsum(np.bincount(cols, minlength=v), out=indptr[1:])
        totals = np.bincount(rows, weights=counts, minlength=k)
        # A task without counts has no entries, so its product is masked to -inf (or is
        # the empty product); log 1 keeps inf - inf out of the arithmetic before the mask.
        log_totals = np.log(np.maximum(totals, 1.0))
        return cls(
            revision=revision,
            task_names=list(task_names),
            task_ids=np.arange(k) if task_ids is None else np.asarray(task_ids),
            vocab={w: i for i, w in enumerate(words)},
            indptr=indptr,
            task_index=rows,
            counts=counts,
            log_counts=np.log(counts),
            totals=totals,
            log_totals=log_totals,
            sizes=np.bincount(rows, minlength=k).astype(np.float64),
            word_totals=np.bincount(cols, weights=counts, minlength=v),
            grand_total=float(counts.sum()),
        )

    @classmethod
    def from_columns(cls, task_names, task_ids, words, indptr, task_index, counts, *, revision=0) -> CountsMatrix:
        """From the column-major arrays themselves (a persisted snapshot): no sort, no SQL."""
        k, v = len(task_names), len(words)
        task_index = np.asarray(task_index, dtype=np.int64)
        counts = np.asarray(counts, dtype=np.float64)
        totals = np.bincount(task_index, weights=counts, minlength=k)
        columns = np.repeat(np.arange(v), np.diff(indptr))
        matrix = cls(
            revision=revision,
            task_names=list(task_names),
            task_ids=np.asarray(task_ids),
            vocab={w: i for i, w in enumerate(words)},
            indptr=np.asarray(indptr, dtype=np.int64),
            task_index=task_index,
            counts=counts,
            log_counts=np.log(counts),
            totals=totals,
            log_totals=np.log(np.maximum(totals, 1.0)),
            sizes=np.bincount(task_index, minlength=k).astype(np.float64),
            word_totals=np.bincount(columns, weights=counts, minlength=v),
            grand_total=float(counts.sum()),
        )
        matrix.derived["columns"] = columns
        return matrix

    @classmethod
    def from_dict(cls, table: dict[str, dict[str, int]]) -> CountsMatrix:
        """{task: {word: count}}: for tests and worked examples."""
        names = list(table)
        words = sorted({w for counts in table.values() for w in counts})
        index = {w: i for i, w in enumerate(words)}
        trip = [(t, index[w], c) for t, n in enumerate(names) for w, c in table[n].items() if c > 0]
        rows, cols, counts = zip(*trip) if trip else ((), (), ())
        return cls.from_triples(names, words, rows, cols, counts)

    def entry_columns(self) -> np.ndarray:
        """The keyword column of every entry (entries are grouped by column)."""
        if "columns" not in self.derived:
            self.derived["columns"] = np.repeat(np.arange(self.n_words), np.diff(self.indptr))
        return self.derived["columns"]

    def gather(self, word_ids: np.ndarray, owner: np.ndarray):
        """Nonzero entries of the columns `word_ids`: (owner of each entry, task, word, position).

        `owner[j]` says which observation of a batch word_ids[j] belongs to; `position`
        indexes `counts` and `log_counts`.
        """
        starts = self.indptr[word_ids]
        lengths = self.indptr[word_ids + 1] - starts
        total = int(lengths.sum())
        # Entry positions: for each column, starts[j] .. starts[j] + lengths[j] - 1.
        offsets = np.repeat(starts - np.cumsum(lengths) + lengths, lengths)
        positions = offsets + np.arange(total)
        return np.repeat(owner, lengths), self.task_index[positions], np.repeat(word_ids, lengths), positions
