"""ABA runs in the knowledge base: stored whole in one transaction, read back for reports."""

from __future__ import annotations

import json
from collections import defaultdict

from sqlalchemy import Connection, insert, select

from capa.kb.models import ABAEpoch, ABAEvent, ABAPhase, ABARun, utcnow
from capa.kb.store import bulk_insert

PHASES = ("A1", "B", "A2")


def save_run(conn: Connection, *, learner: str, condition: str, trials: int, seed: int, config: dict,
             learner_config: dict, versions: dict, seconds: float, steps: int,
             logs: list[dict], reports_events: bool = False) -> int:
    """`logs[t]` = {"steps": [[...] per phase], "returns": [...], "success": [n or None per phase],
    "start_step": [step or None per phase], "events": [{"step": s, "event": kind, ...}]}."""
    run_id = conn.execute(insert(ABARun).returning(ABARun.id), {
        "learner": learner, "condition": condition, "trials": trials, "seed": seed, "config": config,
        "learner_config": learner_config, "versions": versions, "seconds": seconds, "steps": steps,
        "created_at": utcnow(), "reports_events": reports_events,
    }).scalar_one()
    phases, epochs, events = [], [], []
    for t, log in enumerate(logs):
        starts = log.get("start_step", [None] * len(PHASES))
        for p, name in enumerate(PHASES):
            phases.append((run_id, t, name, len(log["steps"][p]), log["success"][p], starts[p]))
            epochs.extend((run_id, t, name, e, s, r) for e, (s, r) in enumerate(zip(log["steps"][p], log["returns"][p])))
        for seq, event in enumerate(log.get("events", [])):
            detail = {k: v for k, v in event.items() if k not in ("step", "event")}
            events.append((run_id, t, seq, event["step"], event["event"], json.dumps(detail)))
    bulk_insert(conn, "aba_phases", ("run_id", "trial", "phase", "epochs", "epochs_to_success", "start_step"), phases)
    bulk_insert(conn, "aba_epochs", ("run_id", "trial", "phase", "epoch", "steps", '"return"'), epochs)
    bulk_insert(conn, "aba_events", ("run_id", "trial", "seq", "step", "kind", "detail"), events)
    return run_id


def list_runs(conn: Connection) -> list[dict]:
    stmt = select(ABARun.id, ABARun.learner, ABARun.condition, ABARun.trials, ABARun.seed, ABARun.seconds,
                  ABARun.steps, ABARun.created_at).order_by(ABARun.id)
    return [dict(r._mapping) for r in conn.execute(stmt)]


def load_run(conn: Connection, run_id: int) -> dict | None:
    head = conn.execute(select(ABARun.__table__).where(ABARun.id == run_id)).mappings().first()
    if head is None:
        return None
    phases = conn.execute(select(ABAPhase.trial, ABAPhase.phase, ABAPhase.epochs, ABAPhase.epochs_to_success,
                                 ABAPhase.start_step).where(ABAPhase.run_id == run_id)).all()
    steps: dict[tuple[int, str], list[int]] = defaultdict(list)
    for trial, phase, _epoch, s in conn.execute(
        select(ABAEpoch.trial, ABAEpoch.phase, ABAEpoch.epoch, ABAEpoch.steps)
        .where(ABAEpoch.run_id == run_id).order_by(ABAEpoch.trial, ABAEpoch.phase, ABAEpoch.epoch)
    ):
        steps[(trial, phase)].append(s)
    events: dict[int, list[dict]] = defaultdict(list)
    for trial, step, kind, detail in conn.execute(
        select(ABAEvent.trial, ABAEvent.step, ABAEvent.kind, ABAEvent.detail)
        .where(ABAEvent.run_id == run_id).order_by(ABAEvent.trial, ABAEvent.seq)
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
