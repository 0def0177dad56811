"""Reads from the knowledge base: summaries for people, the counts snapshot for detectors."""

from __future__ import annotations

from functools import cache
from typing import TYPE_CHECKING, Any

from sqlalchemy import Connection, and_, case, func, select

from capa.core.limits import MAX_COUNT
from capa.kb.live_counts import LiveCounts
from capa.kb.models import (
    AdaptCandidate,
    AdaptStep,
    Calibration,
    Detection,
    Keyword,
    Observation,
    ObservationKeyword,
    Task,
    TaskKeyword,
)
from capa.kb.snapshot import CountsSnapshot, check_counts
from capa.kb.store import get_revision

if TYPE_CHECKING:
    from sqlalchemy import ColumnElement, Subquery


def counts_snapshot(conn: Connection) -> CountsSnapshot:
    """Everything the detectors need, read in three plain queries (`LiveCounts.read`: millions
    of rows load in seconds, driver tuples straight into numpy, no ORM objects)."""
    return LiveCounts.read(conn).snapshot(get_revision(conn))


def _adapt_assigned() -> Subquery:
    """Per task, the adapt observations counted into it, labelled and not: a pooled one's task is
    its candidate's (set when its group made or joined a task), any other's the step's own."""
    joined = AdaptStep.__table__.outerjoin(
        AdaptCandidate, and_(AdaptCandidate.run_id == AdaptStep.run_id, AdaptCandidate.seq == AdaptStep.seq)
    )
    assigned = (
        select(
            func.coalesce(AdaptCandidate.task_id, AdaptStep.counted_task_id).label("task_id"),
            AdaptStep.label.label("label"),
        )
        .select_from(joined)
        .subquery()
    )
    return (
        select(
            assigned.c.task_id,
            func.sum(case((assigned.c.label.is_not(None), 1), else_=0)).label("labelled"),
            func.sum(case((assigned.c.label.is_(None), 1), else_=0)).label("unlabelled"),
        )
        .where(assigned.c.task_id.is_not(None))
        .group_by(assigned.c.task_id)
        .subquery()
    )


def task_summaries(conn: Connection) -> list[dict]:
    """One row per task. `observations` are the labelled ones built into it (`kb build`,
    `ingest`); `adapt_labelled` / `adapt_unlabelled` the stream observations `adapt` counted
    into it (a made task holds only these)."""
    per_task = (
        select(
            TaskKeyword.task_id,
            func.count().label("keywords"),
            func.sum(TaskKeyword.count).label("total"),
        )
        .where(TaskKeyword.count > 0)
        .group_by(TaskKeyword.task_id)
        .subquery()
    )
    observations = (
        select(Task.id.label("task_id"), func.count(Observation.id).label("n"))
        .join(Observation, (Observation.label == Task.name) & Observation.counted.is_(True))
        .group_by(Task.id)
        .subquery()
    )
    adapted = _adapt_assigned()
    parent_alias = Task.__table__.alias("parent")
    stmt = (
        select(
            Task.name,
            Task.origin,
            parent_alias.c.name,
            func.coalesce(per_task.c.keywords, 0),
            func.coalesce(per_task.c.total, 0),
            func.coalesce(observations.c.n, 0),
            func.coalesce(adapted.c.labelled, 0),
            func.coalesce(adapted.c.unlabelled, 0),
            Task.created_at,
        )
        .outerjoin(per_task, per_task.c.task_id == Task.id)
        .outerjoin(observations, observations.c.task_id == Task.id)
        .outerjoin(adapted, adapted.c.task_id == Task.id)
        .outerjoin(parent_alias, parent_alias.c.id == Task.parent_id)
        .order_by(Task.name)
    )
    return [
        {
            "task": name,
            "origin": origin,
            "parent": parent_name,
            "keywords": int(nk),
            "total": int(total),
            "observations": int(nobs),
            "adapt_labelled": int(labelled),
            "adapt_unlabelled": int(unlabelled),
            "created": created.isoformat() if created else None,
        }
        for name, origin, parent_name, nk, total, nobs, labelled, unlabelled, created in conn.execute(stmt)
    ]


def task_id(conn: Connection, name: str) -> int | None:
    return conn.scalar(select(Task.id).where(Task.name == name))


@cache
def _names_and_ids() -> Any:  # read by every step of capa adapt: built once
    return select(Task.name, Task.id)


def task_ids(conn: Connection) -> dict[str, int]:
    """Task name -> id."""
    return dict(conn.execute(_names_and_ids()).all())


def task_names(conn: Connection) -> list[str]:
    return list(conn.scalars(select(Task.name).order_by(Task.name)))


def top_keywords(conn: Connection, tid: int, limit: int | None) -> tuple[int, list[tuple[str, int]]]:
    """(N_i, [(word, c(w,T_i))...]) most frequent first."""
    total = conn.scalar(select(func.coalesce(func.sum(TaskKeyword.count), 0)).where(TaskKeyword.task_id == tid))
    stmt = (
        select(Keyword.word, TaskKeyword.count)
        .join(Keyword, Keyword.id == TaskKeyword.keyword_id)
        .where(TaskKeyword.task_id == tid, TaskKeyword.count > 0)
        .order_by(TaskKeyword.count.desc(), Keyword.word)
    )
    if limit:
        stmt = stmt.limit(limit)
    return int(total or 0), [(w, int(c)) for w, c in conn.execute(stmt)]


def all_counts(conn: Connection) -> dict[str, dict[str, int]]:
    """{task: {word: count}}, most frequent first, in one query."""
    stmt = (
        select(Task.name, Keyword.word, TaskKeyword.count)
        .join(Task, Task.id == TaskKeyword.task_id)
        .join(Keyword, Keyword.id == TaskKeyword.keyword_id)
        .where(TaskKeyword.count > 0)
        .order_by(Task.name, TaskKeyword.count.desc(), Keyword.word)
    )
    out: dict[str, dict[str, int]] = {}
    for task, word, count in conn.execute(stmt):
        if not isinstance(count, int) or count > MAX_COUNT:
            check_counts(conn)  # names them
        out.setdefault(task, {})[word] = count
    return out


def table_counts(conn: Connection) -> dict[str, int]:
    models = {
        "tasks": Task,
        "keywords": Keyword,
        "task_keywords": TaskKeyword,
        "observations": Observation,
        "observation_keywords": ObservationKeyword,
        "detections": Detection,
        "calibrations": Calibration,
    }
    return {name: int(conn.scalar(select(func.count()).select_from(m)) or 0) for name, m in models.items()}


SELF = "self"  # metrics["kind"] of a calibration the KB fitted on itself (capa.novelty.selfcal)


def latest_calibration(
    conn: Connection, method: str, params: dict | None, *, kind: str = "labelled", defaults: dict | None = None
) -> Calibration | None:
    """The newest calibration of `kind` (labelled: fitted on a labelled stream; self: by the KB
    on itself) for `method` with exactly these parameters (one for other parameters says
    nothing about these: a later one must not hide an earlier match). `params` None: any.
    `defaults`: a parameter a stored calibration lacks (it predates the parameter) had this
    value then, as a new parameter's default keeps the detector as it was."""
    from sqlalchemy.orm import Session

    with Session(bind=conn) as session:
        fitted = session.scalars(
            select(Calibration).where(Calibration.method == method).order_by(Calibration.id.desc())
        )
        return next(
            (
                cal
                for cal in fitted
                if (params is None or {**(defaults or {}), **cal.params} == params)
                and (cal.metrics or {}).get("kind", "labelled") == kind
            ),
            None,
        )


def calibrations(conn: Connection) -> list[dict]:
    """Every stored calibration, newest first; `in_use` marks the newest for its method and
    parameters, the one `capa detect` with those settings reads."""
    rows = conn.execute(
        select(
            Calibration.id,
            Calibration.method,
            Calibration.params,
            Calibration.known_threshold,
            Calibration.similar_threshold,
            Calibration.metrics,
            Calibration.kb_revision,
            Calibration.created_at,
        ).order_by(Calibration.id.desc())
    ).all()
    seen: list[tuple[str, str, dict | None]] = []
    out = []
    for cid, method, params, known, similar, metrics, revision, created in rows:
        kind = metrics.get("kind", "labelled")
        key = (method, kind, params if kind != SELF else None)  # the newest self-fit is the one in use
        self_fit = kind == SELF
        out.append(
            {
                "id": cid,
                "method": method,
                "kind": kind,
                "params": {k: v for k, v in params.items() if k != "method"},
                "known": known,
                "similar": similar,
                "observations": metrics.get("simulated_frames") if self_fit else metrics.get("observations"),
                "accuracy": metrics.get("accuracy")
                if self_fit
                else (metrics.get("after") or {}).get("decision_accuracy"),
                "provenance": metrics.get("provenance"),
                "kb_revision": revision,
                "created_at": created,
                "in_use": key not in seen,
            }
        )
        seen.append(key)
    return out


def _observations(conn: Connection, *where: ColumnElement[bool]) -> list[tuple[int, str | None, dict[str, int]]]:
    """(id, label, keyword counts) of the observations matching `where`, in stored order."""
    rows = conn.execute(
        select(Observation.id, Observation.label, Keyword.word, ObservationKeyword.count)
        .join(ObservationKeyword, ObservationKeyword.observation_id == Observation.id)
        .join(Keyword, Keyword.id == ObservationKeyword.keyword_id)
        .where(*where)
        .order_by(Observation.id, Keyword.id)
    ).all()
    out: dict[int, tuple[str | None, dict[str, int]]] = {}
    for oid, label, word, n in rows:
        out.setdefault(oid, (label, {}))[1][word] = n
    return [(oid, label, words) for oid, (label, words) in out.items()]


def labelled_observations(conn: Connection) -> list[tuple[str, list[str]]]:
    """(label, keywords) of every counted, labelled observation, in the order they were stored:
    what isolated learning trains the task-set policy on."""
    rows = _observations(conn, Observation.counted.is_(True), Observation.label.is_not(None))
    return [(str(label), list(words)) for _, label, words in rows]  # the query asked for labelled ones


def observations_of_kind(conn: Connection, kind: str) -> list[tuple[int, str | None, dict[str, int]]]:
    """(id, label, keyword counts) of the stored observations of `kind`, in stored order."""
    return _observations(conn, Observation.kind == kind)
