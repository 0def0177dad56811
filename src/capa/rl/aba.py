"""The ABA experiment of seed 001: train in A1, forces inverted in B, restored in A2.

Conditions: `simple` switches phase when a trial meets the success rule (mean steps >= 195
over its last 100 epochs of the phase); `invsig` does the same with a fifth observation
telling the phase (0 in A, 1 in B); `fixedepoch` switches after a fixed number of epochs
(A1 and A2 `a_epochs`, B `b_epochs`) and records when, if ever, the rule was met. Every phase
has a cap (`max_epochs`) after which it counts as not reached and the next phase starts.
All trials run together in one vectorised environment; each keeps its own phase.

What B changes is `change` (the seed's `invert` by default; `capa.rl.envs.changes` lists the
others); `noise` adds Gaussian sensor noise of that standard deviation to every observation in
every phase. Each trial records the step on which each of its phases began, and a learner that
reports events (the `capa` learner's alarms and decisions) has them stored with the trial, so
the report can measure detection delays.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from capa.errors import InputError
from capa.rl.envs import CartPoleABAVector
from capa.rl.envs.changes import Change
from capa.rl.learners import canonical, make_learner
from capa.rl.learners.base import seeds_for, step

CONDITIONS = ("simple", "invsig", "fixedepoch")
PHASES = ("A1", "B", "A2")


@dataclass(frozen=True)
class ABAConfig:
    condition: str = "simple"
    trials: int = 30
    seed: int = 0
    max_epochs: int = 1000  # per phase; beyond it the phase is recorded as not reached
    a_epochs: int = 250  # fixedepoch: length of A1 and A2
    b_epochs: int = 250  # fixedepoch: length of B (the seed tries 250, 500, 750, 1000)
    success_steps: float = 195.0  # the success rule: mean steps per epoch ...
    success_window: int = 100  # ... over this many consecutive epochs
    change: str = "invert"  # what phase B changes (capa.rl.envs.changes)
    noise: float = 0.0  # sensor noise: standard deviation added to each observed value, all phases

    def __post_init__(self) -> None:
        object.__setattr__(self, "change", str(Change.parse(self.change)))
        if not 0.0 <= self.noise < float("inf"):
            raise InputError(f"--noise {self.noise}: must be a standard deviation >= 0")
        if self.condition not in CONDITIONS:
            raise InputError(f"unknown condition {self.condition!r}; choose from {', '.join(CONDITIONS)}")
        if self.trials < 1:
            raise InputError("--trials must be at least 1")
        if min(self.max_epochs, self.a_epochs, self.b_epochs, self.success_window) < 1:
            raise InputError("epoch counts must be positive")


@dataclass
class TrialLog:
    steps: list[list[int]] = field(default_factory=lambda: [[], [], []])  # per phase, per epoch
    returns: list[list[float]] = field(default_factory=lambda: [[], [], []])
    success: list[int | None] = field(default_factory=lambda: [None, None, None])  # epochs to success
    start_step: list[int | None] = field(default_factory=lambda: [0, None, None])  # steps before each phase
    events: list[dict] = field(default_factory=list)  # the learner's, if it reports any


@dataclass
class ABAResult:
    learner: str
    config: ABAConfig
    learner_config: dict
    trials: list[TrialLog]
    seconds: float
    steps: int  # environment steps, all trials together
    reports_events: bool = False  # the learner reports alarms and decisions

    def as_dict(self) -> dict:
        return {"learner": self.learner, "config": asdict(self.config), "learner_config": self.learner_config,
                "seconds": self.seconds, "steps": self.steps,
                "trials": [asdict(t) for t in self.trials]}


def met(steps: list[int], config: ABAConfig) -> bool:
    window = config.success_window
    return len(steps) >= window and float(np.mean(steps[-window:])) >= config.success_steps


def run(learner_name: str, learner_config, config: ABAConfig,
        progress: Callable[[int, int], None] = lambda done_epochs, total: None) -> ABAResult:
    """Run every trial through A1, B and A2; `progress(epochs finished, epochs at most)`."""
    name = canonical(learner_name)
    seeds = seeds_for(config.seed, config.trials + 1)
    torch.manual_seed(seeds[-1])
    env = CartPoleABAVector(config.trials, change=config.change, phase_signal=config.condition == "invsig",
                            obs_noise=config.noise, zero_action=name == "ona")
    obs, _ = env.reset(seed=seeds[: config.trials])
    learner = make_learner(name, learner_config, config.trials, env.single_observation_space.shape[0],
                           env.single_action_space.n, seeds[-1])
    logs = [TrialLog() for _ in range(config.trials)]
    phase = np.zeros(config.trials, dtype=np.int64)
    ep_steps = np.zeros(config.trials, dtype=np.int64)
    ep_return = np.zeros(config.trials)
    total_steps, finished_epochs, clock = 0, 0, 0
    most = config.trials * (2 * config.a_epochs + config.b_epochs if config.condition == "fixedepoch"
                            else 3 * config.max_epochs)
    start = time.perf_counter()
    try:
        while (phase < 3).any():
            next_obs, rewards, terminated, truncated, done = step(learner, env, obs)
            total_steps += config.trials
            clock += 1
            ep_steps += 1
            ep_return += rewards
            if done.any():
                active = done & (phase < 3)
                learner.end_epoch(active)
                for t in np.flatnonzero(active):
                    finished_epochs += 1
                    if _record(logs[t], int(phase[t]), int(ep_steps[t]), float(ep_return[t]), config):
                        phase[t] += 1
                        if phase[t] < 3:
                            logs[t].start_step[phase[t]] = clock
                env.set_changed(phase == 1, next_obs)  # a new epoch's first reading is of its phase
                ep_steps[done] = 0
                ep_return[done] = 0.0
                progress(finished_epochs, most)
            obs = next_obs
    finally:
        close = getattr(learner, "close", None)  # ONA holds processes
        if close:
            close()
    for event in getattr(learner, "events", ()):
        logs[event["trial"]].events.append({k: v for k, v in event.items() if k != "trial"})
    return ABAResult(name, config, asdict(learner_config), logs, time.perf_counter() - start, total_steps,
                     reports_events=hasattr(learner, "events"))


def _record(log: TrialLog, phase: int, steps: int, ret: float, config: ABAConfig) -> bool:
    """Log one finished epoch; True when the trial moves on to its next phase."""
    log.steps[phase].append(steps)
    log.returns[phase].append(ret)
    n = len(log.steps[phase])
    if log.success[phase] is None and met(log.steps[phase], config):
        log.success[phase] = n
    if config.condition == "fixedepoch":
        return n >= (config.b_epochs if phase == 1 else config.a_epochs)
    return log.success[phase] is not None or n >= config.max_epochs
