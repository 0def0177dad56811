"""Opening a knowledge base: engine for a URL, SQLite pragmas, Alembic upgrade on open.

Any SQLAlchemy URL works (`sqlite:///capa.db`, `postgresql+psycopg://user@host/capa`).
SQLite gets WAL (readers never block the writer), foreign keys and a busy timeout so two
capa processes on one file wait for each other instead of failing.
"""

from __future__ import annotations

import logging
from pathlib import Path

from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, create_engine, event, exc, inspect
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

from capa.errors import CapaError

log = logging.getLogger(__name__)

BUSY_TIMEOUT_MS = 30_000


def migrations_dir() -> Path:
    """Migrations ship inside the wheel as capa/migrations; a source checkout has them on top."""
    packaged = Path(__file__).resolve().parent.parent / "migrations"
    if (packaged / "env.py").exists():
        return packaged
    checkout = Path(__file__).resolve().parents[3] / "migrations"
    if (checkout / "env.py").exists():
        return checkout
    raise CapaError("capa's database migrations are missing from this installation; reinstall capa")


def _alembic_config() -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(migrations_dir()))
    return cfg


def head_revision() -> str:
    return ScriptDirectory.from_config(_alembic_config()).get_current_head() or ""


def _sqlite_pragmas(dbapi_conn, _record) -> None:
    cur = dbapi_conn.cursor()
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
    except exc.ArgumentError:
        return url


def create_kb_engine(url: str) -> Engine:
    try:
        parsed = make_url(url)
    except exc.ArgumentError:
        raise CapaError(f"'{url}' is not a database URL (try sqlite:///capa.db)") from None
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
    try:
        engine = create_engine(url, **kwargs)
    except ModuleNotFoundError as err:
        raise CapaError(
            f"no driver for {parsed.drivername}: {err.name} is not installed "
            "(for PostgreSQL: pip install 'capa[postgres]')"
        ) from None
    if parsed.get_backend_name() == "sqlite":
        event.listen(engine, "connect", _sqlite_pragmas)
    return engine


def upgrade(engine: Engine) -> None:
    """Bring the schema to this capa's head; refuse a database from a newer capa."""
    cfg = _alembic_config()
    script = ScriptDirectory.from_config(cfg)
    head = script.get_current_head()
    with engine.connect() as conn:
        sqlite = conn.dialect.name == "sqlite"
        if sqlite:
            # A migration that rebuilds a table (SQLite's batch mode) drops the old one; with
            # foreign keys on, that would cascade to every row that points at it. The pragma
            # only takes effect outside a transaction.
            conn.exec_driver_sql("PRAGMA foreign_keys=OFF")
            conn.commit()
        try:
            with conn.begin():  # all of it or nothing
                _upgrade(conn, cfg, script, head)
                if sqlite and conn.exec_driver_sql("PRAGMA foreign_key_check").first() is not None:
                    raise CapaError("migrating would leave rows pointing at nothing; the database was left as it was")
        finally:
            if sqlite:
                conn.exec_driver_sql("PRAGMA foreign_keys=ON")
                conn.commit()


def _upgrade(conn, cfg, script, head) -> None:
    current = MigrationContext.configure(conn).get_current_revision()
    if current == head:
        return
    if current is None and inspect(conn).get_table_names():
        raise CapaError("the database holds tables but is not a capa knowledge base")
    if current is not None:
        try:
            script.get_revision(current)
        except Exception:
            raise CapaError(
                f"database schema {current} is newer than this capa knows "
                f"(its newest is {head}); upgrade capa to use this database"
            ) from None
    log.info("migrating database from %s to %s", current or "empty", head)
    cfg.attributes["connection"] = conn
    from alembic import command

    command.upgrade(cfg, "head")


def open_engine(url: str) -> Engine:
    """An engine for `url` with the schema at head, or one clear CapaError."""
    engine = create_kb_engine(url)
    try:
        upgrade(engine)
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


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)
