"""A rerun of `capa adapt` counts nothing twice (issue 33, part 2): over a stream a run finished
it does nothing, over one that grew it goes on with what is new, after a kill at any statement of
the last observation or of the run's end it finishes as an uninterrupted run; `--again` counts
everything again."""

from __future__ import annotations

import shutil

import pytest
from conftest import killed_before_statement, write_jsonl
from sqlalchemy import event, select

from capa.adapt import run as adapt_run
from capa.kb import adapt_store
from capa.kb.base import KnowledgeBase
from capa.kb.models import AdaptRun, Keyword, Observation, Task, TaskKeyword
from capa.rl.taskset import training as taskset
from capa.rl.taskset.policy import TaskSetConfig
from capa.services.build import build_from_jsonl
from capa.synth.world import SynthConfig, World

WORLD = SynthConfig(tasks=4, similar=1, unfamiliar=1, train_per_task=30, stream_size=60)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A KB with a policy, built once; each test works on a copy."""
    where = tmp_path_factory.mktemp("trained")
    kb = KnowledgeBase(f"sqlite:///{where / 'kb.db'}")
    build_from_jsonl(kb, [write_jsonl(where / "train.jsonl", World(WORLD).lines("train"))])
    taskset.ensure(kb, TaskSetConfig(episodes=40))
    kb.engine.dispose()
    return where / "kb.db"


def _copy(trained, tmp_path, name: str) -> KnowledgeBase:
    shutil.copy(trained, tmp_path / name)
    return KnowledgeBase(f"sqlite:///{tmp_path / name}")


@pytest.fixture
def lines():
    return list(World(WORLD).lines("stream", sample_seed=1))


def _counts(kb) -> dict:
    with kb.begin() as conn:
        rows = conn.execute(
            select(Task.name, Keyword.word, TaskKeyword.count)
            .join(TaskKeyword, TaskKeyword.task_id == Task.id)
            .join(Keyword, Keyword.id == TaskKeyword.keyword_id)
        )
        return {(t, w): n for t, w, n in rows}


def _steps(kb, run_id: int) -> list[dict]:
    with kb.begin() as conn:
        return [{k: v for k, v in s.items() if k != "observation_id"} for s in adapt_store.steps(conn, run_id)]


def _runs(kb) -> list[tuple]:
    with kb.begin() as conn:
        return conn.execute(
            select(AdaptRun.id, AdaptRun.status, AdaptRun.position, AdaptRun.total).order_by(AdaptRun.id)
        ).all()


def test_a_finished_stream_again_changes_nothing_and_says_so(trained, tmp_path, lines):
    kb = _copy(trained, tmp_path, "a.db")
    stream = write_jsonl(tmp_path / "s.jsonl", lines)
    first = adapt_run.run(kb, stream)
    counts, steps = _counts(kb), _steps(kb, first)
    with kb.begin() as conn:
        observations = conn.scalar(select(Observation.id).order_by(Observation.id.desc()).limit(1))
    said: list[str] = []
    assert adapt_run.run(kb, stream, said=said.append) == first
    assert _counts(kb) == counts and _steps(kb, first) == steps and _runs(kb) == [(first, "done", 60, 60)]
    with kb.begin() as conn:
        assert conn.scalar(select(Observation.id).order_by(Observation.id.desc()).limit(1)) == observations
    assert len(said) == 1 and "nothing left to do" in said[0] and "--again" in said[0]
    # --again: a new run that counts it all again.
    second = adapt_run.run(kb, stream, again=True)
    assert second != first and sum(_counts(kb).values()) > sum(counts.values())


def test_a_stream_that_grew_goes_on_with_what_is_new_as_one_run_would(trained, tmp_path, lines):
    whole = _copy(trained, tmp_path, "whole.db")
    expected = _steps(whole, adapt_run.run(whole, write_jsonl(tmp_path / "all.jsonl", lines)))
    kb = _copy(trained, tmp_path, "grown.db")
    log = tmp_path / "log.jsonl"
    run = adapt_run.run(kb, write_jsonl(log, lines[:35]))
    said: list[str] = []
    assert adapt_run.run(kb, write_jsonl(log, lines), said=said.append) == run  # 25 lines appended
    assert "first 35 of these 60" in said[0] and "going on from observation 36" in said[0]
    assert _steps(kb, run) == expected and _counts(kb) == _counts(whole)
    assert _runs(kb) == [(run, "done", 60, 60)]
    # A stream that differs early is another stream: a new run.
    changed = [lines[1], lines[0], *lines[2:]]
    assert adapt_run.run(kb, write_jsonl(tmp_path / "other.jsonl", changed)) != run


def test_a_run_stored_by_earlier_capa_under_the_whole_file_hash_is_found(trained, tmp_path, lines):
    """Runs made before the chained digests named a stream by its file's sha256."""
    import hashlib

    kb = _copy(trained, tmp_path, "old.db")
    stream = write_jsonl(tmp_path / "s.jsonl", lines)
    run = adapt_run.run(kb, stream)
    with kb.begin() as conn:
        conn.execute(AdaptRun.__table__.update().values(source_hash=hashlib.sha256(stream.read_bytes()).hexdigest()))
    counts = _counts(kb)
    assert adapt_run.run(kb, stream) == run and _counts(kb) == counts


def _adapt_killed_at(url: str, stream, kill_at: int | None) -> bool:
    """`adapt_run.run` in a forked child, SIGKILLed before its `kill_at`-th SQL statement; True if killed."""

    def adapt(arm) -> None:
        kb = KnowledgeBase(url)
        arm(kb.engine)
        adapt_run.run(kb, stream)
        kb.engine.dispose()

    return killed_before_statement(kill_at, adapt, "adapt")


@pytest.mark.slow
def test_a_kill_at_every_statement_of_the_last_group_and_the_end_then_a_rerun_counts_once(trained, tmp_path, lines):
    stream = write_jsonl(tmp_path / "s.jsonl", lines)
    whole = _copy(trained, tmp_path, "whole.db")
    run = adapt_run.run(whole, stream)
    expected_counts, expected_steps = _counts(whole), _steps(whole, run)
    # The run stopped before its last three observations: what each kill below starts from.
    # The rerun takes those three in one transaction (a group), so a kill anywhere in it must
    # leave all three or none.
    base = _copy(trained, tmp_path, "base.db")

    def stop(done, total):
        if done == len(lines) - 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        adapt_run.run(base, stream, progress=stop, group=1)
    base.engine.dispose()
    probe = tmp_path / "probe.db"
    shutil.copy(tmp_path / "base.db", probe)
    statements = []
    kb = KnowledgeBase(f"sqlite:///{probe}")
    event.listen(kb.engine, "before_cursor_execute", lambda *a: statements.append(1))
    adapt_run.run(kb, stream)
    kb.engine.dispose()
    assert len(statements) > 10
    killed = 0
    for k in range(1, len(statements) + 1):
        target = tmp_path / f"k{k}.db"
        shutil.copy(tmp_path / "base.db", target)
        killed += _adapt_killed_at(f"sqlite:///{target}", stream, k)
        kb = KnowledgeBase(f"sqlite:///{target}")
        assert adapt_run.run(kb, stream) == run  # the rerun: resumes, or finds it finished
        assert adapt_run.run(kb, stream) == run  # and once more: nothing to do
        assert _counts(kb) == expected_counts, f"kill before statement {k}"
        assert _steps(kb, run) == expected_steps, f"kill before statement {k}"
        assert _runs(kb) == [(run, "done", len(lines), len(lines))]
        kb.engine.dispose()
        target.unlink()
    assert killed == len(statements)
    print(f"{killed} kills of the last group and the end, each resumed to the uninterrupted run")


def test_the_cli_says_a_finished_stream_was_taken_and_again_counts_it_anew(trained, tmp_path, lines, cli):
    shutil.copy(trained, tmp_path / "capa.db")  # the `cli` fixture's database
    stream = str(write_jsonl(tmp_path / "s.jsonl", lines))
    assert cli("adapt", stream, "--json").exit_code == 0
    kb = KnowledgeBase(f"sqlite:///{tmp_path / 'capa.db'}")
    counts = _counts(kb)
    again = cli("adapt", stream)
    assert again.exit_code == 0 and "nothing left to do" in again.stderr and _counts(kb) == counts
    assert cli("adapt", stream, "--again").exit_code == 0
    assert [r[0] for r in _runs(kb)] == [1, 2] and sum(_counts(kb).values()) > sum(counts.values())
