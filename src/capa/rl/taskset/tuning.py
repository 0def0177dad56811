"""`capa kb policy tune`: Optuna searches the task-set PPO's settings, as seed 000 did.

The policy learns from the KB's labelled observations; every fifth is held out, and the
objective is the share of held-out observations the trained policy answers with the right
response set (greedily). Every `every` episodes the mean share of right sets over the last
`every` training episodes goes to Optuna's median pruner. The study is stored beside the KB
(as `capa tune`'s), and the best settings become a preset for `kb build --policy-preset`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from capa.core.errors import InputError
from capa.kb.base import KnowledgeBase
from capa.rl import named_presets as presets
from capa.rl import spaces
from capa.rl.aba.tune import counter, open_study, optuna_module, show
from capa.rl.learners.base import apply_overrides
from capa.rl.taskset import policy as taskset
from capa.rl.taskset.env import HRITaskSelect
from capa.rl.taskset.training import greedy_accuracy, training_set

if TYPE_CHECKING:
    from optuna.trial import Trial

HELD_OUT_EVERY = 5  # every fifth labelled observation is kept for judging a setting
MIN_OBSERVATIONS = 10


@dataclass(frozen=True)
class PolicyTuneSpec:
    study: str = "taskset"
    settings: int = 20
    episodes: int = 200  # PPO episodes per setting
    seed: int = 0
    every: int = 10
    ranges: dict[str, str] = field(default_factory=dict)


def tune_policy(
    kb: KnowledgeBase, spec: PolicyTuneSpec, progress: Callable[[int, int], None] = lambda done, total: None
) -> dict:
    optuna = optuna_module()
    presets.check_name(spec.study)
    params = spaces.space("taskset", ranges=spec.ranges)
    base = taskset.TaskSetConfig(episodes=spec.episodes, seed=spec.seed)
    _, _, obs, targets, mask = training_set(kb, base)
    if len(obs) < MIN_OBSERVATIONS:
        raise InputError(
            f"tuning the task-set policy needs at least {MIN_OBSERVATIONS} labelled observations "
            f"(one in {HELD_OUT_EVERY} is held out to judge each setting); the KB has {len(obs)}"
        )
    held = np.arange(len(obs)) % HELD_OUT_EVERY == HELD_OUT_EVERY - 1
    identity = {
        "learner": "taskset",
        "episodes": spec.episodes,
        "seed": spec.seed,
        "every": spec.every,
        "space": {p.name: p.describe() for p in params},
        "kb_revision": kb.revision(),
        "observations": int(len(obs)),
    }
    study = open_study(kb, spec.study, spec.seed, spec.every, identity, trials=1, max_epochs=spec.episodes)

    def objective(trial: Trial) -> float:
        config = apply_overrides(base, spaces.suggest_all(params, trial))
        env = HRITaskSelect(obs[~held], targets[~held], mask, episode_length=config.episode_length)
        shares: list[float] = []

        def on_episode(point: dict) -> None:
            shares.append(point["accuracy"])
            if len(shares) % spec.every == 0:
                trial.report(float(np.mean(shares[-spec.every :])), len(shares))
                if trial.should_prune():
                    raise optuna.TrialPruned()

        policy, _, _ = taskset.train(env, config, on_episode=on_episode)
        right = greedy_accuracy(policy, obs[held], targets[held], mask)
        trial.set_user_attr("reached", int(round(right * held.sum())))
        return right

    study.optimize(objective, n_trials=spec.settings, callbacks=[counter(progress, spec.settings)])
    summary = show(kb, spec.study)
    best = summary["best"]
    if best is not None:
        presets.save(
            kb,
            spec.study,
            "taskset",
            best["params"],
            f"capa kb policy tune study {spec.study}, setting {best['number']}: "
            f"{best['value']:.3f} of held-out observations answered right",
        )
        summary["preset"] = spec.study
    return summary
