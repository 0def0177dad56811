"""Other changes in phase B, sensor noise, phase start steps, learner events and the SAIL-ON
style detection metrics computed from them."""

import json
from dataclasses import replace

import numpy as np
import pytest
from test_aba import balancer  # noqa: F401  (fixture)

from capa.core.errors import InputError
from capa.rl.aba import experiment as aba
from capa.rl.aba import sailon
from capa.rl.aba.report import summary
from capa.rl.envs import CartPoleABA, CartPoleABAVector
from capa.rl.envs.changes import Change
from capa.rl.envs.physics import PRESETS
from capa.rl.learners.base import LearnerDefaults


@pytest.mark.parametrize(
    "text, kind, value",
    [
        ("invert", "invert", 1.0),
        ("force=0.5", "force", 0.5),
        ("gravity=2", "gravity", 2.0),
        ("length=1.5", "length", 1.5),
        ("offset=-0.02", "offset", -0.02),
    ],
)
def test_change_parses_and_prints_back(text, kind, value):
    change = Change.parse(text)
    assert (change.kind, change.value) == (kind, value) and Change.parse(str(change)) == change


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("wind", "unknown change 'wind'"),
        ("gravity", "give a value"),
        ("gravity=heavy", "not a number"),
        ("length=0", "must be positive"),
        ("invert=2", "takes no value"),
    ],
)
def test_bad_changes(text, fragment):
    with pytest.raises(InputError, match=fragment):
        Change.parse(text)


def _run_both(a: CartPoleABA, b: CartPoleABA, actions) -> tuple[list, list]:
    a.reset(seed=4)
    b.reset(seed=4)
    out_a, out_b = [], []
    for action in actions:
        out_a.append(a.step(action)[0])
        out_b.append(b.step(action)[0])
    return out_a, out_b


@pytest.mark.parametrize("change, field, factor", [("gravity=2", "gravity", 2.0), ("length=0.5", "length", 0.5)])
def test_a_physics_change_is_that_physics(change, field, factor):
    p = PRESETS["seed"]
    changed = CartPoleABA(change=change, changed=True)
    same = CartPoleABA(physics=replace(p, **{field: getattr(p, field) * factor}))
    got, want = _run_both(changed, same, [0, 1, 1, 0, 1, 0, 0, 1])
    np.testing.assert_array_equal(got, want)
    off, plain = _run_both(CartPoleABA(change=change), CartPoleABA(), [0, 1, 1, 0])
    np.testing.assert_array_equal(off, plain)  # not changed: the seed's physics


def test_force_change_scales_the_right_push_only():
    p = PRESETS["seed"]
    got, want = _run_both(
        CartPoleABA(change="force=0.3", changed=True), CartPoleABA(physics=replace(p, force_mag=3.0)), [1, 1, 1]
    )
    np.testing.assert_array_equal(got, want)
    got, want = _run_both(CartPoleABA(change="force=0.3", changed=True), CartPoleABA(), [0, 0, 0])
    np.testing.assert_array_equal(got, want)


def test_offset_moves_the_angle_reading_not_the_pole():
    changed, plain = CartPoleABA(change="offset=0.03", changed=True), CartPoleABA()
    got, want = _run_both(changed, plain, [0, 1, 0, 1])
    np.testing.assert_allclose(np.array(got) - np.array(want), [[0, 0, 0.03, 0]] * 4, atol=1e-7)
    np.testing.assert_array_equal(changed.state, plain.state)


def test_run_records_where_each_phase_began_and_takes_change_and_noise(balancer):  # noqa: F811
    config = aba.ABAConfig(
        condition="simple", trials=2, max_epochs=6, success_window=3, change="gravity=1", noise=0.001
    )
    result = aba.run("balancer", balancer, config)
    for log in result.trials:
        a1, b = sum(log.steps[0]), sum(log.steps[1])
        assert log.start_step == [0, a1, a1 + b]
        assert log.success == [3, 3, 3]  # gravity x1 changes nothing: B is A
    with pytest.raises(InputError, match="standard deviation"):
        aba.ABAConfig(noise=-1.0)
    assert aba.ABAConfig(change=" force=0.50").change == "force=0.5"


def _run(events, epoch_steps, starts, reports=True, trials=None):
    trials = trials or len(events)
    return {
        "reports_events": reports,
        "trials": trials,
        "events": events,
        "epoch_steps": {p: [e[i] for e in epoch_steps] for i, p in enumerate(("A1", "B", "A2"))},
        "start_step": {p: [s[i] for s in starts] for i, p in enumerate(("A1", "B", "A2"))},
    }


def test_detection_metrics_by_hand():
    # Trial 0: A1 is 2 epochs of 200 (400 steps); B's epochs are 9, 9, 190 steps; A2 200, 200.
    # Alarm at step 401 (B's first step) confirmed by a remap; a dismissed alarm at 560; an
    # alarm at 609 (A2's step 1) and a reload.
    # Trial 1: an alarm in A1 at step 150 (dismissed); B's change seen at step 420 (its
    # epoch 2: 9 + 9 < 20); in A2 nothing confirmed (an alarm dismissed at 700).
    # Trial 2: never left A1.
    steps = [[[200, 200], [9, 9, 190], [200, 200]], [[200, 200], [9, 9, 190], [200, 200]], [[200] * 3, [], []]]
    starts = [[0, 400, 608], [0, 400, 608], [0, None, None]]
    events = [
        [
            {"step": 401, "event": "alarm"},
            {"step": 421, "event": "remap"},
            {"step": 560, "event": "alarm"},
            {"step": 580, "event": "false alarm"},
            {"step": 609, "event": "alarm"},
            {"step": 629, "event": "reload"},
        ],
        [
            {"step": 150, "event": "alarm"},
            {"step": 170, "event": "false alarm"},
            {"step": 420, "event": "alarm"},
            {"step": 440, "event": "remap"},
            {"step": 700, "event": "alarm"},
            {"step": 720, "event": "false alarm"},
        ],
        [],
    ]
    run = _run(events, steps, starts)
    assert sailon.trial_detection(run, 0, "B") == {
        "delay_steps": 1,
        "delay_epochs": 0,
        "decision": "remap",
        "step": 401,
    }
    assert (
        sailon.trial_detection(run, 1, "B")["delay_steps"] == 20
        and sailon.trial_detection(run, 1, "B")["delay_epochs"] == 2
    )
    assert sailon.trial_detection(run, 1, "A2")["step"] is None and sailon.trial_detection(run, 2, "B") is None
    b, a2 = sailon.detection(run)
    assert (b["switch"], b["trials"], b["detected"]) == ("A1->B", 2, 2)
    # Trial 1's alarm at step 150 was dismissed: no novelty declared in A1.
    assert (b["false_alarm_before"], b["dismissed_before"], b["checked_before"]) == (0, 1, 3)
    assert b["median_delay_steps"] == 10.5 and b["median_delay_epochs"] == 1.0
    assert b["decisions"] == {"reload": 0, "remap": 2, "new": 0, "noise": 0}
    assert (a2["trials"], a2["detected"], a2["median_delay_steps"]) == (2, 1, 1.0)
    # Before A2: trial 0's alarm at 560, after B's detection, was dismissed; trial 1 had none.
    assert (a2["false_alarm_before"], a2["dismissed_before"], a2["checked_before"]) == (0, 1, 2)
    # A declared novelty in A1 is a false alarm.
    events[1][1] = {"step": 170, "event": "new"}
    assert sailon.detection(_run(events, steps, starts))[0]["false_alarm_before"] == 1
    assert sailon.detection({**run, "reports_events": False}) is None


def test_epochs_beyond_the_window():
    run = {
        "condition": "simple",
        "config": {"max_epochs": 500, "success_window": 100},
        "success": {"A1": [100, 104, 300], "B": [None, None, 120], "A2": [101, 101, 101]},
    }
    rows = {r["phase"]: r for r in summary(run)}
    assert rows["A1"]["beyond_window"] == 4 and rows["B"]["beyond_window"] is None and rows["A2"]["beyond_window"] == 1


class Alarmist(LearnerDefaults):
    """Reports an alarm and a decision on the first step after each trial's first epoch."""

    name = "alarmist"
    reports_events = True

    def __init__(self, config, trials, obs_dim, n_actions, seed):
        self.events, self.steps, self.epochs = [], 0, np.zeros(trials, dtype=int)

    def act(self, obs):
        return (obs[:, 2] + 0.5 * obs[:, 3] > 0).astype(np.int64)

    def observe(self, obs, actions, rewards, next_obs, terminated, truncated):
        self.steps += 1
        for t in np.flatnonzero(terminated | truncated):
            if self.epochs[t] == 0:
                self.events.append({"trial": int(t), "step": self.steps, "event": "alarm", "surprise": 2.5})
                self.events.append({"trial": int(t), "step": self.steps + 20, "event": "new", "perm": [0, 1]})
            self.epochs[t] += 1

    def end_epoch(self, done):
        pass


def test_events_and_phase_starts_are_stored_and_reported(cli, db_url, monkeypatch):
    from dataclasses import dataclass

    from capa.kb.aba_store import load_run
    from capa.kb.base import KnowledgeBase
    from capa.rl.aba.runs import store
    from capa.rl.learners import LEARNERS

    @dataclass(frozen=True)
    class NoConfig:
        pass

    monkeypatch.setitem(LEARNERS, "alarmist", (NoConfig, Alarmist))
    result = aba.run("alarmist", NoConfig(), aba.ABAConfig(trials=2, max_epochs=4, success_window=2))
    assert result.reports_events and [e["event"] for e in result.trials[0].events] == ["alarm", "new"]
    with KnowledgeBase(db_url) as kb:
        run = store(kb, result)
        with kb.begin() as conn:
            again = load_run(conn, run["id"])
    assert again["events"][0] == [
        {"step": 200, "event": "alarm", "surprise": 2.5},
        {"step": 220, "event": "new", "perm": [0, 1]},
    ]
    assert again["start_step"]["B"] == [sum(t.steps[0]) for t in result.trials] and again["reports_events"]
    # The first epoch's alarm, confirmed as new, is in A1: a false alarm in both trials.
    b, _ = sailon.detection(again)
    assert b["false_alarm_before"] == 2 and b["detected"] == 0
    shown = cli("abatest", "report", str(run["id"]), "--json")
    assert json.loads(shown.stdout)["detection"][0]["false_alarm_before"] == 2


def test_a_new_phases_first_reading_is_of_that_phase():
    """Episodes reset on the step that ended them: the observation returned there was read
    before the phase switched, so `set_changed(mask, obs)` corrects it."""
    vec = CartPoleABAVector(3, change="offset=0.05", phase_signal=True)
    obs, _ = vec.reset(seed=[1, 2, 3])
    before = obs.copy()
    vec.set_changed([True, False, True], obs)
    np.testing.assert_allclose(obs[:, 2] - before[:, 2], [0.05, 0.0, 0.05], atol=1e-7)
    assert obs[:, 4].tolist() == [1.0, 0.0, 1.0]
    again = obs.copy()
    vec.set_changed([False, False, True], obs)  # only the first flips back
    np.testing.assert_allclose(obs[:, 2] - again[:, 2], [-0.05, 0.0, 0.0], atol=1e-7)
    np.testing.assert_array_equal(vec._observe()[:, :4], obs[:, :4])  # what the sensors read now
