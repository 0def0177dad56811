"""Whether a database is capa's, asked before anything is written to it.

Opening a knowledge base sets pragmas (WAL changes the file's header) and may create or repair
tables; done to another tool's file, that changes or destroys what is not capa's. So before the
engine's first connection a SQLite file is looked at read-only: it must be new or empty, hold
capa's version table (or an earlier capa's row in Alembic's), or hold only Optuna's tables
(`capa tune` shares the file) and tables exactly (to the CREATE statement) as an interrupted
first capa migration left them. Anything else is refused, the file left byte for byte as it was.
PostgreSQL is asked the same inside the migrating transaction (`check_connection`), before DDL.
"""

from __future__ import annotations

import sqlite3
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING

from sqlalchemy import Connection, inspect

from capa.core.errors import CapaError, shown
from capa.kb.bookkeeping import LEGACY_VERSION_TABLE, OPTUNA_TABLES, VERSION_TABLE
from capa.kb.readonly import read_only_connector

if TYPE_CHECKING:
    from collections.abc import Callable

SQLITE_HEADER = b"SQLite format 3\x00"


class Foreign(CapaError):
    """The database is another tool's; nothing was changed."""


def check_sqlite_file(path: Path) -> None:
    """Refuse a file that is not a capa knowledge base, reading it only."""
    if path.is_dir():
        raise CapaError(f"{shown(path)} is a directory, not a database file")
    try:
        with path.open("rb") as handle:
            header = handle.read(len(SQLITE_HEADER))
    except FileNotFoundError:
        return  # a new knowledge base
    except OSError as err:
        raise CapaError(f"cannot read {shown(path)}: {err.strerror}") from None
    if not header and not Path(f"{path}-wal").exists():
        return  # an empty file: capa's to fill
    if header and header != SQLITE_HEADER:
        raise Foreign(f"{shown(path)} is not a capa database (not a SQLite file); it was left as it was")
    try:
        raw = read_only_connector(path)()
    except sqlite3.Error as err:
        raise CapaError(f"cannot open {path}: {err}") from None
    try:
        tables = {
            name
            for (name,) in raw.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%'"
            )
        }
        if _ours(tables, lambda: [r for (r,) in raw.execute(f"SELECT version_num FROM {LEGACY_VERSION_TABLE}")]):
            return
        others = _not_optunas(tables)
        if others and _foreign_leftovers(raw):
            raise Foreign(
                f"{shown(path)} holds tables capa did not make ({_few(others)}); it is not a capa knowledge "
                "base and was left as it was"
            )
    except sqlite3.DatabaseError as err:
        raise CapaError(f"cannot open {path}: {err}") from None
    finally:
        raw.close()


def check_before_migrating(conn: Connection, revision: str | None) -> None:
    """What `migrate.upgrade` asks in its locked transaction, before any DDL: SQLite's file was
    looked at before it was opened, so what an interrupted migration left is repaired
    (`schema_repair`); PostgreSQL is asked here whether the tables are capa's."""
    if conn.dialect.name == "sqlite":
        from capa.kb.schema_repair import repair_interrupted_step

        repair_interrupted_step(conn, revision)
    else:
        check_connection(conn)


def check_connection(conn: Connection) -> None:
    """The same question inside a transaction (PostgreSQL: the migrating one), before any DDL."""
    tables = set(inspect(conn).get_table_names())

    def legacy() -> list[str]:
        return [r for (r,) in conn.exec_driver_sql(f"SELECT version_num FROM {LEGACY_VERSION_TABLE}")]

    if _ours(tables, legacy):
        return
    others = _not_optunas(tables)
    from capa.kb.schema_repair import expected_schema

    ours = set(expected_schema("head"))
    if others & ours:
        raise Foreign(
            f"the database holds tables named as capa's that capa did not make ({_few(others & ours)}); "
            "give capa a database (or schema) of its own - nothing was changed"
        )


def _ours(tables: set[str], legacy_rows: Callable[[], list[str]]) -> bool:
    if VERSION_TABLE in tables:
        return True
    if LEGACY_VERSION_TABLE in tables:
        from capa.kb.migrate import capa_revisions

        return bool(set(legacy_rows()) & capa_revisions())
    return False


def _not_optunas(tables: set[str]) -> set[str]:
    return tables - OPTUNA_TABLES - {VERSION_TABLE}


def _foreign_leftovers(raw: sqlite3.Connection) -> bool:
    """Whether tables in a file with no capa version are other than an interrupted first
    migration's: each of those is exactly (to its CREATE statement) what that migration makes."""
    made = _first_step_sql()
    live = raw.execute("SELECT name, sql FROM sqlite_master WHERE sql IS NOT NULL AND name NOT LIKE 'sqlite_%'")
    return any(name not in OPTUNA_TABLES and made.get(name) != sql for name, sql in live)


@cache
def _first_step_sql() -> dict[str, str]:
    """Table and index -> its CREATE statement, as capa's first migration makes them."""
    from sqlalchemy import create_engine
    from sqlalchemy.pool import StaticPool

    from capa.kb.migrate import run_alembic
    from capa.kb.schema_repair import next_revision

    first = next_revision(None)
    assert first is not None  # capa has migrations
    engine = create_engine("sqlite://", poolclass=StaticPool)
    try:
        with engine.begin() as conn:
            run_alembic(conn, first)
            return dict(conn.exec_driver_sql("SELECT name, sql FROM sqlite_master WHERE sql IS NOT NULL").all())
    finally:
        engine.dispose()


def _few(names: set[str]) -> str:
    shown = sorted(names)[:5]
    return ", ".join(shown) + (f" and {len(names) - 5} more" if len(names) > 5 else "")
