"""The ONA learner's process handling: hung, dying and chatty binaries, feedback-cycle
operations, provenance, retired trials (against the protocol-speaking fake NAR)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from capa.core.errors import CapaError
from capa.rl.learners import make_learner
from capa.rl.learners.ona import NAR, ONAConfig


def _script(tmp_path: Path, body: str) -> str:
    path = tmp_path / "NAR"
    path.write_text("#!/bin/sh\n" + body + "\n")
    path.chmod(0o755)
    return str(path)


def test_a_binary_that_never_answers_times_out_with_a_clear_error(tmp_path):
    binary = _script(tmp_path, "exec sleep 600")
    with pytest.raises(CapaError, match=r"ONA did not finish its 5 cycles within 0.3 s \(--set timeout=SECONDS\)"):
        NAR(binary, ONAConfig(binary=binary, timeout=0.3))


def test_a_binary_that_exits_at_once_says_so_with_its_exit_code(tmp_path):
    with pytest.raises(CapaError, match="the ONA process died.*exit code 0"):
        NAR("/bin/true", ONAConfig(binary="/bin/true"))


def test_a_dying_binary_quotes_the_tail_of_its_stderr(tmp_path):
    binary = _script(tmp_path, 'echo "loading" >&2; echo "Segmentation fault in Memory_Conceptualize" >&2; exit 7')
    with pytest.raises(
        CapaError, match="exit code 7; its stderr ends: loading | Segmentation fault in Memory_Conceptualize"
    ):
        NAR(binary, ONAConfig(binary=binary))


def test_operations_executed_during_feedback_are_the_next_action(fake_ona, monkeypatch):
    monkeypatch.setenv("FAKE_NAR_MODE", "feedback-ops")
    learner = make_learner("ona", ONAConfig(binary=fake_ona), 2, 4, 3, seed=0)
    try:
        obs = np.zeros((2, 4), np.float32)
        first = learner.act(obs)
        assert list(first) == [2, 2]  # no operation while the goal was processed: zero force
        no = np.zeros(2, bool)
        learner.observe(obs, first, np.ones(2), obs, no, no)
        assert list(learner.act(obs)) == [0, 0]  # each NAR executes ^left on the feedback: the next action
        assert learner.feedback_ops == 2
        learner.end_epoch(np.array([True, False]))
        learner.observe(obs, first, np.ones(2), obs, no, no)
        learner.end_epoch(np.array([True, False]))  # an epoch ends: trial 0 starts without it
        assert list(learner.act(obs)) == [2, 0]
    finally:
        learner.close()


def test_provenance_names_the_binary_by_its_sha256(fake_ona):
    learner = make_learner("ona", ONAConfig(binary=fake_ona), 1, 4, 3, seed=0)
    try:
        facts = learner.provenance()
    finally:
        learner.close()
    assert facts["ona_sha256"] == hashlib.sha256(Path(fake_ona).read_bytes()).hexdigest()


def test_a_stored_ona_run_records_the_binary(fake_ona, kb):
    from capa.rl.aba import experiment as aba
    from capa.rl.aba.runs import run_and_store

    run = run_and_store(kb, "ona", aba.ABAConfig(trials=1, max_epochs=2, success_window=2), {"binary": fake_ona})
    assert run["versions"]["ona_sha256"] == hashlib.sha256(Path(fake_ona).read_bytes()).hexdigest()
    assert run["status"] == "done" and run["steps"] == sum(map(sum, (e[0] for e in run["epoch_steps"].values())))


def test_retired_trials_stop_their_reasoner_and_act_with_zero_force(fake_ona):
    learner = make_learner("ona", ONAConfig(binary=fake_ona), 2, 4, 3, seed=0)
    try:
        learner.retire(np.array([0]))
        assert learner.nars[0].proc.poll() is not None  # the process has ended
        actions = learner.act(np.zeros((2, 4), np.float32))
        assert actions[0] == 2 and actions[1] in (0, 1)
    finally:
        learner.close()


def test_trials_whose_reasoners_would_not_fit_in_memory_are_refused_before_any_starts(fake_ona, monkeypatch):
    """ONA takes its whole memory when it starts; the footprint is measured from the binary."""
    from capa.core.errors import InputError
    from capa.rl import learners
    from capa.rl.learners.ona import ONALearner, footprint

    one = footprint(fake_ona)
    assert one > 1 << 20  # the fake is a Python process: megabytes
    config = ONAConfig(binary=fake_ona)
    assert ONALearner.least_memory(config, 3, 4, 3) == 3 * ONALearner.least_memory(config, 1, 4, 3)
    monkeypatch.setattr(learners, "available_memory", lambda: 2 * one)
    started = []
    monkeypatch.setattr(ONALearner, "__init__", lambda self, *a: started.append(a))
    with pytest.raises(
        InputError,
        match=r"ona with these settings and 3 trial\(s\) needs at least .* "
        r"\(lower --trials: each trial is a NAR process",
    ):
        make_learner("ona", config, 3, 4, 3, seed=0)
    assert not started
