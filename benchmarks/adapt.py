"""Seed 000's evaluation on synth streams: isolated learning on the 14 RHM tasks, then
deployment over a stream of known, similar and unfamiliar tasks, with the labels as
feedback. Two streams mimic the seed's test sets by their number of novel tasks: an
"EatSense-like" one with 16 (10 similar, 6 unfamiliar) and a "Polar-like" one with 9 (5 and 4).

Prints, per stream, both accuracies beside the seed's 89 % and 80 %, the detector alone on the
same stream (no adaptation: the AKB never grows) and the throughput.

    python benchmarks/adapt.py [--stream-size 800] [--episodes 500] [--out plots/]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from capa.adapt import adapter as adapt
from capa.adapt import report as adapt_report
from capa.adapt import run as adapt_run
from capa.kb import adapt_store
from capa.kb.base import KnowledgeBase
from capa.novelty.evaluate import accuracy, truth_of
from capa.novelty.methods import DEFAULT_METHOD, make_method
from capa.rl.taskset import training as taskset
from capa.rl.taskset.policy import TaskSetConfig
from capa.services.build import build_from_jsonl
from capa.services.detection import detect, resolve
from capa.services.jsonl import read_lines
from capa.synth.world import SynthConfig, World

STREAMS = {"EatSense-like (16 novel tasks)": (10, 6), "Polar-like (9 novel tasks)": (5, 4)}


def write(path: Path, lines) -> Path:
    import json

    path.write_text("".join(json.dumps(line) + "\n" for line in lines), encoding="utf-8")
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stream-size", type=int, default=800)
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--method", default=DEFAULT_METHOD, help="the detector adapt and 'detector alone' use")
    ap.add_argument(
        "--no-feedback",
        action="store_true",
        help="unlabelled deployment: score against the labels, never learn from them",
    )
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="capa-adapt-"))
    rows = []
    for name, (similar, unfamiliar) in STREAMS.items():
        world = World(
            SynthConfig(seed=args.seed, tasks=14, similar=similar, unfamiliar=unfamiliar, stream_size=args.stream_size)
        )
        db = work / f"{similar}-{unfamiliar}.db"
        kb = KnowledgeBase(f"sqlite:///{db}")
        start = time.perf_counter()
        build_from_jsonl(kb, [write(work / "train.jsonl", world.lines("train"))])
        trained = taskset.ensure(kb, TaskSetConfig(episodes=args.episodes))
        learn_s = time.perf_counter() - start
        stream = write(work / f"stream-{similar}-{unfamiliar}.jsonl", world.lines("stream", sample_seed=1))
        # The detector alone, on an untouched copy of the isolated-learning AKB.
        lines = list(read_lines([stream], need_task=False, strict=True, on_bad=lambda m: None))
        method = make_method(args.method)
        found = detect(kb, method, [ln.record.keywords for ln in lines], resolve(kb, method, None, None)[1])
        known = set(found.matrix.task_names)
        alone = accuracy(found.results, [truth_of(ln.raw, known) for ln in lines])["decision_accuracy"]
        start = time.perf_counter()
        run_id = adapt_run.run(kb, stream, adapt.AdaptConfig(method=args.method, feedback=not args.no_feedback))
        adapt_s = time.perf_counter() - start
        with kb.begin() as conn:
            run, steps = adapt_store.get_run(conn, run_id), adapt_store.steps(conn, run_id)
            candidates = adapt_store.candidate_tasks(conn, run_id)
        report = adapt_report.evaluate(run, steps, candidates)
        if args.out:
            print("wrote", adapt_report.plot(run, steps, args.out / f"adapt-{similar}-{unfamiliar}.png"))
        rows.append((name, report, alone, trained, learn_s, adapt_s))
        kb.close()
    print(
        f"\nisolated learning: 14 tasks x 150 observations, PPO {args.episodes} episodes; "
        f"streams of {args.stream_size} observations (half known, 30 % similar, 20 % unfamiliar)\n"
    )
    print(
        "| stream | novelty detection | (vs the grown AKB) | adaptation | detector alone | "
        "policy greedy on training | learn s | adapt obs/s |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    print("| seed 000 (EatSense, Polar, ARI) | 89 % | | 80 % | | | | |")
    for name, r, alone, trained, learn_s, adapt_s in rows:
        print(
            f"| {name} | {100 * r['novelty_detection_accuracy']:.1f} % | "
            f"{100 * r['novelty_detection_accuracy_growing_akb']:.1f} % | {100 * r['adaptation_accuracy']:.1f} % | "
            f"{100 * alone:.1f} % | {100 * trained['greedy_accuracy']:.1f} % | {learn_s:.1f} | "
            f"{r['observations'] / adapt_s:.0f} |"
        )
    for name, r, *_ in rows:
        made = r["tasks_made"]
        purity = [t["purity"] for t in made.values()]
        print(
            f"\n{name}: {len(made)} tasks made for {r['novel_tasks']} novel tasks in the stream "
            f"({len(made) / max(r['novel_tasks'], 1):.2f}x), "
            f"purity mean {np.mean(purity) if purity else float('nan'):.3f} "
            f"min {min(purity, default=float('nan')):.3f}; "
            + ", ".join(f"{k} ({v['observations']} obs, {v['purity']:.2f} {v['main']})" for k, v in made.items())
        )
        print(
            f"{name}: adaptation by truth { ({k: round(v, 3) for k, v in r['adaptation_by_truth'].items()}) }, "
            f"decisions {r['decisions']}, detection confusion {r['detection_confusion']}"
        )
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
