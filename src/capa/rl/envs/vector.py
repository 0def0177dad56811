"""The ABA cart-pole for many independent trials at once: one numpy step for all of them.

Each sub-environment has its own random generator, seeded like the scalar env, so sub-env i
seeded s_i follows exactly the trajectory `CartPoleABA` seeded s_i would (a test checks). Each
has its own phase (`set_changed(mask)`), as trials reach the success rule at different times.
Episodes auto-reset on the same step: the returned observation is the new epoch's first, and
`info["final_obs"]` holds the last one of the epoch that ended.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from capa.rl.envs.cartpole_aba import PUSH, observation_space
from capa.rl.envs.changes import DRIFT_STEPS, Change, Changes
from capa.rl.envs.physics import PRESETS, Physics, failed, integrate_rows

if TYPE_CHECKING:
    from numpy.typing import ArrayLike


class CartPoleABAVector(VectorEnv):
    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        num_envs: int,
        *,
        preset: str = "seed",
        physics: Physics | None = None,
        change: str | Change | Changes = "invert",
        phase_signal: bool = False,
        obs_noise: float = 0.0,
        act_noise: float = 0.0,
        zero_action: bool = False,
        change_steps: int = DRIFT_STEPS,
    ) -> None:
        self.num_envs = num_envs
        self.physics = physics or PRESETS[preset]
        self.change = Changes.parse(change, change_steps)
        self.phase_signal = phase_signal
        self.obs_noise, self.act_noise = obs_noise, act_noise
        self.single_observation_space: spaces.Box = observation_space(self.physics, phase_signal)
        self.single_action_space: spaces.Discrete = spaces.Discrete(3 if zero_action else 2)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.changed = np.zeros(num_envs, dtype=bool)
        self._factors = self.change.force_factors(int(self.single_action_space.n))
        self._changed_physics = self.change.physics(self.physics)
        self.state = np.zeros((num_envs, 4))
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.b_steps = np.zeros(num_envs, dtype=np.int64)  # steps in B so far (a drift ramps over them)
        self._pending = np.full((num_envs, self.change.delay), -1, dtype=np.int64)  # -1: no action yet
        self._noise = np.zeros((num_envs, 4), dtype=np.float32)  # each env's last sensor noise
        # Which envs' readings carry that noise. It is drawn for every env either way, so the
        # generators advance alike whichever phases are noisy.
        self.noisy = np.ones(num_envs, dtype=bool)
        self._push = np.append(np.array(PUSH), 0.0)  # index -1: no push
        self.rngs = [np.random.default_rng() for _ in range(num_envs)]

    def set_changed(self, changed: ArrayLike, obs: np.ndarray | None = None) -> None:
        """Switch phase (between epochs). Episodes reset on the step that ended them, so the
        observations that step returned were read in the old phase: pass them as `obs` and
        those of envs whose phase flipped are corrected in place to what the sensors read now
        (a sensor change on or off, the phase signal), the noise they were read with kept."""
        new = np.broadcast_to(np.asarray(changed, dtype=bool), (self.num_envs,)).copy()
        flipped = new != self.changed
        self.b_steps[flipped] = 0
        self.changed = new
        if obs is not None and flipped.any():
            obs[flipped] = self._observe(flipped, fresh_noise=False)

    def set_noisy(self, noisy: ArrayLike) -> None:
        """Which envs read with sensor noise from now on (between epochs, before `set_changed`)."""
        self.noisy = np.broadcast_to(np.asarray(noisy, dtype=bool), (self.num_envs,)).copy()

    def _restart(self, which: np.ndarray) -> None:
        for i in np.flatnonzero(which):
            self.state[i] = self.rngs[i].uniform(-0.05, 0.05, size=(4,))
        self.steps[which] = 0
        self._pending[which] = -1

    def _observe(self, which: np.ndarray | None = None, fresh_noise: bool = True) -> np.ndarray:
        """Observations of all envs, or of `which` only (noise is drawn for those alone, or
        with `fresh_noise=False` the noise of their last reading is reused)."""
        rows = np.arange(self.num_envs) if which is None else np.flatnonzero(which)
        obs = self.state[rows].astype(np.float32)
        if self.change.rewires:
            changed = self.changed[rows]
            obs[changed] = self.change.read(obs[changed])
        if self.obs_noise:
            if fresh_noise:
                self._noise[rows] = (
                    np.stack([self.rngs[i].normal(0.0, self.obs_noise, 4) for i in rows])
                    .reshape(-1, 4)
                    .astype(np.float32)
                )
            obs += self._noise[rows] * self.noisy[rows, None]
        if self.phase_signal:
            obs = np.concatenate([obs, self.changed[rows, None].astype(np.float32)], axis=1)
        return obs

    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict]:
        if seed is not None:
            seeds = seed if isinstance(seed, (list, tuple, np.ndarray)) else [seed + i for i in range(self.num_envs)]
            # The same generator a seeded scalar env gets from gymnasium.utils.seeding.
            from gymnasium.utils import seeding

            self.rngs = [seeding.np_random(int(s))[0] for s in seeds]
        self._restart(np.ones(self.num_envs, dtype=bool))
        return self._observe(), {}

    def step(self, actions: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        p = self.physics
        actions = np.asarray(actions, dtype=np.int64)
        applied = actions
        if self._pending.shape[1] and self.changed.any():  # delayed: the action given `delay` steps ago acts
            applied = np.where(self.changed, self._pending[:, 0], actions)
            rows = self.changed
            self._pending[rows] = np.concatenate([self._pending[rows, 1:], actions[rows, None]], axis=1)
        factor = np.where(self.changed, np.append(self._factors, 1.0)[applied], 1.0)
        ramped: dict[str, np.ndarray] = {}
        if self.change.ramps and self.changed.any():
            ramped, push = self.change.dynamics(p, self.b_steps[self.changed])
            factor[self.changed] *= push
        force = self._push[applied] * p.force_mag * factor
        if self.act_noise:
            force = force * (1.0 + np.array([r.normal(0.0, self.act_noise) for r in self.rngs]))
        if self._changed_physics is p and not ramped or not self.changed.any():
            integrate_rows(self.state, force, p)
        else:  # the physics differ between the trials in A and those in B
            for rows, physics, per_row in ((~self.changed, p, None), (self.changed, self._changed_physics, ramped)):
                part = np.ascontiguousarray(self.state[rows])
                integrate_rows(part, force[rows], physics, per_row)
                self.state[rows] = part
        self.b_steps += self.changed
        x, theta = self.state[:, 0], self.state[:, 2]
        self.steps += 1
        terminated = failed(x, theta, p)
        truncated = ~terminated & (self.steps >= p.max_steps)
        reward = np.where(terminated, p.failure_reward, 1.0)
        done = terminated | truncated
        obs = self._observe()
        info: dict[str, Any] = {}
        if done.any():
            info["final_obs"] = obs.copy()
            info["_final_obs"] = done.copy()
            self._restart(done)
            obs[done] = self._observe(done)
        return obs, reward, terminated, truncated, info
