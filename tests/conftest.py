import json
import os
import uuid
from pathlib import Path

# Tests that step learners directly (not through `aba.advance`, which sets one thread itself)
# run two to a 2-core machine under xdist: torch's spinning OpenMP workers then wait for a
# core, and a capa learner test took 12 s with two threads where it takes 2.3 s with one
# (capa.rl.nn.threads). Set before anything imports torch.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest
import typer.testing
from typer.testing import CliRunner

from capa.cli import app
from capa.kb.base import KnowledgeBase

# typer's CliRunner builds the whole click command tree from the app on every invoke (85 ms:
# every command's annotations evaluated again); a `capa` process builds it once. Tests invoke
# the CLI thousands of times, so the tree is built once per app here, as a process does.
_built: dict[int, object] = {}
_build = typer.testing._get_command


def _built_once(typer_app):
    if id(typer_app) not in _built:
        _built[id(typer_app)] = (typer_app, _build(typer_app))  # the app kept: its id stays its own
    return _built[id(typer_app)][1]


typer.testing._get_command = _built_once


@pytest.fixture(autouse=True, scope="session")
def _own_cache_dir(tmp_path_factory):
    """Caches (lemma memo, server-KB matrix snapshots) go to a folder of this test run, also in
    the subprocesses tests start, never to the user's ~/.cache."""
    os.environ["CAPA_CACHE_DIR"] = str(tmp_path_factory.mktemp("cache"))
    yield
    os.environ.pop("CAPA_CACHE_DIR", None)


@pytest.fixture
def kb():
    """An in-memory knowledge base, migrated like a real one."""
    with KnowledgeBase("sqlite://") as handle:
        yield handle


@pytest.fixture
def db_url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'capa.db'}"


@pytest.fixture
def cli(db_url, monkeypatch):
    """Run `capa ARGS...` against a fresh file database; returns the click Result."""
    monkeypatch.delenv("CAPA_DB", raising=False)
    runner = CliRunner()

    def run(*args: str, input: str | None = None):
        return runner.invoke(app, ["--db", db_url, *args], input=input, prog_name="capa")

    return run


def free_port() -> int:
    """A port on 127.0.0.1 that nothing listens on (as the kernel hands them out)."""
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def killed_before_statement(kill_at: int | None, work, what: str) -> bool:
    """Run `work(arm)` in a forked child; `arm(engine)` makes the child SIGKILL itself just before
    that engine's `kill_at`-th SQL statement. True if it was killed; a child that failed by itself
    fails the test (`what` names its job)."""
    import signal

    from sqlalchemy import event

    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        code = 0
        try:
            seen = 0

            def arm(engine) -> None:
                @event.listens_for(engine, "before_cursor_execute")
                def _kill(*_args):
                    nonlocal seen
                    seen += 1
                    if seen == kill_at:
                        os.kill(os.getpid(), signal.SIGKILL)

            work(arm)
        except BaseException:
            code = 1
        os._exit(code)
    _, status = os.waitpid(pid, 0)
    if os.WIFEXITED(status):
        assert os.WEXITSTATUS(status) == 0, f"the child's {what} failed by itself"
    return os.WIFSIGNALED(status)


def write_jsonl(path: Path, lines) -> Path:
    path.write_text("".join(json.dumps(line) + "\n" for line in lines), encoding="utf-8")
    return path


def trained_kb(path: Path, lines, episodes: int) -> KnowledgeBase:
    """A SQLite KB at `path` built from labelled `lines`, with a task-set policy trained for
    `episodes` episodes (what `capa serve` and `capa adapt` need); open, the caller closes it."""
    from capa.rl.taskset import training as taskset
    from capa.rl.taskset.policy import TaskSetConfig
    from capa.services.build import build_from_jsonl

    kb = KnowledgeBase(f"sqlite:///{path}")
    build_from_jsonl(kb, [write_jsonl(path.with_suffix(".train.jsonl"), lines)])
    taskset.ensure(kb, TaskSetConfig(episodes=episodes))
    return kb


# The seed's Drinking task (000, section III-B.1), and a second task chosen so that the
# Fig. 2 case (every keyword known to Drinking) gives a posterior of exactly 0.7.
DRINKING = {
    "drinking": 1900,
    "coffee": 1400,
    "stairs": 1200,
    "chair": 800,
    "cup": 600,
    "glass": 600,
    "alcohol": 300,
    "wine": 200,
    "bar": 100,
    "beer": 100,
}
CLEANING = {"sponge": 1500, "person": 1200, "cup": 100}  # N = 2800, P(cup) = 1/28

PG_URL = os.environ.get("CAPA_TEST_PG_URL")


@pytest.fixture
def pg_url():
    """A PostgreSQL database of this test's own, dropped after it."""
    if not PG_URL:
        pytest.skip("CAPA_TEST_PG_URL is not set (no PostgreSQL server)")
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    name = f"capa_{uuid.uuid4().hex[:12]}"
    with admin.connect() as conn:
        conn.execute(text(f"CREATE DATABASE {name}"))
    url = make_url(PG_URL).set(database=name).render_as_string(hide_password=False)
    yield url
    with admin.connect() as conn:
        conn.execute(text(f"DROP DATABASE {name} WITH (FORCE)"))
    admin.dispose()


@pytest.fixture(params=["sqlite", "postgresql"])
def file_url(request, tmp_path):
    """A database URL that other processes can open too: a SQLite file, then PostgreSQL."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'shared.db'}"
    return request.getfixturevalue("pg_url")


FAKE_NAR = Path(__file__).with_name("fake_nar.py")


@pytest.fixture
def fake_ona(tmp_path):
    """An executable that runs the fake NAR (the learner starts `BIN shell`)."""
    import sys

    script = tmp_path / "NAR"
    script.write_text(f"#!/bin/sh\nexec {sys.executable} {FAKE_NAR}\n")
    script.chmod(0o755)
    return str(script)


@pytest.fixture(autouse=True)
def _default_normaliser():
    """Opening a KB binds its stop list for the process; each test starts from capa's own."""
    from capa.kb.normalize import packaged, use

    use(packaged())
    yield
    use(packaged())


def pytest_xdist_auto_num_workers(config):
    """`-n auto`: one worker more than the machine has cores (up to --maxprocesses). Many tests
    wait on a subprocess, a server or a kill, and a third worker fills those waits: on 2 cores
    the suite took 6:22 with 3 workers against 7:20 with 2 and 7:05 with 4 (2026-12-23)."""
    return (os.cpu_count() or 1) + 1
