"""One random stream per trial: what makes batched trials independent.

Seed 001's protocol is 30 independent trials. Batched in one learner, they must not share a
generator: a draw one trial makes (a dream in B, an extra probe) would shift every other
trial's next draws, and a trial's A1 would depend on what the trials beside it do, on how
many run together and on how a run is split into parts. So every learner draws from
`TrialStreams`: per trial, its own generator for each purpose (exploration, replay sampling,
dreams, initial weights), seeded from (the run's seed, the trial's index in the whole run)
only. A draw for some trials advances only their streams.

Values are drawn a block at a time per trial (a Python call per trial and lock-step would
cost more than the step) and handed out in order, so the numbers a trial sees do not depend
on the block size either.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

BLOCK = 512  # uniforms drawn per trial at a time

# Purposes: separate streams, so drawing more for one never shifts another.
EXPLORE, REPLAY, DREAM, INIT, POLICY = range(5)


def trial_seeds(seed: int, trials: Sequence[int]) -> list[int]:
    """The learner's seed of each trial of a run with seed `seed`: a function of the trial's
    index in the whole run only (not of how many trials run, or beside which)."""
    return [int(np.random.SeedSequence([seed, 1, int(t)]).generate_state(1)[0]) for t in trials]


def _purpose_seed(seed: int, purpose: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed), 7, purpose])


def init_generators(seeds: Sequence[int]) -> list[torch.Generator]:
    """One torch generator per trial, for its networks' initial weights."""
    return [torch.Generator().manual_seed(int(_purpose_seed(s, INIT).generate_state(1)[0])) for s in seeds]


def init_rngs(seeds: Sequence[int]) -> list[np.random.Generator]:
    """The same, as numpy generators (the numpy networks of `ac`)."""
    return [np.random.Generator(np.random.PCG64(_purpose_seed(s, INIT))) for s in seeds]


class TrialStreams:
    """Uniform [0, 1) draws, one stream per trial, for one purpose."""

    def __init__(self, seeds: Sequence[int], purpose: int) -> None:
        self.gens = [np.random.Generator(np.random.PCG64(_purpose_seed(s, purpose))) for s in seeds]
        self.buf = np.empty((len(seeds), BLOCK))
        self.pos = np.full(len(seeds), BLOCK, dtype=np.int64)  # empty: filled at the first draw

    def __len__(self) -> int:
        return len(self.gens)

    def uniform(self, n: int | None = None, rows: np.ndarray | None = None) -> np.ndarray:
        """(T,) draws, one per trial, or (T, n); with `rows` (indices), only those trials draw."""
        rows = np.arange(len(self.gens)) if rows is None else np.asarray(rows, dtype=np.int64)
        k = 1 if n is None else n
        if k > BLOCK:
            out = np.stack([self._take(int(r), k) for r in rows]) if len(rows) else np.empty((0, k))
        else:
            for r in rows[self.pos[rows] + k > BLOCK]:
                self._refill(int(r))
            out = self.buf[rows[:, None], self.pos[rows][:, None] + np.arange(k)]
            self.pos[rows] += k
        return out[:, 0] if n is None else out

    def integers(self, high: ArrayLike, n: int | None = None, rows: np.ndarray | None = None) -> np.ndarray:
        """Integers in [0, high) (`high` a number or one per drawing trial), as `uniform` draws."""
        u = self.uniform(n, rows)
        h = np.asarray(high, dtype=np.float64)
        if n is not None and h.ndim == 1:
            h = h[:, None]
        return np.minimum((u * h).astype(np.int64), np.asarray(high, dtype=np.int64).reshape(h.shape) - 1)

    def _refill(self, r: int) -> None:
        left = self.buf[r, self.pos[r] :].copy()
        self.buf[r, : len(left)] = left
        self.buf[r, len(left) :] = self.gens[r].random(BLOCK - len(left))
        self.pos[r] = 0

    def _take(self, r: int, k: int) -> np.ndarray:
        """k values in order from trial r's stream, more than a block."""
        head = self.buf[r, self.pos[r] :].copy()
        self.pos[r] = BLOCK
        return np.concatenate([head, self.gens[r].random(k - len(head))])

    # The streams' state, for a checkpoint (a resumed run continues every stream where it was).
    def state(self) -> dict:
        return {"gens": [g.bit_generator.state for g in self.gens], "buf": self.buf.copy(), "pos": self.pos.copy()}

    def restore(self, state: dict) -> None:
        for g, s in zip(self.gens, state["gens"]):
            g.bit_generator.state = s
        self.buf, self.pos = state["buf"].copy(), state["pos"].copy()
