"""Clip records: which files `capa ingest` has done or failed, under which pipeline."""

from __future__ import annotations

from sqlalchemy import Connection, select

from capa.kb.models import Clip, utcnow
from capa.kb.store import dialect_insert


def clip_status(conn: Connection, content_hash: str, pipeline: str) -> str | None:
    return conn.scalar(select(Clip.status).where(Clip.content_hash == content_hash, Clip.pipeline == pipeline))


def record_clip(
    conn: Connection,
    *,
    path: str,
    content_hash: str,
    pipeline: str,
    label: str | None,
    status: str,
    error: str | None,
    frames: int,
    vision: str,
    text: str,
) -> int:
    """Insert or update the clip's row (a failed clip that now succeeds becomes done); its id."""
    now = utcnow()
    values = {
        "path": path,
        "label": label,
        "status": status,
        "error": error,
        "frames": frames,
        "vision": vision,
        "text": text,
        "updated_at": now,
    }
    stmt = dialect_insert(conn, Clip.__table__).values(
        content_hash=content_hash, pipeline=pipeline, created_at=now, **values
    )
    conn.execute(stmt.on_conflict_do_update(index_elements=["content_hash", "pipeline"], set_=values))
    return conn.execute(
        select(Clip.id).where(Clip.content_hash == content_hash, Clip.pipeline == pipeline)
    ).scalar_one()
