"""ABA runs in the knowledge base: stored as they go (each block of epochs with the checkpoint it
ends on, one transaction), read back for reports."""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import TYPE_CHECKING

from sqlalchemy import Connection, delete, func, insert, select, update

from capa.core.errors import CapaError
from capa.kb.models import ABACheckpoint, ABAChunk, ABAEpoch, ABAEvent, ABAPhase, ABARun, utcnow
from capa.kb.store import bulk_insert, dialect_insert

if TYPE_CHECKING:
    from typing import Any

PHASES = ("A1", "B", "A2")


def create_run(
    conn: Connection,
    *,
    learner: str,
    condition: str,
    trials: int,
    seed: int,
    config: dict,
    learner_config: dict,
    versions: dict,
    reports_events: bool = False,
    owner: str | None = None,
    heartbeat_seconds: float | None = None,
) -> int:
    """A new run, `running` (by `owner`, its heartbeat every `heartbeat_seconds`), with nothing
    stored yet; its id."""
    now = utcnow()
    return conn.execute(
        insert(ABARun).returning(ABARun.id),
        {
            "learner": learner,
            "condition": condition,
            "trials": trials,
            "seed": seed,
            "config": config,
            "learner_config": learner_config,
            "versions": versions,
            "seconds": 0.0,
            "steps": 0,
            "created_at": now,
            "updated_at": now,
            "reports_events": reports_events,
            "status": "running",
            "owner": owner,
            "heartbeat_seconds": heartbeat_seconds,
        },
    ).scalar_one()


def save_progress(conn: Connection, run_id: int, logs: list[dict], *, seconds: float, steps: int, status: str) -> None:
    """Store what `logs` hold beyond what is stored: new epochs appended, phases and events
    replaced, the head's time, steps, status and heartbeat updated.

    `logs[t]` = {"steps": [[...] per phase], "returns": [...], "success": [n or None per phase],
    "start_step": [step or None per phase], "events": [{"step": s, "event": kind, ...}]}."""
    stored = {
        (t, p): n
        for t, p, n in conn.execute(
            select(ABAEpoch.trial, ABAEpoch.phase, func.count())
            .where(ABAEpoch.run_id == run_id)
            .group_by(ABAEpoch.trial, ABAEpoch.phase)
        )
    }
    conn.execute(delete(ABAPhase).where(ABAPhase.run_id == run_id))
    conn.execute(delete(ABAEvent).where(ABAEvent.run_id == run_id))
    _insert_logs(conn, run_id, logs, stored=stored)
    conn.execute(
        update(ABARun)
        .where(ABARun.id == run_id)
        .values(seconds=seconds, steps=steps, status=status, updated_at=utcnow())
    )


def _insert_logs(
    conn: Connection, run_id: int, logs: list[dict], first: int = 0, stored: dict[tuple[int, str], int] | None = None
) -> None:
    """Insert the phases, events and epochs of `logs` as trials first, first + 1, ...; of each
    (trial, phase) only the epochs beyond the `stored` count."""
    phases: list[tuple] = []
    epochs: list[tuple] = []
    events: list[tuple] = []
    for t, log in enumerate(logs, start=first):
        starts = log.get("start_step", [None] * len(PHASES))
        for p, name in enumerate(PHASES):
            phases.append((run_id, t, name, len(log["steps"][p]), log["success"][p], starts[p]))
            done = (stored or {}).get((t, name), 0)
            epochs.extend(
                (run_id, t, name, e, s, r)
                for e, (s, r) in enumerate(zip(log["steps"][p], log["returns"][p]))
                if e >= done
            )
        for seq, event in enumerate(log.get("events", [])):
            detail = {k: v for k, v in event.items() if k not in ("step", "event")}
            events.append((run_id, t, seq, event["step"], event["event"], json.dumps(detail)))
    bulk_insert(conn, "aba_phases", ("run_id", "trial", "phase", "epochs", "epochs_to_success", "start_step"), phases)
    bulk_insert(conn, "aba_epochs", ("run_id", "trial", "phase", "epoch", "steps", '"return"'), epochs)
    bulk_insert(conn, "aba_events", ("run_id", "trial", "seq", "step", "kind", "detail"), events)


def save_part(
    conn: Connection, run_id: int, first: int, logs: list[dict], *, seconds: float, steps: int, worker: str
) -> bool:
    """Store trials [first, first + len(logs)) of a run, computed whole elsewhere; False (and
    nothing written) when that part is stored already - a retried worker's second answer."""
    # RETURNING, not rowcount: psycopg reports -1 rows for a Core INSERT ... ON CONFLICT.
    taken = conn.execute(
        dialect_insert(conn, ABAChunk.__table__)
        .values(
            run_id=run_id,
            first_trial=first,
            trials=len(logs),
            seconds=seconds,
            steps=steps,
            worker=worker,
            stored_at=utcnow(),
        )
        .on_conflict_do_nothing(index_elements=["run_id", "first_trial"])
        .returning(ABAChunk.run_id)
    ).first()
    if taken is None:
        return False
    _insert_logs(conn, run_id, logs, first=first)
    conn.execute(
        update(ABARun)
        .where(ABARun.id == run_id)
        .values(seconds=ABARun.seconds + seconds, steps=ABARun.steps + steps, updated_at=utcnow())
    )
    return True


def stored_parts(conn: Connection, run_id: int) -> dict[int, int]:
    """{first trial: trials} of the parts of a run stored so far."""
    return dict(conn.execute(select(ABAChunk.first_trial, ABAChunk.trials).where(ABAChunk.run_id == run_id)).all())


def save_run(conn: Connection, *, seconds: float, steps: int, logs: list[dict], **head: Any) -> int:
    """A finished run stored whole (`create_run` + `save_progress`); its id."""
    run_id = create_run(conn, **head)
    save_progress(conn, run_id, logs, seconds=seconds, steps=steps, status="done")
    return run_id


def save_checkpoint(conn: Connection, run_id: int, epochs: int, state: bytes) -> None:
    values = {"epochs": epochs, "state": state, "saved_at": utcnow()}
    stmt = dialect_insert(conn, ABACheckpoint.__table__).values(run_id=run_id, **values)
    conn.execute(stmt.on_conflict_do_update(index_elements=["run_id"], set_=values))


def load_checkpoint(conn: Connection, run_id: int) -> bytes | None:
    return conn.scalar(select(ABACheckpoint.state).where(ABACheckpoint.run_id == run_id))


def finish(conn: Connection, run_id: int) -> None:
    """The run is done: its checkpoint (the largest thing it stored) is no longer needed."""
    conn.execute(delete(ABACheckpoint).where(ABACheckpoint.run_id == run_id))


def set_status(conn: Connection, run_id: int, status: str, owner: str | None = None) -> None:
    """The run's status; with `owner`, only while that process still owns it (an owned run
    taken over is left to its new owner)."""
    stmt = update(ABARun).where(ABARun.id == run_id)
    if owner is not None:
        stmt = stmt.where(ABARun.owner == owner)
    conn.execute(stmt.values(status=status, updated_at=utcnow()))


class TakenOver(CapaError):
    """Another process claimed the run (this one's heartbeat had gone stale): this one stops."""


@dataclass(frozen=True)
class Claim:
    won: bool
    wait: float = 0.0  # seconds until a running run's heartbeat counts as stale (when not won)
    interval: float = 0.0  # the heartbeat interval its staleness was judged by


def _stale_in(beat: datetime | None, interval: float, stale_after: float) -> float:
    """Seconds until a heartbeat at `beat` counts as stale (<= 0: it does)."""
    if beat is None:
        return -math.inf
    if beat.tzinfo is None:  # SQLite keeps no time zone; capa writes UTC
        beat = beat.replace(tzinfo=UTC)
    return stale_after * interval - (utcnow() - beat).total_seconds()


def claim(conn: Connection, run_id: int, owner: str, heartbeat_seconds: float, stale_after: float) -> Claim:
    """Take an unfinished run over for `owner`: interrupted, or running with a heartbeat older
    than `stale_after` beats of the run's own interval (the claimer's, for a run stored before
    capa kept it). One compare-and-set on the (status, heartbeat, owner) just read: of claimers
    racing, exactly one wins."""
    row = conn.execute(
        select(ABARun.status, ABARun.updated_at, ABARun.owner, ABARun.heartbeat_seconds).where(ABARun.id == run_id)
    ).first()
    if row is None or row.status not in ("running", "interrupted"):
        return Claim(False)
    interval = row.heartbeat_seconds if row.heartbeat_seconds is not None else heartbeat_seconds
    if row.status == "running" and (left := _stale_in(row.updated_at, interval, stale_after)) > 0:
        return Claim(False, left, interval)
    won = conn.execute(
        update(ABARun)
        .where(
            ABARun.id == run_id,
            ABARun.status == row.status,
            ABARun.updated_at.is_not_distinct_from(row.updated_at),
            ABARun.owner.is_not_distinct_from(row.owner),
        )
        .values(status="running", owner=owner, heartbeat_seconds=heartbeat_seconds, updated_at=utcnow())
        .returning(ABARun.id)
    ).first()
    return Claim(won is not None, 0.0, interval)


def hold(conn: Connection, run_id: int, owner: str | None) -> None:
    """This transaction writes for `owner`: the run is locked, and if another process has
    claimed it since, `TakenOver` (nothing of the transaction is kept)."""
    if owner is None:
        return
    found = conn.execute(select(ABARun.owner).where(ABARun.id == run_id).with_for_update()).first()
    if found is None or found.owner != owner:
        raise TakenOver(
            f"run {run_id} was taken over by another process (this one's heartbeat had gone stale); "
            "this one stops, and what it stored stays"
        )


def mark_abandoned(conn: Connection, stale_after: float) -> list[int]:
    """Runs `running` whose owner's heartbeat went stale by their own interval (killed, even
    before a first checkpoint): `interrupted`, so that `resume` or a new run takes them. Their ids."""
    rows = conn.execute(
        select(ABARun.id, ABARun.updated_at, ABARun.heartbeat_seconds, ABARun.owner).where(
            ABARun.status == "running", ABARun.owner.is_not(None), ABARun.heartbeat_seconds.is_not(None)
        )
    ).all()
    marked = []
    for row in rows:
        if _stale_in(row.updated_at, row.heartbeat_seconds, stale_after) <= 0:
            done = conn.execute(
                update(ABARun)
                .where(
                    ABARun.id == row.id,
                    ABARun.status == "running",
                    ABARun.owner == row.owner,
                    ABARun.updated_at.is_not_distinct_from(row.updated_at),
                )
                .values(status="interrupted", owner=None)
                .returning(ABARun.id)
            ).first()
            if done is not None:
                marked.append(row.id)
    return marked


def list_runs(conn: Connection) -> list[dict]:
    stmt = select(
        ABARun.id,
        ABARun.learner,
        ABARun.condition,
        ABARun.trials,
        ABARun.seed,
        ABARun.seconds,
        ABARun.steps,
        ABARun.created_at,
        ABARun.status,
        ABARun.updated_at,
    ).order_by(ABARun.id)
    return [dict(r._mapping) for r in conn.execute(stmt)]


def load_run(conn: Connection, run_id: int) -> dict | None:
    head = conn.execute(select(ABARun.__table__).where(ABARun.id == run_id)).mappings().first()
    if head is None:
        return None
    phases = conn.execute(
        select(ABAPhase.trial, ABAPhase.phase, ABAPhase.epochs, ABAPhase.epochs_to_success, ABAPhase.start_step).where(
            ABAPhase.run_id == run_id
        )
    ).all()
    steps: dict[tuple[int, str], list[int]] = defaultdict(list)
    for trial, phase, _epoch, s in conn.execute(
        select(ABAEpoch.trial, ABAEpoch.phase, ABAEpoch.epoch, ABAEpoch.steps)
        .where(ABAEpoch.run_id == run_id)
        .order_by(ABAEpoch.trial, ABAEpoch.phase, ABAEpoch.epoch)
    ):
        steps[(trial, phase)].append(s)
    events: dict[int, list[dict]] = defaultdict(list)
    for trial, step, kind, detail in conn.execute(
        select(ABAEvent.trial, ABAEvent.step, ABAEvent.kind, ABAEvent.detail)
        .where(ABAEvent.run_id == run_id)
        .order_by(ABAEvent.trial, ABAEvent.seq)
    ):
        events[trial].append({"step": step, "event": kind, **detail})
    trials = int(head["trials"])
    success = {(t, p): n for t, p, _, n, _ in phases}
    starts = {(t, p): s for t, p, _, _, s in phases}
    return {
        **dict(head),
        "success": {p: [success.get((t, p)) for t in range(trials)] for p in PHASES},
        "start_step": {p: [starts.get((t, p)) for t in range(trials)] for p in PHASES},
        "epoch_steps": {p: [steps.get((t, p), []) for t in range(trials)] for p in PHASES},
        "events": [events.get(t, []) for t in range(trials)],
    }
