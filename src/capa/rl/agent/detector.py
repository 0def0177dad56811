"""Novelty from prediction error, with a threshold calibrated on the agent's own experience.

Each step gives a scalar surprise: the squared prediction error of each state variable divided
by that variable's error variance in the known context, summed (a chi-square-like score with
one degree of freedom per variable when the model is right). The detector keeps a moving mean
of the surprise over `window` steps. During calibration it records the largest moving mean it
sees; afterwards the threshold is that maximum times `margin`. Noise the agent has lived with
raises no alarm because it is inside the calibration; a change in the dynamics that moves the
prediction error beyond anything seen does, as soon as the window fills with it.

An alarm the learner dismisses (`dismiss`: what it had still explains the probe once it learns
from it) raises the threshold to the probe's surprise, but never beyond `raise_cap` times the
calibrated one, and feeds a one-sided CUSUM (Page 1954) of the dismissed probes' log surprise
over the calibrated threshold: alarms that keep coming, each a little worse, are a change that
comes on slowly (a ramp), and once their sum passes `cusum_h` the change is declared.

Noise that appears (`raise_noise`: a probe explained by noisier readings, `agent.noise`)
widens the variances of the readings it reached; once their errors have fallen RISE-fold
below the widened variances for two windows running, `update` reports the noise gone
(`fell`), and `lower_noise` goes back to the quiet variances.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from capa.rl.agent.noise import RISE


@dataclass(frozen=True)
class DetectorConfig:
    window: int = 10  # steps in the moving mean of the surprise
    calibration: int = 2_000  # steps of known operation the threshold is fitted on
    margin: float = 3.0  # threshold = margin x the largest moving mean seen in calibration
    floor: float = 1e-12  # least error variance per variable (a noise-free simulator has ~0)
    raise_cap: float = 100.0  # a dismissed alarm raises the threshold to at most this x the calibrated one
    cusum_k: float = 0.69  # CUSUM allowance: log 2, a dismissed probe twice the calibrated threshold adds nothing
    cusum_h: float = 4.6  # CUSUM decision level: log 100


class ErrorDetector:
    def __init__(self, config: DetectorConfig, trials: int, obs_dim: int) -> None:
        self.config = config
        self.trials = trials
        self.history = np.zeros((trials, config.window))
        self.filled = np.zeros(trials, dtype=np.int64)
        self.variance = np.ones((trials, obs_dim))
        self.seen = np.zeros(trials, dtype=np.int64)
        self.calib_errors: list[list[np.ndarray]] = [[] for _ in range(trials)]
        self.threshold = np.full(trials, np.inf)
        self.calibrated_threshold = np.full(trials, np.inf)
        self.cusum = np.zeros(trials)
        self.quiet = np.zeros(trials, dtype=bool)  # the variances were widened for noise ...
        self.quiet_variance = np.ones((trials, obs_dim))  # ... from these
        self.widened = np.zeros((trials, obs_dim), dtype=bool)  # ... on these readings
        self.quiet_history = np.zeros((trials, 2 * config.window))
        self.quiet_filled = np.zeros(trials, dtype=np.int64)
        self.fell = np.zeros(trials, dtype=bool)  # the last update found the noise gone

    @property
    def calibrated(self) -> np.ndarray:
        return np.isfinite(self.threshold)

    def reset_calibration(self, which: np.ndarray) -> None:
        """Start calibrating again (a new context's own errors) for the trials in `which`."""
        for t in np.flatnonzero(which):
            self.calib_errors[t] = []
        self.seen[which] = 0
        self.threshold[which] = np.inf
        self.calibrated_threshold[which] = np.inf
        self.cusum[which] = 0.0
        self.filled[which] = 0
        self.quiet[which] = False

    def load(self, t: int, variance: np.ndarray, threshold: float) -> None:
        """Take a stored context's calibration for trial `t` (a reloaded context)."""
        self.calib_errors[t] = []
        self.variance[t] = variance
        self.threshold[t] = self.calibrated_threshold[t] = threshold
        self.cusum[t] = 0.0
        self.seen[t] = self.config.calibration
        self.filled[t] = 0
        self.quiet[t] = False

    def dismiss(self, t: int, surprise: float) -> bool:
        """Trial t's alarm was dismissed with the probe's `surprise`: raise the threshold (up to
        the cap) and accumulate; True when the dismissed alarms add up to a change."""
        c = self.config
        base = self.calibrated_threshold[t]
        self.threshold[t] = min(max(self.threshold[t], surprise), c.raise_cap * base)
        self.cusum[t] = max(0.0, self.cusum[t] + float(np.log(max(surprise, 1e-300) / base)) - c.cusum_k)
        return bool(self.cusum[t] > c.cusum_h)

    def raise_noise(self, t: int, rise: np.ndarray) -> None:
        """Trial t's readings got noisier: their error variances times `rise` (>= 1 each)."""
        if not self.quiet[t]:
            self.quiet_variance[t] = self.variance[t]
        self.widened[t] |= rise > 1.0
        self.variance[t] = self.variance[t] * rise
        self.quiet[t], self.quiet_filled[t], self.filled[t] = True, 0, 0

    def lower_noise(self, t: int) -> None:
        """The noise is gone: back to the quiet variances."""
        self.variance[t] = self.quiet_variance[t]
        self.quiet[t], self.filled[t] = False, 0
        self.widened[t] = False

    def update(self, errors: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
        """Feed one step's prediction errors (T, d); True where novelty is signalled."""
        c = self.config
        active = np.ones(self.trials, dtype=bool) if active is None else active
        calibrating = active & ~self.calibrated
        for t in np.flatnonzero(calibrating):
            self.calib_errors[t].append(errors[t].copy())
            self.seen[t] += 1
            if self.seen[t] >= c.calibration:
                self._fit(int(t))
        surprise = (errors**2 / self.variance).sum(axis=1)
        slot = self.filled % c.window
        self.history[np.arange(self.trials)[active], slot[active]] = surprise[active]
        self.filled[active] += 1
        full = self.filled >= c.window
        means = self.history.mean(axis=1)
        self.fell[:] = False
        watch = active & self.quiet
        if watch.any():  # the widened readings' errors: RISE-fold below their variances again?
            rows = np.flatnonzero(watch)
            widened = self.widened[rows]
            share = (errors[rows] ** 2 / self.variance[rows] * widened).sum(axis=1) / np.maximum(widened.sum(axis=1), 1)
            self.quiet_history[rows, self.quiet_filled[rows] % self.quiet_history.shape[1]] = share
            self.quiet_filled[rows] += 1
            settled = self.quiet_filled[rows] >= self.quiet_history.shape[1]
            self.fell[rows] = settled & (self.quiet_history[rows].mean(axis=1) < 1.0 / RISE)
        return active & self.calibrated & full & (means > self.threshold) & ~calibrating

    def _fit(self, t: int) -> None:
        c = self.config
        e = np.stack(self.calib_errors[t])
        self.variance[t] = np.maximum(e.var(axis=0) + e.mean(axis=0) ** 2, c.floor)
        s = (e**2 / self.variance[t]).sum(axis=1)
        moving = np.convolve(s, np.ones(c.window) / c.window, mode="valid")
        self.threshold[t] = self.calibrated_threshold[t] = c.margin * float(moving.max())
        self.cusum[t] = 0.0
        self.calib_errors[t] = []
        self.filled[t] = 0
