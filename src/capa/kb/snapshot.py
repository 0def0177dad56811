"""The AKB as arrays, as the detectors read it, and the check for counts that cannot be read."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from sqlalchemy import Connection, func, select

from capa.core.errors import CapaError
from capa.core.limits import MAX_COUNT
from capa.kb.models import Keyword, Task, TaskKeyword

if TYPE_CHECKING:
    from collections.abc import Iterable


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
    word_ids: np.ndarray | None = None  # (V,) the keyword id of each column, when known


def check_counts(conn: Connection) -> None:
    """Counts that cannot be read - not whole numbers (another tool wrote text or a fraction into
    the column; SQLite keeps what it is given), or past 2**53 (an older capa let int64 pass):
    name them, and the way out. Returns when there are none."""
    pairs = (
        select(Task.name, Keyword.word)
        .join(TaskKeyword, TaskKeyword.task_id == Task.id)
        .join(Keyword, Keyword.id == TaskKeyword.keyword_id)
    )
    numeric = [func.typeof(TaskKeyword.count).in_(("integer", "real"))] if conn.dialect.name == "sqlite" else []
    bad = conn.execute(pairs.where(*numeric, TaskKeyword.count > MAX_COUNT).limit(3)).all()
    if bad:
        raise CapaError(
            f"the knowledge base holds counts past 2**53 ({_where(bad)}), stored by an older capa; "
            "export the other tasks (capa kb export) and rebuild, or remove those rows"
        )
    if numeric:  # SQLite keeps whatever another tool writes into the column
        bad = conn.execute(pairs.where(func.typeof(TaskKeyword.count) != "integer").limit(3)).all()
        if bad:
            raise CapaError(
                f"the knowledge base holds counts that are not whole numbers ({_where(bad)}), written "
                "outside capa; set them to whole numbers or remove those rows"
            )


def _where(pairs: Iterable[tuple[object, object]]) -> str:
    return ", ".join(f"{str(word)[:40]!r} in {str(task)[:40]!r}" for task, word in pairs)
