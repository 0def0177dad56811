"""Response sets: what the robot may say for each task (seed 000, Table I and Sec. IV).

Every task has one set. The seed's 14 RHM tasks get capa's packaged sentences
(`capa/data/responses.json`); `capa kb responses import` adds a user's own; a task with
neither gets sentences made from templates with its name, so the agent always has something
to say. A task learned by transfer starts with a copy of its parent's set. The set named
"explore" is what the agent says to something it does not know. The agent picks a set (its
policy's action), then one sentence of it at random (seeded, `pick`).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from functools import cache
from importlib import resources
from typing import TYPE_CHECKING

import numpy as np
from sqlalchemy import Connection, bindparam, select, update

from capa.kb.models import Response, ResponseSet, Task, utcnow
from capa.kb.store import bulk_insert, dialect_insert

if TYPE_CHECKING:
    from sqlalchemy import Select

EXPLORE = "explore"
TEMPLATES = (
    "It looks like {task} - can I help?",
    "I see {task}. Let me know if you need anything.",
    "Shall I give you a hand with {task}?",
    "{Task}: I will stay close in case you need me.",
    "Take your time with {task}.",
    "Would you like me to fetch anything for {task}?",
    "I am here if {task} gets difficult.",
    "Careful while {task} - tell me if something is in your way.",
    "Is {task} going well?",
    "I can remind you about {task} later if you like.",
)


@cache
def packaged() -> dict[str, tuple[str, ...]]:
    """The packaged sets, by task name."""
    text = resources.files("capa.data").joinpath("responses.json").read_text(encoding="utf-8")
    return {name: tuple(lines) for name, lines in json.loads(text).items() if not name.startswith("_")}


def templated(task: str) -> tuple[str, ...]:
    return tuple(t.format(task=task, Task=task[:1].upper() + task[1:]) for t in TEMPLATES)


def _new_set(conn: Connection, name: str, task_id: int | None, origin: str, parent_id: int | None = None) -> int:
    """The set named `name`, made now unless another process just made it."""
    stmt = dialect_insert(conn, ResponseSet.__table__).on_conflict_do_nothing(index_elements=["name"])
    made = conn.execute(
        stmt.returning(ResponseSet.id),
        {
            "name": name,
            "task_id": task_id,
            "parent_id": parent_id,
            "origin": origin,
            "created_at": utcnow(),
        },
    ).scalar()
    return (
        made if made is not None else conn.execute(select(ResponseSet.id).where(ResponseSet.name == name)).scalar_one()
    )


def _add_texts(conn: Connection, set_id: int, texts: Iterable[str]) -> int:
    """Add the sentences not in the set yet; how many were added."""
    have = set(conn.execute(select(Response.text).where(Response.set_id == set_id)).scalars())
    fresh = list(dict.fromkeys(t for t in texts if t not in have))
    bulk_insert(
        conn, "responses", ("set_id", "text"), [(set_id, t) for t in fresh], " ON CONFLICT (set_id, text) DO NOTHING"
    )
    return len(fresh)


def ensure_sets(conn: Connection) -> int:
    """Give every task a set (and create the explore set); returns how many sets were made."""
    made = 0
    sets = {
        name: (sid, tid)
        for sid, name, tid in conn.execute(select(ResponseSet.id, ResponseSet.name, ResponseSet.task_id))
    }
    if EXPLORE not in sets:
        _add_texts(conn, _new_set(conn, EXPLORE, None, "package"), packaged()[EXPLORE])
        made += 1
    linked = {tid for _, tid in sets.values() if tid is not None}
    for tid, name in conn.execute(select(Task.id, Task.name).order_by(Task.id)).all():
        if tid in linked:
            continue
        if name in sets:  # imported before the task existed: link it now
            conn.execute(update(ResponseSet).where(ResponseSet.id == sets[name][0]).values(task_id=tid))
            continue
        origin, texts = ("package", packaged()[name]) if name in packaged() else ("template", templated(name))
        _add_texts(conn, _new_set(conn, name, tid, origin), texts)
        made += 1
    return made


def import_responses(conn: Connection, items: list[tuple[str, str]]) -> dict:
    """(set name, sentence) pairs: sets are created as needed (linked to the task of that
    name if there is one), sentences already there are skipped."""
    tasks = dict(conn.execute(select(Task.name, Task.id)).all())
    sets = dict(conn.execute(select(ResponseSet.name, ResponseSet.id)).all())
    report = {"sets_created": 0, "added": 0, "skipped": 0}
    by_set: dict[str, list[str]] = {}
    for name, text in items:
        by_set.setdefault(name, []).append(text)
    for name, texts in by_set.items():
        if name not in sets:
            sets[name] = _new_set(conn, name, tasks.get(name), "import")
            report["sets_created"] += 1
        added = _add_texts(conn, sets[name], texts)
        report["added"] += added
        report["skipped"] += len(texts) - added
    return report


def copy_set(conn: Connection, parent_task_id: int | None, task_id: int, name: str) -> int:
    """A learned task's set: a copy of its parent's (a transfer), or with no parent of the
    explore set (origin explore: it keeps asking what this is until feedback names it)."""
    where = ResponseSet.task_id == parent_task_id if parent_task_id is not None else ResponseSet.name == EXPLORE
    parent = conn.execute(select(ResponseSet.id).where(where)).scalar_one()
    texts = conn.execute(select(Response.text).where(Response.set_id == parent).order_by(Response.id)).scalars().all()
    new = _new_set(conn, name, task_id, "transfer" if parent_task_id is not None else "explore", parent)
    _add_texts(conn, new, texts)
    return new


def list_sets(conn: Connection) -> list[dict]:
    rows = conn.execute(
        select(ResponseSet.name, ResponseSet.origin, ResponseSet.task_id, Response.text)
        .join(Response, Response.set_id == ResponseSet.id, isouter=True)
        .order_by(ResponseSet.id, Response.id)
    ).all()
    out: dict[str, dict] = {}
    for name, origin, task_id, text in rows:
        entry = out.setdefault(name, {"name": name, "origin": origin, "task": task_id is not None, "responses": []})
        if text is not None:
            entry["responses"].append(text)
    return list(out.values())


def texts_of(conn: Connection, task_id: int | None) -> list[str]:
    """A task's sentences; with None, the explore set's."""
    if task_id is None:
        return list(conn.execute(_texts(False), {"set_name": EXPLORE}).scalars())
    return list(conn.execute(_texts(True), {"set_task": task_id}).scalars())


@cache
def _texts(of_task: bool) -> Select[str]:  # read by every step of capa adapt: built once
    where = ResponseSet.task_id == bindparam("set_task") if of_task else ResponseSet.name == bindparam("set_name")
    return select(Response.text).join(ResponseSet, Response.set_id == ResponseSet.id).where(where).order_by(Response.id)


def pick(texts: list[str], rng: np.random.Generator) -> str:
    return texts[int(rng.integers(len(texts)))]
