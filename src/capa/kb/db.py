"""Opening a knowledge base: engine for a URL, SQLite pragmas, the schema upgrade on open (`migrate`).

Any SQLAlchemy URL works (`sqlite:///capa.db`, `postgresql+psycopg://user@host/capa`).
SQLite gets WAL (readers never block the writer), foreign keys and a busy timeout so two
capa processes on one file wait for each other instead of failing.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING

from sqlalchemy import Engine, create_engine, event, exc
from sqlalchemy.engine import make_url

from capa.core.errors import CapaError, shown
from capa.kb.readonly import read_only, read_only_connector

if TYPE_CHECKING:
    from typing import Any

BUSY_TIMEOUT_MS = 30_000


def _sqlite_pragmas(dbapi_conn: Any, _record: object) -> None:
    cur = dbapi_conn.cursor()
    if not cur.execute("PRAGMA query_only").fetchone()[0]:  # a read-only file keeps its journal mode
        cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
    cur.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL: durable across process crashes
    # The counts table takes random-order upserts; SQLite's default 2 MiB page cache thrashes.
    cur.execute("PRAGMA cache_size=-65536")
    cur.close()


def _describe(url: str) -> str:
    try:
        return make_url(url).render_as_string(hide_password=True)
    except (exc.ArgumentError, ValueError):  # ValueError: a port that is not a number
        return url


def sqlite_file(url: str) -> Path | None:
    """The file behind a SQLite URL; None for other databases, memory, or `file:` URIs."""
    try:
        parsed = make_url(url)
    except (exc.ArgumentError, ValueError):  # ValueError: a port that is not a number
        return None
    database = parsed.database or ""
    if parsed.get_backend_name() != "sqlite" or database in ("", ":memory:") or database.startswith("file:"):
        return None
    return Path(database)


def create_kb_engine(url: str) -> Engine:
    try:
        parsed = make_url(url)
    except (exc.ArgumentError, ValueError):  # ValueError: a port that is not a number
        masked = re.sub(r"(://[^:/@]*:)[^@]*@", r"\1***@", url)  # a password, however malformed the rest
        raise CapaError(
            f"{shown(masked)} is not a database URL (try sqlite:///capa.db or postgresql+psycopg://user@host:5432/capa)"
        ) from None
    kwargs: dict = {}
    if parsed.get_backend_name() == "sqlite":
        database = parsed.database or ""
        if database and database != ":memory:" and not database.startswith("file:"):
            path = Path(database)
            if path.is_dir():
                raise CapaError(f"{database} is a directory, not a database file")
            if not path.parent.exists():
                raise CapaError(f"cannot create {database}: folder {path.parent} does not exist")
        if database in ("", ":memory:"):
            from sqlalchemy.pool import StaticPool

            # One shared connection, or every session would see its own empty database.
            kwargs = {"poolclass": StaticPool, "connect_args": {"check_same_thread": False}}
        elif database and not database.startswith("file:") and read_only(Path(database)):
            kwargs = {"creator": read_only_connector(Path(database))}
    else:
        # A server may drop a pooled connection between two transactions (a restart, an idle
        # timeout, pg_terminate_backend): each checkout tests it first and reconnects.
        kwargs = {"pool_pre_ping": True}
        if parsed.get_backend_name() == "postgresql" and parsed.get_driver_name() == "psycopg":
            # Text as UTF-8 even from a SQL_ASCII database, where psycopg would hand back bytes.
            kwargs["connect_args"] = {"client_encoding": "utf8"}
    try:
        engine = create_engine(url, **kwargs)
    except exc.NoSuchModuleError:
        raise CapaError(
            f"'{parsed.drivername}' is not a database capa knows (use sqlite:/// or postgresql+psycopg://)"
        ) from None
    except ModuleNotFoundError as err:
        raise CapaError(
            f"no driver for {parsed.drivername}: {err.name} is not installed "
            "(for PostgreSQL: pip install 'capa[postgres]')"
        ) from None
    if parsed.get_backend_name() == "sqlite":
        event.listen(engine, "connect", _sqlite_pragmas)
    return engine


# The newest migration (tests check it against migrations/versions): a database at it opens
# without loading alembic, which only a migration needs.
SCHEMA_HEAD = "0011"


def _at_head(engine: Engine) -> bool:
    with engine.connect() as conn:
        try:
            return conn.exec_driver_sql("SELECT version_num FROM capa_version").all() == [(SCHEMA_HEAD,)]
        except exc.DBAPIError:  # no version table yet, or not a database: the migration says which
            return False


def open_engine(url: str) -> Engine:
    """An engine for `url` with the schema at head, or one clear CapaError; a database that is
    not capa's is refused before anything is written to it (`capa.kb.recognise`)."""
    path = sqlite_file(url)
    if path is not None:
        from capa.kb.recognise import check_sqlite_file

        check_sqlite_file(path)
    engine = create_kb_engine(url)
    try:
        if not _at_head(engine):
            if path is not None and path.exists() and read_only(path):
                raise CapaError(
                    f"{shown(path)} can only be read here and its schema is not this capa's; open it "
                    "once where it can be written (capa upgrades it), or use the capa that made it"
                )
            from capa.kb.migrate import upgrade
            from capa.kb.recognise import check_before_migrating

            upgrade(engine, check_before_migrating)
    except CapaError:
        engine.dispose()
        raise
    except exc.DatabaseError as err:
        engine.dispose()
        raise CapaError(f"cannot open {_describe(url)}: {_db_reason(err)}") from None
    return engine


def _db_reason(err: exc.DBAPIError | exc.DatabaseError) -> str:
    text = str(getattr(err, "orig", err)).strip().splitlines()[0]
    if "file is not a database" in text:
        return "the file is not a capa database (not SQLite)"
    return text
