"""ABA runs are stored as they go; a killed or interrupted run resumes to the uninterrupted result."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import event, select, update

from capa.core.errors import CapaError
from capa.kb.aba_store import load_run
from capa.kb.base import KnowledgeBase
from capa.kb.models import ABARun, utcnow
from capa.rl.aba.experiment import CHECKPOINT_FORMAT
from capa.rl.aba.runs import resume, run_and_store
from tests.aba_child import CONFIG, EVERY_SECONDS, NUMPY_LEARNERS, OVERRIDES, forked

CHILD = Path(__file__).with_name("aba_child.py")
ROOT = Path(__file__).resolve().parents[1]


def _outcome(run: dict) -> dict:
    """What a run found, without its wall-clock time."""
    return {k: run[k] for k in ("epoch_steps", "success", "start_step", "events", "steps", "status")}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted runs, and how many statements each stored (to spread the kills)."""
    out = {}
    for learner in ("q", "ddqn"):
        with KnowledgeBase(f"sqlite:///{tmp_path_factory.mktemp(learner) / 'ref.db'}") as kb:
            seen = []
            event.listen(kb.engine, "before_cursor_execute", lambda *a, seen=seen: seen.append(1))
            run = run_and_store(kb, learner, CONFIG, OVERRIDES[learner], every_seconds=EVERY_SECONDS)
            out[learner] = (_outcome(run), len(seen))
    return out


def _child(url: str, learner: str, at: int, how: str) -> int:
    if learner in NUMPY_LEARNERS:
        return forked(url, learner, at, how)
    return subprocess.run(
        [sys.executable, str(CHILD), url, learner, str(at), how], cwd=ROOT, capture_output=True, text=True, timeout=300
    ).returncode


@pytest.mark.slow
@pytest.mark.parametrize("learner,share", [("q", 0.3), ("q", 0.75), ("ddqn", 0.5)])
def test_a_run_killed_mid_write_resumes_to_the_uninterrupted_result(tmp_path, reference, learner, share):
    want, statements = reference[learner]
    url = f"sqlite:///{tmp_path / 'capa.db'}"
    assert _child(url, learner, max(int(statements * share), 30), "kill") == -9
    with KnowledgeBase(url) as kb:
        with kb.begin() as conn:
            partial = load_run(conn, 1)
        assert partial["status"] == "running"  # a kill leaves it running; its heartbeat goes stale
        stored = sum(len(e) for p in partial["epoch_steps"].values() for e in p)
        assert 0 < stored < sum(len(e) for p in want["epoch_steps"].values() for e in p)
        done = resume(kb, 1, every_seconds=0.0)
    assert _outcome(done) == want


def test_sigterm_stops_at_a_step_marks_the_run_interrupted_and_it_resumes(tmp_path, reference, cli, db_url):
    want, statements = reference["q"]
    assert _child(db_url, "q", statements // 2, "term") == 130
    with KnowledgeBase(db_url) as kb, kb.begin() as conn:
        assert load_run(conn, 1)["status"] == "interrupted"
    listed = cli("abatest", "list")
    assert "interrupted" in listed.output
    shown = cli("abatest", "report", "1")
    assert shown.exit_code == 0 and "PARTIAL (interrupted; continue with: capa abatest resume 1)" in shown.output
    resumed = cli("--json", "abatest", "resume", "1")
    assert resumed.exit_code == 0, resumed.output
    with KnowledgeBase(db_url) as kb, kb.begin() as conn:
        assert _outcome(load_run(conn, 1)) == want
        assert conn.exec_driver_sql("SELECT count(*) FROM aba_checkpoints").scalar() == 0  # done: dropped
    again = cli("abatest", "resume", "1")
    assert again.exit_code == 2 and "run 1 is complete" in again.output


def test_a_run_with_a_fresh_heartbeat_is_not_taken_over_by_a_resumer_of_another_interval(tmp_path, reference):
    """Staleness is the run's own heartbeat interval, not the resumer's (issue 33: a resumer
    asking for 0.2 s took over a run beating every 4 s, and both ran)."""
    _, statements = reference["q"]
    url = f"sqlite:///{tmp_path / 'capa.db'}"
    assert _child(url, "q", statements // 2, "kill") == -9
    with KnowledgeBase(url) as kb:
        with kb.begin() as conn:  # as a run that beats every 10 minutes, last a moment ago
            conn.execute(update(ABARun).where(ABARun.id == 1).values(heartbeat_seconds=600.0, updated_at=utcnow()))
        with pytest.raises(CapaError, match="being run by another process") as refused:
            resume(kb, 1, every_seconds=0.0)
        with kb.begin() as conn:  # the last heartbeat 100 s ago
            conn.execute(update(ABARun).where(ABARun.id == 1).values(updated_at=utcnow() - timedelta(seconds=100)))
        with pytest.raises(CapaError, match="being run by another process") as later:
            resume(kb, 1, every_seconds=0.0)
        with kb.begin() as conn:  # 31 minutes ago: gone
            conn.execute(update(ABARun).where(ABARun.id == 1).values(updated_at=utcnow() - timedelta(seconds=1860)))
        assert resume(kb, 1, every_seconds=0.0)["status"] == "done"
    # The wait is what is left of 3 x 600 s since the heartbeat.
    waits = [int(re.search(r"try again in (\d+) s", str(e.value)).group(1)) for e in (refused, later)]
    assert 1790 <= waits[0] <= 1800 and 1690 <= waits[1] <= 1700
    assert "interval, 600 s" in str(refused.value)


def test_of_claimers_racing_for_a_run_exactly_one_wins(tmp_path, file_url):
    """The claim is one compare-and-set on what it read: 20 rounds of two claimers at once."""
    import threading

    from capa.kb import aba_store

    with KnowledgeBase(file_url) as kb:
        with kb.begin() as conn:
            run_id = aba_store.create_run(
                conn,
                learner="q",
                condition="simple",
                trials=1,
                seed=0,
                config={},
                learner_config={},
                versions={},
                owner="first",
                heartbeat_seconds=1.0,
            )
        for round_ in range(20):
            with kb.begin() as conn:
                aba_store.set_status(conn, run_id, "interrupted")
            start, won = threading.Barrier(2), []

            def claimer(name: str, start=start, won=won) -> None:
                start.wait()
                try:
                    with kb.begin() as conn:
                        if aba_store.claim(conn, run_id, name, 1.0, 3).won:
                            won.append(name)
                except CapaError:  # SQLite: the loser's write waited, then found the row changed or busy
                    pass

            threads = [threading.Thread(target=claimer, args=(f"r{round_}-{i}",)) for i in (0, 1)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            assert len(won) == 1, (round_, won)
            with kb.begin() as conn:
                assert load_run(conn, run_id)["status"] == "running"
                assert conn.scalar(select(ABARun.owner).where(ABARun.id == run_id)) == won[0]


def test_a_process_whose_run_was_taken_over_stops_and_leaves_the_new_owners_run_alone(tmp_path, monkeypatch):
    """The original's next block finds another owner: it stops, and never sets the run back
    (issue 33: after the original marked the run done, the resumer set it to `running`)."""
    from capa.kb import aba_store
    from capa.rl.aba import runs as abatest

    url = f"sqlite:///{tmp_path / 'capa.db'}"
    with KnowledgeBase(url) as kb, KnowledgeBase(url) as other:
        calls = []
        real_hold = aba_store.hold

        def hold_after_a_steal(conn, run_id, owner):
            calls.append(owner)
            if len(calls) == 2:  # between the first and the second block another process claims it
                with other.begin() as theirs:
                    theirs.execute(update(ABARun).where(ABARun.id == run_id).values(owner="someone-else"))
            real_hold(conn, run_id, owner)

        monkeypatch.setattr(aba_store, "hold", hold_after_a_steal)
        with pytest.raises(aba_store.TakenOver, match="taken over by another process"):
            abatest.run_and_store(kb, "q", CONFIG, OVERRIDES["q"], every_seconds=0.0)
        with kb.begin() as conn:
            run = load_run(conn, 1)
            owner = conn.scalar(select(ABARun.owner).where(ABARun.id == 1))
    assert run["status"] == "running" and owner == "someone-else"  # not set to interrupted over its head
    assert sum(len(e) for p in run["epoch_steps"].values() for e in p) > 0  # the first block stays


@pytest.mark.slow
def test_a_run_killed_before_its_first_checkpoint_is_marked_interrupted(tmp_path, cli, db_url):
    from capa.kb import aba_store

    with KnowledgeBase(db_url) as kb, kb.begin() as conn:  # as a process killed at once: no block stored
        aba_store.create_run(
            conn,
            learner="q",
            condition="simple",
            trials=1,
            seed=0,
            config={},
            learner_config={},
            versions={},
            owner="gone",
            heartbeat_seconds=1.0,
        )
        conn.execute(update(ABARun).values(updated_at=utcnow() - timedelta(seconds=10)))
    listed = cli("abatest", "list", "--json")
    assert listed.exit_code == 0 and json.loads(listed.output)[0]["status"] == "interrupted"
    again = cli("abatest", "resume", "1")
    assert again.exit_code == 1 and "no checkpoint to resume from" in again.output


def _replace_checkpoint(url: str, blob: bytes) -> dict:
    from capa.kb.models import ABACheckpoint

    with KnowledgeBase(url) as kb, kb.begin() as conn:
        conn.execute(update(ABACheckpoint).values(state=blob))
        return load_run(conn, 1)


def test_a_checkpoint_from_an_older_capa_is_refused_in_one_line_and_the_run_kept(tmp_path, reference):
    """A run interrupted under a capa that pickled its checkpoints (formats 1-4): refused without
    being unpickled; what was stored stays."""
    import pickle

    _, statements = reference["q"]
    url = f"sqlite:///{tmp_path / 'capa.db'}"
    assert _child(url, "q", statements // 2, "kill") == -9
    before = _replace_checkpoint(url, pickle.dumps({"checkpoint_format": 4}))
    with KnowledgeBase(url) as kb:
        with pytest.raises(
            CapaError,
            match=rf"written by another capa \(format 1-4, pickled, this one reads "
            rf"{CHECKPOINT_FORMAT}\)",
        ):
            resume(kb, 1, every_seconds=0.0)
        with kb.begin() as conn:
            after = load_run(conn, 1)
    assert after["status"] == "interrupted"
    assert after["epoch_steps"] == before["epoch_steps"]  # what was stored stays


class _Payload:
    """What a hostile writer of a shared KB could store: unpickling it would create a file."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (Path.touch, (self.path,))


def test_resuming_runs_no_code_a_stored_checkpoint_names(tmp_path, reference):
    """A pickle whose loading would run code, and a capa-format checkpoint naming a class it may
    not hold: each refused in one line, nothing run, the run's epochs kept."""
    import io
    import json
    import pickle

    import numpy as np

    _, statements = reference["q"]
    url = f"sqlite:///{tmp_path / 'capa.db'}"
    assert _child(url, "q", statements // 2, "kill") == -9
    touched = tmp_path / "ran"
    skeleton = {"format": CHECKPOINT_FORMAT, "root": {"id": 0, "object": "pathlib.Path", "attrs": {}}}
    buffer = io.BytesIO()
    np.savez(buffer, skeleton=np.frombuffer(json.dumps(skeleton).encode(), dtype=np.uint8))
    for blob, said in (
        (pickle.dumps(_Payload(touched)), "format 1-4, pickled"),
        (buffer.getvalue(), "may not hold a pathlib.Path"),
    ):
        before = _replace_checkpoint(url, blob)
        with KnowledgeBase(url) as kb:
            with pytest.raises(CapaError, match="run 1's checkpoint") as refused:
                resume(kb, 1, every_seconds=0.0)
            with kb.begin() as conn:
                after = load_run(conn, 1)
        assert said in str(refused.value) and "\n" not in str(refused.value)
        assert not touched.exists()
        assert after["status"] == "interrupted" and after["epoch_steps"] == before["epoch_steps"]


@pytest.mark.slow
def test_a_run_killed_mid_write_resumes_on_postgresql(pg_url, reference):
    """The same as on SQLite, by URL: the claim and the checkpoint's upsert decide by what the
    database returns (a rowcount of -1 once hid stored rows there)."""
    want, statements = reference["q"]
    assert _child(pg_url, "q", statements // 2, "kill") == -9
    with KnowledgeBase(pg_url) as kb:
        with kb.begin() as conn:
            assert load_run(conn, 1)["status"] == "running"
        done = resume(kb, 1, every_seconds=0.0)
    assert _outcome(done) == want
