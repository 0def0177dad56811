"""The learners of the ABA experiment, by name, each with its config (seed 001, Table 1)."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, cast

from capa.core.errors import InputError
from capa.core.limits import available_memory
from capa.core.registry import Registry
from capa.rl.learners.ac import ACConfig, ACLearner
from capa.rl.learners.adaptive import AdaptiveConfig, AdaptiveLearner
from capa.rl.learners.base import Learner, LearnerDefaults, apply_overrides
from capa.rl.learners.ddqn import DDQNConfig, DDQNLearner
from capa.rl.learners.ona import ONAConfig, ONALearner
from capa.rl.learners.pg import PGConfig, PGLearner
from capa.rl.learners.ppo import PPOConfig, PPOLearner
from capa.rl.learners.q import QConfig, QLearner
from capa.rl.learners.streams import trial_seeds

if TYPE_CHECKING:
    from capa.rl.learners.base import LearnerConfig

LEARNERS: Registry[tuple[type, type[LearnerDefaults]]] = Registry(
    "learner",
    {
        "q": (QConfig, QLearner),
        "pg": (PGConfig, PGLearner),
        "ddqn": (DDQNConfig, DDQNLearner),
        "ac": (ACConfig, ACLearner),
        "ppo": (PPOConfig, PPOLearner),
        "ona": (ONAConfig, ONALearner),
        "capa": (AdaptiveConfig, AdaptiveLearner),  # novelty-aware: detects, reloads, remaps
    },
    aliases={"dqn": "ddqn"},
)


def canonical(name: str) -> str:
    return LEARNERS.canonical(name)


def make_config(name: str, overrides: dict[str, str]) -> LearnerConfig:
    config_cls, _ = LEARNERS[canonical(name)]
    return apply_overrides(config_cls(), overrides)


def learner_class(name: str) -> type[LearnerDefaults]:
    return LEARNERS[canonical(name)][1]


def check_memory(name: str, config: LearnerConfig, trials: int, obs_dim: int, n_actions: int) -> None:
    """Refuse settings whose arrays alone would not fit in this machine's free memory, before
    any is made (a MemoryError, or the kernel's OOM killer, halfway into a run says less)."""
    cls = learner_class(name)
    need = cls.least_memory(config, trials, obs_dim, n_actions)
    have = available_memory()
    if have is not None and need > have:
        raise InputError(
            f"{canonical(name)} with these settings and {trials} trial(s) needs at least "
            f"{_size(need)} of memory; this machine has {_size(have)} free "
            f"({cls.memory_hint})"
        )


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024:
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} PiB"


def make_learner(
    name: str, config: LearnerConfig, trials: int, obs_dim: int, n_actions: int, seed: int, first: int = 0
) -> Learner:
    """`trials` trials of a run with seed `seed`, the first of them the run's trial `first`:
    each trial's random streams come from (seed, its index in the run) alone (`streams`)."""
    check_memory(name, config, trials, obs_dim, n_actions)
    make = cast(Callable[..., Learner], learner_class(name))  # each learner takes these five
    return make(config, trials, obs_dim, n_actions, trial_seeds(seed, range(first, first + trials)))
