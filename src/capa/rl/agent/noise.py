"""Noise as an explanation of a probe: the readings got noisier, nothing else changed.

A forward model calibrated in a noise-free simulator has error variances near zero, so noise
appearing in the readings gives surprises of 1e9 under every hypothesis, and the smallest of
them - some sensor map or delay that fits the noise a little better - would win by default.
So after an alarm (`AdaptiveLearner._decide`) a stored context, relabelling, rewiring or delay
is adopted only where it explains the probe (predicts it within its context's threshold, or
ten times better than what failed); where none does, the noise hypothesis is tried before a new
context: the current explanation, its error variance per reading fitted to the probe,

    s_i = mean_t z_ti^2   (z: errors normalised by the context's variances),

risen where s_i > RISE. Errors the model cannot explain are not all noise. Readings y = x + n
with white noise n give errors e_t = n_t+1 - J_t n_t (J_t the model's Jacobian at the step),
so two things hold that a change of the dynamics breaks:
- The noise sequence that explains the errors (the least-norm n with D n = e, run by run) is
  white: its lag-one autocorrelation is near 0, within WHITE times its spread over as many
  pairs (1 / sqrt(pairs): a short probe tells less). A heavier pole, a weaker push or friction
  gives errors that follow the state or the action; the n that explains them is a ramp (the
  errors accumulate) or alternates with a bang-bang policy's actions - far from white either
  way. (The errors themselves alternate under noise, lag-one -1/2, and so do those of a
  change that acts through the alternating actions: their own autocorrelation cannot tell.)
- The errors do not depend on which action was taken: the mean error per action explains
  little of them (a weaker push on one side, a changed pole mass: nearly all).
Noise explains the probe only if every reading whose errors rose passes both.
"""

from __future__ import annotations

import numpy as np

RISE = 4.0  # a reading's error variance this many times its context's: the noise rose there
# Lag-one autocorrelations of white noise over m pairs spread as 1 / sqrt(m): from this many
# times that, the explaining noise is not white.
WHITE = 2.5
BY_ACTION = 0.5  # share of a reading's squared errors the per-action means may explain
MIN_PAIRS = 16  # pairs of explaining noise values needed to tell (a shorter probe goes on)


MIN_RUN = 3  # consecutive transitions from which a run's explaining noise says something


def runs(follows: np.ndarray) -> list[np.ndarray]:
    """The runs of at least MIN_RUN consecutive transitions (`follows[i]`: i continues i - 1)."""
    starts = np.flatnonzero(~follows.astype(bool) | (np.arange(len(follows)) == 0))
    return [r for r in np.split(np.arange(len(follows)), starts[1:]) if len(r) >= MIN_RUN]


def telling(follows: np.ndarray) -> bool:
    """Enough consecutive transitions to tell noise from a change (a run of k gives k pairs of
    explaining noise values)."""
    return sum(len(r) for r in runs(follows)) >= MIN_PAIRS


def explaining_noise(errors: np.ndarray, jacobians: np.ndarray, follows: np.ndarray) -> list[np.ndarray]:
    """Per run of k consecutive transitions, the (k + 1, d) least-norm noise n (in units of each
    reading's noise size, taken as half its mean squared error) with n_t+1 - J_t n_t = e_t."""
    n, d = errors.shape
    sigma = np.sqrt((errors.astype(np.float64) ** 2).mean(axis=0) / 2)
    sigma = np.maximum(sigma, max(1e-6 * float(sigma.max()), 1e-300))  # a reading that never errs: nearly none
    out = []
    for run in runs(follows):
        k = len(run)
        # Scaled: m = n / sigma, so m_t+1 - (J_t / sigma) m_t sigma = e_t reads, per row i,
        # m_t+1,i - sum_j J_t,ij sigma_j / sigma_i m_t,j = e_t,i / sigma_i.
        step = np.zeros((k * d, (k + 1) * d))
        for r, t in enumerate(run):
            step[r * d : (r + 1) * d, (r + 1) * d : (r + 2) * d] = np.eye(d)
            step[r * d : (r + 1) * d, r * d : (r + 1) * d] = -jacobians[t] * sigma[None, :] / sigma[:, None]
        target = (errors[run] / sigma).reshape(-1)
        out.append(np.linalg.lstsq(step, target, rcond=None)[0].reshape(k + 1, d))
    return out


def whiteness(noise: list[np.ndarray]) -> np.ndarray:
    """(d,) lag-one autocorrelation of each reading's explaining noise, pooled over the runs,
    in units of white noise's spread over as many pairs (inf: too few pairs to tell)."""
    pairs = [(m[1:], m[:-1]) for m in noise]
    count = sum(len(a) for a, _ in pairs)
    if count < MIN_PAIRS:
        return np.full(noise[0].shape[1] if noise else 1, np.inf)
    a = np.concatenate([p[0] for p in pairs])
    b = np.concatenate([p[1] for p in pairs])
    a, b = a - a.mean(axis=0), b - b.mean(axis=0)
    scale = np.sqrt((a**2).sum(axis=0) * (b**2).sum(axis=0))
    return np.where(scale > 0, (a * b).sum(axis=0) / np.where(scale > 0, scale, 1.0), 1.0) * np.sqrt(count)


def by_action(errors: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(d,) share of each reading's squared errors that their mean per action explains."""
    e = errors.astype(np.float64)
    left = e.copy()
    for a in np.unique(labels):
        left[labels == a] -= e[labels == a].mean(axis=0)
    total = (e**2).sum(axis=0)
    return np.where(total > 0, 1.0 - (left**2).sum(axis=0) / np.where(total > 0, total, 1.0), 0.0)


def rise(
    errors: np.ndarray, variance: np.ndarray, jacobians: np.ndarray, labels: np.ndarray, follows: np.ndarray
) -> np.ndarray:
    """(d,) per reading, how many times its error variance rose on the probe - if noise explains
    the probe: all ones where it does not (no reading rose, or one that rose has errors noise
    cannot give). `errors` (n, d) the current explanation's, `variance` (d,) its context's,
    `jacobians` (n, d, d) its model's at the probe's steps, `labels` the actions, `follows`
    which transitions continue the one before."""
    m = (errors.astype(np.float64) ** 2 / variance).mean(axis=0)
    rose = m > RISE
    if not rose.any():
        return np.ones_like(m)
    white = np.abs(whiteness(explaining_noise(errors, jacobians, follows))) < WHITE
    independent = by_action(errors, labels) < BY_ACTION
    if not (white & independent)[rose].all():
        return np.ones_like(m)
    return np.where(rose, m, 1.0)
