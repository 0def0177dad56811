"""The ABA cart-pole: Gymnasium's checker, CartPole-v1 step for step, scalar == vector."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import capa.rl.envs  # noqa: F401  (registers capa/CartPoleABA-v0)
from capa.rl.envs import CartPoleABA, CartPoleABAVector
from capa.rl.envs.physics import PRESETS, integrate


@pytest.mark.parametrize(
    "kwargs", [{}, {"phase_signal": True}, {"zero_action": True, "obs_noise": 0.01, "act_noise": 0.1}]
)
def test_passes_gymnasiums_env_checker(kwargs):
    check_env(CartPoleABA(**kwargs), skip_render_check=True)


def test_registered_and_made_by_id():
    env = gym.make("capa/CartPoleABA-v0", phase_signal=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (5,) and obs[4] == 0.0


def test_gym_preset_reproduces_cartpole_v1_exactly():
    ours, theirs = CartPoleABA(preset="gym"), gym.make("CartPole-v1")
    rng = np.random.default_rng(0)
    for episode in range(5):
        a, _ = ours.reset(seed=episode)
        b, _ = theirs.reset(seed=episode)
        np.testing.assert_array_equal(a, b)
        while True:
            action = int(rng.integers(2))
            a, ra, ta, ua, _ = ours.step(action)
            b, rb, tb, ub, _ = theirs.step(action)
            np.testing.assert_array_equal(a, b)
            assert (ra, ta, ua) == (rb, tb, ub)
            if ta or ua:
                break


def test_seed_physics_numbers():
    p = PRESETS["seed"]
    assert (p.gravity, p.masscart, p.masspole, p.length, p.force_mag, p.tau, p.substeps) == (
        9.81,
        1.0,
        0.1,
        0.5,
        10.0,
        0.02,
        20,
    )
    assert p.theta_threshold == pytest.approx(np.deg2rad(12)) and p.x_threshold == 2.4 and p.max_steps == 200
    # Twenty 1 ms sub-steps are not one 20 ms step: the sub-stepped pole falls a little differently.
    one = integrate(0.0, 0.0, 0.05, 0.0, 10.0, PRESETS["gym"].__class__(substeps=1))
    twenty = integrate(0.0, 0.0, 0.05, 0.0, 10.0, p)
    assert one[3] == pytest.approx(twenty[3], rel=0.01) and one != twenty


def test_rewards_failure_truncation_and_inversion():
    env = CartPoleABA()
    env.reset(seed=1)
    total, steps = 0.0, 0
    while True:
        _, r, term, trunc, _ = env.step(1)  # always push right: the pole falls left
        total, steps = total + r, steps + 1
        if term or trunc:
            break
    assert term and r == -1.0 and total == steps - 2
    right, left = CartPoleABA(), CartPoleABA(changed=True)
    for env_ in (right, left):
        env_.reset(seed=3)
        env_.step(1)
    assert right.state[1] > 0 > left.state[1]  # the same push moves the cart the other way in B
    still = CartPoleABA(zero_action=True)
    still.reset(seed=3)
    before = still.state.copy()
    still.step(2)
    assert abs(still.state[1] - before[1]) < abs(right.state[1] - before[1])
    # A pole kept up by a simple controller is truncated at 200 steps.
    obs, _ = env.reset(seed=2)
    for _ in range(200):
        obs, r, term, trunc, _ = env.step(int(obs[2] + 0.5 * obs[3] > 0))
        if term:
            break
    assert trunc and not term and env.steps == 200


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"phase_signal": True, "obs_noise": 0.02, "act_noise": 0.05},
        *(
            {"change": c, "obs_noise": 0.01, "phase_signal": True}
            for c in (
                "force=0.5",
                "gravity=3",
                "length=2",
                "offset=0.05",
                "invert+swap=0,2+delay=2",
                "drift_masspole=5+drift_push=0.5",
            )
        ),
    ],
)
def test_vector_equals_scalar_step_for_step(kwargs):
    n = 6
    if "drift" in kwargs.get("change", ""):
        kwargs = {**kwargs, "change_steps": 300}  # the ramp runs within the test's steps
    vec = CartPoleABAVector(n, **kwargs)
    scalars = [CartPoleABA(**kwargs) for _ in range(n)]
    inverted = np.array([False, True] * (n // 2))
    vec.set_changed(inverted)
    obs_v, _ = vec.reset(seed=list(range(10, 10 + n)))
    obs_s = []
    for i, env in enumerate(scalars):
        env.set_changed(bool(inverted[i]))
        obs_s.append(env.reset(seed=10 + i)[0])
    np.testing.assert_array_equal(obs_v, np.stack(obs_s))
    rng = np.random.default_rng(5)
    for _ in range(600):
        actions = rng.integers(2, size=n)
        obs_v, r_v, t_v, u_v, info = vec.step(actions)
        for i, env in enumerate(scalars):
            o, r, t, u, _ = env.step(int(actions[i]))
            assert (r_v[i], t_v[i], u_v[i]) == (r, t, u)
            if t or u:
                np.testing.assert_array_equal(info["final_obs"][i], o)
                o, _ = env.reset()
            np.testing.assert_array_equal(obs_v[i], o)


def test_same_seed_same_run():
    def run():
        env = CartPoleABAVector(4, obs_noise=0.01)
        env.reset(seed=7)
        return [env.step(np.array([0, 1, 1, 0]))[0] for _ in range(50)]

    np.testing.assert_array_equal(run(), run())
