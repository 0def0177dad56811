"""How long a KB's self-fit takes (`capa kb build`, `capa kb calibrate --self`), and what its
pooled sums cost against the pair-by-pair scatter they replaced (session 31).

For each world: the fit's wall time (best of `--repeats`), then, on the fit's own first fold
scored as one batch at its fitted settings, the neighbours' sum (`pooling.summed`, frames'
pairs summed in runs) against np.add.at over the same pairs, and a second look-up of the
batch's neighbours (kept with the batch) against finding them again.

    python benchmarks/selfcal_speed.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from capa.kb.base import KnowledgeBase
from capa.kb.queries import labelled_observations
from capa.novelty import pooling, selfcal
from capa.novelty.core import Batch
from capa.novelty.hypotheses import grid_likelihoods
from capa.services.build import build_from_jsonl
from capa.synth.world import SynthConfig
from capa.synth.worlds import make_world

WORLDS = (("activity", 0), ("pseudo", 0), ("family", 29))


def _observations(world: str, seed: int, tmp: Path) -> list:
    train = tmp / f"{world}-{seed}.jsonl"
    train.write_text(
        "".join(json.dumps(x) + "\n" for x in make_world(SynthConfig(world=world, seed=seed)).lines("train"))
    )
    kb = KnowledgeBase("sqlite://")
    build_from_jsonl(kb, [train])
    with kb.begin() as conn:
        out = labelled_observations(conn)
    kb.close()
    return out


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def _scatter(values: np.ndarray, pairs: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """The baseline: each pair added on its own (np.add.at), as before session 31."""
    total = values.copy()
    np.add.at(total, pairs[0], values[pairs[1]])
    return total


def measure(world: str, seed: int, tmp: Path, repeats: int) -> str:
    """One world's row."""
    obs = _observations(world, seed, tmp)
    fit_s = _best(lambda: selfcal.fit(obs), repeats)
    fitted = selfcal.fit(obs).params
    fold = selfcal.simulate(obs)[0]
    batch = Batch.encode(fold.matrix, fold.words)
    per_share, unfamiliar = grid_likelihoods(fold.matrix, batch, fitted)
    g, b, k = per_share.shape
    values = np.concatenate([per_share.transpose(1, 0, 2).reshape(b, g * k), unfamiliar.T], axis=1)
    shared = int(fitted.pool)
    pairs = pooling.neighbours(fold.matrix, batch, shared)
    np.testing.assert_allclose(pooling.summed(values, pairs)[0], _scatter(values, pairs), atol=1e-9)
    runs = _best(lambda: pooling.summed(values, pairs), 20)
    scatter = _best(lambda: _scatter(values, pairs), 20)
    again = _best(lambda: pooling.neighbours(fold.matrix, batch, shared), 20)
    anew = _best(lambda: pooling._neighbours(fold.matrix, batch, shared), 20)
    return (
        f"{world + ' ' + str(seed):<12}{len(obs):>7}{fit_s:>8.2f}{len(pairs[0]):>8}{runs * 1e3:>11.2f}"
        f"{scatter * 1e3:>12.2f}{scatter / runs:>6.1f}x{again * 1e6:>16.1f}{anew * 1e3:>15.2f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print(
        f"{'world':<12}{'obs':>7}{'fit s':>8}{'pairs':>8}{'summed ms':>11}{'scatter ms':>12}{'ratio':>7}"
        f"{'pairs again us':>16}{'found anew ms':>15}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for world, seed in WORLDS:
            print(measure(world, seed, Path(tmp), args.repeats), flush=True)


if __name__ == "__main__":
    main()
