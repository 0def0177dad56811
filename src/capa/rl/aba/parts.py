"""Pieces of ABA work that can run anywhere: no database, plain data in and out.

`run_part` computes trials [first, first + count) of a run and returns their logs; `evaluate_a1`
runs A1 alone for `capa tune`. Both report as they go through a callback that may ask them to
stop, so the local executor and Ray workers (`capa.rl.aba.executors`) call the same code.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from capa.rl.aba import experiment as aba
from capa.rl.learners import canonical, make_config

# report(epochs done, epochs at most, value or None) -> True to stop
Report = Callable[[int, int, "float | None"], bool]


def _never(done: int, most: int, value: float | None) -> bool:
    return False


@dataclass(frozen=True)
class Part:
    """Trials [first, first + count) of a run of `learner` with `settings` (as `--set` takes them)."""

    learner: str
    settings: dict[str, str]
    config: aba.ABAConfig
    first: int = 0
    count: int = 0  # 0: all of the run's trials

    @property
    def trials(self) -> int:
        return self.count or self.config.trials - self.first


@dataclass
class PartResult:
    first: int
    logs: list[dict]  # asdict(TrialLog), trials first ... first + count - 1
    seconds: float
    steps: int
    worker: str = field(default_factory=lambda: f"{socket.gethostname()}:{os.getpid()}")
    learner_config: dict = field(default_factory=dict)
    reports_events: bool = False


def run_part(part: Part, report: Report = _never) -> PartResult:
    """Compute the part to its end (every trial through A2)."""
    state = aba.start(
        canonical(part.learner), make_config(part.learner, part.settings), part.config, part.first, part.trials
    )

    def progress(done: int, most: int) -> None:
        report(done, most, None)  # a part is computed whole: its answer is not asked

    try:
        aba.advance(state, progress)
    finally:
        aba.close(state)
    return PartResult(
        part.first,
        [asdict(t) for t in state.logs],
        state.seconds,
        state.total_steps,
        learner_config=state.learner_config,
        reports_events=state.learner.reports_events,
    )


@dataclass(frozen=True)
class A1Outcome:
    trials: int
    reached: int  # trials that met the success rule in A1
    median_epochs: float  # over all trials; one that never met the rule counts as cap + 1
    cap: int
    curve: list[tuple[int, float]]  # (epochs, mean of the trials' rolling means)
    stopped: bool  # asked to stop (pruned) before every trial was done
    seconds: float

    @property
    def value(self) -> float:
        """What `capa tune` maximises: trials meeting the rule first, fewer epochs to it second,
        and - where fewer than half met it - a higher final rolling mean third. The fraction
        stays below 1, so one more trial meeting the rule always counts for more."""
        final = self.curve[-1][1] if self.curve else 0.0
        return self.reached + (self.cap + 1 - self.median_epochs + final / 400) / (self.cap + 2)


def evaluate_a1(
    learner: str, settings: dict[str, str], config: aba.ABAConfig, every: int = 25, report: Report = _never
) -> A1Outcome:
    """Run A1 alone (`config.trials` trials, to the rule or `config.max_epochs`). Every `every`
    epochs of the slowest trial still in A1, `report(epochs, cap, rolling mean)` is called: the
    mean over trials of the mean steps of each one's last `success_window` A1 epochs."""
    state = aba.start(canonical(learner), make_config(learner, settings), config)
    began = time.perf_counter()
    curve: list[tuple[int, float]] = []
    stop = False
    window = config.success_window

    def rolling() -> float:
        return float(np.mean([np.mean(log.steps[0][-window:]) if log.steps[0] else 0.0 for log in state.logs]))

    def progress(done: int, most: int) -> None:
        nonlocal stop
        in_a1 = [len(log.steps[0]) for log, p in zip(state.logs, state.phase) if p == 0]
        epochs = min(in_a1) if in_a1 else config.max_epochs
        while not stop and (len(curve) + 1) * every <= epochs:
            point = ((len(curve) + 1) * every, rolling())
            curve.append(point)
            stop = report(point[0], config.max_epochs, point[1])

    try:
        aba.advance(state, progress, should_stop=lambda: stop or bool((state.phase >= 1).all()))
    finally:
        aba.close(state)
    success = [log.success[0] for log in state.logs]
    reached = sum(s is not None for s in success)
    median = float(np.median([s if s is not None else config.max_epochs + 1 for s in success]))
    return A1Outcome(
        config.trials,
        reached,
        median,
        config.max_epochs,
        curve,
        stop and reached < config.trials,
        time.perf_counter() - began,
    )
