"""Held-out novelty-detection accuracy of every method, against the goals of issue 13.

Each world (a `capa kb synth` seed) gets a KB built from its train split through the real
store and is scored on a stream draw (sample seed 2) that neither the build nor any fit saw.
Two settings per method:
- default: the method's own thresholds (`paper`/`evidence`: the seed's 0.9 / 0.6;
  `hypotheses`: fitted once on worlds 100-109 by benchmarks/fit_hypotheses.py);
- calibrated: thresholds fitted (`capa kb calibrate`'s grid search) on the streams of other
  worlds (5-9, sample seed 1, pooled), then applied to worlds 0-4.
Per frame and per clip (frames judged by their clip segment's verdict). Prints decision
accuracy, recall per class, best-task accuracy for known frames and parent accuracy for
similar ones, mean [min-max] over the scored worlds.

    python benchmarks/accuracy.py [--world activity|pseudo] [--worlds 5]

`--family N` scores instead N held-out members of the randomized family (seeds 0..N-1,
`capa kb synth --world family`), each KB self-calibrated at build as `kb build` does; the
thresholds of the "calibrated" rows are fitted on family seeds 1000+ (never scored). Prints
per method the median and worst world, then the activity and pseudo worlds, against the goals
of issue 25.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from capa.kb.base import KnowledgeBase
from capa.kb.records import keyword_counts
from capa.novelty.clips import per_frame, segments
from capa.novelty.core import verdicts
from capa.novelty.evaluate import accuracy, calibrate, truth_of
from capa.novelty.methods import Method, make_method
from capa.services import detection
from capa.services.build import build_from_jsonl
from capa.services.detection import ThresholdChoice, detect
from capa.synth.family import parse_family
from capa.synth.world import SynthConfig
from capa.synth.worlds import make_world

CONFIGS = [
    ("paper (seed: alpha 0)", "paper", {}),
    ("paper, alpha 1", "paper", {"alpha": 1.0}),
    ("evidence", "evidence", {}),
    ("hypotheses", "hypotheses", {}),
]
GOAL = {"decision": 0.95, "similar": 0.85, "unfamiliar": 0.90, "known": 0.97}
COLUMNS = ("decision", "known", "similar", "unfamiliar", "task", "parent")


def load(world_name: str, seed: int, sample: int, tmp: Path, self_calibrate: bool = False, fixed=()):
    world = make_world(SynthConfig(world=world_name, seed=seed, family=fixed if world_name == "family" else ()))
    train = tmp / f"train-{world_name}-{seed}.jsonl"
    train.write_text("".join(json.dumps(x) + "\n" for x in world.lines("train")))
    kb = KnowledgeBase("sqlite://")
    build_from_jsonl(kb, [train])
    if self_calibrate:  # what `capa kb build` does after the counts
        detection.self_calibrate(kb)
    lines = list(world.lines("stream", sample))
    known = {t.name for t in world.known}
    return kb, lines, [truth_of(x, known) for x in lines]


def run(kb, lines, truths, method: Method, thresholds=None) -> tuple[dict, dict, np.ndarray]:
    method, choice = detection.resolve(kb, method, None, None)
    found = detect(kb, method, [list(keyword_counts(x["keywords"])) for x in lines], choice)
    if thresholds is not None:
        choice = ThresholdChoice(thresholds, "calibrated")
    results = verdicts(found.matrix, found.batch, found.scores, choice.thresholds)
    segs = segments(
        found.matrix,
        found.batch,
        found.scores,
        results,
        method.params,
        [x.get("clip") for x in lines],
        choice.thresholds,
    )
    clip = accuracy(per_frame(segs, len(lines)), truths) if segs else {}
    return accuracy(results, truths), clip, np.array([r.similarity for r in results])


def row(acc: dict) -> dict:
    r = acc["recall"]
    return {
        "decision": acc["decision_accuracy"],
        "known": r["known"],
        "similar": r["similar"],
        "unfamiliar": r["unfamiliar"],
        "task": acc["known_task_accuracy"],
        "parent": acc["parent_accuracy"],
    }


def table(title: str, rows: dict[str, list[dict]]) -> None:
    if not any(rows.values()):
        return
    print(f"\n{title}")
    print(f"{'method':<24}" + "".join(f"{c:>20}" for c in COLUMNS) + "   goals")
    for label, runs in rows.items():
        if not runs:
            continue
        cells = []
        for c in COLUMNS:
            a = np.array([r[c] for r in runs if r[c] is not None])
            cells.append(f"{a.mean():.3f} [{a.min():.3f}-{a.max():.3f}]" if a.size else "-")
        met = all(np.mean([r[c] for r in runs]) >= g for c, g in GOAL.items())
        print(f"{label:<24}" + "".join(f"{x:>20}" for x in cells) + f"   {'met' if met else 'not met'}")


FAMILY_GOAL = {"decision": 0.96, "decision_worst": 0.92, "similar": 0.88, "unfamiliar": 0.90, "known": 0.97}
FAMILY_FIT_SEEDS = range(1000, 1010)
FAMILY_CONFIGS = [("paper (seed Eq. 1-6)", "paper", {}), ("hypotheses", "hypotheses", {})]


def family(n: int, first: int = 0, fixed: tuple = ()) -> None:
    """Held-out family members (seeds first..first+n-1, `fixed` parameters set), then the
    activity and pseudo worlds, median and worst world."""
    scored: dict[str, dict[str, list[dict]]] = {}
    fitted = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, name, params in FAMILY_CONFIGS:  # thresholds fitted on family seeds 1000+, pooled
            method = make_method(name, **params)
            s, kinds = [], []
            for seed in FAMILY_FIT_SEEDS:
                kb, lines, truths = load("family", seed, 1, Path(tmp), self_calibrate=True, fixed=fixed)
                s.append(run(kb, lines, truths, method)[2])
                kinds += [t.decision if t else "unfamiliar" for t in truths]
                kb.close()
            fitted[label] = calibrate(np.concatenate(s), kinds)[0]
        worlds = [("family", seed) for seed in range(first, first + n)]
        worlds += [("activity", seed) for seed in range(5)] + [("pseudo", 0)]
        for world, seed in worlds:
            kb, lines, truths = load(world, seed, 2, Path(tmp), self_calibrate=True, fixed=fixed)
            for label, name, params in FAMILY_CONFIGS:
                method = make_method(name, **params)
                scored.setdefault(f"{world}|{label}|self", []).append(row(run(kb, lines, truths, method)[0]))
                scored.setdefault(f"{world}|{label}|fitted", []).append(
                    row(run(kb, lines, truths, method, fitted[label])[0])
                )
            kb.close()
            print(f"  scored {world} {seed}", flush=True)
    fixed_text = f" with {', '.join(f'{k}={v}' for k, v in fixed)}" if fixed else ""
    print(
        f"\nfamily worlds {first}-{first + n - 1}{fixed_text} (held out), activity worlds 0-4, pseudo world 0; "
        "600 stream observations each"
    )
    print("goals (issue 25): " + ", ".join(f"{k} >= {v}" for k, v in FAMILY_GOAL.items()))
    head = f"{'world':<9}{'method':<24}{'thresholds':<28}" + "".join(
        f"{c:>16}" for c in ("decision med", "decision worst", "known", "similar", "unfamiliar")
    )
    print(head)
    for key, runs in scored.items():
        world, label, how = key.split("|")
        d = np.array([r["decision"] for r in runs])
        med = {
            c: float(np.median([r[c] for r in runs if r[c] is not None])) for c in ("known", "similar", "unfamiliar")
        }
        how_text = "the KB's own (default)" if how == "self" else "fitted on family 1000+"
        if label.startswith("paper") and how == "self":
            how_text = "the seed's 0.9 / 0.6"
        print(
            f"{world:<9}{label:<24}{how_text:<28}{np.median(d):>16.3f}{d.min():>16.3f}"
            + "".join(f"{med[c]:>16.3f}" for c in ("known", "similar", "unfamiliar"))
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="activity", choices=["activity", "pseudo"])
    ap.add_argument("--worlds", type=int, default=5)
    ap.add_argument("--family", type=int, default=0, metavar="N", help="score N held-out family worlds instead")
    ap.add_argument("--first-seed", type=int, default=0, help="the first family seed scored (default 0)")
    ap.add_argument(
        "--set", action="append", default=[], metavar="NAME=VALUE", help="fix a family parameter (repeatable)"
    )
    args = ap.parse_args()
    if args.family:
        family(args.family, args.first_seed, parse_family(dict(x.split("=", 1) for x in args.set)))
        return
    scored = range(args.worlds)
    fitting = range(args.worlds, 2 * args.worlds)
    results: dict[str, dict[str, list[dict]]] = {
        k: {c[0]: [] for c in CONFIGS} for k in ("default", "default, per clip", "calibrated")
    }
    fitted = {}
    with tempfile.TemporaryDirectory() as tmp:
        fit_worlds = [load(args.world, seed, 1, Path(tmp)) for seed in fitting]
        for label, name, params in CONFIGS:
            method = make_method(name, **params)
            s, kinds = [], []
            for kb, lines, truths in fit_worlds:
                s.append(run(kb, lines, truths, method)[2])
                kinds += [t.decision if t else "unfamiliar" for t in truths]
            fitted[label] = calibrate(np.concatenate(s), kinds)[0]
        for kb, _, _ in fit_worlds:
            kb.close()
        for seed in scored:
            kb, lines, truths = load(args.world, seed, 2, Path(tmp))
            for label, name, params in CONFIGS:
                method = make_method(name, **params)
                frame, clip, _ = run(kb, lines, truths, method)
                results["default"][label].append(row(frame))
                if clip:
                    results["default, per clip"][label].append(row(clip))
                results["calibrated"][label].append(row(run(kb, lines, truths, method, fitted[label])[0]))
            kb.close()
    where = f"{args.world} worlds {scored.start}-{scored.stop - 1}, 600 held-out observations each"
    goals = ", ".join(f"{k} >= {v}" for k, v in GOAL.items())
    print(f"{where}; goals: {goals}; task = best task of known frames, parent = of similar ones")
    table("default settings, per frame", results["default"])
    table("default settings, per clip (each frame judged by its clip segment)", results["default, per clip"])
    fits = ", ".join(f"{label}: {t.known:.2f}/{t.similar:.2f}" for label, t in fitted.items())
    table(
        f"thresholds calibrated on worlds {fitting.start}-{fitting.stop - 1} ({fits}), per frame", results["calibrated"]
    )


if __name__ == "__main__":
    main()
