"""The novelty suite's changes (issue 17): each against its hand-computed effect, and the
vectorised env equal to the scalar one step for step, phases switching mid-run."""

from dataclasses import replace

import numpy as np
import pytest

from capa.core.errors import InputError
from capa.rl.envs import CartPoleABA, CartPoleABAVector
from capa.rl.envs.changes import DRIFT_STEPS, Change
from capa.rl.envs.physics import PRESETS, integrate

SUITE = (
    "force_left=0",
    "force_right=0.3",
    "push=0.95",
    "delay=2",
    "swap=0,2",
    "flip=3",
    "scale=1:2",
    "offset=0.01",
    "masspole=5",
    "friction=0.3",
    "drift=2",
    "gravity=2",
    "invert",
)


@pytest.mark.parametrize("text", SUITE)
def test_every_change_prints_back_as_it_parses(text):
    assert str(Change.parse(text)) == text and Change.parse(str(Change.parse(text))) == Change.parse(text)


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("swap=0", "two readings"),
        ("swap=1,1", "two different"),
        ("swap=0,4", "readings 0-3"),
        ("flip=x", "not an observation index"),
        ("scale=2", "READING:FACTOR"),
        ("scale=2:0", "non-zero"),
        ("scale=2:nan", "finite"),
        ("delay=1.5", "whole number"),
        ("delay=-1", "0 or more"),
        ("delay=51", "delay takes from 0 to 50"),
        ("friction=-0.1", "0 or more"),
        ("masspole=0", "positive"),
        ("drift=inf", "finite"),
        ("force_left=1e9", "force_left takes from -100 to 100"),
        ("offset=0.3", r"offset takes from -0.2095 to 0.2095 \(the pole counts as fallen"),
        ("drift_masspole=200", r"from 0 \(excluded\) to 100"),
    ],
)
def test_bad_suite_values_are_one_clear_error(text, fragment):
    with pytest.raises(InputError, match=fragment):
        Change.parse(text)


def _pair(change: str, actions, seed: int = 3):
    """Observations of the changed env and of the plain one, from the same start."""
    changed, plain = CartPoleABA(change=change, changed=True), CartPoleABA()
    got, want = [changed.reset(seed=seed)[0]], [plain.reset(seed=seed)[0]]
    for a in actions:
        got.append(changed.step(a)[0])
        want.append(plain.step(a)[0])
    return np.array(got), np.array(want), changed, plain


def test_a_dead_left_push_moves_nothing_and_the_right_is_untouched():
    got, _, changed, _ = _pair("force_left=0", [0, 0, 0])
    still = CartPoleABA()
    still.reset(seed=3)
    state = tuple(still.state)
    for _ in range(3):
        state = integrate(*state, 0.0, PRESETS["seed"])  # no force at all
    np.testing.assert_allclose(changed.state, state, rtol=0, atol=0)
    right, plain_right, _, _ = _pair("force_left=0", [1, 1, 1])
    np.testing.assert_array_equal(right, plain_right)


def test_push_scales_both_forces():
    p = PRESETS["seed"]
    got, _, _, _ = _pair("push=0.95", [0, 1, 1, 0])
    weaker = CartPoleABA(physics=replace(p, force_mag=p.force_mag * 0.95))
    want = [weaker.reset(seed=3)[0]] + [weaker.step(a)[0] for a in [0, 1, 1, 0]]
    np.testing.assert_array_equal(got, want)


def test_delay_applies_each_action_n_steps_late_and_nothing_first():
    changed = CartPoleABA(change="delay=2", changed=True)
    changed.reset(seed=3)
    state = tuple(changed.state)
    for a in [1, 1, 0, 0, 1]:
        changed.step(a)
    for force in [0.0, 0.0, 10.0, 10.0, -10.0]:  # none, none, then the actions of steps 1, 2, 3
        state = integrate(*state, force, PRESETS["seed"])
    np.testing.assert_array_equal(changed.state, np.array(state))


@pytest.mark.parametrize(
    "change, reading",
    [
        ("swap=0,2", lambda s: s[[2, 1, 0, 3]]),
        ("flip=3", lambda s: s * np.float32([1, 1, 1, -1])),
        ("scale=1:2", lambda s: s * np.float32([1, 2, 1, 1])),
        ("offset=0.01", lambda s: s + np.float32([0, 0, 0.01, 0])),
    ],
)
def test_a_sensor_change_alters_the_reading_not_the_physics(change, reading):
    got, want, changed, plain = _pair(change, [0, 1, 1, 0, 1])
    np.testing.assert_array_equal(changed.state, plain.state)
    np.testing.assert_array_equal(got, np.stack([reading(w) for w in want]))


@pytest.mark.parametrize("change, field, factor", [("masspole=5", "masspole", 5.0), ("gravity=2", "gravity", 2.0)])
def test_a_dynamics_factor_is_that_physics(change, field, factor):
    p = PRESETS["seed"]
    got, _, _, _ = _pair(change, [0, 1, 1, 0])
    same = CartPoleABA(physics=replace(p, **{field: getattr(p, field) * factor}))
    np.testing.assert_array_equal(got, [same.reset(seed=3)[0]] + [same.step(a)[0] for a in [0, 1, 1, 0]])


def test_friction_by_hand_one_substep():
    """One 1 ms Euler sub-step from x_dot = 1, theta = 0: the friction mu*(M+m)*g opposes the
    push, so the cart accelerates by (F - mu (M+m) g) / (M+m) - the pole term (0 at theta 0)."""
    p = replace(PRESETS["seed"], substeps=1, tau=0.001, friction=0.3)
    x, x_dot, theta, theta_dot = integrate(0.0, 1.0, 0.0, 0.0, 10.0, p)
    total = 1.1
    temp = (10.0 - 0.3 * total * 9.81) / total
    thetaacc = (0.0 - temp) / (0.5 * (4 / 3 - 0.1 / total))
    xacc = temp - 0.05 * thetaacc / total
    assert x_dot == pytest.approx(1.0 + 0.001 * xacc, abs=1e-15)
    assert theta_dot == pytest.approx(0.001 * thetaacc, abs=1e-15)
    moving_left = integrate(0.0, -1.0, 0.0, 0.0, 10.0, p)[1]
    assert moving_left == pytest.approx(
        -1.0
        + 0.001
        * (
            (10.0 + 0.3 * total * 9.81) / total
            - 0.05 * ((0 - (10.0 + 0.3 * total * 9.81) / total) / (0.5 * (4 / 3 - 0.1 / total))) / total
        ),
        abs=1e-15,
    )


def test_drift_ramps_gravity_over_b_and_stays_at_the_end():
    change = Change.parse("drift=3")
    assert change.ramp_factor(0) == 1.0 and change.ramp_factor(DRIFT_STEPS // 2) == 2.0
    assert change.ramp_factor(10 * DRIFT_STEPS) == 3.0 and change.ramp_factor(50, ramp_steps=100) == 2.0
    env = CartPoleABA(change="drift=3", changed=True)
    env.reset(seed=1)
    start = tuple(env.state)
    env.step(1)
    np.testing.assert_array_equal(env.state, integrate(*start, 10.0, PRESETS["seed"]))  # x1 at B's first step
    env.b_steps = DRIFT_STEPS
    before = tuple(env.state)
    env.step(0)
    p3 = replace(PRESETS["seed"], gravity=PRESETS["seed"].gravity * 3)
    np.testing.assert_array_equal(env.state, integrate(*before, -10.0, p3))


@pytest.mark.parametrize("change", SUITE)
def test_vector_equals_scalar_with_phases_switching(change):
    """Every change, the sensors noisy, trials in A and B at once and switching between epochs
    (the correction of the auto-reset observation included)."""
    n, kwargs = 6, {"change": change, "obs_noise": 0.01, "phase_signal": True}
    vec = CartPoleABAVector(n, **kwargs)
    scalars = [CartPoleABA(**kwargs) for _ in range(n)]
    changed = np.array([False, True] * (n // 2))
    vec.set_changed(changed)
    obs_v, _ = vec.reset(seed=list(range(20, 20 + n)))
    for i, env in enumerate(scalars):
        env.set_changed(bool(changed[i]))
        np.testing.assert_array_equal(obs_v[i], env.reset(seed=20 + i)[0])
    rng = np.random.default_rng(8)
    epochs = np.zeros(n, dtype=int)
    for _ in range(700):
        actions = rng.integers(2, size=n)
        obs_v, r_v, t_v, u_v, info = vec.step(actions)
        done = t_v | u_v
        epochs += done
        new = changed ^ (done & (epochs % 2 == 1))  # a trial switches phase after every other epoch
        vec.set_changed(new, obs_v)
        for i, env in enumerate(scalars):
            o, r, t, u, _ = env.step(int(actions[i]))
            assert (r_v[i], t_v[i], u_v[i]) == (r, t, u)
            if t or u:
                np.testing.assert_array_equal(info["final_obs"][i], o)
                env.set_changed(bool(new[i]))
                o, _ = env.reset()
            np.testing.assert_array_equal(obs_v[i], o)
        changed = new
