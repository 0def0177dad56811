"""Held-out accuracy of `paper` and `evidence` on `capa kb synth` worlds, side by side.

For each world seed: build a KB from the train split through the real store, fit thresholds
on one stream draw (sample seed 1) with the same grid search as `capa kb calibrate`, and
score another draw (sample seed 2) that neither the build nor the fit saw. Prints decision
accuracy (known / similar / unfamiliar) and best-task accuracy, mean and range over worlds,
with the seed's fixed 0.9 / 0.6 thresholds and with fitted ones, at two noise levels.

    python benchmarks/accuracy.py [--worlds 5] [--noise 0.08 0.0]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from capa.kb.base import KnowledgeBase
from capa.novelty.core import Thresholds, verdicts
from capa.novelty.evaluate import accuracy, calibrate, truth_of
from capa.novelty.methods import make_method
from capa.services.build import build_from_jsonl
from capa.services.detection import ThresholdChoice, detect
from capa.synth import SynthConfig, World

CONFIGS = [
    ("paper (seed: alpha 0)", "paper", {}),
    ("paper, alpha 1", "paper", {"alpha": 1.0}),
    ("evidence", "evidence", {}),
]


def run_world(seed: int, noise: float, tmp: Path) -> dict:
    world = World(SynthConfig(seed=seed, noise=noise))
    train = tmp / f"train-{seed}-{noise}.jsonl"
    train.write_text("".join(json.dumps(x) + "\n" for x in world.lines("train")))
    kb = KnowledgeBase("sqlite://")
    build_from_jsonl(kb, [train])
    known = {t.name for t in world.known}
    cal = list(world.lines("stream", 1))
    test = list(world.lines("stream", 2))
    out = {}
    default = ThresholdChoice(Thresholds(), "default")
    for label, name, params in CONFIGS:
        method = make_method(name, **params)
        cal_found = detect(kb, method, [x["keywords"] for x in cal], default)
        fitted, _ = calibrate(np.array([r.similarity for r in cal_found.results]), [x["kind"] for x in cal])
        found = detect(kb, method, [x["keywords"] for x in test], default)
        truths = [truth_of(x, known) for x in test]
        fixed = accuracy(found.results, truths)
        tuned = accuracy(verdicts(found.matrix, found.batch, found.scores, fitted), truths)
        out[label] = (fixed["decision_accuracy"], tuned["decision_accuracy"], fixed["task_accuracy"], fitted)
    kb.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=5)
    ap.add_argument("--noise", type=float, nargs="+", default=[0.08, 0.0])
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for noise in args.noise:
            runs = [run_world(seed, noise, Path(tmp)) for seed in range(args.worlds)]
            print(f"\nnoise {noise}: {args.worlds} worlds x 600 held-out observations "
                  f"(50% known, 30% similar, 20% unfamiliar)")
            print(f"{'method':<24}{'decision @0.9/0.6':>20}{'decision, fitted':>20}{'best task':>14}   fitted thresholds")
            for label, *_ in CONFIGS:
                fixed = np.array([r[label][0] for r in runs])
                tuned = np.array([r[label][1] for r in runs])
                task = np.array([r[label][2] for r in runs])
                ths = ", ".join(f"{r[label][3].known:.2f}/{r[label][3].similar:.2f}" for r in runs)

                def cell(a):
                    return f"{a.mean():.3f} [{a.min():.3f}-{a.max():.3f}]"

                print(f"{label:<24}{cell(fixed):>20}{cell(tuned):>20}{task.mean():>14.3f}   {ths}")


if __name__ == "__main__":
    main()
