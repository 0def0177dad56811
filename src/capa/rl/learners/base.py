"""What every learner shares: the batched interface, configs with CLI overrides, schedules.

A learner holds T independent trials (one agent each) and is driven in lock-step with a
vectorised environment of T sub-environments:

    actions = learner.act(obs)                     # (T,) from (T, obs_dim)
    learner.observe(obs, actions, rewards, next_obs, terminated, truncated)
    learner.end_epoch(done)                        # per-epoch decays, for trials whose epoch ended
    learner.retire(trials)                         # these trials are finished: stop learning, free

`next_obs` is the last observation of an epoch that just ended (not the next epoch's first).
Trials never share parameters or experience; batching is only for speed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, TypeAlias, TypeVar

import numpy as np

from capa.core.errors import InputError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance
    from gymnasium.vector import VectorEnv

# A learner's settings: its own frozen dataclass (QConfig, DDQNConfig, ...), which --set overrides.
LearnerConfig: TypeAlias = "DataclassInstance"
C = TypeVar("C", bound="DataclassInstance")


class Learner(Protocol):
    name: str
    zero_action: ClassVar[bool]  # needs the environment's third, zero-force action
    reports_events: ClassVar[bool]  # records alarms and decisions in `events`
    events: Sequence[dict]  # {"trial": t, "step": s, "event": kind, ...}, in order

    def act(self, obs: np.ndarray) -> np.ndarray: ...

    def observe(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None: ...

    def end_epoch(self, done: np.ndarray) -> None: ...

    def retire(self, trials: np.ndarray) -> None: ...

    def close(self) -> None: ...

    def provenance(self) -> dict: ...


class LearnerDefaults:
    """The answers most learners give to the harness's questions; a learner overrides what differs."""

    zero_action: ClassVar[bool] = False
    reports_events: ClassVar[bool] = False
    events: Sequence[dict] = ()

    def retire(self, trials: np.ndarray) -> None:
        """Nothing to free: trials share batched, preallocated arrays; a finished one adds little to a step."""

    def close(self) -> None:
        """Nothing held outside this process."""

    def provenance(self) -> dict:
        """Nothing to record beyond the package versions."""
        return {}

    memory_hint = "lower --trials, or the sizes given with --set"  # what to change when it does not fit

    @classmethod
    def least_memory(cls, config: Any, trials: int, obs_dim: int, n_actions: int) -> int:
        """Bytes the learner's arrays take at the least, known before any is made: settings
        that would not fit are refused before allocation (`capa.rl.learners.check_memory`)."""
        return 0


def mlp_bytes(sizes: Sequence[int], trials: int, copies: int) -> int:
    """float32 weights and biases of `trials` stacked MLPs with these layer sizes, `copies`
    times over (the parameters, their gradients, Adam's two moments, a target network...)."""
    params = sum((a + 1) * b for a, b in zip(sizes[:-1], sizes[1:]))
    return 4 * params * trials * copies


def step(
    learner: Learner, env: VectorEnv, obs: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One lock-step of all trials: act, step the vector env, give the learner the transitions
    (with an ended epoch's last observation, not the next epoch's first). Returns the next
    observations, rewards, terminated, truncated and done; `end_epoch` is the caller's."""
    actions = learner.act(obs)
    next_obs, rewards, terminated, truncated, info = env.step(actions)
    done = terminated | truncated
    final = np.where(done[:, None], info["final_obs"], next_obs) if done.any() else next_obs
    learner.observe(obs, actions, rewards, final, terminated, truncated)
    return next_obs, rewards, terminated, truncated, done


# Every numeric learner setting (rates, discounts, sizes, counts) is >= 0; none needs more.
MAX_SETTING = 1e9


def apply_overrides(config: C, overrides: dict[str, str]) -> C:
    """`--set lr=0.01 hidden=128`: each key a field of the learner's config, values parsed by
    type; numbers must be finite and within [0, MAX_SETTING] (the config checks finer ranges)."""
    fields = {f.name: f for f in dataclasses.fields(config)}
    values: dict[str, Any] = {}
    for key, raw in overrides.items():
        if key not in fields:
            raise InputError(
                f"--set {key}: not a setting of {type(config).__name__}; choose from {', '.join(sorted(fields))}"
            )
        current = getattr(config, key)
        try:
            if isinstance(current, bool):
                if raw.lower() not in ("true", "false", "1", "0", "yes", "no"):
                    raise ValueError(raw)
                values[key] = raw.lower() in ("true", "1", "yes")
            elif isinstance(current, int):
                values[key] = int(raw)
                if not 0 <= values[key] <= MAX_SETTING:
                    raise InputError(f"--set {key}={raw}: a whole number from 0 to {MAX_SETTING:g}")
            elif isinstance(current, float):
                values[key] = float(raw)
                if not (math.isfinite(values[key]) and 0.0 <= values[key] <= MAX_SETTING):
                    raise InputError(f"--set {key}={raw}: a finite number from 0 to {MAX_SETTING:g}")
            else:
                values[key] = type(current)(raw)
        except ValueError:
            raise InputError(f"--set {key}={raw}: expected a {type(current).__name__}") from None
    return dataclasses.replace(config, **values)


def decay(value: np.ndarray, factor: float, floor: float, done: np.ndarray) -> np.ndarray:
    """value *= factor (not below floor) for the trials whose epoch ended."""
    return np.where(done, np.maximum(value * factor, floor), value)


DECAY_EVERY = ("epoch", "step")


def check_decay_every(value: str) -> None:
    if value not in DECAY_EVERY:
        raise InputError(f"--set decay_every={value}: choose {' or '.join(DECAY_EVERY)}")


def seeds_for(seed: int, trials: int) -> list[int]:
    """Independent, reproducible seeds for each trial of a run."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(trials)]
