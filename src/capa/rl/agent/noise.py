"""Noise as an explanation of a probe: the readings got noisier, nothing else changed.

A forward model calibrated in a noise-free simulator has error variances near zero, so noise
appearing in the readings gives surprises of 1e9 under every hypothesis, and the smallest of
them - some sensor map or delay that fits the noise a little better - would win by default.
So after an alarm (`AdaptiveLearner._decide`) a stored context, relabelling, rewiring or delay
is adopted only where it explains the probe (predicts it within its context's threshold, or
ten times better than what failed); where none does, the noise hypothesis is tried before a new
context: the current explanation, with the error variance of each reading fitted to the probe,

    s_i = mean_t z_ti^2   (z: errors normalised by the context's variances),

risen where s_i > RISE. A rise is not any error the model cannot explain: a change of the
dynamics (a heavier pole) gives errors that persist from one step to the next, as the state
they depend on does, while noise on the readings gives errors e_t = n_t+1 - (I + J) n_t that
alternate (lag-one autocorrelation near -1/2). Only readings whose consecutive errors do not
persist (autocorrelation below PERSISTS) may have their noise rise.
"""

from __future__ import annotations

import numpy as np

RISE = 4.0  # a reading's error variance this many times its context's: the noise rose there
PERSISTS = 0.5  # lag-one autocorrelation of a reading's errors from which they are systematic
MIN_PAIRS = 8  # consecutive transitions needed to tell


def autocorrelation(z: np.ndarray, follows: np.ndarray) -> np.ndarray:
    """(d,) lag-one autocorrelation of each reading's errors over the consecutive pairs
    (`follows[i]`: transition i continues transition i - 1); 1 (persisting) with too few."""
    pairs = np.flatnonzero(follows[1:]) + 1
    if len(pairs) < MIN_PAIRS:
        return np.ones(z.shape[1])
    a, b = z[pairs].astype(np.float64), z[pairs - 1].astype(np.float64)
    a, b = a - a.mean(axis=0), b - b.mean(axis=0)
    scale = np.sqrt((a**2).sum(axis=0) * (b**2).sum(axis=0))
    return np.where(scale > 0, (a * b).sum(axis=0) / np.where(scale > 0, scale, 1.0), 1.0)


def rise(z: np.ndarray, follows: np.ndarray) -> np.ndarray:
    """(d,) per reading, how many times its error variance rose on the probe (1: not, or its
    errors persist, so noise does not explain them); `z` (n, d) the current explanation's
    normalised errors, `follows` which transitions continue the one before."""
    m = (z.astype(np.float64) ** 2).mean(axis=0)
    return np.where((m > RISE) & (autocorrelation(z, follows) < PERSISTS), m, 1.0)
