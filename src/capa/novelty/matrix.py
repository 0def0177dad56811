"""The AKB counts as an in-memory sparse matrix, column-major, for fast per-word gathers.

A 20-word observation touches 20 columns; holding c(w,T) by keyword (CSC) makes the gather
a few slices, so detection costs O(entries in those columns), not O(tasks x vocabulary).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from capa.kb.snapshot import CountsSnapshot

if TYPE_CHECKING:
    from collections.abc import Sequence

    from numpy.typing import ArrayLike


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
            snap.task_names,
            snap.words,
            snap.rows,
            snap.cols,
            snap.counts,
            revision=snap.revision,
            task_ids=snap.task_ids,
        )

    @classmethod
    def from_triples(
        cls,
        task_names: Sequence[str],
        words: Sequence[str],
        rows: ArrayLike,
        cols: ArrayLike,
        counts: ArrayLike,
        *,
        revision: int = 0,
        task_ids: Sequence[int] | np.ndarray | None = None,
    ) -> CountsMatrix:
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
    def from_columns(
        cls,
        task_names: Sequence[str],
        task_ids: Sequence[int],
        words: Sequence[str],
        indptr: np.ndarray,
        task_index: np.ndarray,
        counts: np.ndarray,
        *,
        revision: int = 0,
    ) -> CountsMatrix:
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

    def gather(self, word_ids: np.ndarray, owner: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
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

    # --- changed, without reading or sorting everything again --------------------------
    # `capa adapt` changes a few counts per observation; rebuilding the matrix (a sort of every
    # entry) cost hundreds of ms at 1 000 tasks x 100 000 words. These give the matrix a fresh
    # build would give, touching only what changed: O(tasks + words) for new rows and columns,
    # O(changes) for counts that exist, one O(entries) copy when entries appear or vanish.
    def with_tasks(self, task_ids: list[int], names: list[str], renamed: dict[int, str], revision: int) -> CountsMatrix:
        """Rows appended for new tasks (ids above every row's, as the store gives them) and
        rows renamed ({row: name}); their totals start at 0."""
        n = len(task_ids)
        task_names = list(self.task_names)
        for row, name in renamed.items():
            task_names[row] = name
        zeros = np.zeros(n)
        return CountsMatrix(
            revision=revision,
            task_names=task_names + list(names),
            task_ids=np.concatenate([self.task_ids, np.asarray(task_ids, dtype=self.task_ids.dtype)]),
            vocab=self.vocab,
            indptr=self.indptr,
            task_index=self.task_index,
            counts=self.counts,
            log_counts=self.log_counts,
            totals=np.concatenate([self.totals, zeros]),
            log_totals=np.concatenate([self.log_totals, zeros]),
            sizes=np.concatenate([self.sizes, zeros]),
            word_totals=self.word_totals,
            grand_total=self.grand_total,
        )

    def with_columns(self, at: np.ndarray, words: list[str]) -> CountsMatrix:
        """Empty columns for `words`, each inserted before old column at[j] (sorted; n_words
        appends): where a fresh build puts them."""
        if not words:
            return self
        at = np.asarray(at, dtype=np.int64)
        sizes = np.insert(np.diff(self.indptr), at, 0)
        indptr = np.zeros(len(sizes) + 1, dtype=np.int64)
        np.cumsum(sizes, out=indptr[1:])
        if len(at) and at.min() >= self.n_words:  # all appended: the dict grows, the order stays
            vocab = dict(self.vocab)
            vocab.update((w, self.n_words + j) for j, w in enumerate(words))
        else:
            ordered = list(self.vocab)
            for j, (place, word) in enumerate(zip(at.tolist(), words)):
                ordered.insert(place + j, word)
            vocab = {w: i for i, w in enumerate(ordered)}
        return CountsMatrix(
            revision=self.revision,
            task_names=self.task_names,
            task_ids=self.task_ids,
            vocab=vocab,
            indptr=indptr,
            task_index=self.task_index,
            counts=self.counts,
            log_counts=self.log_counts,
            totals=self.totals,
            log_totals=self.log_totals,
            sizes=self.sizes,
            word_totals=np.insert(self.word_totals, at, 0.0),
            grand_total=self.grand_total,
        )

    def with_counts(self, rows: np.ndarray, cols: np.ndarray, deltas: np.ndarray, revision: int) -> CountsMatrix:
        """c(cols[j], rows[j]) += deltas[j] (each pair once); an entry that reaches 0 leaves."""
        rows, cols = np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)
        deltas = np.asarray(deltas, dtype=np.float64)
        # Where each pair is, or would go, in its column's rows (sorted within the column).
        pos = np.empty(len(rows), dtype=np.int64)
        for j, (row, col) in enumerate(zip(rows.tolist(), cols.tolist())):
            start, end = self.indptr[col], self.indptr[col + 1]
            pos[j] = start + np.searchsorted(self.task_index[start:end], row)
        found = (pos < len(self.task_index)) & (pos < self.indptr[cols + 1])
        found[found] = self.task_index[pos[found]] == rows[found]
        counts, log_counts = self.counts.copy(), self.log_counts.copy()
        counts[pos[found]] += deltas[found]
        log_counts[pos[found]] = np.log(np.maximum(counts[pos[found]], 1e-300))
        task_index = self.task_index
        sizes = self.sizes.copy()
        column_sizes = np.diff(self.indptr)
        gone = pos[found][counts[pos[found]] <= 0]
        if len(gone):
            np.subtract.at(sizes, task_index[gone], 1)
            np.subtract.at(column_sizes, np.searchsorted(self.indptr, gone, side="right") - 1, 1)
        new = ~found & (deltas > 0)
        if new.any():
            order = np.lexsort((rows[new], cols[new], pos[new]))  # at one position: by column, then row
            at, new_rows, new_cols = pos[new][order], rows[new][order], cols[new][order]
            values = deltas[new][order]
            task_index = np.insert(task_index, at, new_rows)
            counts = np.insert(counts, at, values)
            log_counts = np.insert(log_counts, at, np.log(values))
            np.add.at(sizes, new_rows, 1)
            np.add.at(column_sizes, new_cols, 1)
            if len(gone):  # positions of the removed entries, moved by the inserts before them
                gone = gone + np.searchsorted(at, gone, side="right")
        if len(gone):
            keep = np.ones(len(counts), dtype=bool)
            keep[gone] = False
            task_index, counts, log_counts = task_index[keep], counts[keep], log_counts[keep]
        indptr = self.indptr
        if len(gone) or new.any():
            indptr = np.zeros(len(column_sizes) + 1, dtype=np.int64)
            np.cumsum(column_sizes, out=indptr[1:])
        applied = found | new
        totals = self.totals.copy()
        np.add.at(totals, rows[applied], deltas[applied])
        word_totals = self.word_totals.copy()
        np.add.at(word_totals, cols[applied], deltas[applied])
        return CountsMatrix(
            revision=revision,
            task_names=self.task_names,
            task_ids=self.task_ids,
            vocab=self.vocab,
            indptr=indptr,
            task_index=task_index,
            counts=counts,
            log_counts=log_counts,
            totals=totals,
            log_totals=np.log(np.maximum(totals, 1.0)),
            sizes=sizes,
            word_totals=word_totals,
            grand_total=self.grand_total + float(deltas[applied].sum()),
        )
