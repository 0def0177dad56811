"""PPO (Schulman et al. 2017) for T trials, with seed 000's tuned hyper-parameters.

Seed 000 (CAPA-AI, section III-A): policy learning rate 0.000407, value learning rate
6.662e-5, one hidden layer of 64 units, clip 0.202, gamma 0.911, lambda 0.889, entropy and
value coefficients 0.0418. The rest (rollout length, update epochs, minibatch) is chosen
here. Every trial collects `n_steps` transitions, then each trial's policy and value networks
take `update_epochs` passes over its own rollout in shuffled minibatches. Advantages are GAE;
an epoch that is truncated (not failed) bootstraps from the value of its last state. The update
itself is `capa.rl.nn.ppo`'s, shared with the task-set policy (why `vf_coef` has no effect: there).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from capa.rl.learners.base import LearnerDefaults, mlp_bytes
from capa.rl.learners.streams import POLICY, REPLAY, TrialStreams, init_generators
from capa.rl.nn import ppo
from capa.rl.nn.stacked import StackedMLP


@dataclass(frozen=True)
class PPOConfig:
    policy_lr: float = 0.000407
    value_lr: float = 6.662e-5
    hidden: int = 64  # one hidden layer (tanh)
    clip: float = 0.202
    gamma: float = 0.911
    gae_lambda: float = 0.889
    ent_coef: float = 0.0418
    vf_coef: float = 0.0418  # no effect with separate optimisers (capa.rl.nn.ppo), kept as the seed states it
    n_steps: int = 256  # rollout length per trial
    update_epochs: int = 4
    minibatch: int = 64


class PPOLearner(LearnerDefaults):
    name = "ppo"

    @classmethod
    def least_memory(cls, config: PPOConfig, trials: int, obs_dim: int, n_actions: int) -> int:
        nets = mlp_bytes([obs_dim, config.hidden, n_actions], trials, copies=4) + mlp_bytes(
            [obs_dim, config.hidden, 1], trials, copies=4
        )
        return nets + 4 * trials * config.n_steps * (obs_dim + 7)  # the rollout

    def __init__(self, config: PPOConfig, trials: int, obs_dim: int, n_actions: int, seeds: Sequence[int]) -> None:
        c = self.config = config
        self.trials = trials
        self.sampling = TrialStreams(seeds, POLICY)  # each trial's own draws (`streams`)
        self.shuffling = TrialStreams(seeds, REPLAY)
        init = init_generators(seeds)
        self.policy = StackedMLP(trials, [obs_dim, c.hidden, n_actions], init, torch.tanh)
        self.value = StackedMLP(trials, [obs_dim, c.hidden, 1], init, torch.tanh)
        self.optimisers = ppo.Optimisers(self.policy.parameters(), self.value.parameters(), c.policy_lr, c.value_lr)
        n = c.n_steps
        self.obs = torch.zeros(trials, n, obs_dim)
        self.actions = torch.zeros(trials, n, dtype=torch.long)
        self.logp = torch.zeros(trials, n)
        self.values = torch.zeros(trials, n)
        self.next_values = torch.zeros(trials, n)
        self.rewards = torch.zeros(trials, n)
        self.failed = torch.zeros(trials, n)
        self.ended = torch.zeros(trials, n)
        self.k = 0
        self._pending: tuple | None = None
        # Trials whose V(s') of the last step is still to come: s' is the next step's s (the
        # epoch went on), whose value `act` computes anyway with the same weights.
        self._deferred = np.zeros(trials, dtype=bool)

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            s = torch.from_numpy(obs)[:, None, :]
            # The policy's log-probabilities directly: a `Categorical` here cost more than the network.
            log_probs = torch.log_softmax(self.policy(s)[:, 0], dim=1)
            # Inverse CDF: the first action whose cumulative probability exceeds the trial's draw.
            u = torch.from_numpy(self.sampling.uniform().astype(np.float32))[:, None]
            action = (u >= log_probs.exp().cumsum(dim=1)[:, :-1]).sum(dim=1)
            value = self.value(s)[:, 0, 0]
            if self._deferred.any():
                later = torch.from_numpy(self._deferred)
                self.next_values[later, self.k - 1] = value[later]
                self._deferred[:] = False
            self._pending = (s[:, 0], action, log_probs.gather(1, action[:, None])[:, 0], value)
        return action.numpy()

    def observe(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        assert self._pending is not None, "act() comes before observe()"
        s, action, logp, value = self._pending
        k = self.k
        self.obs[:, k], self.actions[:, k], self.logp[:, k], self.values[:, k] = s, action, logp, value
        ended = terminated | truncated
        # V(s') now where s' is an ended epoch's last state, or for every trial before the update;
        # else from the next act (`_deferred`).
        now = np.ones_like(ended) if k == self.config.n_steps - 1 else ended
        if now.any():
            rows = torch.from_numpy(np.flatnonzero(now))
            with torch.no_grad():
                self.next_values[rows, k] = self.value(torch.from_numpy(next_obs[now])[:, None, :], rows)[:, 0, 0]
        self._deferred = ~now
        self.rewards[:, k] = torch.from_numpy(rewards.astype(np.float32))
        self.failed[:, k] = torch.from_numpy(terminated.astype(np.float32))
        self.ended[:, k] = torch.from_numpy(ended.astype(np.float32))
        self.k += 1
        if self.k == self.config.n_steps:
            self.update()
            self.k = 0

    def update(self) -> None:
        c = self.config
        advantages = ppo.gae(
            self.rewards, self.values, self.next_values, self.failed, self.ended, c.gamma, c.gae_lambda
        )
        returns = advantages + self.values
        rows = torch.arange(self.trials)[:, None]
        for _ in range(c.update_epochs):
            order = torch.from_numpy(self.shuffling.uniform(c.n_steps).argsort(axis=1))  # per-trial shuffle
            for start in range(0, c.n_steps, c.minibatch):
                idx = order[:, start : start + c.minibatch]
                obs = self.obs[rows, idx]
                dist = torch.distributions.Categorical(logits=self.policy(obs))
                self.optimisers.step(
                    ppo.clipped_loss(
                        dist,
                        self.actions[rows, idx],
                        self.logp[rows, idx],
                        ppo.normalised(advantages[rows, idx]),
                        self.value(obs)[..., 0],
                        returns[rows, idx],
                        clip=c.clip,
                        ent_coef=c.ent_coef,
                        vf_coef=c.vf_coef,
                    )
                )

    def end_epoch(self, done: np.ndarray) -> None:
        pass
