"""The store: schema, pragmas, idempotent builds, crash consistency, refusals."""

import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections import Counter

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import func, select, text

from capa.core.errors import CapaError
from capa.kb.base import KnowledgeBase
from capa.kb.migrate import VERSION_TABLE, current_revision, head_revision
from capa.kb.models import Base, Observation
from capa.kb.queries import all_counts, counts_snapshot, task_summaries
from capa.kb.records import ObservationRecord, keyword_counts
from capa.kb.store import add_observations, get_revision, pending_observation_ids
from capa.services.build import build_from_jsonl, build_from_observations
from tests.conftest import DRINKING, write_jsonl


def rec(task, words, frame=None, source="clip.mp4"):
    return ObservationRecord(keywords=keyword_counts(words), label=task, source=source, frame_index=frame)


def test_migrations_create_exactly_the_models(kb):
    with kb.engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn, opts={"version_table": VERSION_TABLE}), Base.metadata)
        assert diff == []
        assert current_revision(conn) == head_revision()


def test_sqlite_file_uses_wal_foreign_keys_and_busy_timeout(db_url):
    with KnowledgeBase(db_url) as kb, kb.engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() >= 5000


def test_counts_add_up_and_a_second_build_counts_nothing(kb):
    batch = [
        rec("drinking", ["cup", "coffee"], 1),
        rec("drinking", ["Cups", "wine"], 2),
        rec("stairs up", ["stairs"], 1),
    ]
    with kb.begin() as conn:
        first, ids = add_observations(conn, batch, "jsonl", count=True)
    with kb.begin() as conn:
        second, ids2 = add_observations(conn, batch, "jsonl", count=True)
        counts = all_counts(conn)
    assert (first.added, first.increments, first.new_tasks) == (3, 5, 2)
    assert (second.added, second.skipped, second.increments) == (0, 3, 0)
    assert ids == ids2
    assert counts == {"drinking": {"cup": 2, "coffee": 1, "wine": 1}, "stairs up": {"stair": 1}}


def test_revision_moves_only_when_counts_change(kb):
    with kb.begin() as conn:
        add_observations(conn, [rec("a", ["x"])], "jsonl", count=True)
        r1 = get_revision(conn)
        add_observations(conn, [rec("a", ["x"])], "jsonl", count=True)  # already stored
        add_observations(conn, [rec(None, ["y"])], "detect", count=False)
        assert get_revision(conn) == r1 == 1


def test_a_failed_batch_leaves_nothing_behind(kb):
    with kb.begin() as conn:
        add_observations(conn, [rec("a", ["x"])], "jsonl", count=True)
    with pytest.raises(RuntimeError):
        with kb.begin() as conn:
            add_observations(conn, [rec("a", ["y"]), rec("b", ["z"])], "jsonl", count=True)
            raise RuntimeError("crash mid-transaction")
    with kb.begin() as conn:
        assert all_counts(conn) == {"a": {"x": 1}}
        assert conn.scalar(select(func.count()).select_from(Observation)) == 1


def test_ingested_observations_are_counted_once_by_from_observations(kb):
    with kb.begin() as conn:
        add_observations(
            conn,
            [rec("drinking", ["cup"], 1), rec("drinking", ["cup", "wine"], 2), rec(None, ["x"], 3)],
            "ingest",
            count=False,
        )
        assert all_counts(conn) == {}
        assert len(pending_observation_ids(conn, ["ingest"])) == 2  # the unlabelled one waits
    first = build_from_observations(kb)
    second = build_from_observations(kb)
    assert (first.totals.added, first.totals.increments) == (2, 3)
    assert second.totals.added == 0
    with kb.begin() as conn:
        assert all_counts(conn) == {"drinking": {"cup": 2, "wine": 1}}


def test_detect_observations_are_never_counted(kb):
    with kb.begin() as conn:
        add_observations(conn, [rec("drinking", ["cup"])], "detect", count=False)
    build_from_observations(kb)
    with kb.begin() as conn:
        assert all_counts(conn) == {}


def test_snapshot_arrays_match_the_tables(kb):
    with kb.begin() as conn:
        add_observations(conn, [rec("drinking", DRINKING), rec("b", ["cup", "tea"])], "jsonl", count=True)
        snap = counts_snapshot(conn)
    assert sorted(snap.task_names) == ["b", "drinking"]
    total = {snap.task_names[r]: 0 for r in snap.rows}
    for r, c in zip(snap.rows, snap.counts):
        total[snap.task_names[r]] += c
    assert total == {"drinking": 7200, "b": 2}
    assert sorted(snap.words) == sorted(
        {"drink", "coffee", "stair", "chair", "cup", "glass", "alcohol", "wine", "bar", "beer", "tea"}
    )


def test_build_from_jsonl_skips_bad_lines_and_names_them(kb, tmp_path):
    path = tmp_path / "obs.jsonl"
    path.write_text(
        '{"task": "a", "keywords": ["cup"]}\nnot json\n{"task": "a", "keywords": ["the"]}\n'
        '{"keywords": ["cup"]}\n\n{"task": "b", "keywords": {"cup": 3}}\n'
    )
    seen = []
    report = build_from_jsonl(kb, [path], on_bad=seen.append)
    assert report.lines == 2 and report.bad_lines == 3
    assert [m.split(":")[1] for m in seen] == ["2", "3", "4"]
    with kb.begin() as conn:
        assert all_counts(conn) == {"a": {"cup": 1}, "b": {"cup": 3}}


def test_strict_build_writes_nothing_when_any_line_is_bad(kb, tmp_path):
    path = tmp_path / "obs.jsonl"
    path.write_text('{"task": "a", "keywords": ["cup"]}\n{"task": "a", "keywords": "cup"}\n')
    with pytest.raises(CapaError, match=r"obs.jsonl:2"):
        build_from_jsonl(kb, [path], strict=True)
    with kb.begin() as conn:
        assert all_counts(conn) == {}


def test_a_file_that_is_not_a_database_is_refused_untouched(tmp_path):
    path = tmp_path / "notes.db"
    path.write_bytes(b"these are my notes, not a database" * 100)
    before = path.read_bytes()
    with pytest.raises(CapaError, match="not a capa database"):
        KnowledgeBase(f"sqlite:///{path}")
    assert path.read_bytes() == before


def test_a_foreign_sqlite_database_is_refused(tmp_path):
    path = tmp_path / "other.db"
    with sqlite3.connect(path) as conn:
        conn.execute("CREATE TABLE mine (x)")
    with pytest.raises(CapaError, match="not a capa knowledge base"):
        KnowledgeBase(f"sqlite:///{path}")


def test_a_database_from_a_newer_capa_is_refused_unchanged(db_url, tmp_path):
    with KnowledgeBase(db_url) as kb, kb.begin() as conn:
        conn.execute(text("UPDATE capa_version SET version_num = '9999_future'"))
    with pytest.raises(CapaError, match="newer than this capa"):
        KnowledgeBase(db_url)
    with sqlite3.connect(tmp_path / "capa.db") as conn:
        assert conn.execute("SELECT version_num FROM capa_version").fetchone() == ("9999_future",)


def test_task_summaries(kb):
    with kb.begin() as conn:
        add_observations(
            conn, [rec("drinking", ["cup", "cup", "tea"], 1), rec("drinking", ["cup"], 2)], "jsonl", count=True
        )
        (row,) = task_summaries(conn)
    assert (row["task"], row["origin"], row["keywords"], row["total"], row["observations"]) == (
        "drinking",
        "isolated",
        2,
        4,
        2,
    )


KILL_SCRIPT = """
import sys
from pathlib import Path
from capa.kb.base import KnowledgeBase
from capa.services.build import build_from_jsonl
build_from_jsonl(KnowledgeBase(sys.argv[1]), [Path(sys.argv[2])])
"""


def consistent(db_path):
    """Task counts equal the sum of the counted observations' keyword links."""
    with sqlite3.connect(db_path) as conn:
        counts = dict(((t, k), n) for t, k, n in conn.execute("SELECT task_id, keyword_id, count FROM task_keywords"))
        links = Counter()
        for t, k, n in conn.execute(
            "SELECT tasks.id, ok.keyword_id, ok.count FROM observation_keywords ok "
            "JOIN observations o ON o.id = ok.observation_id JOIN tasks ON tasks.name = o.label WHERE o.counted"
        ):
            links[(t, k)] += n
        n_obs = conn.execute("SELECT count(*) FROM observations").fetchone()[0]
    return counts == dict(links), n_obs


@pytest.mark.slow
def test_kill_9_mid_build_loses_nothing_committed_and_a_rerun_completes(tmp_path):
    lines = [
        {"task": f"t{i % 7}", "keywords": [f"w{(i * 7 + j) % 997}" for j in range(12)], "frame": i}
        for i in range(60_000)
    ]
    src = write_jsonl(tmp_path / "big.jsonl", lines)
    db = tmp_path / "kill.db"
    url = f"sqlite:///{db}"
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, url, str(src)])
    deadline = time.time() + 120
    stored = 0
    while time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
        try:
            with sqlite3.connect(db, timeout=1) as conn:
                stored = conn.execute("SELECT count(*) FROM observations").fetchone()[0]
        except sqlite3.Error:
            continue
        if stored >= 4_000:
            break
    assert proc.poll() is None, "the build finished before it could be killed; make the input larger"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    ok, n_obs = consistent(db)
    assert ok and 0 < n_obs < len(lines)
    build_from_jsonl(KnowledgeBase(url), [src])
    ok, n_obs = consistent(db)
    assert ok and n_obs == len(lines)
    with sqlite3.connect(db) as conn:
        total = conn.execute("SELECT sum(count) FROM task_keywords").fetchone()[0]
    assert total == 12 * len(lines)


def test_the_matrix_cache_follows_the_revision_and_never_crosses_databases():
    from capa.services.detection import load_matrix

    a, b = KnowledgeBase("sqlite://"), KnowledgeBase("sqlite://")
    with a.begin() as conn:
        add_observations(conn, [rec("drinking", ["cup"])], "jsonl", count=True)
    with b.begin() as conn:
        add_observations(conn, [rec("walking", ["shoe"])], "jsonl", count=True)
    first = load_matrix(a)
    assert load_matrix(a) is first  # same revision: the cached matrix
    assert load_matrix(b).task_names == ["walking"]  # same URL and revision, other database
    with a.begin() as conn:
        add_observations(conn, [rec("drinking", ["mug"])], "jsonl", count=True)
    assert set(load_matrix(a).vocab) == {"cup", "mug"}


def test_upgrading_an_old_database_keeps_every_stored_abarun(tmp_path):
    """Migrations run with SQLite's foreign keys off: a table rebuilt by batch mode must not
    cascade-delete what points at it (0004 once lost every stored ABA phase and epoch)."""
    from alembic import command
    from sqlalchemy import create_engine

    from capa.kb.migrate import alembic_config as _alembic_config

    path = tmp_path / "old.db"
    engine = create_engine(f"sqlite:///{path}")
    with engine.begin() as conn:
        conn.exec_driver_sql("PRAGMA foreign_keys=ON")
        cfg = _alembic_config()
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "0003")
        conn.exec_driver_sql(
            "INSERT INTO aba_runs (id, learner, condition, trials, seed, config, learner_config, versions, seconds,"
            " steps, created_at) VALUES (1, 'q', 'simple', 1, 0, '{}', '{}', '{}', 1.0, 10, '2026-12-12')"
        )
        conn.exec_driver_sql("INSERT INTO aba_phases VALUES (1, 0, 'A1', 2, 2)")
        conn.exec_driver_sql("INSERT INTO aba_epochs VALUES (1, 0, 'A1', 0, 5, 4.0), (1, 0, 'A1', 1, 5, 4.0)")
    engine.dispose()
    with KnowledgeBase(f"sqlite:///{path}") as kb, kb.begin() as conn:
        assert current_revision(conn) == head_revision()
        assert conn.exec_driver_sql("SELECT count(*) FROM aba_phases").scalar() == 1
        assert conn.exec_driver_sql("SELECT count(*) FROM aba_epochs").scalar() == 2
        assert conn.exec_driver_sql("SELECT reports_events FROM aba_runs").scalar() == 0
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1  # on again for normal work


def test_counts_that_cannot_be_stored_exactly_are_refused_by_file_and_line(kb, tmp_path):
    from capa.core.errors import InputError

    path = tmp_path / "big.jsonl"
    path.write_text(
        '{"task": "a", "keywords": {"cup": 1000000000000000000000000000000}}\n'
        '{"task": "a", "keywords": {"cups": 4503599627370497, "cup": 4503599627370496}}\n'
        '{"task": "a", "keywords": ["cup"], "frame": 100000000000000000000000}\n'
        '{"task": "a", "keywords": ["cup"], "time": NaN}\n'
        '{"task": "a", "keywords": ' + "[" * 50_000 + "]" * 50_000 + "}\n",
        encoding="utf-8",
    )
    problems = []
    with pytest.raises(InputError, match="no valid observation lines"):
        build_from_jsonl(kb, [path], on_bad=problems.append)
    assert problems == [
        f"{path}:1: keyword counts must be whole numbers from 0 to 2**53",
        f"{path}:2: a keyword's count passes 2**53",
        f"{path}:3: 'frame' must be a whole number from 0 to 2**53",
        f"{path}:4: 'time' must be a finite number of seconds >= 0",
        f"{path}:5: JSON nested too deeply",
    ]


def test_a_sum_past_the_largest_count_stores_nothing_of_its_batch(file_url):
    kb = KnowledgeBase(file_url)
    with kb.begin() as conn:
        add_observations(
            conn, [ObservationRecord(keywords=Counter({"mug": 2**53 - 1}), label="b", source="1")], "jsonl", count=True
        )
    with pytest.raises(CapaError, match="count of 'mug' in task 'b' would pass 2\\*\\*53"):
        with kb.begin() as conn:
            add_observations(
                conn,
                [
                    rec("b", ["spoon"], source="2"),
                    ObservationRecord(keywords=Counter({"mug": 2}), label="b", source="3"),
                ],
                "jsonl",
                count=True,
            )
    with kb.begin() as conn:
        assert all_counts(conn) == {"b": {"mug": 2**53 - 1}}  # exact, an INTEGER still
        assert conn.exec_driver_sql("SELECT count(*) FROM observations").scalar() == 1
    kb.close()


def test_counts_an_older_capa_stored_past_int64_are_named_not_a_traceback(tmp_path):
    """Before counts were bounded, two huge counts summed past int64 and SQLite kept a REAL."""
    from capa.services.detection import load_matrix

    url = f"sqlite:///{tmp_path / 'old.db'}"
    with KnowledgeBase(url) as kb:
        with kb.begin() as conn:
            add_observations(conn, [rec("drinking", ["cup", "mug"])], "jsonl", count=True)
            conn.exec_driver_sql("UPDATE task_keywords SET count = 9.3e18 WHERE keyword_id = 1")
            assert (
                conn.exec_driver_sql("SELECT typeof(count) FROM task_keywords WHERE keyword_id = 1").scalar() == "real"
            )
        with pytest.raises(CapaError, match="counts past 2\\*\\*53 \\('cup' in 'drinking'\\)"):
            load_matrix(kb)


def test_zero_counts_make_no_task_and_are_refused_under_strict(tmp_path):
    """{"cup": 0} observes nothing: no task of N = 0, no count row; --strict stops at it."""
    from capa.core.errors import InputError

    path = tmp_path / "zero.jsonl"
    path.write_text(
        '{"task": "ghost", "keywords": {"cup": 0}}\n{"task": "drinking", "keywords": {"cup": 0, "sip": 2}}\n'
    )
    warnings, bad = [], []
    with KnowledgeBase("sqlite://") as kb:
        build_from_jsonl(kb, [path], on_bad=bad.append, on_warn=warnings.append)
        with kb.begin() as conn:
            snap = counts_snapshot(conn)
        assert snap.task_names == ["drinking"] and list(snap.counts) == [2]
    assert bad == [f"{path}:1: every keyword has count 0; nothing was observed"]
    assert warnings == [f"{path}:2: ignored keywords with count 0: cup"]
    with KnowledgeBase("sqlite://") as kb, pytest.raises(InputError, match="count 0 for cup"):
        build_from_jsonl(kb, [path], strict=True)
