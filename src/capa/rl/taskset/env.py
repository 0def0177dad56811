"""`capa/HRITaskSelect-v0`: choose the robot's response set for what it sees (seed 000, Fig. 3).

The seed simulates its human-robot interaction over clips: the agent observes what its
knowledge base makes of the current observation and answers with a task's response set; the
environment's feedback says whether that was the right set. This env replays such a stream.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from capa.novelty.core import DECISIONS_ORDER, Scores

PER_TASK = 3  # similarity s_i, Jaccard J_i, posterior P(T_i | W)


def feature_size(max_tasks: int) -> int:
    return PER_TASK * max_tasks + len(DECISIONS_ORDER)


def encode(scores: Scores, decisions: list[str], slot_of_column: np.ndarray, max_tasks: int) -> np.ndarray:
    """(B, 3 max_tasks + 3) float32: per slot its task's s, J and posterior, then the detector's
    decision one-hot. `slot_of_column[k]` is the slot of the counts matrix's task k."""
    n = len(decisions)
    out = np.zeros((n, feature_size(max_tasks)), dtype=np.float32)
    cols = np.flatnonzero(slot_of_column >= 0)
    slots = slot_of_column[cols]
    for j, part in enumerate((scores.similarity, scores.jaccard, scores.posterior)):
        out[:, PER_TASK * slots + j] = np.clip(part[:, cols], 0.0, 1.0)
    index = {d: i for i, d in enumerate(DECISIONS_ORDER)}
    out[np.arange(n), PER_TASK * max_tasks + np.array([index[d] for d in decisions], dtype=np.int64)] = 1.0
    return out


class HRITaskSelect(gym.Env):
    """Pick the response set that fits the observation.

    Observation (Box [0, 1], float32, 3 max_tasks + 3): for each action slot, the similarity s,
    Jaccard J and posterior of the task in that slot (zeros for a free slot), then the novelty
    detector's decision one-hot (known, similar, unfamiliar).

    Action (Discrete max_tasks): the slot whose task's response set the robot answers with.
    Only slots holding a task are valid: `info["action_mask"]` marks them (1) - the number of
    tasks grows up to `max_tasks` as tasks are added, the action space does not change.

    Reward: +1 for the right set (the observation's task's, or for a novel observation the set
    of the task it is similar to), -1 for any other: the seed's environmental feedback.

    Episode: `episode_length` observations, drawn in a seeded random order (`shuffle`) or
    replayed in stream order from `start`; it terminates after the last.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        features: np.ndarray,
        targets: np.ndarray,
        mask: np.ndarray,
        *,
        episode_length: int = 32,
        shuffle: bool = True,
    ) -> None:
        features = np.asarray(features, dtype=np.float32)
        targets = np.asarray(targets, dtype=np.int64)
        keep = targets >= 0  # observations whose right set is known
        if not keep.any():
            raise ValueError("no observation has a right response set among the policy's tasks")
        self.features, self.targets = features[keep], targets[keep]
        self.mask = np.asarray(mask, dtype=np.int8)
        self.episode_length = min(episode_length, len(self.targets)) if not shuffle else episode_length
        self.shuffle = shuffle
        self.observation_space: spaces.Box = spaces.Box(0.0, 1.0, shape=(features.shape[1],), dtype=np.float32)
        self.action_space: spaces.Discrete = spaces.Discrete(len(self.mask))
        self._order = np.arange(len(self.targets))
        self._t = 0
        self._start = 0

    def _info(self) -> dict[str, Any]:
        return {"action_mask": self.mask.copy(), "target": int(self.targets[self._order[self._t]])}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        n = len(self.targets)
        if self.shuffle:
            self._order = self.np_random.integers(n, size=self.episode_length)
        else:
            self._start = int((options or {}).get("start", 0)) % n
            self._order = (self._start + np.arange(self.episode_length)) % n
        self._t = 0
        return self.features[self._order[0]].copy(), self._info()

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict]:
        target = self.targets[self._order[self._t]]
        reward = 1.0 if int(action) == target else -1.0
        self._t += 1
        terminated = self._t >= self.episode_length
        if terminated:
            self._t -= 1  # the last observation again: what comes after the end is never used
        return self.features[self._order[self._t]].copy(), reward, terminated, False, self._info()
