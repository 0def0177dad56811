"""Several processes writing one database at the same moment: none fails, nothing counts twice."""

from __future__ import annotations

import multiprocessing
from collections import Counter

from capa.kb.base import KnowledgeBase
from capa.kb.queries import all_counts as task_counts
from capa.kb.records import ObservationRecord
from capa.kb.store import count_observations, get_revision, pending_observation_ids
from capa.novelty.methods import make_method
from capa.services.build import build_from_jsonl
from capa.services.detection import detect, record, resolve
from tests.conftest import write_jsonl

WORKERS = 4
FORK = multiprocessing.get_context("fork")


def _together(target, *args) -> list[int]:
    """Run target(barrier, *args) in WORKERS forked processes released at once; exit codes."""
    barrier = FORK.Barrier(WORKERS)
    procs = [FORK.Process(target=target, args=(barrier, *args)) for _ in range(WORKERS)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    return [p.exitcode for p in procs]


def _build(barrier, url, path):
    kb = KnowledgeBase(url)
    barrier.wait()
    build_from_jsonl(kb, [path])
    kb.close()


def _lines(n: int) -> list[dict]:
    return [{"task": f"task{i % 7}", "keywords": [f"w{i % 13}", f"w{(i * 5) % 17}", f"x{i}"]} for i in range(n)]


def test_builds_of_one_file_at_once_all_succeed_and_count_each_line_once(tmp_path, file_url):
    path = write_jsonl(tmp_path / "obs.jsonl", _lines(3000))
    url = file_url
    KnowledgeBase(url).close()  # schema first: this test is about the writes
    assert _together(_build, url, path) == [0] * WORKERS
    with KnowledgeBase("sqlite://") as alone:
        build_from_jsonl(alone, [path])
        with alone.begin() as conn:
            want = task_counts(conn)
    with KnowledgeBase(url) as kb, kb.begin() as conn:
        assert task_counts(conn) == want
        assert conn.exec_driver_sql("SELECT count(*) FROM observations").scalar() == 3000
        assert conn.exec_driver_sql("SELECT count(*) FROM response_sets").scalar() == 7 + 1  # + explore


def _detect(barrier, url):
    kb = KnowledgeBase(url)
    method = make_method("paper")
    barrier.wait()
    found = detect(kb, method, [["cup", "zznword"]], resolve(kb, method, None, None)[1])
    record(kb, [ObservationRecord(keywords=Counter({"cup": 1, "zznword": 1}), source="cli")], found)
    kb.close()


def test_the_same_new_observation_detected_by_four_processes_at_once_is_stored_once(tmp_path, file_url):
    url = file_url
    with KnowledgeBase(url) as kb:
        build_from_jsonl(kb, [write_jsonl(tmp_path / "a.jsonl", [{"task": "drinking", "keywords": ["cup"]}])])
    assert _together(_detect, url) == [0] * WORKERS
    with KnowledgeBase(url) as kb, kb.begin() as conn:
        assert conn.exec_driver_sql("SELECT count(*) FROM observations WHERE kind = 'detect'").scalar() == 1
        assert conn.exec_driver_sql("SELECT count(*) FROM detections").scalar() == WORKERS


def _count_pending(barrier, url):
    kb = KnowledgeBase(url)
    with kb.begin() as conn:
        ids = pending_observation_ids(conn, ["ingest"])
    barrier.wait()
    with kb.begin() as conn:
        count_observations(conn, ids)
    kb.close()


def test_counting_stored_observations_twice_at_once_counts_them_once(file_url):
    url = file_url
    records = [
        ObservationRecord(keywords=Counter({f"w{i % 5}": 2}), label="walking", source=f"v{i}.mp4", frame_index=i)
        for i in range(200)
    ]
    from capa.kb.store import add_observations

    with KnowledgeBase(url) as kb, kb.begin() as conn:
        add_observations(conn, records, "ingest", count=False)
    assert _together(_count_pending, url) == [0] * WORKERS
    with KnowledgeBase(url) as kb, kb.begin() as conn:
        assert sum(task_counts(conn)["walking"].values()) == 400
        assert get_revision(conn) == 1  # one counting transaction did the work, the others found none


def test_revision_bumps_from_many_processes_are_never_lost(tmp_path, file_url):
    url = file_url
    KnowledgeBase(url).close()
    paths = [write_jsonl(tmp_path / f"p{i}.jsonl", [{"task": "t", "keywords": [f"only{i}"]}]) for i in range(WORKERS)]
    barrier = FORK.Barrier(WORKERS)
    procs = [FORK.Process(target=_build, args=(barrier, url, p)) for p in paths]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0] * WORKERS
    with KnowledgeBase(url) as kb, kb.begin() as conn:
        assert get_revision(conn) == WORKERS
