"""Fit the `hypotheses` detector once, on held-out activity worlds, and show how stable it is.

Worlds 100-109 of `capa kb synth --world activity` (never used by benchmarks/accuracy.py,
which scores worlds 0-4): each KB is built from the world's train split through the real
store, and scored on one stream draw (sample seed 1). Step 1 searches the model's shares on a
coarse grid for the best mean decision accuracy at per-world fitted thresholds; step 2 fits
the thresholds once on all ten streams pooled (the rule: one fit on pooled worlds, so no
single world moves them) and prints the per-world fits beside it, which is their spread.

    python benchmarks/fit_hypotheses.py [--grid]
"""

from __future__ import annotations

import argparse
import itertools
import json
import tempfile
from pathlib import Path

import numpy as np

from capa.kb.base import KnowledgeBase
from capa.kb.records import keyword_counts
from capa.novelty import hypotheses as H
from capa.novelty.core import Batch
from capa.novelty.evaluate import calibrate
from capa.services.build import build_from_jsonl
from capa.services.detection import load_matrix
from capa.synth.world import SynthConfig
from capa.synth.worlds import make_world

FIT_WORLDS = range(100, 110)


def load_world(seed: int, tmp: Path):
    world = make_world(SynthConfig(world="activity", seed=seed))
    train = tmp / f"train-{seed}.jsonl"
    train.write_text("".join(json.dumps(x) + "\n" for x in world.lines("train")))
    kb = KnowledgeBase("sqlite://")
    build_from_jsonl(kb, [train])
    matrix = load_matrix(kb)
    stream = list(world.lines("stream", 1))
    batch = Batch.encode(matrix, [list(keyword_counts(x["keywords"])) for x in stream])
    kb.close()
    return matrix, batch, [x["kind"] for x in stream]


def decision_scalar(world, params: H.HypothesesParams) -> np.ndarray:
    matrix, batch, _ = world
    return H.scores(matrix, batch, params).decision


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", action="store_true", help="search the shares too (slower)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        worlds = [load_world(seed, Path(tmp)) for seed in FIT_WORLDS]
    params = H.HypothesesParams()
    if args.grid:
        best = (-1.0, params)
        for eps, eta, lmin, lmax, rho, rho_u in itertools.product(
            [0.05, 0.1], [0.3, 0.6], [0.35, 0.5], [0.7, 0.85], [0.5, 0.7, 0.9], [0.35, 0.5]
        ):
            p = H.HypothesesParams(eps=eps, eta=eta, lambda_min=lmin, lambda_max=lmax, rho=rho, rho_u=rho_u)
            acc = np.mean([calibrate(decision_scalar(w, p), w[2])[1] for w in worlds])
            if acc > best[0]:
                best = (acc, p)
        print(f"best shares (mean per-world fitted accuracy {best[0]:.3f}): {best[1]}")
        params = best[1]
    per_world = [calibrate(decision_scalar(w, params), w[2]) for w in worlds]
    pooled, acc = calibrate(
        np.concatenate([decision_scalar(w, params) for w in worlds]), [k for w in worlds for k in w[2]]
    )
    print(f"{'world':>6}{'known':>8}{'similar':>9}{'accuracy':>10}")
    for seed, (th, a) in zip(FIT_WORLDS, per_world):
        print(f"{seed:>6}{th.known:>8.2f}{th.similar:>9.2f}{a:>10.3f}")
    knowns = np.array([th.known for th, _ in per_world])
    similars = np.array([th.similar for th, _ in per_world])
    print(
        f"spread: known {knowns.min():.2f}-{knowns.max():.2f} (sd {knowns.std():.3f}), "
        f"similar {similars.min():.2f}-{similars.max():.2f} (sd {similars.std():.3f})"
    )
    print(
        f"pooled fit (the default): known {pooled.known:.2f}, similar {pooled.similar:.2f}, "
        f"accuracy {acc:.3f} on the ten fitting streams"
    )


if __name__ == "__main__":
    main()
