"""Runs computed in parts (`abatest --part-trials`, `--executor`): stored once per part, resumed
after a kill at any statement to the uninterrupted result, and split runs reproducible."""

from __future__ import annotations

import pytest
from sqlalchemy import event

from capa.kb import aba_store
from capa.kb.base import KnowledgeBase
from capa.rl.aba import experiment as aba
from capa.rl.aba import sweeps
from capa.rl.aba.executors import LocalExecutor
from capa.rl.aba.parts import Part, run_part
from capa.rl.aba.runs import run_and_store
from capa.rl.learners import make_config
from tests.aba_child import CONFIG, forked
from tests.test_aba_resume import _outcome as outcome


@pytest.fixture(scope="module")
def split_reference(tmp_path_factory):
    """The uninterrupted run in parts of one trial, and how many statements it stored."""
    with KnowledgeBase(f"sqlite:///{tmp_path_factory.mktemp('ref') / 'ref.db'}") as kb:
        seen: list[str] = []
        event.listen(kb.engine, "before_cursor_execute", lambda conn, cursor, sql, *a: seen.append(sql))
        [run] = sweeps.run_all(kb, [sweeps.Sweep("q", {}, CONFIG, part_trials=1)], LocalExecutor())
        writes = [
            i + 1 for i, sql in enumerate(seen) if sql.lstrip().split()[0].upper() in ("INSERT", "UPDATE", "DELETE")
        ]
        return outcome(run), writes


def test_one_part_is_the_whole_run_exactly(file_url):
    """A run of one part (the Ray executor's default) is the same run as the checkpointed one,
    on SQLite and on PostgreSQL (where a rowcount test once stored parts as nothing: issue 32)."""
    with KnowledgeBase(file_url) as kb:
        whole = run_and_store(kb, "ddqn", CONFIG, {})
        [one_part] = sweeps.run_all(kb, [sweeps.Sweep("ddqn", {}, CONFIG, part_trials=0)], LocalExecutor())
    assert outcome(one_part) == outcome(whole)


def test_a_split_run_is_reproducible_and_each_trial_keeps_its_environment_seed():
    first = run_part(Part("q", {}, CONFIG, first=1, count=2))
    again = run_part(Part("q", {}, CONFIG, first=1, count=2))
    assert first.logs == again.logs
    # Q's trials share nothing but the generator of exploration; the env seeds are the run's:
    # the first epoch of trial 1 starts from the same state in the whole run and in the part.
    whole = aba.start("q", make_config("q", {}), CONFIG)
    part = aba.start("q", make_config("q", {}), CONFIG, first=1, count=2)
    assert (whole.env.state[1:3] == part.env.state).all()


def test_a_part_is_stored_once_whatever_a_retried_worker_sends(file_url):
    with KnowledgeBase(file_url) as kb:
        result = run_part(Part("q", {}, CONFIG, first=0, count=1))
        with kb.begin() as conn:
            run_id = aba_store.create_run(
                conn, learner="q", condition="simple", trials=3, seed=3, config={}, learner_config={}, versions={}
            )
            assert aba_store.save_part(conn, run_id, 0, result.logs, seconds=1.0, steps=result.steps, worker="w1")
            assert not aba_store.save_part(conn, run_id, 0, result.logs, seconds=1.0, steps=result.steps, worker="w2")
            run = aba_store.load_run(conn, run_id)
        assert run["steps"] == result.steps  # counted once
        assert [len(e) for e in run["epoch_steps"]["A1"]] == [len(result.logs[0]["steps"][0]), 0, 0]


def test_split_runs_are_queued_until_their_first_part_is_stored(tmp_path):
    """A sweep submits every run at once; `abatest list` shows queued, running, done as the parts arrive."""
    seen: list[list[str]] = []

    class Watching(LocalExecutor):
        def run_parts(self, parts, progress):
            for i, result in super().run_parts(parts, progress):
                with kb.begin() as conn:
                    seen.append([r["status"] for r in aba_store.list_runs(conn)])
                yield i, result

    with KnowledgeBase(f"sqlite:///{tmp_path / 'a.db'}") as kb:
        sweeps.run_all(
            kb,
            [sweeps.Sweep("q", {}, CONFIG, part_trials=2), sweeps.Sweep("pg", {}, CONFIG, part_trials=2)],
            Watching(),
        )
        with kb.begin() as conn:
            final = [r["status"] for r in aba_store.list_runs(conn)]
    # Before each part is stored: both queued; q's first part in; q done; pg's first part in.
    assert seen == [["queued", "queued"], ["running", "queued"], ["done", "queued"], ["done", "running"]]
    assert final == ["done", "done"]


def _child(url: str, at: int) -> int:
    return forked(url, "q", at, "kill", in_parts=True)


@pytest.mark.slow
def test_a_kill_at_every_statement_of_a_split_run_resumes_to_the_uninterrupted_result(tmp_path, split_reference):
    want, writes = split_reference  # counted, as in the child, from the open database on
    # The run's first writes, through its first part's, and its last ones: the later parts
    # repeat the first's statements.
    kills, chosen = 0, sorted({*writes[:7], *writes[-2:]})
    for at in chosen:
        url = f"sqlite:///{tmp_path / f'k{at}.db'}"
        assert _child(url, at) == -9
        kills += 1
        with KnowledgeBase(url) as kb:
            with kb.begin() as conn:
                runs = aba_store.list_runs(conn)
            if not runs:  # killed before the run was created: nothing to resume
                continue
            with kb.begin() as conn:
                stored = aba_store.load_run(conn, 1)
            done = stored if stored["status"] == "done" else sweeps.resume(kb, 1, LocalExecutor())
        assert outcome(done) == want, f"killed at statement {at}"
    assert kills == len(chosen) >= 8


def test_a_run_whose_parts_stored_nothing_is_never_done(tmp_path, monkeypatch):
    """Done is what the database holds, not what the workers said (issue 32: on PostgreSQL a
    rowcount of -1 once made every part look stored twice, and runs ended done and empty)."""
    monkeypatch.setattr(aba_store, "save_part", lambda *a, **k: True)  # answers, stores nothing
    with KnowledgeBase(f"sqlite:///{tmp_path / 'a.db'}") as kb:
        [run] = sweeps.run_all(kb, [sweeps.Sweep("q", {}, CONFIG, part_trials=1)], LocalExecutor())
    assert run["status"] == "interrupted" and run["steps"] == 0


def test_a_partial_split_runs_report_counts_only_the_trials_stored():
    """Two of four parts stored: 1 of 2 reached A1, not 1 of 4 (the other two have not run)."""
    from capa.rl.aba import report

    run = {
        "condition": "simple",
        "config": {"success_window": 100, "max_epochs": 1000},
        "success": {"A1": [150, None, None, None], "B": [None] * 4, "A2": [None] * 4},
        "epoch_steps": {"A1": [[20] * 250, [30] * 1000, [], []], "B": [[9] * 1000, [], [], []], "A2": [[], [], [], []]},
    }
    a1, b, _ = report.summary(run)
    assert (a1["trials"], a1["reached"], a1["median"]) == (2, 1, None)  # half reached: the median is > cap
    assert (b["trials"], b["reached"]) == (2, 0)


@pytest.mark.slow
def test_sigterm_stops_a_split_run_as_ctrl_c_does_and_resume_completes_it(tmp_path):
    """A scheduler's SIGTERM: the parts stored stay, the run is marked interrupted (not left
    `running` as the signal's default would), and resume computes only the rest."""
    import os
    import signal
    import subprocess
    import sys
    import time

    db = tmp_path / "capa.db"
    capa = [sys.executable, "-c", "from capa.cli import main; main()"]
    argv = [*capa, "--db", str(db), "abatest", "--learner", "q", "--trials", "4"]
    argv += ["--max-epochs", "60", "--success-window", "10", "--part-trials", "1"]
    child = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env={**os.environ, "CI": "1"})
    url = f"sqlite:///{db}"
    deadline = time.monotonic() + 120
    stored = 0
    while stored == 0 and time.monotonic() < deadline and child.poll() is None:
        time.sleep(0.05)
        if db.exists():
            try:
                with KnowledgeBase(url) as kb, kb.begin() as conn:
                    stored = len(aba_store.stored_parts(conn, 1))
            except Exception:  # the schema is being made
                stored = 0
    assert stored >= 1 and child.poll() is None, "the run ended before it could be stopped"
    child.send_signal(signal.SIGTERM)
    _, err = child.communicate(timeout=60)
    assert child.returncode == 130, err
    assert "Traceback" not in err.decode()
    with KnowledgeBase(url) as kb, kb.begin() as conn:
        run = aba_store.load_run(conn, 1)
        kept = len(aba_store.stored_parts(conn, 1))
    assert run["status"] == "interrupted" and 1 <= kept < 4
    resumed = subprocess.run(
        [*capa, "--db", str(db), "abatest", "resume", "1"],
        capture_output=True,
        env={**os.environ, "CI": "1"},
        timeout=300,
    )
    assert resumed.returncode == 0, resumed.stderr
    with KnowledgeBase(url) as kb, kb.begin() as conn:
        assert aba_store.load_run(conn, 1)["status"] == "done" and len(aba_store.stored_parts(conn, 1)) == 4


@pytest.mark.slow
def test_sigterm_to_a_parallel_batch_stops_its_workers_too(tmp_path):
    """`abatest --workers 2` killed with SIGTERM: each worker is asked to stop as after Ctrl-C
    and marks its run interrupted (before, the workers ran on after the parent was gone)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    db = tmp_path / "capa.db"
    capa = [sys.executable, "-c", "from capa.cli import main; main()"]
    argv = [*capa, "--db", str(db), "abatest", "--learner", "q,pg", "--workers", "2", "--trials", "2"]
    argv += ["--max-epochs", "5000", "--success-window", "4000"]
    child = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env={**os.environ, "CI": "1"})
    url = f"sqlite:///{db}"

    def statuses() -> list[str]:
        try:
            with KnowledgeBase(url) as kb, kb.begin() as conn:
                return [r["status"] for r in aba_store.list_runs(conn)]
        except Exception:  # the schema is being made
            return []

    deadline = time.monotonic() + 120
    while statuses() != ["running", "running"] and time.monotonic() < deadline and child.poll() is None:
        time.sleep(0.1)
    assert statuses() == ["running", "running"] and child.poll() is None, "the runs ended before they could be stopped"
    child.send_signal(signal.SIGTERM)
    _, err = child.communicate(timeout=60)
    assert child.returncode != 0 and "Traceback" not in err.decode(), err
    deadline = time.monotonic() + 30
    while statuses() != ["interrupted", "interrupted"] and time.monotonic() < deadline:
        time.sleep(0.2)
    assert statuses() == ["interrupted", "interrupted"]
