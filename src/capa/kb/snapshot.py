"""The AKB as arrays, as the detectors read it, and the check for counts that cannot be read."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sqlalchemy import Connection, select

from capa.errors import CapaError
from capa.kb.models import Keyword, Task, TaskKeyword
from capa.limits import MAX_COUNT


@dataclass(frozen=True)
class CountsSnapshot:
    """The AKB as arrays: c(w,T) for every nonzero (task, keyword) pair, at one revision."""

    revision: int
    task_ids: np.ndarray  # (K,) database ids, row order of the matrix
    task_names: list[str]
    words: list[str]  # column order of the matrix
    rows: np.ndarray  # (nnz,) task index
    cols: np.ndarray  # (nnz,) keyword index
    counts: np.ndarray  # (nnz,) c(w,T) > 0


def check_counts(conn: Connection) -> None:
    """Counts an older capa let pass int64 (SQLite then stores a REAL): name them, and the way out."""
    bad = conn.execute(
        select(Task.name, Keyword.word).join(TaskKeyword, TaskKeyword.task_id == Task.id)
        .join(Keyword, Keyword.id == TaskKeyword.keyword_id).where(TaskKeyword.count > MAX_COUNT).limit(3)
    ).all()
    if bad:
        where = ", ".join(f"{word!r} in {task!r}" for task, word in bad)
        raise CapaError(f"the knowledge base holds counts past 2**53 ({where}), stored by an older capa; "
                        "export the other tasks (capa kb export) and rebuild, or remove those rows")
