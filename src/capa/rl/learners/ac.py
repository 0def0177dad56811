"""One-step actor-critic (Konda and Tsitsiklis 2000) for T trials; seed 001's settings:
learning rate 0.00075 (Adam), discount 0.99.

The seed leaves the networks open; here actor and critic are separate MLPs with one hidden
layer of 128 units, both updated every step from the TD error
delta = r + gamma V(s') - V(s) (no bootstrap past a failure): the critic by delta^2, the actor
by -log pi(a|s) delta.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from capa.rl.learners.base import LearnerDefaults
from capa.rl.learners.nets import StackedMLP


@dataclass(frozen=True)
class ACConfig:
    lr: float = 0.00075  # Adam step size, actor and critic
    gamma: float = 0.99  # discount factor
    hidden: int = 128  # units in the hidden layer of each network


class ACLearner(LearnerDefaults):
    name = "ac"

    def __init__(self, config: ACConfig, trials: int, obs_dim: int, n_actions: int, seed: int) -> None:
        c = self.config = config
        self.trials = trials
        self.gen = torch.Generator().manual_seed(seed)
        self.actor = StackedMLP(trials, [obs_dim, c.hidden, n_actions], self.gen)
        self.critic = StackedMLP(trials, [obs_dim, c.hidden, 1], self.gen)
        params = [*self.actor.parameters(), *self.critic.parameters()]
        self.optimizer = torch.optim.Adam(params, lr=c.lr, fused=True)

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            logits = self.actor(torch.from_numpy(obs)[:, None, :])[:, 0]
            return torch.multinomial(torch.softmax(logits, dim=1), 1, generator=self.gen)[:, 0].numpy()

    def observe(self, obs, actions, rewards, next_obs, terminated, truncated) -> None:
        c = self.config
        s = torch.from_numpy(obs)[:, None, :]
        s2 = torch.from_numpy(next_obs)[:, None, :]
        value = self.critic(s)[:, 0, 0]
        with torch.no_grad():
            future = self.critic(s2)[:, 0, 0] * torch.from_numpy((~terminated).astype(np.float32))
            target = torch.from_numpy(rewards.astype(np.float32)) + c.gamma * future
        delta = target - value
        log_probs = torch.log_softmax(self.actor(s)[:, 0], dim=1)
        chosen = log_probs.gather(1, torch.from_numpy(actions)[:, None])[:, 0]
        loss = (delta.pow(2) - chosen * delta.detach()).sum()  # summed over trials: separate gradients
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()

    def end_epoch(self, done: np.ndarray) -> None:
        pass  # nothing decays per epoch
