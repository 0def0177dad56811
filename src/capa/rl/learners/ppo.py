"""PPO (Schulman et al. 2017) for T trials, with seed 000's tuned hyper-parameters.

Seed 000 (CAPA-AI, section III-A): policy learning rate 0.000407, value learning rate
6.662e-5, one hidden layer of 64 units, clip 0.202, gamma 0.911, lambda 0.889, entropy and
value coefficients 0.0418. The rest (rollout length, update epochs, minibatch) is chosen
here. Every trial collects `n_steps` transitions, then each trial's policy and value networks
take `update_epochs` passes over its own rollout in shuffled minibatches. Advantages are GAE;
an epoch that is truncated (not failed) bootstraps from the value of its last state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from capa.rl.learners.nets import StackedMLP


@dataclass(frozen=True)
class PPOConfig:
    policy_lr: float = 0.000407
    value_lr: float = 6.662e-5
    hidden: int = 64  # one hidden layer (tanh)
    clip: float = 0.202
    gamma: float = 0.911
    gae_lambda: float = 0.889
    ent_coef: float = 0.0418
    vf_coef: float = 0.0418
    n_steps: int = 256  # rollout length per trial
    update_epochs: int = 4
    minibatch: int = 64


class _TanhMLP(StackedMLP):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        (w1, w2), (b1, b2) = self.weights, self.biases
        return torch.baddbmm(b2, torch.tanh(torch.baddbmm(b1, x, w1)), w2)


class PPOLearner:
    name = "ppo"

    def __init__(self, config: PPOConfig, trials: int, obs_dim: int, n_actions: int, seed: int) -> None:
        c = self.config = config
        self.trials = trials
        self.gen = torch.Generator().manual_seed(seed)
        self.policy = _TanhMLP(trials, [obs_dim, c.hidden, n_actions], self.gen)
        self.value = _TanhMLP(trials, [obs_dim, c.hidden, 1], self.gen)
        self.policy_opt = torch.optim.Adam(self.policy.parameters(), lr=c.policy_lr)
        self.value_opt = torch.optim.Adam(self.value.parameters(), lr=c.value_lr)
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

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            s = torch.from_numpy(obs)[:, None, :]
            dist = torch.distributions.Categorical(logits=self.policy(s)[:, 0])
            action = torch.multinomial(dist.probs, 1, generator=self.gen)[:, 0]
            self._pending = (s[:, 0], action, dist.log_prob(action), self.value(s)[:, 0, 0])
        return action.numpy()

    def observe(self, obs, actions, rewards, next_obs, terminated, truncated) -> None:
        assert self._pending is not None, "act() comes before observe()"
        s, action, logp, value = self._pending
        k = self.k
        self.obs[:, k], self.actions[:, k], self.logp[:, k], self.values[:, k] = s, action, logp, value
        with torch.no_grad():
            self.next_values[:, k] = self.value(torch.from_numpy(next_obs)[:, None, :])[:, 0, 0]
        self.rewards[:, k] = torch.from_numpy(rewards.astype(np.float32))
        self.failed[:, k] = torch.from_numpy(terminated.astype(np.float32))
        self.ended[:, k] = torch.from_numpy((terminated | truncated).astype(np.float32))
        self.k += 1
        if self.k == self.config.n_steps:
            self.update()
            self.k = 0

    def update(self) -> None:
        c = self.config
        # GAE: delta_k = r_k + gamma V(s'_k) [not failed] - V(s_k); the trace stops at an epoch's end.
        deltas = self.rewards + c.gamma * self.next_values * (1 - self.failed) - self.values
        advantages = torch.zeros_like(deltas)
        running = torch.zeros(self.trials)
        for k in range(c.n_steps - 1, -1, -1):
            running = deltas[:, k] + c.gamma * c.gae_lambda * (1 - self.ended[:, k]) * running
            advantages[:, k] = running
        returns = advantages + self.values
        rows = torch.arange(self.trials)[:, None]
        for _ in range(c.update_epochs):
            order = torch.rand(self.trials, c.n_steps, generator=self.gen).argsort(dim=1)  # per-trial shuffle
            for start in range(0, c.n_steps, c.minibatch):
                idx = order[:, start : start + c.minibatch]
                obs, actions = self.obs[rows, idx], self.actions[rows, idx]
                adv = advantages[rows, idx]
                adv = (adv - adv.mean(dim=1, keepdim=True)) / (adv.std(dim=1, keepdim=True) + 1e-8)
                dist = torch.distributions.Categorical(logits=self.policy(obs))
                ratio = torch.exp(dist.log_prob(actions) - self.logp[rows, idx])
                clipped = torch.clamp(ratio, 1 - c.clip, 1 + c.clip)
                policy_loss = -torch.min(ratio * adv, clipped * adv).mean(dim=1).sum()
                entropy = dist.entropy().mean(dim=1).sum()
                value_loss = (self.value(obs)[..., 0] - returns[rows, idx]).pow(2).mean(dim=1).sum()
                self.policy_opt.zero_grad(set_to_none=True)
                self.value_opt.zero_grad(set_to_none=True)
                (policy_loss - c.ent_coef * entropy + c.vf_coef * value_loss).backward()
                self.policy_opt.step()
                self.value_opt.step()

    def end_epoch(self, done: np.ndarray) -> None:
        pass

    def retire(self, trials: np.ndarray) -> None:
        """Nothing to free: trials share batched, preallocated arrays, a finished one adds little to a step."""
