"""Imagined transitions from the forward model, for re-learning when nothing stored explains a
change (Dyna: Sutton 1990, "Integrated architectures for learning, planning, and reacting").

When a trial starts a new context its forward model learns from nothing, and after
`dyna_after` real transitions it predicts the new dynamics well enough near where the agent
has been. From then on each policy update is followed by `dyna_updates` more on imagined
transitions: a state the trial visited in this context, an action drawn at random - most
often the one it did not take, which the real stream never shows - and the model's next state.
Off by default (`AdaptiveConfig.dyna_updates` = 0): measured, the dreams hurt more than they
helped (docs/reproduction.md, "Dyna off").

The reward and the end of an epoch are learned from experience as well, without knowing the
task: a predicted state is terminal if any reading lies outside the envelope of the readings
after every non-terminal step so far (the agent has seen the pole fall from all sides while
it learned A1), and its reward is the mean reward of the real steps that ended so, or did not.
This is conservative: a state beyond anything survived counts as a failure.
"""

from __future__ import annotations

import numpy as np

from capa.rl.agent.forward import ForwardModel, predict_rows


class Imagination:
    def __init__(self, trials: int, obs_dim: int) -> None:
        self.lo = np.full((trials, obs_dim), np.inf)  # envelope of the readings after surviving steps
        self.hi = np.full((trials, obs_dim), -np.inf)
        self.reward_sum = np.zeros((trials, 2))  # per trial: [survived, ended] steps' rewards ...
        self.reward_count = np.zeros((trials, 2))  # ... and how many

    def observe(self, next_obs: np.ndarray, rewards: np.ndarray, terminated: np.ndarray) -> None:
        alive = ~terminated
        self.lo[alive] = np.minimum(self.lo[alive], next_obs[alive])
        self.hi[alive] = np.maximum(self.hi[alive], next_obs[alive])
        column = terminated.astype(np.int64)
        rows = np.arange(len(rewards))
        self.reward_sum[rows, column] += rewards
        self.reward_count[rows, column] += 1

    def rewards(self) -> np.ndarray:
        """(T, 2): the mean reward of a surviving and of a final step (1 and -1 if never seen)."""
        default = np.array([1.0, -1.0])
        return np.where(self.reward_count > 0, self.reward_sum / np.maximum(self.reward_count, 1), default)

    def imagine(
        self, model: ForwardModel, obs: np.ndarray, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Next states, rewards and terminal flags of (T, B) states and actions under each
        trial's model."""
        t, b, d = obs.shape
        trial = np.repeat(np.arange(t), b)
        nxt = predict_rows(obs.reshape(t * b, d).astype(np.float64), model.weights[trial, actions.reshape(-1)])
        nxt = nxt.reshape(t, b, d)
        outside = ((nxt < self.lo[:, None, :]) | (nxt > self.hi[:, None, :])).any(axis=2)
        rewards = self.rewards()
        reward = np.where(outside, rewards[:, 1:2], rewards[:, 0:1])
        return nxt.astype(np.float32), np.asarray(reward, np.float32), np.asarray(outside, np.float32)
