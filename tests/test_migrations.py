"""Schema creation and upgrade survive `kill -9` at every statement, and racing processes.

A forked child runs the migrations and is killed by SIGKILL just before its k-th SQL
statement - for every k where each statement commits (the legacy path), at the points that
cover an atomic migration's one transaction otherwise (`_kill_points`); the parent then opens
the database as a user would and finds it whole: at head, with every row stored before, and the
schema the migrations promise.
"""

from __future__ import annotations

import os
import shutil

import pytest
from sqlalchemy import create_engine, event

from capa.core.errors import CapaError
from capa.kb.base import KnowledgeBase
from capa.kb.db import create_kb_engine
from capa.kb.migrate import current_revision, head_revision, run_alembic, upgrade
from capa.kb.schema_repair import expected_schema, live_schema
from tests.conftest import killed_before_statement


def _legacy_upgrade(engine) -> None:
    """How capa migrated before: the driver's own transactions, so each DDL commits alone."""
    with engine.connect() as conn:
        conn.exec_driver_sql("PRAGMA foreign_keys=OFF")
        conn.commit()
        with conn.begin():
            run_alembic(conn, "head")


def _run_child(url: str, kill_at: int | None, legacy: bool = False) -> bool:
    """Migrate `url` in a forked child, SIGKILLed before statement `kill_at`; True if it was killed."""

    def migrate(arm) -> None:
        engine = create_kb_engine(url)
        arm(engine)
        (_legacy_upgrade if legacy else upgrade)(engine)
        engine.dispose()

    return killed_before_statement(kill_at, migrate, "migration")


def _statement_count(url: str, legacy: bool = False) -> int:
    engine = create_kb_engine(url)
    seen = []
    event.listen(engine, "before_cursor_execute", lambda *a: seen.append(1))
    (_legacy_upgrade if legacy else upgrade)(engine)
    engine.dispose()
    return len(seen)


def _kill_points(statements: int, atomic: bool) -> list[int]:
    """Where to kill. A migration that commits per statement (legacy) can break at any of them:
    all. An atomic one is one transaction, so every kill before its commit must leave the same
    database; a statement that committed by itself would show at every kill after it - so the
    first five, every seventh and the last five (around the commit) cover what every one would."""
    if not atomic:
        return list(range(1, statements + 1))
    return sorted({*range(1, 6), *range(1, statements + 1, 7), *range(max(1, statements - 4), statements + 1)})


def _at_0001_with_rows(path) -> str:
    url = f"sqlite:///{path}"
    engine = create_engine(url)
    with engine.begin() as conn:
        run_alembic(conn, "0001")
        conn.exec_driver_sql(
            "INSERT INTO tasks (id, name, origin, created_at) VALUES (1, 'drinking', 'isolated', '2026-12-16')"
        )
        conn.exec_driver_sql("INSERT INTO keywords (id, word) VALUES (1, 'cup')")
        conn.exec_driver_sql("INSERT INTO task_keywords (task_id, keyword_id, count) VALUES (1, 1, 600)")
    engine.dispose()
    return url


def _assert_whole(url: str, rows_expected: bool) -> None:
    with KnowledgeBase(url) as kb, kb.begin() as conn:
        assert current_revision(conn) == head_revision()
        assert live_schema(conn) == expected_schema("head")
        assert conn.exec_driver_sql("PRAGMA integrity_check").scalar() == "ok"
        if rows_expected:
            assert conn.exec_driver_sql("SELECT count FROM task_keywords").all() == [(600,)]


@pytest.mark.slow
@pytest.mark.parametrize("legacy", [False, True], ids=["atomic", "legacy-then-repaired"])
def test_a_kill_at_every_statement_of_schema_creation_leaves_a_database_that_opens(tmp_path, legacy):
    statements = _statement_count(f"sqlite:///{tmp_path / 'probe.db'}", legacy)
    assert statements > 20
    points = _kill_points(statements, atomic=not legacy)
    killed = 0
    for k in points:
        url = f"sqlite:///{tmp_path / f'new{k}.db'}"
        killed += _run_child(url, k, legacy)
        _assert_whole(url, rows_expected=False)
    assert killed == len(points)  # every kill really interrupted


@pytest.mark.slow
@pytest.mark.parametrize("legacy", [False, True], ids=["atomic", "legacy-then-repaired"])
def test_a_kill_at_every_statement_of_an_upgrade_keeps_the_old_rows(tmp_path, legacy):
    template = tmp_path / "0001.db"
    _at_0001_with_rows(template)
    shutil.copy(template, tmp_path / "probe.db")
    statements = _statement_count(f"sqlite:///{tmp_path / 'probe.db'}", legacy)
    points = _kill_points(statements, atomic=not legacy)
    killed = 0
    for k in points:
        shutil.copy(template, tmp_path / f"old{k}.db")
        url = f"sqlite:///{tmp_path / f'old{k}.db'}"
        killed += _run_child(url, k, legacy)
        if not legacy:  # all or nothing: still 0001, or at head
            engine = create_engine(url)
            with engine.connect() as conn:
                assert current_revision(conn) in ("0001", head_revision())
            engine.dispose()
        _assert_whole(url, rows_expected=True)
    assert killed == len(points)


def test_processes_opening_one_new_database_at_once_all_succeed(tmp_path):
    url = f"sqlite:///{tmp_path / 'shared.db'}"
    pids = []
    for _ in range(4):
        pid = os.fork()
        if pid == 0:
            code = 0
            try:
                KnowledgeBase(url).close()
            except BaseException:
                code = 1
            os._exit(code)
        pids.append(pid)
    codes = [os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]) for pid in pids]
    assert codes == [0, 0, 0, 0]
    _assert_whole(url, rows_expected=False)


def test_leftovers_holding_rows_are_not_dropped(tmp_path):
    url = _at_0001_with_rows(tmp_path / "old.db")
    engine = create_engine(url)
    with engine.begin() as conn:  # as if 0002 had created clips and someone stored into it
        conn.exec_driver_sql(_ddl_of("0002", "clips"))
        conn.exec_driver_sql(
            "INSERT INTO clips VALUES (1, 'kept', 'h', 'p', NULL, 'done', NULL, 1, 'v', 't', "
            "'2026-01-01', '2026-01-01')"
        )
    engine.dispose()
    with pytest.raises(CapaError, match="half-migrated and table clips already holds rows"):
        KnowledgeBase(url)
    engine = create_engine(url)
    with engine.connect() as conn:
        assert conn.exec_driver_sql("SELECT path FROM clips").scalar() == "kept"
    engine.dispose()


def _ddl_of(revision: str, table: str) -> str:
    """The CREATE TABLE the migrations up to `revision` make for `table`."""
    engine = create_engine("sqlite://")
    with engine.begin() as conn:
        run_alembic(conn, revision)
        ddl = conn.exec_driver_sql("SELECT sql FROM sqlite_master WHERE name = ?", (table,)).scalar()
    engine.dispose()
    return ddl


def test_a_foreign_database_is_refused_and_left_alone(tmp_path):
    url = f"sqlite:///{tmp_path / 'other.db'}"
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.exec_driver_sql("CREATE TABLE invoices (id INTEGER PRIMARY KEY)")
    engine.dispose()
    with pytest.raises(CapaError, match="not a capa knowledge base"):
        KnowledgeBase(url)


def test_the_schema_head_known_without_alembic_is_the_newest_migration():
    from capa.kb.db import SCHEMA_HEAD

    assert SCHEMA_HEAD == head_revision()


def _as_before_0009(path) -> str:
    """A database as capa before 0009 left it: its version in Alembic's default table."""
    url = _at_0001_with_rows(path)
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.exec_driver_sql("ALTER TABLE capa_version RENAME TO alembic_version")
    engine.dispose()
    return url


@pytest.mark.slow
def test_a_kill_at_every_statement_of_moving_the_old_version_table_keeps_the_database(tmp_path):
    template = tmp_path / "before.db"
    _as_before_0009(template)
    shutil.copy(template, tmp_path / "probe.db")
    statements = _statement_count(f"sqlite:///{tmp_path / 'probe.db'}")
    points = _kill_points(statements, atomic=True)
    killed = 0
    for k in points:
        shutil.copy(template, tmp_path / f"old{k}.db")
        url = f"sqlite:///{tmp_path / f'old{k}.db'}"
        killed += _run_child(url, k)
        _assert_whole(url, rows_expected=True)
        engine = create_engine(url)
        with engine.connect() as conn:  # the old table is gone: Optuna may have it
            assert conn.exec_driver_sql("SELECT name FROM sqlite_master WHERE name = 'alembic_version'").first() is None
        engine.dispose()
    assert killed == len(points)


def test_an_optuna_study_and_the_knowledge_base_share_one_database(tmp_path):
    optuna = pytest.importorskip("optuna")
    url = _as_before_0009(tmp_path / "shared.db")
    KnowledgeBase(url).close()  # moves capa's version out of alembic_version
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(study_name="s", storage=url)
    study.optimize(lambda trial: trial.suggest_float("x", 0, 1), n_trials=2)
    _assert_whole(url, rows_expected=True)  # Optuna's tables are not taken for leftovers
    assert len(optuna.load_study(study_name="s", storage=url).trials) == 2
