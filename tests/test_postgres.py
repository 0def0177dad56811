"""The same store on PostgreSQL, by URL. Runs when CAPA_TEST_PG_URL names a server (`.ci/run`
starts one); each test gets a database of its own."""

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import text

from capa.core.errors import CapaError
from capa.kb.base import KnowledgeBase
from capa.kb.migrate import VERSION_TABLE
from capa.kb.models import Base
from capa.kb.queries import all_counts
from capa.novelty.core import Thresholds
from capa.novelty.methods import make_method
from capa.services.build import build_from_jsonl
from capa.services.detection import ThresholdChoice, detect
from capa.synth.world import SynthConfig, World
from tests.conftest import PG_URL, write_jsonl

pytestmark = pytest.mark.skipif(not PG_URL, reason="CAPA_TEST_PG_URL is not set (no PostgreSQL server)")


def test_migrations_match_the_models_on_postgresql(pg_url):
    with KnowledgeBase(pg_url) as kb, kb.engine.connect() as conn:
        assert (
            compare_metadata(MigrationContext.configure(conn, opts={"version_table": VERSION_TABLE}), Base.metadata)
            == []
        )


def test_build_detect_agree_with_sqlite_and_rebuild_counts_nothing(pg_url, tmp_path):
    world = World(SynthConfig(seed=2, train_per_task=30, stream_size=120))
    train = write_jsonl(tmp_path / "train.jsonl", world.lines("train"))
    stream = list(world.lines("stream", 1))
    verdicts = {}
    for url in (pg_url, f"sqlite:///{tmp_path / 'same.db'}"):
        with KnowledgeBase(url) as kb:
            build_from_jsonl(kb, [train])
            again = build_from_jsonl(kb, [train])
            assert again.totals.increments == 0
            with kb.begin() as conn:
                counts = all_counts(conn)
            found = detect(
                kb, make_method("evidence"), [x["keywords"] for x in stream], ThresholdChoice(Thresholds(), "default")
            )
            verdicts[url] = (counts, [(r.task, r.decision, round(r.similarity, 9)) for r in found.results])
    pg, lite = verdicts.values()
    assert pg == lite


def test_newer_schema_is_refused_on_postgresql(pg_url):
    with KnowledgeBase(pg_url) as kb, kb.begin() as conn:
        conn.execute(text("UPDATE capa_version SET version_num = 'ffff'"))
    with pytest.raises(CapaError, match="newer than this capa"):
        KnowledgeBase(pg_url)


def test_aba_events_and_an_adapt_run_on_postgresql_agree_with_sqlite(pg_url, tmp_path):
    from capa.adapt import run as adapt_run
    from capa.kb import adapt_store
    from capa.kb.aba_store import load_run
    from capa.rl.aba import experiment as aba
    from capa.rl.aba.runs import store
    from capa.rl.taskset import training as taskset
    from capa.rl.taskset.policy import TaskSetConfig
    from tests.test_aba_changes import Alarmist

    world = World(SynthConfig(tasks=4, similar=2, unfamiliar=1, train_per_task=30, stream_size=60))
    train = write_jsonl(tmp_path / "train.jsonl", world.lines("train"))
    stream = write_jsonl(tmp_path / "stream.jsonl", world.lines("stream", 1))
    seen = {}
    for url in (pg_url, f"sqlite:///{tmp_path / 'same.db'}"):
        with KnowledgeBase(url) as kb:
            import dataclasses

            from capa.rl.learners import LEARNERS

            @dataclasses.dataclass(frozen=True)
            class NoConfig:
                pass

            LEARNERS["alarmist"] = (NoConfig, Alarmist)
            try:
                result = aba.run("alarmist", NoConfig(), aba.ABAConfig(trials=2, max_epochs=3, success_window=2))
            finally:
                del LEARNERS["alarmist"]
            run = store(kb, result)
            with kb.begin() as conn:
                events = load_run(conn, run["id"])["events"]
            build_from_jsonl(kb, [train])
            taskset.ensure(kb, TaskSetConfig(episodes=20))
            rid = adapt_run.run(kb, stream)
            with kb.begin() as conn:
                steps = [{k: v for k, v in s.items() if k != "observation_id"} for s in adapt_store.steps(conn, rid)]
            seen[url] = (events, steps)
    pg, lite = seen.values()
    assert pg == lite and pg[0][0][0]["event"] == "alarm" and len(pg[1]) == 60


def _drop_connections(url: str) -> int:
    """What a server restart does to every client: their connections end."""
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    name = make_url(url).database
    admin = create_engine(make_url(url).set(database="postgres"), isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        dropped = conn.execute(
            text(
                "SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity "
                "WHERE datname = :name AND pid <> pg_backend_pid()"
            ),
            {"name": name},
        ).scalar()
    admin.dispose()
    return int(dropped)


def test_a_connection_the_server_dropped_between_transactions_is_replaced(pg_url):
    with KnowledgeBase(pg_url) as kb:
        before = kb.revision()
        assert _drop_connections(pg_url) >= 1
        assert kb.revision() == before  # the pooled connection was tested, found dead, replaced


def test_a_connection_dropped_inside_a_transaction_is_one_error_and_keeps_what_was_committed(pg_url):
    with KnowledgeBase(pg_url) as kb:
        with kb.begin() as conn:
            conn.execute(text("INSERT INTO kb_meta (key, value) VALUES ('kept', '1')"))
        with pytest.raises(CapaError, match="connection to the database was lost"):
            with kb.begin() as conn:
                conn.execute(text("INSERT INTO kb_meta (key, value) VALUES ('lost', '1')"))
                _drop_connections(pg_url)
                conn.execute(text("SELECT 1"))
        with kb.begin() as conn:
            keys = set(conn.execute(text("SELECT key FROM kb_meta")).scalars())
        assert "kept" in keys and "lost" not in keys
