"""The counts matrix changed in place (`with_tasks`, `with_columns`, `with_counts`) is the matrix
a fresh build from the changed counts gives, array for array (issue 27, part 1)."""

from __future__ import annotations

import numpy as np
import pytest

from capa.novelty.matrix import CountsMatrix

FIELDS = ("indptr", "task_index", "counts", "log_counts", "totals", "log_totals", "sizes", "word_totals")


def _build(dense: np.ndarray, names: list[str], words: list[str], ids: np.ndarray) -> CountsMatrix:
    used = dense.sum(axis=0) > 0
    r, c = np.nonzero(dense[:, used])
    return CountsMatrix.from_triples(
        names, [w for w, u in zip(words, used) if u], r, c, dense[:, used][r, c], task_ids=ids
    )


def _same(got: CountsMatrix, want: CountsMatrix) -> None:
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    assert got.task_names == want.task_names and list(got.vocab) == list(want.vocab)
    assert list(got.vocab.values()) == list(range(got.n_words)) and got.grand_total == want.grand_total
    np.testing.assert_array_equal(got.task_ids, want.task_ids)


@pytest.mark.parametrize("seed", range(4))
def test_changed_in_place_equals_built_afresh(seed):
    rng = np.random.default_rng(seed)
    for _ in range(300):
        k, v = int(rng.integers(1, 6)), int(rng.integers(2, 9))
        names, words = [f"t{i}" for i in range(k)], [f"w{j}" for j in range(v)]
        ids = np.arange(1, k + 1) * 3
        dense = rng.integers(0, 4, size=(k, v)) * (rng.random((k, v)) < 0.5)
        if not dense.any():
            dense[0, 0] = 1
        before = _build(dense, names, words, ids)
        # New tasks (ids above the others), renames, words that gain their first counts, counts
        # that grow, appear and vanish.
        grown = int(rng.integers(0, 3))
        new_ids, new_names = [int(ids[-1]) + 3 * (j + 1) for j in range(grown)], [f"n{j}" for j in range(grown)]
        renamed = {int(rng.integers(k)): "renamed"} if rng.random() < 0.3 else {}
        after = np.vstack([dense, np.zeros((grown, v), dtype=dense.dtype)])
        changes: dict[tuple[int, int], int] = {}
        for _ in range(int(rng.integers(1, 8))):
            row, col = int(rng.integers(k + grown)), int(rng.integers(v))
            delta = int(rng.integers(-after[row, col], 4)) if after[row, col] else int(rng.integers(1, 4))
            if delta and (row, col) not in changes:
                changes[(row, col)] = delta
                after[row, col] += delta
        used_before, used_after = dense.sum(axis=0) > 0, after.sum(axis=0) > 0
        if (used_before & ~used_after).any():
            continue  # a word losing its last count: the caller reads the store again instead
        all_names = [renamed.get(i, n) for i, n in enumerate(names)] + new_names
        want = _build(after, all_names, words, np.concatenate([ids, new_ids]))
        got = before.with_tasks(new_ids, new_names, renamed, revision=5)
        fresh = np.flatnonzero(used_after & ~used_before)
        columns = np.flatnonzero(used_before)  # word index of each old column
        got = got.with_columns(np.searchsorted(columns, fresh), [words[j] for j in fresh])
        columns = np.flatnonzero(used_after)
        if changes:
            rows, cols = zip(*changes)
            got = got.with_counts(np.array(rows), np.searchsorted(columns, cols), np.array(list(changes.values())), 5)
        _same(got, want)
        assert got.revision == 5 and got.derived == {}
