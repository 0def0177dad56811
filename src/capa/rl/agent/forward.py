"""A forward model s' = f(s, a) for T trials, learned from each trial's own transitions.

Per trial and action, the change of state is regressed on quadratic features of the state,
phi(s) = [1, s_i, s_i s_j (i <= j)], by ridge regression from running sufficient statistics
(X^T X and X^T Y), so a refit costs one batched solve and no transition is stored. Quadratic
features know nothing about cart-poles; near the operating region they are enough to predict
the next state far better than the noise, which is what novelty detection needs.
"""

from __future__ import annotations

from functools import cache

import numpy as np


@cache
def _pairs(d: int) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) with i <= j: `np.triu_indices` builds a d x d mask each call, twice a step."""
    return np.triu_indices(d)


def features(obs: np.ndarray) -> np.ndarray:
    """(N, d) -> (N, 1 + d + d(d+1)/2)."""
    n, d = obs.shape
    i, j = _pairs(d)
    return np.concatenate([np.ones((n, 1)), obs, obs[:, i] * obs[:, j]], axis=1)


def predict_rows(obs: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Next states: obs (N, d) with one weight matrix per row, weights (N, F, d)."""
    return obs + np.einsum("nf,nfd->nd", features(obs.astype(np.float64)), weights)


def jacobians(obs: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(N, d, d) d next_state / d state of each row's prediction at `obs` (N, d), weights (N, F, d):
    I + (d phi / d s)^T W, phi's quadratic terms giving s_j at (i, j) for s_i and s_i at it for s_j."""
    n, d = obs.shape
    i, j = _pairs(d)
    x = obs.astype(np.float64)
    dphi = np.zeros((n, weights.shape[1], d))  # d phi_f / d s_k
    dphi[:, 1 : 1 + d] = np.eye(d)
    quadratic = np.arange(1 + d, 1 + d + len(i))
    dphi[:, quadratic, i] += x[:, j]
    dphi[:, quadratic, j] += x[:, i]
    return np.eye(d) + np.einsum("nfk,nfd->ndk", dphi, weights)


class ForwardModel:
    """Per trial and action, ridge regression from running sufficient statistics. The last
    `recent` transitions each trial learned are kept too, so that they can be unlearned
    (`forget_recent`): those a detector alarmed on came from a world that may have changed."""

    def __init__(self, trials: int, obs_dim: int, n_actions: int, ridge: float = 1e-6, recent: int = 0) -> None:
        self.trials, self.obs_dim, self.n_actions, self.ridge = trials, obs_dim, n_actions, ridge
        f = 1 + obs_dim + obs_dim * (obs_dim + 1) // 2
        self.xtx = np.zeros((trials, n_actions, f, f))
        self.xty = np.zeros((trials, n_actions, f, obs_dim))
        self.weights = np.zeros((trials, n_actions, f, obs_dim))
        self.recent = recent
        self._phi = np.zeros((trials, recent, f))
        self._delta = np.zeros((trials, recent, obs_dim))
        self._action = np.zeros((trials, recent), dtype=np.int64)
        self._learned = np.zeros(trials, dtype=np.int64)  # transitions learned since the statistics were set

    def add(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Accumulate one transition per trial (where `mask`)."""
        rows = np.arange(self.trials) if mask is None else np.flatnonzero(mask)
        if not len(rows):
            return
        phi = features(obs[rows].astype(np.float64))
        delta = (next_obs[rows] - obs[rows]).astype(np.float64)
        a = actions[rows]
        self.xtx[rows, a] += phi[:, :, None] * phi[:, None, :]
        self.xty[rows, a] += phi[:, :, None] * delta[:, None, :]
        if self.recent:
            slot = self._learned[rows] % self.recent
            self._phi[rows, slot], self._delta[rows, slot], self._action[rows, slot] = phi, delta, a
        self._learned[rows] += 1

    def set_stats(self, t: int, weights: np.ndarray, xtx: np.ndarray, xty: np.ndarray) -> None:
        """Trial t's model is another's (a stored context's; zeros: a new one): nothing recent to unlearn."""
        self.weights[t], self.xtx[t], self.xty[t] = weights, xtx, xty
        self._learned[t] = 0

    def clear(self, t: int) -> None:
        """Trial t's model starts from nothing (a new context's)."""
        self.set_stats(t, np.zeros_like(self.weights[t]), np.zeros_like(self.xtx[t]), np.zeros_like(self.xty[t]))

    def forget_recent(self, t: int) -> None:
        """Unlearn the last `recent` transitions trial t learned (fewer if its statistics were
        set since), and refit it."""
        n = int(min(self._learned[t], self.recent))
        for k in range(n):
            slot = int((self._learned[t] - 1 - k) % self.recent)
            phi, a = self._phi[t, slot], int(self._action[t, slot])
            self.xtx[t, a] -= np.outer(phi, phi)
            self.xty[t, a] -= np.outer(phi, self._delta[t, slot])
        self._learned[t] = 0
        self.refit(np.arange(self.trials) == t)

    def refit(self, mask: np.ndarray | None = None) -> None:
        rows = np.arange(self.trials) if mask is None else np.flatnonzero(mask)
        if not len(rows):
            return
        regularised = self.xtx[rows] + np.eye(self.xtx.shape[-1]) * self.ridge
        self.weights[rows] = np.linalg.solve(regularised, self.xty[rows])  # solve: more exact than inv @

    def predict(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Next states for each trial's (obs, action)."""
        return predict_rows(obs, self.weights[np.arange(len(obs)), actions])
