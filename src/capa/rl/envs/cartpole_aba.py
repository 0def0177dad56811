"""`capa/CartPoleABA-v0`: the cart-pole task of seed 001, with its ABA force inversion (or
another change, `capa.rl.envs.changes`)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.classic_control.utils import maybe_parse_reset_bounds

from capa.rl.envs.changes import DRIFT_STEPS, Change, Changes
from capa.rl.envs.physics import PRESETS, Physics, failed, integrate

PUSH = (-1.0, 1.0, 0.0)  # action -> direction of the force: left, right, none


def observation_space(p: Physics, phase_signal: bool) -> spaces.Box:
    top = float(np.finfo(np.float32).max)
    high = [p.x_threshold * 2, top, p.theta_threshold * 2, top]
    low = [-h for h in high]
    if phase_signal:
        low, high = low + [0.0], high + [1.0]
    return spaces.Box(np.array(low, np.float32), np.array(high, np.float32), dtype=np.float32)


class CartPoleABA(gym.Env):
    """A pole on a cart; push the cart left or right to keep the pole up.

    Observation (Box, float32): cart position x (m), cart velocity v (m/s), pole angle theta
    (rad), pole angular velocity omega (rad/s); with `phase_signal` (the seed's InvSIG) a fifth
    value, 0 in phase A and 1 in phase B.

    Actions (Discrete): 0 pushes left with `force_mag` N, 1 pushes right; with `zero_action`
    (for ONA) 2 pushes with 0 N. While `changed` (phase B) the `change` is on: by default
    (`invert`) the pushes are reversed; see `capa.rl.envs.changes` for the others (weak or
    dead pushes, an action delay, rewired or scaled sensors, pole mass, friction, a drift).

    Reward: +1 for each step the pole stays up, `failure_reward` (-1) for the step on which
    it falls. An epoch terminates when |theta| > 12 degrees or |x| > 2.4 m, and is truncated
    after `max_steps` (200) steps. The start state is uniform in [-0.05, 0.05]^4.

    Noise: `obs_noise` adds N(0, obs_noise^2) to every observed value, `act_noise` multiplies
    the force by (1 + N(0, act_noise^2)). `preset="gym"` reproduces Gymnasium's CartPole-v1.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        *,
        preset: str = "seed",
        physics: Physics | None = None,
        changed: bool = False,
        change: str | Change | Changes = "invert",
        phase_signal: bool = False,
        obs_noise: float = 0.0,
        act_noise: float = 0.0,
        zero_action: bool = False,
        change_steps: int = DRIFT_STEPS,
    ) -> None:
        self.physics = physics or PRESETS[preset]
        self.change = Changes.parse(change, change_steps)
        self.changed = changed
        self.phase_signal = phase_signal
        self.obs_noise, self.act_noise = obs_noise, act_noise
        self.observation_space = observation_space(self.physics, phase_signal)
        self.action_space = spaces.Discrete(3 if zero_action else 2)
        self._factors = self.change.force_factors(int(self.action_space.n))
        self._changed_physics = self.change.physics(self.physics)
        self.state: np.ndarray | None = None
        self.steps = 0
        self.b_steps = 0  # steps taken in B so far (a drift ramps over them)
        self._pending: list[int | None] = []  # actions not yet in effect (a delay)

    def set_changed(self, changed: bool) -> None:
        """Switch phase between epochs: the change is on in B."""
        if changed != self.changed:
            self.b_steps = 0
        self.changed = changed

    def _observe(self) -> np.ndarray:
        assert self.state is not None, "reset() first"
        obs = self.state.astype(np.float32)
        if self.changed:
            obs = self.change.read(obs)
        if self.obs_noise:
            obs = obs + self.np_random.normal(0.0, self.obs_noise, 4).astype(np.float32)
        if self.phase_signal:
            obs = np.append(obs, np.float32(self.changed))
        return obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        low, high = maybe_parse_reset_bounds(options, -0.05, 0.05)
        self.state = self.np_random.uniform(low=low, high=high, size=(4,))
        self.steps = 0
        self._pending = [None] * self.change.delay
        return self._observe(), {}

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict]:
        assert self.state is not None, "call reset before step"
        p = self.physics
        applied: int | None = int(action)
        if self.changed and self._pending:  # delayed: the action given `delay` steps ago acts
            self._pending.append(applied)
            applied = self._pending.pop(0)
        factor = self._factors[applied] if self.changed and applied is not None else 1.0
        physics = self._changed_physics if self.changed else p
        if self.changed and self.change.ramps:
            ramped, push = self.change.dynamics(p, np.array([self.b_steps]))
            factor = factor * float(push[0])
            ramped_now: dict[str, Any] = {k: float(v[0]) for k, v in ramped.items()}
            physics = replace(physics, **ramped_now)
        force = 0.0 if applied is None else PUSH[applied] * p.force_mag * factor
        if self.act_noise:
            force *= 1.0 + self.np_random.normal(0.0, self.act_noise)
        x, x_dot, theta, theta_dot = self.state
        x, x_dot, theta, theta_dot = integrate(x, x_dot, theta, theta_dot, force, physics)
        self.b_steps += int(self.changed)
        self.state = np.array((x, x_dot, theta, theta_dot), dtype=np.float64)
        self.steps += 1
        terminated = bool(failed(x, theta, p))
        reward = p.failure_reward if terminated else 1.0
        truncated = not terminated and self.steps >= p.max_steps
        return self._observe(), reward, terminated, truncated, {}
