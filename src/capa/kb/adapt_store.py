"""The writes `capa adapt` makes: runs and their steps, tasks it learns, counts it moves,
and the unfamiliar observations it keeps as candidates. Every function runs inside the
caller's transaction: one observation's whole effect commits together or not at all."""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from functools import cache

from sqlalchemy import Connection, bindparam, delete, func, insert, select, update

from capa.core.errors import CapaError
from capa.kb.models import (
    AdaptCandidate,
    AdaptRun,
    AdaptStep,
    Keyword,
    Meta,
    Observation,
    ObservationKeyword,
    ResponseSet,
    Task,
    utcnow,
)
from capa.kb.names import MAX_NAME_CHARS, task_name
from capa.kb.responses import copy_set
from capa.kb.store import add_counts, bump_revision, chunks, dialect_insert, ensure_keywords


def find_run(conn: Connection, names: Mapping[str, int | None]) -> dict | None:
    """The run over the most of a stream: `names` maps each digest the stream (or a beginning of
    it) may be stored under to how many observations it covers; the newest run among equals."""
    best: dict | None = None
    for part in chunks(list(names)):
        rows = conn.execute(select(AdaptRun.__table__).where(AdaptRun.source_hash.in_(part)))
        for row in rows.mappings():
            key = (names[row["source_hash"]] or 0, row["id"])
            if best is None or key > (names[best["source_hash"]] or 0, best["id"]):
                best = dict(row)
    return best


def extend_run(conn: Connection, run_id: int, source_hash: str, total: int | None) -> None:
    """The stream grew: the run goes on over all of it."""
    conn.execute(
        update(AdaptRun)
        .where(AdaptRun.id == run_id)
        .values(source_hash=source_hash, total=total, status="running", updated_at=utcnow())
    )


ADAPT_LOCK_KEY = 0x63617062  # "capb": pg_advisory_xact_lock key of adapt's steps (migrations use "capa")


# What every step runs, built once (building an expression costs more than running it).
_STEP = {
    "lock": cache(lambda: update(Meta).where(Meta.key == "revision").values(value=Meta.value)),
    "advance": cache(
        lambda: (
            update(AdaptRun)
            .where(AdaptRun.id == bindparam("run"))
            .values(position=bindparam("to"), status=bindparam("state"), updated_at=bindparam("now"))
        )
    ),
    "save": cache(lambda: insert(AdaptStep)),
    "run": cache(lambda: select(AdaptRun.__table__).where(AdaptRun.id == bindparam("run"))),
}


def lock(conn: Connection) -> None:
    """Hold the KB's adapt lock until the caller's transaction ends: one observation's step at a
    time over the whole KB, whichever process (a fleet of `capa serve`, `capa adapt` runs) takes
    it. What a step reads after this - the counts revision, the run's position, its candidates,
    the policy - no other step can change before it commits. PostgreSQL: an advisory lock;
    SQLite: a first write, which takes the database's one write lock (waiting for the holder)."""
    if conn.dialect.name == "postgresql":
        conn.exec_driver_sql(f"SELECT pg_advisory_xact_lock({ADAPT_LOCK_KEY})")
    else:
        conn.execute(_STEP["lock"]())


def new_run(conn: Connection, source: str, source_hash: str, total: int | None, config: dict) -> int:
    now = utcnow()
    return conn.execute(
        insert(AdaptRun).returning(AdaptRun.id),
        {
            "source": source,
            "source_hash": source_hash,
            "position": 0,
            "total": total,
            "status": "running",
            "config": config,
            "created_at": now,
            "updated_at": now,
        },
    ).scalar_one()


def advance(conn: Connection, run_id: int, position: int, done: bool = False) -> None:
    conn.execute(
        _STEP["advance"](), {"run": run_id, "to": position, "state": "done" if done else "running", "now": utcnow()}
    )


def _with_task_id(conn: Connection, values: dict, ids: Mapping[str, int] | None = None) -> dict:
    """The counted task by id as well as by name: names change (feedback renames a made task).
    `ids`: names the caller knows the ids of (read in this transaction), else the store says."""
    if "counted_task" not in values:
        return values
    name = values["counted_task"]
    if name is None:
        return {**values, "counted_task_id": None}
    known = ids.get(name) if ids else None
    return {
        **values,
        "counted_task_id": known if known is not None else conn.scalar(select(Task.id).where(Task.name == name)),
    }


def save_step(conn: Connection, run_id: int, step: dict, ids: Mapping[str, int] | None = None) -> None:
    conn.execute(_STEP["save"](), {"run_id": run_id, **_with_task_id(conn, step, ids)})


def unique_name(conn: Connection, base: str) -> str:
    """`base k` for the first k no task has; `base` cut to leave room for k in a name."""
    base = base[: MAX_NAME_CHARS - 8].rstrip()
    taken = set(conn.execute(select(Task.name).where(Task.name.like(f"{base}%"))).scalars())
    k = 1
    while f"{base} {k}" in taken:
        k += 1
    return f"{base} {k}"


def create_task(conn: Connection, name: str, origin: str, parent_id: int | None) -> tuple[int, str]:
    """A task learned while deployed, with its response set (`copy_set`); its id and name.

    A made-up name (`unique_name`) another process took meanwhile becomes the next free one."""
    task_name(name)
    while True:
        stmt = dialect_insert(conn, Task.__table__).on_conflict_do_nothing(index_elements=["name"])
        tid = conn.execute(
            stmt.returning(Task.id), {"name": name, "origin": origin, "parent_id": parent_id, "created_at": utcnow()}
        ).scalar()
        if tid is not None:
            break
        base, _, k = name.rpartition(" ")
        if not k.isdigit():
            raise CapaError(f"a task named {name!r} exists already")
        name = unique_name(conn, base)
    copy_set(conn, parent_id, tid, name)
    return tid, name


def rename_task(conn: Connection, tid: int, name: str, bump: bool = True) -> None:
    """Feedback named a task the agent made up: the task and its response set take the name.
    `bump=False`: the caller advances the revision once for its whole transaction."""
    task_name(name)
    conn.execute(update(Task).where(Task.id == tid).values(name=name))
    conn.execute(update(ResponseSet).where(ResponseSet.task_id == tid).values(name=name))
    if bump:
        bump_revision(conn)  # the detectors' matrix holds task names


def delete_task(conn: Connection, tid: int, bump: bool = True) -> None:
    """A task made by mistake (feedback says it was a known one); its counts were moved first."""
    conn.execute(delete(ResponseSet).where(ResponseSet.task_id == tid))
    conn.execute(update(AdaptStep).where(AdaptStep.counted_task_id == tid).values(counted_task_id=None))
    conn.execute(delete(Task).where(Task.id == tid))
    if bump:
        bump_revision(conn)


def count(
    conn: Connection,
    tid: int,
    keywords: Counter[str],
    sign: int = 1,
    bump: bool = True,
    known: Mapping[str, int] | None = None,
) -> dict[str, int]:
    """c(w, T) += keywords (or -=, to move an observation's keywords away from a wrong task);
    the keywords' ids (`known`: the caller has them all, as an adapter's counts in memory do,
    so none is looked up; the words were stored, and their normaliser checked, already)."""
    ids = dict(known) if known is not None else ensure_keywords(conn, keywords)[0]
    add_counts(conn, Counter({(tid, ids[w]): sign * n for w, n in keywords.items()}))
    if bump:
        bump_revision(conn)
    return ids


def add_candidate(
    conn: Connection, run_id: int, seq: int, keywords: Counter[str], label: str | None, parent_id: int | None = None
) -> int:
    return conn.execute(
        insert(AdaptCandidate).returning(AdaptCandidate.id),
        {"run_id": run_id, "seq": seq, "keywords": dict(keywords), "label": label, "parent_id": parent_id},
    ).scalar_one()


def open_candidates(
    conn: Connection, run_id: int, label: str | None = None, limit: int | None = None, since_seq: int | None = None
) -> list[dict]:
    """Open candidates of the run, whatever they were judged (similar to a task: `parent_id`;
    unfamiliar: None), oldest first; with `label`, only those with that label; `limit`: only
    the newest; `since_seq`: only those of later steps."""
    where = [AdaptCandidate.run_id == run_id, AdaptCandidate.task_id.is_(None)]
    if since_seq is not None:
        where.append(AdaptCandidate.seq > since_seq)
    if label is not None:
        where.append(AdaptCandidate.label == label)
    query = (
        select(
            AdaptCandidate.id,
            AdaptCandidate.seq,
            AdaptCandidate.keywords,
            AdaptCandidate.label,
            AdaptCandidate.parent_id,
        )
        .where(*where)
        .order_by(AdaptCandidate.id.desc())
    )
    if limit is not None:
        query = query.limit(limit)
    return [dict(r) for r in reversed(conn.execute(query).mappings().all())]


def close_candidate(conn: Connection, run_id: int, seq: int, tid: int) -> None:
    conn.execute(
        update(AdaptCandidate).where(AdaptCandidate.run_id == run_id, AdaptCandidate.seq == seq).values(task_id=tid)
    )


def promote_task(conn: Connection, old_tid: int, tid: int) -> None:
    """The candidates that made task `old_tid`, and the steps counted into it, now belong to
    `tid` (it was merged into it)."""
    conn.execute(update(AdaptCandidate).where(AdaptCandidate.task_id == old_tid).values(task_id=tid))
    conn.execute(update(AdaptStep).where(AdaptStep.counted_task_id == old_tid).values(counted_task_id=tid))


def promote(conn: Connection, ids: list[int], tid: int) -> None:
    conn.execute(update(AdaptCandidate).where(AdaptCandidate.id.in_(ids)).values(task_id=tid))


def member_labels(conn: Connection, run_id: int, tid: int) -> Counter[str]:
    """The true labels (from the run's stored steps) of the candidates that went into task
    `tid`: what a task the agent made up really is, for scoring only."""
    rows = conn.execute(
        select(AdaptStep.label)
        .join(AdaptCandidate, (AdaptCandidate.run_id == AdaptStep.run_id) & (AdaptCandidate.seq == AdaptStep.seq))
        .where(AdaptCandidate.run_id == run_id, AdaptCandidate.task_id == tid, AdaptStep.label.is_not(None))
    )
    return Counter(str(label) for (label,) in rows)


def member_count(conn: Connection, run_id: int, tid: int) -> int:
    """How many of the run's candidates went into task `tid`."""
    return int(
        conn.scalar(
            select(func.count())
            .select_from(AdaptCandidate)
            .where(AdaptCandidate.run_id == run_id, AdaptCandidate.task_id == tid)
        )
        or 0
    )


def candidate_tasks(conn: Connection, run_id: int) -> dict[int, str]:
    """seq -> the task each of the run's closed candidates went into (made, merged or corrected)."""
    rows = conn.execute(
        select(AdaptCandidate.seq, Task.name)
        .join(Task, Task.id == AdaptCandidate.task_id)
        .where(AdaptCandidate.run_id == run_id)
    )
    return {int(seq): name for seq, name in rows}


def stepped(conn: Connection, run_id: int, content_hash: str) -> bool:
    """Whether the observation with this content hash already has a step in the run."""
    return (
        conn.scalar(
            select(AdaptStep.seq)
            .join(Observation, Observation.id == AdaptStep.observation_id)
            .where(AdaptStep.run_id == run_id, Observation.content_hash == content_hash)
            .limit(1)
        )
        is not None
    )


def step(conn: Connection, run_id: int, seq: int) -> dict | None:
    row = (
        conn.execute(select(AdaptStep.__table__).where(AdaptStep.run_id == run_id, AdaptStep.seq == seq))
        .mappings()
        .first()
    )
    return dict(row) if row else None


def update_step(conn: Connection, run_id: int, seq: int, values: dict) -> None:
    conn.execute(
        update(AdaptStep).where(AdaptStep.run_id == run_id, AdaptStep.seq == seq).values(**_with_task_id(conn, values))
    )


def open_candidate(conn: Connection, run_id: int, seq: int) -> int | None:
    """The candidate step `seq` left, if it is still open."""
    return conn.scalar(
        select(AdaptCandidate.id).where(
            AdaptCandidate.run_id == run_id, AdaptCandidate.seq == seq, AdaptCandidate.task_id.is_(None)
        )
    )


def candidate_counts(conn: Connection, run_id: int, tid: int) -> Counter[str]:
    """The keywords of the candidates that went into task `tid`, summed."""
    out: Counter[str] = Counter()
    for (keywords,) in conn.execute(
        select(AdaptCandidate.keywords).where(AdaptCandidate.run_id == run_id, AdaptCandidate.task_id == tid)
    ):
        out.update(keywords)
    return out


def counted_by(conn: Connection, run_id: int) -> Counter[str]:
    """What a run without feedback counted into the AKB: the keywords of each step that acted,
    and of each candidate that became a task or joined one (a fleet's check of its counts)."""
    counted: Counter[str] = Counter()
    acted = select(AdaptStep.observation_id).where(AdaptStep.run_id == run_id, AdaptStep.action == "act")
    for (observation_id,) in conn.execute(acted):
        if observation_id is not None:  # an observation removed since keeps its step, not its words
            counted.update(observation_keywords(conn, observation_id))
    for (keywords,) in conn.execute(
        select(AdaptCandidate.keywords).where(AdaptCandidate.run_id == run_id, AdaptCandidate.task_id.is_not(None))
    ):
        counted.update(keywords)
    return counted


def observation_keywords(conn: Connection, observation_id: int) -> Counter[str]:
    rows = conn.execute(
        select(Keyword.word, ObservationKeyword.count)
        .join(ObservationKeyword, ObservationKeyword.keyword_id == Keyword.id)
        .where(ObservationKeyword.observation_id == observation_id)
    )
    return Counter({w: int(n) for w, n in rows})


def steps_since(conn: Connection, run_id: int, since: int, limit: int) -> list[dict]:
    """The run's steps after `since` (a seq), oldest first, at most `limit`."""
    rows = conn.execute(
        select(AdaptStep.__table__)
        .where(AdaptStep.run_id == run_id, AdaptStep.seq > since)
        .order_by(AdaptStep.seq)
        .limit(limit)
    )
    return [dict(r) for r in rows.mappings()]


def steps(conn: Connection, run_id: int) -> list[dict]:
    rows = conn.execute(select(AdaptStep.__table__).where(AdaptStep.run_id == run_id).order_by(AdaptStep.seq))
    return [dict(r) for r in rows.mappings()]


def list_runs(conn: Connection) -> list[dict]:
    """Every adapt run: id, source, status, and how far it got."""
    columns = (AdaptRun.id, AdaptRun.source, AdaptRun.status, AdaptRun.position, AdaptRun.total)
    return [dict(r) for r in conn.execute(select(*columns).order_by(AdaptRun.id)).mappings()]


def get_run(conn: Connection, run_id: int) -> dict | None:
    row = conn.execute(_STEP["run"](), {"run": run_id}).mappings().first()
    return dict(row) if row else None
