"""A fleet: two `capa serve` services on one knowledge base, each with its own engine and its
own adapter in memory, answering clients at once (issue 32, part 4). Afterwards the KB holds
exactly what the accepted observations say: one step each, numbered once, counts equal to what
the steps counted, no task made twice; each service's counts in memory equal a fresh read."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
from conftest import write_jsonl
from sqlalchemy import func, select

from capa.kb import adapt_store
from capa.kb.base import KnowledgeBase
from capa.kb.models import AdaptStep, Task, TaskKeyword
from capa.kb.queries import counts_snapshot
from capa.novelty.matrix import CountsMatrix
from capa.rl.taskset import training as taskset
from capa.rl.taskset.policy import TaskSetConfig
from capa.serve.app import create_app
from capa.serve.background import BackgroundServer
from capa.serve.service import Service
from capa.services.build import build_from_jsonl
from capa.synth.world import SynthConfig, World

WORLD = SynthConfig(tasks=4, similar=2, unfamiliar=2, train_per_task=30, stream_size=120)


def _total(conn) -> int:
    return int(conn.scalar(select(func.coalesce(func.sum(TaskKeyword.count), 0))))


@pytest.fixture
def fleet(file_url, tmp_path):
    first = KnowledgeBase(file_url)
    build_from_jsonl(first, [write_jsonl(tmp_path / "train.jsonl", World(WORLD).lines("train"))])
    taskset.ensure(first, TaskSetConfig(episodes=30))
    second = KnowledgeBase(file_url)  # another engine, another adapter: another process's view
    services = [Service(first), Service(second)]
    servers = [BackgroundServer(create_app(s)) for s in services]
    yield first, services, servers
    for server in servers:
        server.stop()
    first.close()
    second.close()


def test_two_services_on_one_kb_count_every_accepted_observation_once(fleet):
    kb, services, servers = fleet
    with kb.begin() as conn:
        before = _total(conn)
    stream = [list(line["keywords"]) for line in World(WORLD).lines("stream", sample_seed=3)]

    def post(i: int) -> dict:
        url = servers[i % 2].url
        return httpx.post(f"{url}/observations", json={"keywords": stream[i]}, timeout=60).json()

    with ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(post, range(len(stream))))
    assert all("seq" in a for a in answers), [a for a in answers if "seq" not in a][:3]
    seqs = sorted(a["seq"] for a in answers)
    assert seqs == list(range(len(stream)))  # one run, each observation numbered once
    assert services[0].session.run_id == services[1].session.run_id
    run_id = services[0].session.run_id
    with kb.begin() as conn:
        steps = adapt_store.steps(conn, run_id)
        assert len(steps) == len(stream)
        counted = adapt_store.counted_by(conn, run_id)
        assert _total(conn) == before + sum(counted.values())  # nothing lost, nothing doubled
        made = conn.scalar(select(func.count()).select_from(Task).where(Task.origin.in_(("transfer", "explore"))))
        assert made == sum(1 for s in steps if s["new_task"] is not None)  # each task made once
        assert {"act", "transfer", "explore"} <= {s["action"] for s in steps}
        fresh = CountsMatrix.from_snapshot(counts_snapshot(conn))
    # Each service's counts in memory, brought up to date under the lock, equal a fresh read.
    for service in services:
        with service.kb.begin() as conn:
            adapt_store.lock(conn)
            mine = service.session.adapter.akb.current(conn)
        assert mine.task_names == fresh.task_names and mine.vocab == fresh.vocab
        np.testing.assert_array_equal(mine.counts, fresh.counts)


def test_feedback_to_one_service_for_what_the_other_decided(fleet):
    kb, services, servers = fleet
    world = World(WORLD)
    words = list(next(t for t in world.known if t.name == "walking").words[:8])
    decided = httpx.post(f"{servers[0].url}/observations", json={"keywords": words}, timeout=60).json()
    label = "running" if decided["task"] == "walking" else "walking"
    fed = httpx.post(f"{servers[1].url}/observations/{decided['seq']}/feedback", json={"task": label}, timeout=60)
    assert fed.status_code == 200, fed.text
    with kb.begin() as conn:
        step = conn.execute(select(AdaptStep.label).where(AdaptStep.seq == decided["seq"])).scalar()
    assert step == label
    # The first service's next step reads the policy the second one taught.
    after = httpx.post(f"{servers[0].url}/observations", json={"keywords": words}, timeout=60).json()
    assert after["seq"] == decided["seq"] + 1
    assert services[0].session.adapter.stored.updates == services[1].session.adapter.stored.updates
