"""The learners of the ABA experiment, by name, each with its config (seed 001, Table 1)."""

from __future__ import annotations

from collections.abc import Callable
from typing import cast

from capa.registry import Registry
from capa.rl.learners.ac import ACConfig, ACLearner
from capa.rl.learners.adaptive import AdaptiveConfig, AdaptiveLearner
from capa.rl.learners.base import Learner, LearnerDefaults, apply_overrides
from capa.rl.learners.ddqn import DDQNConfig, DDQNLearner
from capa.rl.learners.ona import ONAConfig, ONALearner
from capa.rl.learners.pg import PGConfig, PGLearner
from capa.rl.learners.ppo import PPOConfig, PPOLearner
from capa.rl.learners.q import QConfig, QLearner
from capa.rl.learners.streams import trial_seeds

LEARNERS: Registry[tuple[type, type[LearnerDefaults]]] = Registry("learner", {
    "q": (QConfig, QLearner),
    "pg": (PGConfig, PGLearner),
    "ddqn": (DDQNConfig, DDQNLearner),
    "ac": (ACConfig, ACLearner),
    "ppo": (PPOConfig, PPOLearner),
    "ona": (ONAConfig, ONALearner),
    "capa": (AdaptiveConfig, AdaptiveLearner),  # novelty-aware: detects, reloads, remaps
}, aliases={"dqn": "ddqn"})
def canonical(name: str) -> str:
    return LEARNERS.canonical(name)


def make_config(name: str, overrides: dict[str, str]):
    config_cls, _ = LEARNERS[canonical(name)]
    return apply_overrides(config_cls(), overrides)


def learner_class(name: str) -> type[LearnerDefaults]:
    return LEARNERS[canonical(name)][1]


def make_learner(name: str, config, trials: int, obs_dim: int, n_actions: int, seed: int, first: int = 0) -> Learner:
    """`trials` trials of a run with seed `seed`, the first of them the run's trial `first`:
    each trial's random streams come from (seed, its index in the run) alone (`streams`)."""
    make = cast(Callable[..., Learner], learner_class(name))  # each learner takes these five
    return make(config, trials, obs_dim, n_actions, trial_seeds(seed, range(first, first + trials)))
