"""Group commit (`capa serve`): observations that share one transaction are decided and stored
exactly as one transaction each would; a bad job in a group gets its own error."""

import shutil
import threading
from collections import Counter

import pytest
from conftest import trained_kb
from sqlalchemy import text

from capa.adapt.session import ServeSession
from capa.core.errors import InputError
from capa.kb.base import KnowledgeBase
from capa.kb.live_counts import LiveCounts
from capa.kb.records import keyword_counts
from capa.novelty.matrix import CountsMatrix
from capa.serve.group import GroupCommit
from capa.serve.service import Service
from capa.synth.world import SynthConfig, World

# Novel tasks in the stream: groups that make tasks, transfer and explore inside one transaction.
WORLD = SynthConfig(tasks=4, similar=2, unfamiliar=2, train_per_task=40)


@pytest.fixture
def two_kbs(tmp_path):
    """The same built KB twice (a file copy)."""
    first = tmp_path / "a.db"
    trained_kb(first, World(WORLD).lines("train"), episodes=30).close()
    shutil.copy(first, tmp_path / "b.db")
    kbs = [KnowledgeBase(f"sqlite:///{tmp_path / name}") for name in ("a.db", "b.db")]
    yield kbs
    for kb in kbs:
        kb.close()


def frames(n=60, seed=3):
    return [keyword_counts(list(x["keywords"])) for x in World(WORLD).lines("stream", sample_seed=seed)][:n]


def store(kb):
    with kb.begin() as conn:
        counts = set(
            conn.execute(
                text(
                    "SELECT t.name, t.parent_id, k.word, tk.count FROM task_keywords tk "
                    "JOIN tasks t ON t.id = tk.task_id JOIN keywords k ON k.id = tk.keyword_id"
                )
            ).all()
        )
        steps = conn.execute(
            text(
                "SELECT seq, observation_id, decision, similarity, action, counted_task, new_task, response "
                "FROM adapt_steps ORDER BY seq"
            )
        ).all()
        candidates = conn.execute(
            text("SELECT seq, keywords, parent_id, task_id FROM adapt_candidates ORDER BY seq")
        ).all()
        revision = conn.scalar(text("SELECT value FROM kb_meta WHERE key = 'revision'"))
    return counts, steps, candidates, revision


def test_a_group_in_one_transaction_equals_one_transaction_each(two_kbs):
    grouped_kb, single_kb = two_kbs
    stream = frames()
    grouped, single = ServeSession(grouped_kb), ServeSession(single_kb)
    revision_before = grouped_kb.revision()
    rows = []
    for start in range(0, len(stream), 7):  # groups of 7, the last shorter
        rows += grouped.observe_many([(f, "serve") for f in stream[start : start + 7]])
    alone = [single.observe(f) for f in stream]
    assert rows == alone
    assert {r["action"] for r in rows} >= {"act", "transfer", "explore"}
    assert any(r["new_task"] for r in rows)  # a task made inside a group, read by the steps after it
    *grouped_store, grouped_revision = store(grouped_kb)
    *single_store, single_revision = store(single_kb)
    assert grouped_store == single_store
    # The revision advances once a transaction that wrote: once a group, not once a step.
    groups = -(-len(stream) // 7)
    assert int(grouped_revision) - revision_before <= groups < int(single_revision) - revision_before
    assert grouped.adapter.akb.matrix is not None  # the counts in memory followed the group
    with grouped_kb.begin() as conn:  # and equal a fresh read
        read = CountsMatrix.from_snapshot(LiveCounts.read(conn).snapshot(grouped.adapter.akb.matrix.revision))
    held = grouped.adapter.akb.matrix
    assert held.task_names == read.task_names and list(held.vocab) == list(read.vocab)
    assert (held.counts == read.counts).all() and (held.indptr == read.indptr).all()


def test_a_group_that_fails_stores_nothing_and_its_jobs_run_alone():
    written: list[list[int]] = []

    def write(jobs):
        if 13 in jobs and len(jobs) > 1:
            raise InputError("thirteen")  # the group fails as a whole ...
        if jobs == [13]:
            raise InputError("thirteen alone")  # ... and alone, only the bad job fails
        written.append(list(jobs))
        return [j * 10 for j in jobs]

    group = GroupCommit(write, threading.Lock(), most=8)
    barrier = threading.Barrier(8)
    results: dict[int, object] = {}

    def submit(j):
        barrier.wait()
        try:
            results[j] = group.submit(j)
        except InputError as err:
            results[j] = str(err)

    threads = [threading.Thread(target=submit, args=(j,)) for j in (11, 12, 13, 14, 15, 16, 17, 18)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results[13] == "thirteen alone"
    assert {j: results[j] for j in results if j != 13} == {j: j * 10 for j in (11, 12, 14, 15, 16, 17, 18)}
    assert sorted(j for g in written for j in g) == [11, 12, 14, 15, 16, 17, 18]  # each written once


def test_concurrent_observations_share_transactions_and_equal_a_replay(two_kbs):
    served_kb, replay_kb = two_kbs
    service = Service(served_kb)
    stream = [list(f) for f in frames(48, seed=5)]
    gate = threading.Barrier(8)
    out: dict[int, dict] = {}

    def worker(k):
        gate.wait()
        for f in stream[k::8]:
            body = service.observe(f, None, "serve")
            out[body["seq"]] = body

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(out) == list(range(48))
    with served_kb.begin() as conn:
        order = conn.execute(
            text(
                "SELECT s.seq, k.word, ok.count FROM adapt_steps s JOIN observation_keywords ok "
                "ON ok.observation_id = s.observation_id JOIN keywords k ON k.id = ok.keyword_id ORDER BY s.seq"
            )
        ).all()
    by_seq: dict[int, Counter] = {}
    for seq, word, n in order:
        by_seq.setdefault(seq, Counter())[word] = n
    replay = ServeSession(replay_kb)
    again = [replay.observe(by_seq[s]) for s in range(48)]
    assert [out[s]["decision"] for s in range(48)] == [r["decision"] for r in again]
    assert store(served_kb)[0] == store(replay_kb)[0]
    assert service.writes.jobs == 48


def test_coroutines_awaiting_a_write_each_get_their_own_result_or_error():
    import asyncio

    sizes: list[int] = []
    entered = threading.Event()
    release = threading.Event()

    def write(jobs):
        sizes.append(len(jobs))
        if len(sizes) == 1:  # hold the first group, so the others queue behind it
            entered.set()
            release.wait(5)
        if "bad" in jobs:
            raise InputError("bad job")
        return [f"{j}!" for j in jobs]

    group = GroupCommit(write, threading.Lock())

    async def main():
        first = asyncio.ensure_future(group.asubmit("a"))
        await asyncio.get_running_loop().run_in_executor(None, entered.wait, 5)
        rest = [asyncio.ensure_future(group.asubmit(j)) for j in ("b", "bad", "c", "d")]
        await asyncio.sleep(0.05)
        release.set()
        return await asyncio.gather(first, *rest, return_exceptions=True)

    results = asyncio.run(main())
    assert results[0] == "a!" and results[1] == "b!" and results[3:] == ["c!", "d!"]
    assert isinstance(results[2], InputError) and str(results[2]) == "bad job"
    # "a" alone, then the four queued behind it as one group (which failed on "bad"), then each alone.
    assert sizes == [1, 4, 1, 1, 1, 1]
    assert group.jobs == 4 and group.groups == 4


def test_one_writer_thread_serves_jobs_that_arrive_while_it_lingers_and_a_new_one_after():
    """Starting a thread blocks its caller (the event loop) until the thread runs, so an idle
    writer waits `linger` seconds for the next job rather than ending after every group."""
    writers: list[threading.Thread] = []

    def write(jobs):
        writers.append(threading.current_thread())  # kept alive here: no object is reused
        return list(jobs)

    group = GroupCommit(write, threading.Lock(), linger=5.0)
    assert [group.submit(i) for i in range(5)] == list(range(5))
    assert len(set(writers)) == 1  # one after another, each while the writer lingered
    brief = GroupCommit(write, threading.Lock(), linger=0.0)
    writers.clear()
    for i in range(3):
        brief.submit(i)
        while brief._writing:  # let it end before the next job
            threading.Event().wait(0.01)
    assert len(set(writers)) == 3  # no linger: a writer for each
