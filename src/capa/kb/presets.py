"""Named learner settings in the knowledge base: one row per (preset, learner)."""

from __future__ import annotations

from sqlalchemy import Connection, delete, select

from capa.kb.models import Preset, utcnow
from capa.kb.store import dialect_insert


def save(conn: Connection, name: str, learner: str, settings: dict[str, str], source: str) -> None:
    """Store (or replace) `name`'s settings for `learner`."""
    values = {"settings": settings, "source": source, "created_at": utcnow()}
    stmt = dialect_insert(conn, Preset.__table__).values(name=name, learner=learner, **values)
    conn.execute(stmt.on_conflict_do_update(index_elements=["name", "learner"], set_=values))


def load(conn: Connection, name: str) -> dict[str, dict]:
    """{learner: {"settings": {...}, "source": ..., "created_at": ...}} of `name`; {} if none."""
    rows = conn.execute(
        select(Preset.learner, Preset.settings, Preset.source, Preset.created_at)
        .where(Preset.name == name)
        .order_by(Preset.learner)
    )
    return {r.learner: {"settings": r.settings, "source": r.source, "created_at": r.created_at} for r in rows}


def list_all(conn: Connection) -> list[dict]:
    rows = conn.execute(
        select(Preset.name, Preset.learner, Preset.settings, Preset.source, Preset.created_at).order_by(
            Preset.name, Preset.learner
        )
    )
    return [dict(r._mapping) for r in rows]


def remove(conn: Connection, name: str) -> int:
    return len(conn.execute(delete(Preset).where(Preset.name == name).returning(Preset.name)).all())
