"""The context search on the observation side (issue 17): rewired, negated, rescaled and
offset sensors found on constructed probes, jointly with relabelled actions."""

import numpy as np
import pytest
from test_agent_parts import _context_from, capa_on_cartpole, transitions

from capa.rl.agent.contexts import all_permutations
from capa.rl.agent.search import Explanation, Probe, refine, search
from capa.rl.agent.sensors import Sensors, signed_permutations, surprises, suspects
from capa.rl.envs import CartPoleABAVector

PERMS = all_permutations(2)


def _probe(env_kwargs, inverted, steps=20, seed=5):
    """Random transitions of a cart-pole in B (`inverted`: the change on) from its first step."""
    rng = np.random.default_rng(seed)
    env = CartPoleABAVector(1, **env_kwargs)
    env.set_changed(inverted)
    obs, _ = env.reset(seed=seed)
    data, _ = transitions(env, steps, rng, obs)
    return tuple(np.concatenate(x) for x in zip(*data))


FREE = np.ones(4, dtype=bool)


@pytest.fixture(scope="module")
def a1():
    return _context_from({}, steps=4000)


def _search(a1, change, inverted=True, steps=40):
    obs, actions, nxt = _probe({"change": change}, inverted=inverted, steps=steps)
    now = Explanation(0, 0, Sensors.identity(4), float("nan"))
    return search([a1], Probe(obs, actions, nxt), PERMS, now, FREE), (obs, actions, nxt)


def _own():
    obs, actions, nxt = _probe({}, inverted=False, steps=40)
    return actions, obs, nxt


def test_signed_permutations_of_two_readings():
    maps = signed_permutations(4, [1, 3])
    assert len(maps) == 2 * 4 and maps[0].is_identity
    assert Sensors((0, 3, 2, 1), (1.0, -1.0, 1.0, 1.0), (0.0,) * 4) in maps
    reading = Sensors((0, 3, 2, 1), (1.0, -1.0, 1.0, 1.0), (0.0,) * 4).read(np.array([[1.0, 2.0, 3.0, 4.0]]))
    assert reading.tolist() == [[1.0, -4.0, 3.0, 2.0]]


def test_suspects_are_the_readings_out_of_line():
    assert suspects(np.array([0.5, 3e4, 0.9, 4e6]), FREE) == [1, 3]
    assert suspects(np.array([0.5, 30.0, 0.9, 4e6]), FREE) == [3]  # 30 is not out of line beside 4e6
    assert suspects(np.array([0.5, 3e4, 0.9, 4e6]), np.array([True, True, True, False])) == [1]
    assert suspects(np.array([0.5, 0.7, 0.9, 0.2]), FREE) == []


@pytest.mark.parametrize(
    "change, expected",
    [
        ("swap=0,2", Sensors((2, 1, 0, 3), (1.0,) * 4, (0.0,) * 4)),
        # Swaps whose partner barely errs: only the cart position's prediction is off (draw
        # 5281's swap=0,1 was out of the search's reach), or only one of the pair is suspect.
        ("swap=0,1", Sensors((1, 0, 2, 3), (1.0,) * 4, (0.0,) * 4)),
        ("swap=1,2", Sensors((0, 2, 1, 3), (1.0,) * 4, (0.0,) * 4)),
        ("swap=2,3", Sensors((0, 1, 3, 2), (1.0,) * 4, (0.0,) * 4)),
        ("flip=3", Sensors((0, 1, 2, 3), (1.0, 1.0, 1.0, -1.0), (0.0,) * 4)),
        ("invert", Sensors.identity(4)),
    ],
)
def test_a_rewired_sensor_or_a_relabelled_action_is_found(a1, change, expected):
    (best, _, dims), (obs, actions, nxt) = _search(a1, change)
    assert best.sensors == expected
    assert best.perm == (1 if change == "invert" else 0)
    plain = surprises(a1.weights, a1.variance, actions, obs, nxt, [Sensors.identity(4)])[0]
    assert best.surprise < 5 * surprises(a1.weights, a1.variance, *_own(), [Sensors.identity(4)])[0]
    assert best.surprise < plain / 100  # the explanation predicts the probe; the world as it was does not


def test_a_rescaled_sensor_is_corrected_by_the_fitted_gain(a1):
    (best, others, dims), (obs, actions, nxt) = _search(a1, "scale=1:2")
    assert 1 in dims
    fitted = refine([a1], Probe(obs, actions, nxt), PERMS, [best, *others], dims, enough=5.0)
    assert fitted.sensors.order == (0, 1, 2, 3)
    assert fitted.sensors.gain[1] == pytest.approx(0.5, rel=0.02)  # the reading was twice the true one
    assert fitted.sensors.gain[0] == 1.0 and np.abs(fitted.sensors.bias).max() < 1e-3  # nothing else corrected
    assert fitted.surprise < best.surprise / 20


def test_an_offset_angle_sensor_is_corrected_by_the_fitted_bias(a1):
    (best, others, dims), (obs, actions, nxt) = _search(a1, "offset=0.05")
    fitted = refine([a1], Probe(obs, actions, nxt), PERMS, [best, *others], dims, enough=5.0)
    assert 2 in dims and fitted.sensors.bias[2] == pytest.approx(-0.05, abs=0.005)
    assert [b for i, b in enumerate(fitted.sensors.bias) if i != 2] == [0.0] * 3 and fitted.sensors.gain[
        2
    ] == pytest.approx(1, abs=1e-3)


@pytest.mark.parametrize("change, reading, bias", [("bias=1:-0.403", 1, -0.403), ("bias=3:0.497", 3, 0.497)])
def test_an_offset_velocity_is_corrected_though_only_its_position_errs(a1, change, reading, bias):
    """Draw 6607's biased velocities: the offset is read back in the next velocity and cancels
    there, so only the position's prediction errs (x' = x + 0.02 x-dot) and the position alone
    is suspect; the fitted bias is on the velocity, which was out of reach before."""
    (best, others, dims), (obs, actions, nxt) = _search(a1, change)
    assert reading not in dims
    fitted = refine([a1], Probe(obs, actions, nxt), PERMS, [best, *others], dims, enough=5.0, free=FREE)
    assert fitted is not None and fitted.sensors.order == (0, 1, 2, 3)
    assert fitted.sensors.bias[reading] == pytest.approx(-bias, abs=0.005)  # the correction undoes the offset
    assert [b for i, b in enumerate(fitted.sensors.bias) if i != reading] == [0.0] * 3
    assert fitted.surprise < 5 * surprises(a1.weights, a1.variance, *_own(), [Sensors.identity(4)])[0]
    assert fitted.surprise < best.surprise / 1e5


def test_no_rewiring_explains_a_heavier_pole(a1):
    """A dynamics change: the best map is no better than the identity by much, and no fitted
    correction brings the surprise near what the model has on its own world."""
    (best, others, dims), (obs, actions, nxt) = _search(a1, "masspole=5", inverted=True)
    fitted = refine([a1], Probe(obs, actions, nxt), PERMS, [best, *others], dims, enough=5.0)
    o, a, n = _probe({}, inverted=False, steps=40)
    own = surprises(a1.weights, a1.variance, a, o, n, [Sensors.identity(4)])[0]
    assert min(best.surprise, fitted.surprise if fitted else np.inf) > 10 * own


@pytest.mark.parametrize("delay", [1, 2])
def test_an_action_delay_is_found_as_the_actions_sent_earlier(a1, delay):
    (best, _, _), (obs, actions, nxt) = _search(a1, f"delay={delay}")
    assert (best.delay, best.perm, best.sensors.is_identity) == (delay, 0, True)
    plain = surprises(a1.weights, a1.variance, actions, obs, nxt, [Sensors.identity(4)])[0]
    assert best.surprise < plain / 100


def test_probe_rows_need_predecessors_in_the_same_epoch():
    obs = np.array([[0.0], [1.0], [2.0], [9.0], [10.0]])  # an epoch ended after the third
    nxt = np.array([[1.0], [2.0], [3.0], [10.0], [11.0]])
    probe = Probe(obs, np.array([0, 1, 0, 1, 1]), nxt)
    assert probe.rows(0).tolist() == [0, 1, 2, 3, 4]
    assert probe.rows(1).tolist() == [1, 2, 4] and probe.rows(2).tolist() == [2]
    _, labels, _ = probe.part(np.array([1, 0]), 1)  # actions relabelled, one step late
    assert labels.tolist() == [1, 0, 0]  # env actions 0, 1, 1 sent one step before rows 1, 2, 4


def test_a_delayed_trial_acts_on_the_state_its_actions_on_the_way_will_make():
    from capa.rl.agent.delay import NONE, ActionHistory
    from capa.rl.agent.forward import ForwardModel

    model = ForwardModel(2, 1, 2)
    model.weights[:, 0, 0, 0], model.weights[:, 1, 0, 0] = -1.0, 1.0  # action 0: x - 1, action 1: x + 1
    history = ActionHistory(2, 2)
    seen = np.zeros((2, 1), dtype=np.float32)
    delay = np.array([2, 0])
    np.testing.assert_array_equal(history.ahead(model, seen, delay), seen)  # nothing on the way yet
    history.push(np.array([1, 1]))
    history.push(np.array([1, 0]))
    assert history.applied(delay).tolist() == [NONE, 0]  # trial 0's first action acts next step
    np.testing.assert_array_equal(history.ahead(model, seen, delay), [[2.0], [0.0]])  # +1 +1; no delay: as seen
    history.push(np.array([0, 0]))
    assert history.applied(delay).tolist() == [1, 0]
    history.reset(np.array([True, False]))
    assert history.applied(delay).tolist() == [NONE, 0]


def test_a_fitted_offset_far_beyond_the_readings_is_not_an_explanation():
    from capa.rl.agent.search import _plausible

    obs = np.array([[0.1, 0.2, 0.03, 0.4], [-0.2, 0.1, -0.02, 0.3]])
    assert _plausible(Sensors((0, 1, 2, 3), (1.0,) * 4, (0.0, 0.0, -0.05, 0.0)), obs)
    assert not _plausible(Sensors((0, 1, 2, 3), (1.0,) * 4, (-11.9, 0.0, 0.0, 0.0)), obs)


def test_a_probe_of_epochs_shorter_than_the_current_delay_is_still_scored(a1):
    """A trial acting 5 steps late whose epochs end within 4 steps: no transition of the probe
    is preceded by 5 of its epoch. The current explanation is scored at the longest delay the
    probe allows (before, an empty probe part crashed the search: `--change delay=5`)."""
    parts = [_probe({"change": "delay=5"}, inverted=True, steps=4, seed=s) for s in range(8)]
    obs, actions, nxt = (np.concatenate(x) for x in zip(*parts))
    probe = Probe(obs, actions, nxt)
    assert len(probe.rows(5)) == 0 and probe.scorable(5) == 3 and probe.scorable(0) == 0
    now = Explanation(0, 0, Sensors.identity(4), float("nan"), delay=5)
    best, _, _ = search([a1], probe, PERMS, now, FREE)
    assert np.isfinite(best.surprise)


@pytest.fixture(scope="module")
def calibrated():
    """A capa learner (2 trials) that has learnt A1 for 1 800 steps and calibrated on it."""
    from capa.rl.learners.base import step

    learner, env, obs = capa_on_cartpole()
    for _ in range(1800):
        obs, _, _, _, done = step(learner, env, obs)
        learner.end_epoch(done)
    assert learner.detector.calibrated.all()
    return learner


def _decide_on(learner, *parts):
    """Trial 0 decides on a probe made of `parts` (one after another, as it would gather them):
    the events of each decision."""
    import copy

    learner = copy.deepcopy(learner)
    decided = []
    for obs, actions, nxt in parts:
        learner.probing[0] += list(zip(obs, actions, nxt))
        learner.is_probing[0] = True
        before = len(learner.events)
        learner._decide(0)
        decided.append([e for e in learner.events[before:] if e["trial"] == 0])
    return learner, decided


def test_a_fitted_correction_is_adopted_once_it_predicts_the_transitions_after_its_probe(calibrated):
    first = _probe({"change": "offset=0.1"}, inverted=True, steps=20, seed=5)
    then = _probe({"change": "offset=0.1"}, inverted=True, steps=20, seed=6)
    learner, (waiting, decided) = _decide_on(calibrated, first, then)
    assert waiting == []  # fitted on the first 20: nothing decided before the next 20
    (event,) = decided
    assert event["event"] == "remap" and not learner.is_probing[0]
    assert learner.sensors[0].bias[2] == pytest.approx(-0.1, abs=0.005)


def test_a_fitted_correction_the_next_transitions_contradict_is_not_adopted(calibrated):
    """A bias fitted on one probe and of the other sign on the next is what a changed gravity
    looks like on short probes: no correction is adopted, the policy's view stays as it was."""
    first = _probe({"change": "offset=0.1"}, inverted=True, steps=20, seed=5)
    then = _probe({"change": "offset=-0.1"}, inverted=True, steps=20, seed=6)
    learner, (waiting, decided) = _decide_on(calibrated, first, then)
    assert waiting == []
    assert [e["event"] for e in decided] != ["remap"] and learner.sensors[0].is_identity


def _decided(learner, change, seeds):
    """Trial 0's first decision on probes of `change` (a second probe if the first was fitted):
    the events and the learner after them."""
    parts = [_probe({"change": change}, inverted=True, steps=20, seed=seed) for seed in seeds]
    learner, decided = _decide_on(learner, *parts)
    return next(part for part in decided if part), learner


def test_a_sensor_fault_beside_a_dynamics_change_is_read_through_by_the_new_context(calibrated):
    """Draw 7136's `scale=0:1.903+length=2.336` (5 of its 13 harmful responses): no correction
    explains the probe, the pole being longer too, but one on the cart position cuts its
    surprise over tenfold, on the transitions after its probe as well: the new context reads
    through it instead of relearning the rescaled reading with the new dynamics. The position's
    offset is left alone (its fit drifted to 13-36 m: nothing depends on where the cart is)."""
    events, learner = _decided(calibrated, "scale=0:1.903+length=2.336", (7, 8))
    assert [e["event"] for e in events] == ["new"], events
    sensors = learner.sensors[0]
    assert sensors.altered == 1 and sensors.gain[0] == pytest.approx(1 / 1.903, abs=0.02)
    assert sensors.bias == (0.0,) * 4


@pytest.mark.parametrize("change", ["length=2.336", "gravity=3.334", "friction=0.3", "force_left=0.269"])
def test_a_pure_dynamics_change_gets_a_new_context_reading_as_before(calibrated, change):
    """A longer pole is imitated by gains on two readings (the angle and its rate), which a
    partial correction may not be; heavier gravity, friction, a weak push: no correction."""
    events, learner = _decided(calibrated, change, (7, 8))
    assert events[0]["event"] == "new" and learner.sensors[0].is_identity, events
