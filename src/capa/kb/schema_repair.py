"""Repairing a SQLite database that an earlier capa left half-migrated.

Before migrations ran in one transaction (`capa.kb.migrate`), a kill during a migration
step left that step's first tables, columns or indexes committed without the version row
that says the step ran: the next open then failed ("table clips already exists", or "holds
tables but is not a capa knowledge base"). Such leftovers are found by comparing the live
schema with the schema its version row promises (built in memory by the same migrations);
they are removed when nothing was stored in them, so the step can run again whole. Anything
else that differs is not capa's doing and is left alone, with an error.
"""

from __future__ import annotations

import logging
from functools import cache

from sqlalchemy import Connection, create_engine, inspect
from sqlalchemy.pool import StaticPool

from capa.core.errors import CapaError
from capa.kb.bookkeeping import OPTUNA_TABLES, VERSION_TABLE
from capa.kb.migrate import run_alembic

log = logging.getLogger(__name__)

TMP_PREFIX = "_alembic_tmp_"  # batch mode's copy of a table being rebuilt


def live_schema(conn: Connection) -> dict[str, tuple[frozenset[str], frozenset[str]]]:
    """{table: (columns, named indexes)}, without the version tables and Optuna's."""
    insp = inspect(conn)
    out = {}
    for table in insp.get_table_names():
        if table == VERSION_TABLE or table in OPTUNA_TABLES:
            continue
        columns = frozenset(c["name"] for c in insp.get_columns(table))
        indexes = frozenset(i["name"] for i in insp.get_indexes(table) if i["name"])
        out[table] = (columns, indexes)
    return out


@cache
def expected_schema(revision: str | None) -> dict[str, tuple[frozenset[str], frozenset[str]]]:
    """The schema the migrations build up to `revision` (None: nothing yet); do not mutate."""
    if revision is None:
        return {}
    engine = create_engine("sqlite://", poolclass=StaticPool)
    try:
        with engine.begin() as conn:
            run_alembic(conn, revision)
            return live_schema(conn)
    finally:
        engine.dispose()


@cache
def next_revision(revision: str | None) -> str | None:
    """The migration step after `revision` (None: the first), or None after the newest."""
    from alembic.script import ScriptDirectory

    from capa.kb.migrate import alembic_config

    for step in ScriptDirectory.from_config(alembic_config()).walk_revisions():
        if step.down_revision == revision:
            return step.revision
    return None


def foreign_parts(live: dict[str, tuple[frozenset[str], frozenset[str]]], revision: str | None) -> list[str]:
    """What in a live schema at `revision` neither that revision nor an interrupted next step
    made: a leftover must be exactly what the next step creates (a whole table with its
    columns, or columns and indexes it adds), or it is another tool's."""
    want = expected_schema(revision)
    after = next_revision(revision)
    step = expected_schema(after) if after is not None else want
    out = []
    for table, (columns, indexes) in live.items():
        if table in want:
            extra_columns, extra_indexes = columns - want[table][0], indexes - want[table][1]
            made = step.get(table, (frozenset(), frozenset()))
            if want[table][0] - columns or not (extra_columns <= made[0] and extra_indexes <= made[1]):
                out.append(f"table {table} as it is")
            continue
        name = table.removeprefix(TMP_PREFIX)
        if name not in step or columns != step[name][0] or not indexes <= step[name][1]:
            out.append(f"table {table}")
    return out


def repair_interrupted_step(conn: Connection, revision: str | None) -> None:
    """Drop what an interrupted migration step left behind, in the caller's transaction."""
    live = live_schema(conn)
    want = expected_schema(revision)
    if live.keys() <= want.keys() and all(live[t][0] == want[t][0] and live[t][1] <= want[t][1] for t in live):
        if want.keys() - live.keys():
            raise CapaError(
                f"the database lacks tables its schema version {revision} promises "
                f"({', '.join(sorted(want.keys() - live.keys()))}); it was not made by capa"
            )
        return
    if foreign_parts(live, revision) or want.keys() - live.keys():
        if revision is None:
            raise CapaError("the database holds tables but is not a capa knowledge base")
        raise CapaError(f"the database's tables do not match capa's schema {revision}; it was changed outside capa")
    extra_tables = sorted(live.keys() - want.keys())
    for table in extra_tables:
        if conn.exec_driver_sql(f'SELECT 1 FROM "{table}" LIMIT 1').first() is not None:
            raise CapaError(
                f"the database was left half-migrated and table {table} already holds rows; "
                "restore a backup or remove the table"
            )
    for table in extra_tables:
        log.warning("removing table %s, left empty by an interrupted migration", table)
        conn.exec_driver_sql(f'DROP TABLE "{table}"')
    for table, (columns, indexes) in want.items():
        live_columns, live_indexes = live[table]
        for index in sorted(live_indexes - indexes):
            log.warning("removing index %s, left by an interrupted migration", index)
            conn.exec_driver_sql(f'DROP INDEX "{index}"')
        for column in sorted(live_columns - columns):
            # The step that added it runs again and adds it afresh (with its default).
            log.warning("removing column %s.%s, left by an interrupted migration", table, column)
            conn.exec_driver_sql(f'ALTER TABLE "{table}" DROP COLUMN "{column}"')
