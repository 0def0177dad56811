"""Writes to the knowledge base: observations, their keywords, and the task counts.

Everything here is set-based SQL that runs on SQLite and PostgreSQL alike; INSERT ... ON
CONFLICT comes from the dialect's own `insert` (`dialect_insert`), and the two bulk inserts of a build
(keyword links and count upserts, tens of thousands of rows a batch) go through the driver's
executemany in standard SQL (`bulk_insert`), since SQLAlchemy's per-row parameter handling costs
more than the database's own work there.
Each batch is one transaction: a crash leaves whole batches or nothing, and because
observations are identified by content hash, a re-run picks up exactly where it stopped.
"""

from __future__ import annotations

import uuid
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING, Any, NoReturn

from sqlalchemy import BigInteger, Connection, String, bindparam, cast, func, select, update

from capa.core.errors import CapaError
from capa.core.limits import MAX_COUNT
from capa.kb.models import (
    Keyword,
    Meta,
    Observation,
    ObservationKeyword,
    Task,
    TaskKeyword,
    utcnow,
)
from capa.kb.names import task_name
from capa.kb.records import ObservationRecord

if TYPE_CHECKING:
    from sqlalchemy import ColumnElement


CHUNK = 500  # bound parameters per IN (...) list; SQLite allows 32 766, PostgreSQL 65 535


def dialect_insert(conn: Connection, table: Any) -> Any:
    """The dialect's INSERT, which has on_conflict_do_nothing / _do_update (both dialects).
    `table`: a model's `__table__` (a Table; SQLAlchemy types it as any FromClause)."""
    return _dialect_insert(conn.dialect.name, table)


def _dialect_insert(name: str, table: Any) -> Any:
    if name == "sqlite":
        from sqlalchemy.dialects import sqlite

        return sqlite.insert(table)
    if name == "postgresql":
        from sqlalchemy.dialects import postgresql

        return postgresql.insert(table)
    raise CapaError(f"capa supports SQLite and PostgreSQL, not {name}")


_MARKERS = {"qmark": "?", "format": "%s", "pyformat": "%s"}


def bulk_insert(conn: Connection, table: str, columns: Sequence[str], rows: list[tuple], suffix: str = "") -> int:
    """INSERT `rows` (tuples in `columns` order) with one executemany; the rows changed."""
    if not rows:
        return 0
    marker = _MARKERS.get(conn.dialect.paramstyle)
    if marker is None:
        raise CapaError(f"unsupported database driver paramstyle {conn.dialect.paramstyle!r}")
    values = ", ".join([marker] * len(columns))
    return conn.exec_driver_sql(f"INSERT INTO {table} ({', '.join(columns)}) VALUES ({values}){suffix}", rows).rowcount


def chunks(items: Sequence, size: int = CHUNK) -> Iterable[Sequence]:
    for start in range(0, len(items), size):
        yield items[start : start + size]


@dataclass
class BatchResult:
    added: int = 0
    skipped: int = 0
    increments: int = 0
    new_tasks: int = 0
    new_keywords: int = 0

    def __iadd__(self, other: BatchResult) -> BatchResult:
        self.added += other.added
        self.skipped += other.skipped
        self.increments += other.increments
        self.new_tasks += other.new_tasks
        self.new_keywords += other.new_keywords
        return self


# The statements a step runs every time, built once: SQLAlchemy's compiled cache already
# spares the compile, but building an expression and its cache key cost 5x the execution on
# SQLite (about 70 of 90 us), repeated some 15 times an observation.
@cache
def _meta_value() -> Any:
    return select(Meta.value).where(Meta.key == bindparam("meta_key"))


@cache
def _bump(dialect: str) -> tuple[Any, Any]:
    insert_meta = _dialect_insert(dialect, Meta.__table__)
    revision = (
        insert_meta.values(key="revision", value="1")
        .on_conflict_do_update(index_elements=["key"], set_={"value": cast(cast(Meta.value, BigInteger) + 1, String)})
        .returning(Meta.value)
    )
    token = insert_meta.values(key=TOKEN_KEY, value=bindparam("token"))
    return revision, token.on_conflict_do_update(index_elements=["key"], set_={"value": token.excluded.value})


def get_revision(conn: Connection, lock: bool = False) -> int:
    """The counts revision; with `lock`, held until the transaction ends (PostgreSQL: FOR
    UPDATE; SQLite has one writer, and a snapshot that went stale fails the first write)."""
    stmt = _meta_value()
    value = conn.scalar(stmt.with_for_update() if lock else stmt, {"meta_key": "revision"})
    return int(value) if value is not None else 0


TOKEN_KEY = "counts_token"


def bump_revision(conn: Connection) -> int:
    """Advance the counts revision inside the caller's transaction (detector caches key on it).

    One statement, so two writers cannot both read n and both write n + 1. A random token
    changes with it: a snapshot persisted between processes is keyed on the token, which no
    other state of any KB shares (a KB restored from a backup and changed again reaches an old
    revision number, never an old token)."""
    revision_stmt, token_stmt = _bump(conn.dialect.name)
    revision = int(conn.execute(revision_stmt).scalar_one())
    conn.execute(token_stmt, {"token": uuid.uuid4().hex})
    return revision


def counts_state(conn: Connection) -> tuple[int, str | None]:
    """(revision, token) in one query: what a cached snapshot of the counts is checked against."""
    found = dict(conn.execute(select(Meta.key, Meta.value).where(Meta.key.in_(("revision", TOKEN_KEY)))).all())
    return int(found.get("revision", 0)), found.get(TOKEN_KEY)


@cache
def _ids_of(model: Any, column: str) -> Any:
    col = getattr(model, column)
    return select(col, model.id).where(col.in_(bindparam("wanted", expanding=True)))


def ensure_ids(
    conn: Connection, model: Any, column: str, values: Iterable[str], **defaults: object
) -> tuple[dict[str, int], int]:
    """Ids of `values` in `model`, inserting the missing ones; returns (ids, how many were new)."""
    wanted = sorted(set(values))
    lookup = _ids_of(model, column)
    ids: dict[str, int] = {}
    for part in chunks(wanted):
        ids.update(conn.execute(lookup, {"wanted": list(part)}).all())
    missing = [v for v in wanted if v not in ids]
    if missing:
        stmt = dialect_insert(conn, model.__table__).on_conflict_do_nothing(index_elements=[column])
        conn.execute(stmt, [{column: v, **defaults} for v in missing])
        for part in chunks(missing):
            ids.update(conn.execute(lookup, {"wanted": list(part)}).all())
    return ids, len(missing)


def record_normaliser(conn: Connection) -> None:
    """Store the active normaliser with the KB at its first keyword write; refuse a different one."""
    from capa.kb.normalize import active
    from capa.kb.vocabulary import META_KEY

    spec = active().spec()
    have = conn.scalar(_meta_value(), {"meta_key": META_KEY})
    if have is None:
        conn.execute(
            dialect_insert(conn, Meta.__table__)
            .values(key=META_KEY, value=spec)
            .on_conflict_do_nothing(index_elements=["key"])
        )
        have = conn.scalar(_meta_value(), {"meta_key": META_KEY})
    if have != spec:
        raise CapaError(
            "these keywords were normalised with another stop list than the knowledge base's; "
            "nothing was stored (open the KB through capa, which uses its stored list)"
        )


def ensure_keywords(conn: Connection, words: Iterable[str]) -> tuple[dict[str, int], int]:
    """Keyword ids, inserting new words; the words are in the KB's normaliser's language."""
    record_normaliser(conn)
    return ensure_ids(conn, Keyword, "word", words)


def add_counts(conn: Connection, increments: Counter[tuple[int, int]]) -> None:
    """c(w,T) += n for every ((task_id, keyword_id), n), as one upsert; no count passes MAX_COUNT."""
    rows = [(t, k, n) for (t, k), n in increments.items()]
    too_big = next(((t, k) for t, k, n in rows if abs(n) > MAX_COUNT), None)
    if too_big is not None:
        _refuse_overflow(conn, too_big)
    # Standard upsert, the same text on SQLite (>= 3.24) and PostgreSQL. A sum past MAX_COUNT is
    # not written (the WHERE), which shows as fewer rows changed than sent.
    changed = bulk_insert(
        conn,
        "task_keywords",
        ("task_id", "keyword_id", "count"),
        rows,
        " ON CONFLICT (task_id, keyword_id) DO UPDATE SET count = task_keywords.count + excluded.count"
        f" WHERE task_keywords.count + excluded.count <= {MAX_COUNT}",
    )
    if changed < len(rows):
        for t, k, n in rows:
            stored = conn.scalar(select(TaskKeyword.count).where(TaskKeyword.task_id == t, TaskKeyword.keyword_id == k))
            if stored is not None and stored + n > MAX_COUNT:
                _refuse_overflow(conn, (t, k))
        raise CapaError("the database changed fewer counts than it was sent; nothing of this batch was stored")


def _refuse_overflow(conn: Connection, pair: tuple[int, int]) -> NoReturn:
    task = conn.scalar(select(Task.name).where(Task.id == pair[0]))
    word = conn.scalar(select(Keyword.word).where(Keyword.id == pair[1]))
    raise CapaError(f"the count of {word!r} in task {task!r} would pass 2**53; nothing of this batch was stored")


def add_observations(
    conn: Connection, records: Sequence[ObservationRecord], kind: str, *, count: bool
) -> tuple[BatchResult, list[int | None]]:
    """Store `records` not stored before; with `count`, add labelled ones to the task counts.

    Returns the batch totals and, per record, its observation id (old or new).
    """
    result = BatchResult()
    hashes = [r.identity(kind) for r in records]
    existing = _ids_by_hash(conn, hashes)
    fresh: dict[str, ObservationRecord] = {}
    for h, r in zip(hashes, records):
        if h not in existing and h not in fresh:
            fresh[h] = r
    result.skipped = len(records) - len(fresh)
    if fresh:
        words = {w for r in fresh.values() for w in r.keywords}
        keyword_ids, result.new_keywords = ensure_keywords(conn, words)
        labels = {task_name(r.label) for r in fresh.values() if r.label}
        task_ids: dict[str, int] = {}
        if count and labels:
            task_ids, result.new_tasks = ensure_ids(conn, Task, "name", labels, origin="isolated", created_at=utcnow())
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
                "clip_id": r.clip_id,
            }
            for h, r in fresh.items()
        ]
        # Insert-or-ignore: another process may have stored some of these since they were looked
        # up. RETURNING names the rows this insert made (in no particular order, so SQLAlchemy
        # batches it); only those get keyword links and counts, the others are skipped.
        stmt = (
            dialect_insert(conn, Observation.__table__)
            .on_conflict_do_nothing(index_elements=["content_hash"])
            .returning(Observation.content_hash, Observation.id)
        )
        made = {h: i for h, i in conn.execute(stmt, rows)}
        raced = [h for h in fresh if h not in made]
        if raced:
            existing.update(_ids_by_hash(conn, raced))
            fresh = {h: r for h, r in fresh.items() if h in made}
            result.skipped += len(raced)
        new_ids = [made[h] for h in fresh]
        links = []
        increments: Counter[tuple[int, int]] = Counter()
        for obs_id, r in zip(new_ids, fresh.values()):
            for word, n in r.keywords.items():
                kid = keyword_ids[word]
                links.append((obs_id, kid, n))
                if count and r.label:
                    increments[(task_ids[r.label], kid)] += n
        bulk_insert(conn, ObservationKeyword.__tablename__, ("observation_id", "keyword_id", "count"), links)
        add_counts(conn, increments)
        result.added = len(new_ids)
        result.increments = sum(increments.values())
        if increments:
            bump_revision(conn)
        existing.update(zip(fresh.keys(), new_ids))
    return result, [existing.get(h) for h in hashes]


def _ids_by_hash(conn: Connection, hashes: Sequence[str]) -> dict[str, int]:
    found: dict[str, int] = {}
    for part in chunks(hashes):
        stmt = select(Observation.content_hash, Observation.id).where(Observation.content_hash.in_(part))
        found.update(conn.execute(stmt).all())
    return found


def _pending(kinds: Sequence[str]) -> tuple[ColumnElement[bool], ...]:
    """Labelled observations of `kinds` whose keywords are not yet in the task counts."""
    return (Observation.kind.in_(kinds), *_uncounted())


def _uncounted() -> tuple[ColumnElement[bool], ...]:
    return (Observation.counted.is_(False), Observation.label.is_not(None))


def pending_observation_ids(conn: Connection, kinds: Sequence[str]) -> list[int]:
    return list(conn.scalars(select(Observation.id).where(*_pending(kinds)).order_by(Observation.id)))


def pending_observation_count(conn: Connection, kinds: Sequence[str]) -> int:
    return int(conn.scalar(select(func.count()).select_from(Observation).where(*_pending(kinds))) or 0)


def count_observations(conn: Connection, ids: Sequence[int]) -> BatchResult:
    """Add stored observations `ids` to the task counts and mark them counted (one transaction).

    The rows are claimed first (counted = true where it was false): a second build running at
    the same time claims none of them, so nothing is counted twice."""
    result = BatchResult()
    claimed: list[int] = []
    for part in chunks(ids):
        claim = (
            update(Observation)
            .where(Observation.id.in_(part), *_uncounted())
            .values(counted=True)
            .returning(Observation.id)
        )
        claimed.extend(conn.scalars(claim))
    if not claimed:
        return result
    labels: set[str] = set()
    for part in chunks(claimed):
        labels.update(conn.scalars(select(Observation.label).where(Observation.id.in_(part)).distinct()))
    task_ids, result.new_tasks = ensure_ids(conn, Task, "name", labels, origin="isolated", created_at=utcnow())
    increments: Counter[tuple[int, int]] = Counter()
    for part in chunks(claimed):
        stmt = (
            select(Observation.label, ObservationKeyword.keyword_id, func.sum(ObservationKeyword.count))
            .join(ObservationKeyword, ObservationKeyword.observation_id == Observation.id)
            .where(Observation.id.in_(part))
            .group_by(Observation.label, ObservationKeyword.keyword_id)
        )
        for label, kid, n in conn.execute(stmt):
            increments[(task_ids[str(label)], kid)] += int(n)  # claimed rows have labels
    add_counts(conn, increments)
    result.added = len(claimed)
    result.skipped = len(ids) - len(claimed)
    result.increments = sum(increments.values())
    if increments:
        bump_revision(conn)
    return result
