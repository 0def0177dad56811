"""Tabular Q-learning (Watkins), seed 001's settings: bucketed state, epsilon-greedy.

Table 1: learning rate 1.0, x0.999 down to 0.1; exploration rate 1.0, x0.999 down to 0.1
(per epoch by default, per step with `decay_every=step`); discount 1.0. Buckets: theta 12 over
+-0.21 rad, x 6 over +-2.4 m, v 6 over +-20 m/s, omega 6 over +-6 rad/s (values outside go to the edge buckets). With a
phase signal the table doubles (A and B). Nothing is reset when the forces invert.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from capa.rl.learners.base import LearnerDefaults, check_decay_every, decay
from capa.rl.learners.streams import EXPLORE, TrialStreams


@dataclass(frozen=True)
class QConfig:
    lr: float = 1.0  # learning rate alpha
    lr_decay: float = 0.999  # per epoch
    lr_min: float = 0.1
    er: float = 1.0  # exploration rate epsilon
    er_decay: float = 0.999  # per epoch
    er_min: float = 0.1
    gamma: float = 1.0  # discount factor
    theta_buckets: int = 12  # over +-theta_range
    theta_range: float = 0.21  # rad
    x_buckets: int = 6  # over +-2.4 m
    x_range: float = 2.4
    v_buckets: int = 6  # over +-20 m/s
    v_range: float = 20.0
    omega_buckets: int = 6  # over +-6 rad/s
    omega_range: float = 6.0
    # When the two decays apply. The seed's Table 1 gives "x0.999" with no unit: per epoch
    # leaves exploration at 0.37 after 1 000 epochs (no trial meets the rule); per step
    # reaches the 0.1 floor within about 2 300 steps (docs/reproduction.md, the readings).
    decay_every: str = "epoch"  # "epoch" or "step"

    def __post_init__(self) -> None:
        check_decay_every(self.decay_every)


class QLearner(LearnerDefaults):
    name = "q"

    def __init__(self, config: QConfig, trials: int, obs_dim: int, n_actions: int, seeds: Sequence[int]) -> None:
        c = self.config = config
        self.exploring = TrialStreams(seeds, EXPLORE)  # each trial's own draws (`streams`)
        self.trials, self.n_actions = trials, n_actions
        # Observation order (x, v, theta, omega[, phase]) -> buckets and ranges.
        self.buckets = np.array([c.x_buckets, c.v_buckets, c.theta_buckets, c.omega_buckets])
        self.ranges = np.array([c.x_range, c.v_range, c.theta_range, c.omega_range])
        self.phase = obs_dim == 5
        n_states = int(np.prod(self.buckets)) * (2 if self.phase else 1)
        self.q = np.zeros((trials, n_states, n_actions))
        self.lr = np.full(trials, c.lr)
        self.er = np.full(trials, c.er)
        self._rows = np.arange(trials)

    @classmethod
    def least_memory(cls, config: QConfig, trials: int, obs_dim: int, n_actions: int) -> int:
        states = config.x_buckets * config.v_buckets * config.theta_buckets * config.omega_buckets
        return 8 * trials * states * (2 if obs_dim == 5 else 1) * n_actions

    def state(self, obs: np.ndarray) -> np.ndarray:
        scaled = (obs[:, :4] + self.ranges) / (2 * self.ranges) * self.buckets
        index = np.clip(scaled.astype(np.int64), 0, self.buckets - 1)
        flat = np.ravel_multi_index(index.T, self.buckets)
        if self.phase:
            flat = flat + (obs[:, 4] > 0.5) * int(np.prod(self.buckets))
        return flat

    def act(self, obs: np.ndarray) -> np.ndarray:
        values = self.q[self._rows, self.state(obs)]
        greedy = values.argmax(axis=1)
        explore = self.exploring.uniform() < self.er
        return np.where(explore, self.exploring.integers(self.n_actions), greedy)

    def observe(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        s, s2 = self.state(obs), self.state(next_obs)
        future = self.q[self._rows, s2].max(axis=1) * ~terminated
        target = rewards + self.config.gamma * future
        current = self.q[self._rows, s, actions]
        self.q[self._rows, s, actions] = current + self.lr * (target - current)
        if self.config.decay_every == "step":
            self._decay(np.ones(self.trials, dtype=bool))

    def end_epoch(self, done: np.ndarray) -> None:
        if self.config.decay_every == "epoch":
            self._decay(done)

    def _decay(self, which: np.ndarray) -> None:
        c = self.config
        self.lr = decay(self.lr, c.lr_decay, c.lr_min, which)
        self.er = decay(self.er, c.er_decay, c.er_min, which)
