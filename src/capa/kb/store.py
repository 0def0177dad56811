"""Writes to the knowledge base: observations, their keywords, and the task counts.

Everything here is set-based Core SQL that runs on SQLite and PostgreSQL alike; the only
dialect-specific piece, INSERT ... ON CONFLICT, is chosen per dialect in `_insert`.
Each batch is one transaction: a crash leaves whole batches or nothing, and because
observations are identified by content hash, a re-run picks up exactly where it stopped.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from sqlalchemy import Connection, func, select, update

from capa.errors import CapaError
from capa.kb.models import (
    Keyword,
    Meta,
    Observation,
    ObservationKeyword,
    Task,
    TaskKeyword,
    utcnow,
)
from capa.kb.records import ObservationRecord

CHUNK = 500  # bound parameters per IN (...) list; SQLite allows 32 766, PostgreSQL 65 535


def _insert(conn: Connection, table):
    name = conn.dialect.name
    if name == "sqlite":
        from sqlalchemy.dialects.sqlite import insert
    elif name == "postgresql":
        from sqlalchemy.dialects.postgresql import insert
    else:
        raise CapaError(f"capa supports SQLite and PostgreSQL, not {name}")
    return insert(table)


def _chunks(items: Sequence, size: int = CHUNK) -> Iterable[Sequence]:
    for start in range(0, len(items), size):
        yield items[start : start + size]


@dataclass
class BatchResult:
    added: int = 0
    skipped: int = 0
    increments: int = 0
    new_tasks: int = 0
    new_keywords: int = 0

    def __iadd__(self, other: "BatchResult") -> "BatchResult":
        self.added += other.added
        self.skipped += other.skipped
        self.increments += other.increments
        self.new_tasks += other.new_tasks
        self.new_keywords += other.new_keywords
        return self


def get_revision(conn: Connection) -> int:
    value = conn.scalar(select(Meta.value).where(Meta.key == "revision"))
    return int(value) if value is not None else 0


def bump_revision(conn: Connection) -> int:
    """Advance the counts revision inside the caller's transaction (detector caches key on it)."""
    new = get_revision(conn) + 1
    stmt = _insert(conn, Meta.__table__).values(key="revision", value=str(new))
    conn.execute(stmt.on_conflict_do_update(index_elements=["key"], set_={"value": str(new)}))
    return new


def ensure_ids(conn: Connection, model, column: str, values: Iterable[str], **defaults) -> tuple[dict[str, int], int]:
    """Ids of `values` in `model`, inserting the missing ones; returns (ids, how many were new)."""
    wanted = sorted(set(values))
    col = getattr(model, column)
    ids: dict[str, int] = {}
    for part in _chunks(wanted):
        ids.update(conn.execute(select(col, model.id).where(col.in_(part))).all())
    missing = [v for v in wanted if v not in ids]
    if missing:
        stmt = _insert(conn, model.__table__).on_conflict_do_nothing(index_elements=[column])
        conn.execute(stmt, [{column: v, **defaults} for v in missing])
        for part in _chunks(missing):
            ids.update(conn.execute(select(col, model.id).where(col.in_(part))).all())
    return ids, len(missing)


def add_counts(conn: Connection, increments: Counter[tuple[int, int]]) -> None:
    """c(w,T) += n for every ((task_id, keyword_id), n), as one upsert."""
    if not increments:
        return
    table = TaskKeyword.__table__
    stmt = _insert(conn, table)
    stmt = stmt.on_conflict_do_update(
        index_elements=["task_id", "keyword_id"],
        set_={"count": table.c.count + stmt.excluded["count"]},
    )
    rows = [{"task_id": t, "keyword_id": k, "count": n} for (t, k), n in increments.items()]
    conn.execute(stmt, rows)


def add_observations(
    conn: Connection, records: Sequence[ObservationRecord], kind: str, *, count: bool
) -> tuple[BatchResult, list[int | None]]:
    """Store `records` not stored before; with `count`, add labelled ones to the task counts.

    Returns the batch totals and, per record, its observation id (old or new).
    """
    result = BatchResult()
    hashes = [r.identity(kind) for r in records]
    existing: dict[str, int] = {}
    for part in _chunks(hashes):
        existing.update(
            conn.execute(
                select(Observation.content_hash, Observation.id).where(
                    Observation.content_hash.in_(part)
                )
            ).all()
        )
    fresh: dict[str, ObservationRecord] = {}
    for h, r in zip(hashes, records):
        if h not in existing and h not in fresh:
            fresh[h] = r
    result.skipped = len(records) - len(fresh)
    if fresh:
        words = {w for r in fresh.values() for w in r.keywords}
        keyword_ids, result.new_keywords = ensure_ids(conn, Keyword, "word", words)
        labels = {r.label for r in fresh.values() if r.label}
        task_ids: dict[str, int] = {}
        if count and labels:
            task_ids, result.new_tasks = ensure_ids(
                conn, Task, "name", labels, origin="isolated", created_at=utcnow()
            )
        now = utcnow()
        rows = [
            {
                "content_hash": h,
                "kind": kind,
                "source": r.source,
                "frame_index": r.frame_index,
                "frame_time": r.frame_time,
                "label": r.label,
                "description": r.description,
                "backend": r.backend,
                "model": r.model,
                "counted": bool(count and r.label),
                "created_at": now,
            }
            for h, r in fresh.items()
        ]
        stmt = _insert(conn, Observation.__table__).returning(
            Observation.id, sort_by_parameter_order=True
        )
        new_ids = list(conn.scalars(stmt, rows))
        links = []
        increments: Counter[tuple[int, int]] = Counter()
        for obs_id, r in zip(new_ids, fresh.values()):
            for word, n in r.keywords.items():
                kid = keyword_ids[word]
                links.append({"observation_id": obs_id, "keyword_id": kid, "count": n})
                if count and r.label:
                    increments[(task_ids[r.label], kid)] += n
        if links:
            conn.execute(_insert(conn, ObservationKeyword.__table__), links)
        add_counts(conn, increments)
        result.added = len(new_ids)
        result.increments = sum(increments.values())
        if increments:
            bump_revision(conn)
        existing.update(zip(fresh.keys(), new_ids))
    return result, [existing.get(h) for h in hashes]


def pending_observation_ids(conn: Connection, kinds: Sequence[str]) -> list[int]:
    """Labelled observations of `kinds` whose keywords are not yet in the task counts."""
    stmt = (
        select(Observation.id)
        .where(Observation.kind.in_(kinds), Observation.counted.is_(False))
        .where(Observation.label.is_not(None))
        .order_by(Observation.id)
    )
    return list(conn.scalars(stmt))


def count_observations(conn: Connection, ids: Sequence[int]) -> BatchResult:
    """Add stored observations `ids` to the task counts and mark them counted (one transaction)."""
    result = BatchResult()
    if not ids:
        return result
    labels = set()
    for part in _chunks(ids):
        labels.update(
            conn.scalars(select(Observation.label).where(Observation.id.in_(part)).distinct())
        )
    task_ids, result.new_tasks = ensure_ids(
        conn, Task, "name", labels, origin="isolated", created_at=utcnow()
    )
    increments: Counter[tuple[int, int]] = Counter()
    for part in _chunks(ids):
        stmt = (
            select(Observation.label, ObservationKeyword.keyword_id, func.sum(ObservationKeyword.count))
            .join(ObservationKeyword, ObservationKeyword.observation_id == Observation.id)
            .where(Observation.id.in_(part), Observation.counted.is_(False))
            .group_by(Observation.label, ObservationKeyword.keyword_id)
        )
        for label, kid, n in conn.execute(stmt):
            increments[(task_ids[label], kid)] += int(n)
        conn.execute(update(Observation).where(Observation.id.in_(part)).values(counted=True))
    add_counts(conn, increments)
    result.added = len(ids)
    result.increments = sum(increments.values())
    if increments:
        bump_revision(conn)
    return result
