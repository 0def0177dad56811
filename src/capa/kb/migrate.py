"""Bringing a database to this capa's schema: all of it or nothing, one process at a time.

SQLite: Python's sqlite3 driver opens a transaction only before INSERT/UPDATE/DELETE, so
each CREATE TABLE of a migration would commit by itself and a kill between two of them
leaves a half-made schema. Here the driver's own transaction handling is turned off for the
migrating connection and capa says `BEGIN IMMEDIATE` itself: every DDL statement and the
version row commit together, and the write lock it takes makes a second process wait
(busy timeout) and then find the schema already at head. PostgreSQL has transactional DDL;
an advisory lock serialises migrating processes there.

capa's schema version lives in its own table, `capa_version`, not in Alembic's default
`alembic_version`: Optuna's study storage (`capa tune`, in the same database) keeps its own
Alembic version there. A database from a capa that used `alembic_version` has its row moved
on open, in the migrating transaction.

A database that an earlier capa left half-made (tables from an interrupted step, no version
row for them) is repaired on open when what that step left is empty: see `schema_repair`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from functools import cache
from pathlib import Path

from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, Engine

from capa.core.errors import CapaError
from capa.kb.bookkeeping import LEGACY_VERSION_TABLE, VERSION_TABLE

log = logging.getLogger(__name__)

PG_LOCK_KEY = 0x63617061  # "capa": pg_advisory_xact_lock key for migrating processes


def migrations_dir() -> Path:
    """Migrations ship inside the wheel as capa/migrations; a source checkout has them on top."""
    packaged = Path(__file__).resolve().parent.parent / "migrations"
    if (packaged / "env.py").exists():
        return packaged
    checkout = Path(__file__).resolve().parents[3] / "migrations"
    if (checkout / "env.py").exists():
        return checkout
    raise CapaError("capa's database migrations are missing from this installation; reinstall capa")


def alembic_config() -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(migrations_dir()))
    return cfg


def head_revision() -> str:
    return ScriptDirectory.from_config(alembic_config()).get_current_head() or ""


@cache
def capa_revisions() -> frozenset[str]:
    return frozenset(rev.revision for rev in ScriptDirectory.from_config(alembic_config()).walk_revisions())


def current_revision(conn: Connection) -> str | None:
    return MigrationContext.configure(conn, opts={"version_table": VERSION_TABLE}).get_current_revision()


def _adopt_legacy_version(conn: Connection) -> None:
    """Move a capa revision from `alembic_version` (capa before 0009) into `capa_version`."""
    from sqlalchemy import inspect

    tables = set(inspect(conn).get_table_names())
    if VERSION_TABLE in tables or LEGACY_VERSION_TABLE not in tables:
        return
    ours = capa_revisions()
    rows = [r for (r,) in conn.exec_driver_sql(f"SELECT version_num FROM {LEGACY_VERSION_TABLE}") if r in ours]
    if not rows:
        return  # Optuna's, or another tool's
    log.info("moving capa's schema version %s from %s to %s", rows[0], LEGACY_VERSION_TABLE, VERSION_TABLE)
    conn.exec_driver_sql(f"CREATE TABLE {VERSION_TABLE} (version_num VARCHAR(32) NOT NULL PRIMARY KEY)")
    conn.exec_driver_sql(f"INSERT INTO {VERSION_TABLE} (version_num) VALUES ('{rows[0]}')")
    conn.exec_driver_sql(f"DELETE FROM {LEGACY_VERSION_TABLE} WHERE version_num = '{rows[0]}'")
    if conn.exec_driver_sql(f"SELECT 1 FROM {LEGACY_VERSION_TABLE}").first() is None:
        conn.exec_driver_sql(f"DROP TABLE {LEGACY_VERSION_TABLE}")


def run_alembic(conn: Connection, target: str) -> None:
    """Alembic's upgrade to `target` on `conn`, inside the caller's transaction."""
    from alembic import command

    cfg = alembic_config()
    cfg.attributes["connection"] = conn
    command.upgrade(cfg, target)


Check = Callable[[Connection, "str | None"], None]


def _no_check(conn: Connection, revision: str | None) -> None:
    """Nothing to ask before migrating (a database capa made, as the tests make them)."""


def upgrade(engine: Engine, check: Check = _no_check) -> None:
    """Bring the schema to this capa's head; refuse a database from a newer capa. `check(conn,
    revision)` runs in the locked transaction before any DDL (`capa.kb.recognise`: is it capa's,
    and what did an interrupted migration leave)."""
    head = head_revision()
    with engine.connect() as conn:
        current = current_revision(conn)  # the common case, read without taking the write lock
        conn.rollback()
        if current == head:
            return
        if conn.dialect.name == "sqlite":
            _upgrade_sqlite(conn, head, check)
        else:
            with conn.begin():
                conn.exec_driver_sql(f"SELECT pg_advisory_xact_lock({PG_LOCK_KEY})")
                _upgrade_locked(conn, head, check)


def _upgrade_sqlite(conn: Connection, head: str, check: Check) -> None:
    raw = conn.connection.dbapi_connection
    assert raw is not None
    saved = raw.isolation_level
    # Foreign keys off: a table rebuilt by batch mode is dropped and re-made, and with them on
    # the drop would cascade to every row that points at it. The pragma only works outside a
    # transaction, so it is set before BEGIN.
    raw.isolation_level = None
    raw.execute("PRAGMA foreign_keys=OFF")
    try:
        raw.execute("BEGIN IMMEDIATE")  # waits for another migrating process (busy timeout)
        with conn.begin():  # SQLAlchemy's view of the transaction; commit/rollback go to the driver
            _upgrade_locked(conn, head, check)
            if conn.exec_driver_sql("PRAGMA foreign_key_check").first() is not None:
                raise CapaError("migrating would leave rows pointing at nothing; the database was left as it was")
    finally:
        if raw.in_transaction:  # an error before SQLAlchemy took the transaction over
            raw.rollback()
        raw.execute("PRAGMA foreign_keys=ON")
        raw.isolation_level = saved


def _upgrade_locked(conn: Connection, head: str, check: Check) -> None:
    _adopt_legacy_version(conn)
    current = current_revision(conn)  # again: another process may have migrated meanwhile
    if current == head:
        return
    script = ScriptDirectory.from_config(alembic_config())
    if current is not None:
        try:
            script.get_revision(current)
        except Exception:
            raise CapaError(
                f"database schema {current} is newer than this capa knows "
                f"(its newest is {head}); upgrade capa to use this database"
            ) from None
    check(conn, current)
    log.info("migrating database from %s to %s", current or "empty", head)
    run_alembic(conn, "head")
