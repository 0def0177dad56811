"""A policy-gradient learner for T trials; seed 001's settings: learning rate 0.05, discount 0.99.

The seed leaves the policy open; here it is a linear softmax over the observations (plus a
bias). How its gradient is estimated is `estimator`:

- "reinforce" (the default; Williams 1992): gradient ascent at the end of each epoch with the
  epoch's discounted returns, normalised (mean 0, std 1) - the classic cart-pole PG learner.
- "actor_critic": what the seed's citation (Silver et al. 2014, Sec. 2.2) describes, the
  policy-gradient theorem with a critic learned by temporal differences: every step the actor
  moves along grad log pi(a|s) times the TD error delta = r + gamma V(s') - V(s) of a linear
  state-value critic (step size `critic_lr`), which estimates the advantage. (The paper's
  deterministic gradient needs continuous actions; cart-pole's two are discrete.)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from capa.core.errors import InputError
from capa.rl.learners.base import LearnerDefaults
from capa.rl.learners.streams import POLICY, TrialStreams

if TYPE_CHECKING:
    pass

ESTIMATORS = ("reinforce", "actor_critic")


@dataclass(frozen=True)
class PGConfig:
    lr: float = 0.05  # gradient-ascent step size
    gamma: float = 0.99  # discount factor
    normalise: bool = True  # reinforce: returns scaled to mean 0, std 1 within each epoch
    estimator: str = "reinforce"  # or "actor_critic" (Silver et al. 2014, Sec. 2.2)
    critic_lr: float = 0.1  # actor_critic: the linear critic's step size

    def __post_init__(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise InputError(f"--set estimator={self.estimator}: choose {' or '.join(ESTIMATORS)}")


class PGLearner(LearnerDefaults):
    name = "pg"

    def __init__(self, config: PGConfig, trials: int, obs_dim: int, n_actions: int, seeds: Sequence[int]) -> None:
        self.config = config
        self.sampling = TrialStreams(seeds, POLICY)  # each trial's own draws (`streams`)
        self.trials, self.n_actions = trials, n_actions
        self.w = np.zeros((trials, obs_dim + 1, n_actions))  # +1: bias
        self.v = np.zeros((trials, obs_dim + 1))  # actor_critic: V(s) = v . features(s)
        self.episodes: list[list[tuple[np.ndarray, int, float]]] = [[] for _ in range(trials)]
        self.live = np.ones(trials, dtype=bool)

    def _features(self, obs: np.ndarray) -> np.ndarray:
        return np.concatenate([obs, np.ones((len(obs), 1), obs.dtype)], axis=1)

    def probs(self, obs: np.ndarray) -> np.ndarray:
        logits = np.einsum("ti,tia->ta", self._features(obs), self.w)
        logits -= logits.max(axis=1, keepdims=True)
        e = np.exp(logits)
        return e / e.sum(axis=1, keepdims=True)

    def act(self, obs: np.ndarray) -> np.ndarray:
        p = self.probs(obs)
        u = self.sampling.uniform()[:, None]
        return (u > np.cumsum(p, axis=1)).sum(axis=1).clip(max=self.n_actions - 1)

    def observe(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        feats = self._features(obs)
        if self.config.estimator == "actor_critic":
            self._actor_critic(feats, actions, rewards, self._features(next_obs), terminated)
            return
        for t in np.flatnonzero(self.live):
            self.episodes[t].append((feats[t], int(actions[t]), float(rewards[t])))

    def _actor_critic(
        self,
        feats: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_feats: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """One TD step of every live trial: critic, then actor along grad log pi times delta."""
        c = self.config
        value = np.einsum("ti,ti->t", feats, self.v)
        future = np.einsum("ti,ti->t", next_feats, self.v) * ~terminated  # no value past a failure
        delta = (rewards + c.gamma * future - value) * self.live
        self.v += c.critic_lr * delta[:, None] * feats
        grad_logits = -self.probs(feats[:, :-1])
        grad_logits[np.arange(self.trials), actions] += 1.0  # d log pi(a|s) / d logits
        self.w += c.lr * delta[:, None, None] * feats[:, :, None] * grad_logits[:, None, :]

    def end_epoch(self, done: np.ndarray) -> None:
        c = self.config
        if c.estimator == "actor_critic":
            return  # it learned at every step
        for t in np.flatnonzero(done):
            episode, self.episodes[t] = self.episodes[t], []
            if not episode:
                continue
            feats = np.stack([e[0] for e in episode])
            actions = np.array([e[1] for e in episode])
            rewards = np.array([e[2] for e in episode])
            returns = np.zeros(len(rewards))
            running = 0.0
            for k in range(len(rewards) - 1, -1, -1):
                running = rewards[k] + c.gamma * running
                returns[k] = running
            if c.normalise and len(returns) > 1:
                returns = (returns - returns.mean()) / (returns.std() + 1e-8)
            logits = feats @ self.w[t]
            logits -= logits.max(axis=1, keepdims=True)
            p = np.exp(logits)
            p /= p.sum(axis=1, keepdims=True)
            grad_logits = -p
            grad_logits[np.arange(len(actions)), actions] += 1.0  # d log pi(a|s) / d logits
            self.w[t] += c.lr * feats.T @ (grad_logits * returns[:, None])  # summed over the epoch

    def retire(self, trials: np.ndarray) -> None:
        """Finished trials keep no episode buffer (it would grow until the last trial is done)."""
        self.live[trials] = False
        for t in trials:
            self.episodes[t] = []
