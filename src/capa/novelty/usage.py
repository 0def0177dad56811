"""Which tasks use a word: the measure that tells a task's own words from the scene words
every task shows, read by `breadth` (an unrelated task's known words lean towards words many
tasks use) and by the self-fit (a removed task's own words become unseen ones).

A task uses a word it has counts of. Where the vocabulary is small, every task has nearly
every word (family world 24: 13 tasks of 140 words from a vocabulary of 135), and "the tasks
that have it" no longer tells one task's words from the room's: the tasks differ only in how
often they show each word. There a task uses the words it shows at least as often as its own
mean count, and the room's words, frequent in every task, stay the ones most tasks use.

Which of the two is read, the KB's self-fit decides once (`shares_vocabulary`) and stores
(`HypothesesParams.by_rate`), so that detection reads one measure while `adapt` adds tasks:
the rate-based use wherever the words fewer than half the tasks have carry less than half of
the occurrences that the words fewer than half the tasks use by rate carry (family worlds 24
and 47: 0.19-0.23; the activity worlds 0.74-0.77, the pseudo world 0.36; docs/novelty.md,
"A vocabulary every task shares").
"""

from __future__ import annotations

import numpy as np

from capa.novelty.matrix import CountsMatrix

# Below this ratio of the two measures' task-specific occurrences, the tasks share their words.
SHARED_VOCABULARY = 0.5


def _had(matrix: CountsMatrix) -> np.ndarray:
    """(V,) tasks with any count of the word."""
    return np.diff(matrix.indptr).astype(np.float64)


def _by_rate(matrix: CountsMatrix) -> np.ndarray:
    """(V,) tasks showing the word at least as often as their mean count over their words."""
    mean = matrix.totals / np.maximum(matrix.sizes, 1.0)
    used = matrix.counts >= mean[matrix.task_index]
    return np.bincount(matrix.entry_columns(), weights=used.astype(np.float64), minlength=matrix.n_words)


def shares_vocabulary(matrix: CountsMatrix) -> bool:
    """Whether the KB's tasks share their vocabulary, so that use is read by rate."""
    half = matrix.n_tasks / 2
    own_had = float(matrix.word_totals[_had(matrix) < half].sum())
    own_by_rate = float(matrix.word_totals[_by_rate(matrix) < half].sum())
    return own_had < SHARED_VOCABULARY * own_by_rate


def users(matrix: CountsMatrix, by_rate: bool) -> np.ndarray:
    """(V,) how many tasks use each word (at least 1): the tasks that have it, or with
    `by_rate` those that show it at their mean count or more; cached per KB snapshot."""
    key = ("usage-users", by_rate)
    if key not in matrix.derived:
        matrix.derived[key] = np.maximum(_by_rate(matrix) if by_rate else _had(matrix), 1.0)
    return matrix.derived[key]
