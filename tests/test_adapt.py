"""`capa adapt`: deployment over a labelled stream (issue 5, parts 4-6)."""

import json

import pytest
from conftest import write_jsonl
from sqlalchemy import select

from capa.adapt import adapter as adapt
from capa.adapt import report as adapt_report
from capa.adapt import run as adapt_run
from capa.adapt import streams as adapt_streams
from capa.core.errors import CapaError
from capa.kb import adapt_store
from capa.kb.base import KnowledgeBase
from capa.kb.models import Response, ResponseSet, Task
from capa.rl.taskset import training as taskset
from capa.rl.taskset.policy import TaskSetConfig
from capa.services.build import build_from_jsonl
from capa.synth.world import SynthConfig, World

WORLD = SynthConfig(tasks=5, similar=2, unfamiliar=2, train_per_task=40, stream_size=150)


def _trained(url: str, tmp_path) -> KnowledgeBase:
    kb = KnowledgeBase(url)
    build_from_jsonl(kb, [write_jsonl(tmp_path / "train.jsonl", World(WORLD).lines("train"))])
    taskset.ensure(kb, TaskSetConfig(episodes=80))
    return kb


@pytest.fixture
def stream(tmp_path):
    return write_jsonl(tmp_path / "stream.jsonl", World(WORLD).lines("stream", sample_seed=1))


def _run(kb, path, **kw):
    rid = adapt_run.run(kb, path, **kw)
    with kb.begin() as conn:
        return adapt_store.get_run(conn, rid), adapt_store.steps(conn, rid)


def test_adapt_over_a_stream_with_novel_tasks(tmp_path, stream):
    kb = _trained(f"sqlite:///{tmp_path / 'a.db'}", tmp_path)
    run, steps = _run(kb, stream)
    assert run["status"] == "done" and [s["seq"] for s in steps] == list(range(150))
    report = adapt_report.evaluate(run, steps)
    assert report["labelled"] == 150 and {"act", "transfer", "explore"} <= set(report["actions"])
    assert report["adaptation_accuracy"] > 0.6 and report["novelty_detection_accuracy"] > 0.5
    with kb.begin() as conn:
        tasks = {t.name: t for t in conn.execute(select(Task.id, Task.name, Task.origin, Task.parent_id))}
        sets = {
            r.name: r
            for r in conn.execute(select(ResponseSet.id, ResponseSet.name, ResponseSet.origin, ResponseSet.parent_id))
        }

        def texts(set_id):
            return (
                conn.execute(select(Response.text).where(Response.set_id == set_id).order_by(Response.id))
                .scalars()
                .all()
            )

        # A transfer named by feedback: origin transfer, parent the task it was most similar
        # to, its response set a copy of the parent's.
        named = [s for s in steps if s["action"] == "transfer" and s["new_task"] == s["label"]]
        assert named
        for s in named:
            task = tasks[s["label"]]
            assert task.origin == "transfer" and task.parent_id == tasks[s["nearest_task"]].id
            assert sets[s["label"]].origin == "transfer"
            assert texts(sets[s["label"]].id) == texts(sets[s["nearest_task"]].id)
        # Every label the stream named is a task now: known ones were, novel ones were learned.
        assert {s["label"] for s in steps} <= set(tasks)
    # Each step's truth and the accuracies agree with the rows.
    ok = [s["adaptation_correct"] for s in steps]
    assert report["adaptation_accuracy"] == pytest.approx(sum(ok) / len(ok))
    assert all((s["reward"] == 1.0) == bool(s["adaptation_correct"]) for s in steps)


@pytest.mark.slow
def test_a_killed_run_resumes_where_it_stopped_and_ends_as_an_uninterrupted_one(tmp_path, stream):
    whole = _trained(f"sqlite:///{tmp_path / 'whole.db'}", tmp_path)
    _, expected = _run(whole, stream)
    kb = _trained(f"sqlite:///{tmp_path / 'killed.db'}", tmp_path)

    stopped = []

    def die(done, total):  # called after each commit (a group of observations)
        if done >= 40:
            stopped.append(done)
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        adapt_run.run(kb, stream, progress=die)
    with kb.begin() as conn:
        (half,) = [adapt_store.get_run(conn, 1)]
    assert half["status"] == "running" and half["position"] == stopped[0] < half["total"]
    run, steps = _run(kb, stream)
    assert run["id"] == 1 and run["status"] == "done"

    def strip(rows):
        return [{k: v for k, v in r.items() if k not in ("observation_id",)} for r in rows]

    assert strip(steps) == strip(expected)
    # Done: the same file again starts a new run only when asked.
    run2, _ = _run(kb, stream, again=True)
    assert run2["id"] == 2


def test_adapt_without_a_policy_or_with_a_corrupt_one_says_what_to_do(tmp_path, stream):
    from capa.kb.models import Policy

    kb = KnowledgeBase(f"sqlite:///{tmp_path / 'p.db'}")
    build_from_jsonl(kb, [write_jsonl(tmp_path / "train.jsonl", World(WORLD).lines("train"))])
    with pytest.raises(CapaError, match="capa kb build"):
        adapt_run.run(kb, stream)
    taskset.ensure(kb, TaskSetConfig(episodes=5))
    with kb.begin() as conn:
        conn.execute(Policy.__table__.update().values(state=b"\x00garbage"))
    with pytest.raises(CapaError, match="--retrain-policy"):
        adapt_run.run(kb, stream)


def test_cli_adapt_prints_both_accuracies_and_stores_the_run(cli, tmp_path, stream):
    train = write_jsonl(tmp_path / "train.jsonl", World(WORLD).lines("train"))
    assert cli("kb", "build", str(train), "--policy-episodes", "40").exit_code == 0
    shown = cli("adapt", str(stream), "--out", str(tmp_path / "plots"))
    assert shown.exit_code == 0, shown.stderr
    assert "novelty-detection accuracy (seed 000: 89 %)" in shown.stdout and "adaptation accuracy" in shown.stdout
    assert (tmp_path / "plots" / "adapt1-curve.png").read_bytes()[:4] == b"\x89PNG"
    data = json.loads(cli("adapt", "--report", "1", "--json").stdout)
    assert data["observations"] == 150 and 0 <= data["adaptation_accuracy"] <= 1
    assert json.loads(cli("adapt", "--list", "--json").stdout)[0]["status"] == "done"
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"keywords": ["cup"]}\n{oops\n')
    result = cli("adapt", str(bad))
    assert result.exit_code == 2 and "bad.jsonl:2" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert cli("adapt", "--report", "9").exit_code == 2


def test_adapt_over_videos_and_over_ingested_observations(tmp_path):
    from test_ingest import stub_config

    from capa.services.build import build_from_observations
    from capa.services.ingest import ingest
    from capa.synth.video import write_dataset

    write_dataset(tmp_path / "videos", tasks=3, clips=2, seed=1)
    kb = KnowledgeBase(f"sqlite:///{tmp_path / 'v.db'}")
    ingest(kb, [tmp_path / "videos"], stub_config())
    build_from_observations(kb)
    taskset.ensure(kb, TaskSetConfig(episodes=60))
    # The same clips through perception: labelled by their folders, every keyframe known.
    stream = adapt_streams.from_media([tmp_path / "videos"], stub_config())
    assert stream.items and {i.label for i in stream.items} == {p.name for p in (tmp_path / "videos").iterdir()}
    run, steps = _run(kb, stream)
    assert run["status"] == "done" and len(steps) == len(stream.items)
    assert all(s["decision"] == "known" for s in steps) and all(s["adaptation_correct"] for s in steps)
    # Resuming is by content: the same files again continue nothing (the run is done), a
    # new run over them is asked for with restart.
    assert adapt_streams.from_media([tmp_path / "videos"], stub_config()).digest == stream.digest
    ingested = adapt_streams.from_observations(kb)
    assert len(ingested.items) == len(stream.items)
    run2, steps2 = _run(kb, ingested)
    assert run2["id"] == 2 and [s["observation_id"] for s in steps2] == [i.record.id for i in ingested.items]


def test_the_counts_adapt_keeps_in_memory_equal_the_store_at_every_step(tmp_path, stream, monkeypatch):
    """Counted, moved, merged, renamed, new tasks and words: the matrix adapt changes in memory
    after each observation is the one a fresh read of the store gives (array for array)."""
    import numpy as np

    from capa.kb.queries import counts_snapshot
    from capa.novelty.matrix import CountsMatrix

    kb = _trained(f"sqlite:///{tmp_path / 'm.db'}", tmp_path)
    items = adapt_streams.from_jsonl(stream).items
    with kb.begin() as conn:
        run_id = adapt_store.new_run(conn, "s", "digest", len(items), {})
    adapter = adapt.Adapter(kb, run_id, adapt.AdaptConfig())
    deleted: list[int] = []
    delete_task = adapt_store.delete_task
    monkeypatch.setattr(
        adapt_store, "delete_task", lambda conn, tid, **kw: (deleted.append(tid), delete_task(conn, tid, **kw))
    )
    actions = set()
    for seq, item in enumerate(items):
        actions.add(adapter.step(seq, item)["action"])
        with kb.begin() as conn:
            fresh = CountsMatrix.from_snapshot(counts_snapshot(conn))
        mine = adapter.akb.matrix
        assert mine is not None and mine.revision == fresh.revision
        assert mine.task_names == fresh.task_names and mine.vocab == fresh.vocab
        for name in (
            "task_ids",
            "indptr",
            "task_index",
            "counts",
            "log_counts",
            "totals",
            "log_totals",
            "sizes",
            "word_totals",
        ):
            np.testing.assert_array_equal(getattr(mine, name), getattr(fresh, name), err_msg=f"step {seq}: {name}")
        assert mine.grand_total == fresh.grand_total and list(mine.vocab) == list(fresh.vocab)
    assert {"act", "transfer", "explore"} <= actions
    # Changed in memory, not read again: only the first read and those after a task was deleted.
    assert adapter.akb.reads <= 1 + len(deleted), (adapter.akb.reads, deleted)
