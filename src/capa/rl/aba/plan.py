"""What `capa abatest` will run, decided before anything runs: one run per (learner, condition),
each learner's settings (a preset under `--set`, ONA's binary), every one checked - bad
settings and runs that cannot fit in memory are refused here, before any training starts."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from capa.core.errors import InputError

if TYPE_CHECKING:
    from capa.kb.base import KnowledgeBase
    from capa.rl.aba.experiment import ABAConfig


@dataclass(frozen=True)
class Plan:
    jobs: list[tuple[str, ABAConfig]]  # (learner, the run's settings), learners within conditions
    settings: dict[str, dict[str, str]]  # per learner: its --set values
    notes: list[str] = field(default_factory=list)  # what the user should be told before it runs

    def with_settings(self) -> list[tuple[str, dict[str, str], ABAConfig]]:
        return [(name, self.settings[name], config) for name, config in self.jobs]


def plan(
    kb: KnowledgeBase,
    *,
    learners: str,
    conditions: str,
    config: dict[str, Any],
    overrides: dict[str, str],
    preset: str | None = None,
    ona_bin: str | None = None,
    part_trials: int = 0,
) -> Plan:
    """`learners` and `conditions` comma-separated; `config`: the ABAConfig fields but the condition."""
    from capa.rl.aba import experiment as aba  # torch, gymnasium and numba load only when an experiment runs
    from capa.rl.learners import canonical, make_config

    chosen = [c.strip().lower() for c in conditions.split(",") if c.strip()]
    if not chosen:
        raise InputError("--condition needs at least one condition")
    configs = [aba.ABAConfig(condition=c, **config) for c in chosen]
    if part_trials > configs[0].trials:
        raise InputError(f"--part-trials {part_trials} is more than the run's {configs[0].trials} trials")
    names = [canonical(n.strip()) for n in learners.split(",") if n.strip()]
    if not names:
        raise InputError("--learner needs at least one learner")
    settings = {name: dict(overrides) for name in names}
    notes = []
    if preset is not None:
        from capa.rl.named_presets import covering

        given, without = covering(kb, preset, names)
        settings = {name: {**given.get(name, {}), **overrides} for name in names}
        if without:
            notes.append(
                f"preset {preset!r} has no settings for {', '.join(without)}; "
                f"{'it runs' if len(without) == 1 else 'they run'} with the defaults"
            )
    if "ona" in names:
        from capa.rl.learners.ona import binary_from

        settings["ona"]["binary"] = binary_from(ona_bin)
    for name in names:
        learner_config = make_config(name, settings[name])  # bad overrides fail before any training
        for run_config in configs:  # and settings that cannot fit in memory, before any is dispatched
            aba.check_fits(name, learner_config, run_config, min(part_trials or run_config.trials, run_config.trials))
    return Plan([(name, c) for c in configs for name in names], settings, notes)
