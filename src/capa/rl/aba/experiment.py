"""The ABA experiment of seed 001: train in A1, forces inverted in B, restored in A2.

Conditions: `simple` switches phase when a trial meets the success rule (mean steps >= 195
over its last 100 epochs of the phase); `invsig` does the same with a fifth observation
telling the phase (0 in A, 1 in B); `fixedepoch` switches after a fixed number of epochs
(A1 and A2 `a_epochs`, B `b_epochs`) and records when, if ever, the rule was met. Every phase
has a cap (`max_epochs`) after which it counts as not reached and the next phase starts.
All trials run together in one vectorised environment; each keeps its own phase.

What B changes is `change` (the seed's `invert` by default; `capa.rl.envs.changes` lists the
others); `noise` adds Gaussian sensor noise of that standard deviation to every observation in
the phases `noise_phases` names (all three by default). Each trial records the step on which
each of its phases began, and a learner that
reports events (the `capa` learner's alarms and decisions) has them stored with the trial, so
the report can measure detection delays.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch

from capa.core.errors import InputError
from capa.core.limits import MAX_NOISE, SEED_MAX
from capa.rl.aba.report import PHASES
from capa.rl.envs import CartPoleABAVector
from capa.rl.envs.changes import DRIFT_STEPS, Changes
from capa.rl.learners import canonical, check_memory, learner_class, make_learner
from capa.rl.learners.base import Learner, seeds_for, step
from capa.rl.nn.threads import torch_threads

if TYPE_CHECKING:
    from capa.rl.learners.base import LearnerConfig

CONDITIONS = ("simple", "invsig", "fixedepoch")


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
    change: str = "invert"  # what phase B changes (capa.rl.envs.changes; several joined by "+")
    change_steps: int = DRIFT_STEPS  # steps of B over which a ramp (drift=K, ...) reaches its value
    noise: float = 0.0  # sensor noise: standard deviation added to each observed value ...
    noise_phases: str = "A1,B,A2"  # ... in these phases (the seed's abstract: B only)

    def __post_init__(self) -> None:
        object.__setattr__(self, "change", str(Changes.parse(self.change, self.change_steps)))
        object.__setattr__(self, "noise_phases", _phases(self.noise_phases))
        if not 0.0 <= self.noise <= MAX_NOISE:
            raise InputError(f"--noise {self.noise}: a standard deviation from 0 to {MAX_NOISE:g}")
        if self.condition not in CONDITIONS:
            raise InputError(f"unknown condition {self.condition!r}; choose from {', '.join(CONDITIONS)}")
        if self.trials < 1:
            raise InputError("--trials must be at least 1")
        if not 0 <= self.seed <= SEED_MAX:
            raise InputError(f"--seed {self.seed}: from 0 to {SEED_MAX}")
        if min(self.max_epochs, self.a_epochs, self.b_epochs, self.success_window) < 1:
            raise InputError("epoch counts must be positive")
        if not (math.isfinite(self.success_steps) and 0 < self.success_steps <= 200):
            raise InputError(f"success steps {self.success_steps}: above 0 and at most an epoch's 200")
        if self.condition != "fixedepoch" and self.max_epochs < self.success_window:
            raise InputError(
                f"--max-epochs {self.max_epochs} is below the {self.success_window}-epoch success "
                "window: no trial could meet the rule (lower --success-window for a quick run)"
            )


def _phases(text: str) -> str:
    names = [p.strip().upper() for p in str(text).split(",") if p.strip()]
    unknown = [p for p in names if p not in PHASES]
    if unknown or not names:
        raise InputError(f"--noise-phases {text!r}: phases from {', '.join(PHASES)}, comma-separated (e.g. B)")
    return ",".join(p for p in PHASES if p in names)


def noisy_phases(config: ABAConfig) -> np.ndarray:
    """Per phase index (A1, B, A2, finished): does it read with sensor noise."""
    return np.array([p in config.noise_phases.split(",") for p in PHASES] + [False])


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
        return {
            "learner": self.learner,
            "config": asdict(self.config),
            "learner_config": self.learner_config,
            "seconds": self.seconds,
            "steps": self.steps,
            "trials": [asdict(t) for t in self.trials],
        }


def met(steps: list[int], config: ABAConfig) -> bool:
    window = config.success_window
    return len(steps) >= window and float(np.mean(steps[-window:])) >= config.success_steps


# What a checkpoint's layout is: raised whenever a learner's or the harness's state changes
# shape (2: the numpy actor-critic, DDQN's live trials; 3: output layers stored (T, out, in),
# DDQN's replay in one tensor; 4: one random stream per trial; 5: data, not a pickle -
# `capa.rl.aba.checkpoint`; 6: the capa learner keeps its context from before noise rose;
# 7: its planner and made contexts; 8: the planner's balance points), so that a run
# interrupted under an older capa is refused with one clear error instead of failing mid-run.
CHECKPOINT_FORMAT = 8


@dataclass
class ABAState:
    """Everything a run needs to go on: written whole into its checkpoint (`capa.rl.aba.checkpoint`),
    so a resumed run continues from exactly here (the learners' and env's random generators
    included)."""

    learner_name: str
    config: ABAConfig
    learner_config: dict
    env: CartPoleABAVector
    learner: Learner
    obs: np.ndarray
    logs: list[TrialLog]
    phase: np.ndarray  # per trial: 0 A1, 1 B, 2 A2, 3 finished
    ep_steps: np.ndarray
    ep_return: np.ndarray
    total_steps: int = 0  # steps of unfinished trials only
    finished_epochs: int = 0
    clock: int = 0  # lock-steps since the start (every trial's step counter)
    seconds: float = 0.0  # working time, summed over the sessions of a resumed run
    torch_rng: torch.Tensor | None = None
    events_seen: int = 0  # learner events already moved into the logs
    checkpoint_format: int = CHECKPOINT_FORMAT

    @property
    def done(self) -> bool:
        return bool((self.phase >= 3).all())

    def most_epochs(self) -> int:
        return most_epochs(self.config, len(self.logs))

    def at_most_now(self) -> int:
        """The epochs done plus the most the trials can still run: it shrinks each time a trial
        meets the rule before a phase's cap, so progress moves steadily to its end instead of
        jumping there from halfway (most trials never run a phase to its cap)."""
        c = self.config
        caps = (c.a_epochs, c.b_epochs, c.a_epochs) if c.condition == "fixedepoch" else (c.max_epochs,) * 3
        left = 0
        for log, phase in zip(self.logs, self.phase.tolist()):
            if phase < 3:
                left += caps[phase] - len(log.steps[phase]) + sum(caps[phase + 1 :])
        return self.finished_epochs + left


def most_epochs(config: ABAConfig, trials: int) -> int:
    """The epochs `trials` trials run at most: every phase to its cap (or fixed length)."""
    c = config
    return trials * (2 * c.a_epochs + c.b_epochs if c.condition == "fixedepoch" else 3 * c.max_epochs)


def start(
    learner_name: str, learner_config: LearnerConfig, config: ABAConfig, first: int = 0, count: int | None = None
) -> ABAState:
    """A run's trials [first, first + count) (all of them by default), ready to `advance`.

    Each trial's environment and learner streams have the seeds they have in the whole run
    (`learners.streams`): a trial's results do not depend on which trials run beside it, on
    how many, or on how the run is split into parts."""
    name = canonical(learner_name)
    count = config.trials - first if count is None else count
    if not (0 <= first and 1 <= count and first + count <= config.trials):
        raise InputError(f"trials {first} to {first + count - 1} are not in a run of {config.trials}")
    seeds = seeds_for(config.seed, config.trials)
    torch.manual_seed(config.seed)  # nothing should draw from torch's global generator; if it did, the same
    env = CartPoleABAVector(
        count,
        change=config.change,
        change_steps=config.change_steps,
        phase_signal=config.condition == "invsig",
        obs_noise=config.noise,
        zero_action=learner_class(name).zero_action,
    )
    env.set_noisy(noisy_phases(config)[0])
    obs, _ = env.reset(seed=seeds[first : first + count])
    learner = make_learner(
        name,
        learner_config,
        count,
        env.single_observation_space.shape[0],
        int(env.single_action_space.n),
        config.seed,
        first,
    )
    return ABAState(
        name,
        config,
        asdict(learner_config),
        env,
        learner,
        obs,
        [TrialLog() for _ in range(count)],
        np.zeros(count, dtype=np.int64),
        np.zeros(count, dtype=np.int64),
        np.zeros(count),
    )


def check_fits(name: str, learner_config: LearnerConfig, config: ABAConfig, trials: int | None = None) -> None:
    """`make_learner`'s memory check, asked before a run is dispatched (to workers, or a cluster)."""
    obs_dim = 5 if config.condition == "invsig" else 4
    n_actions = 3 if learner_class(name).zero_action else 2
    check_memory(name, learner_config, config.trials if trials is None else trials, obs_dim, n_actions)


def advance(
    state: ABAState,
    progress: Callable[[int, int], None] = lambda done_epochs, total: None,
    checkpoint: Callable[[ABAState], None] | None = None,
    every_seconds: float = 60.0,
    should_stop: Callable[[], bool] = lambda: False,
) -> None:
    """Step every unfinished trial until all have done A2, or until `should_stop()`.

    `checkpoint(state)` is called between two lock-steps, never inside one, so what it saves is
    whole: when at least `every_seconds` have passed since the last call and some epoch has
    ended since, and once more when `should_stop()` ends the loop early."""
    with torch_threads():  # capa.rl.nn.threads: why one, whoever calls (the CLI, a worker, a script)
        _advance(state, progress, checkpoint, every_seconds, should_stop)


def _advance(
    state: ABAState,
    progress: Callable[[int, int], None],
    checkpoint: Callable[[ABAState], None] | None,
    every_seconds: float,
    should_stop: Callable[[], bool],
) -> None:
    config, learner, env = state.config, state.learner, state.env
    if state.torch_rng is not None:
        torch.set_rng_state(state.torch_rng)
    began = last_save = time.perf_counter()
    saved_epochs = state.finished_epochs
    try:
        while not state.done:
            next_obs, rewards, terminated, truncated, done = step(learner, env, state.obs)
            running = state.phase < 3
            state.total_steps += int(running.sum())
            state.clock += 1
            state.ep_steps += 1
            state.ep_return += rewards
            if done.any():
                active = done & running
                learner.end_epoch(active)
                for t in np.flatnonzero(active):
                    state.finished_epochs += 1
                    if _record(
                        state.logs[t], int(state.phase[t]), int(state.ep_steps[t]), float(state.ep_return[t]), config
                    ):
                        state.phase[t] += 1
                        if state.phase[t] < 3:
                            state.logs[t].start_step[state.phase[t]] = state.clock
                        else:
                            learner.retire(np.array([t]))
                env.set_noisy(noisy_phases(config)[state.phase])
                env.set_changed(state.phase == 1, next_obs)  # a new epoch's first reading is of its phase
                state.ep_steps[done] = 0
                state.ep_return[done] = 0.0
                progress(state.finished_epochs, state.at_most_now())
            state.obs = next_obs
            now = time.perf_counter()
            stopping = should_stop()
            if (
                checkpoint is not None
                and not state.done
                and (stopping or (state.finished_epochs > saved_epochs and now - last_save >= every_seconds))
            ):
                _sync(state, now - began)
                began = now
                checkpoint(state)
                last_save, saved_epochs = time.perf_counter(), state.finished_epochs
            if stopping:
                return
    finally:
        _sync(state, time.perf_counter() - began)


def _sync(state: ABAState, seconds: float) -> None:
    """Bring the parts kept outside the loop (time, torch's generator, events) into the state."""
    state.seconds += seconds
    state.torch_rng = torch.get_rng_state()
    events = state.learner.events
    for event in events[state.events_seen :]:
        state.logs[event["trial"]].events.append({k: v for k, v in event.items() if k != "trial"})
    state.events_seen = len(events)


def close(state: ABAState) -> None:
    state.learner.close()  # ONA holds processes


def result(state: ABAState) -> ABAResult:
    return ABAResult(
        state.learner_name,
        state.config,
        state.learner_config,
        state.logs,
        state.seconds,
        state.total_steps,
        reports_events=state.learner.reports_events,
    )


def run(
    learner_name: str,
    learner_config: LearnerConfig,
    config: ABAConfig,
    progress: Callable[[int, int], None] = lambda done_epochs, total: None,
) -> ABAResult:
    """Run every trial through A1, B and A2 in one go; `progress(epochs finished, epochs at most)`."""
    state = start(learner_name, learner_config, config)
    try:
        advance(state, progress)
    finally:
        close(state)
    return result(state)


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
