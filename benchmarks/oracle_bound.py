"""How sure can a KB be of its own tasks? Two naive-Bayes measures per world, beside accuracy.py.

- **Known task, from the KB's frames**: a Bernoulli naive Bayes (which words a frame lists and
  which it does not, add-half smoothed, the tasks' share of the frames as prior) fitted on the
  frames the KB is built from (split `train`) names the task of each known frame of the scored
  stream (`accuracy.py`'s: sample seed 2). "Known" means "act with that task's policy"; where
  this classifier cannot tell which task, no model of the same counts is likely to be sure.
- **Oracle decision**: the same classifier told what no detector is - every task of the world,
  the new ones too, with `--oracle-streams` more streams of 600 labelled frames - decides each
  frame as the class of its most probable task, scored as `accuracy.py` scores a detector. High
  everywhere: the classes are separable once the new tasks are known, so what a detector lacks
  is that knowledge, not the words.

    python benchmarks/oracle_bound.py --family 24,47,3     # family members 24, 47 and 3
    python benchmarks/oracle_bound.py --world activity --seeds 0-4
"""

from __future__ import annotations

import argparse

import numpy as np

from capa.synth.world import SynthConfig
from capa.synth.worlds import make_world

SCORED_SAMPLE = 2  # the stream sample accuracy.py scores
CLASSES = ("known", "similar", "unfamiliar")


def seeds_of(text: str) -> list[int]:
    """ "0-2,5" -> [0, 1, 2, 5]; anything else is one argparse error line."""
    out: list[int] = []
    try:
        for part in text.split(","):
            lo, dash, hi = part.partition("-")
            first, last = int(lo), int(hi if dash else lo)
            if first < 0 or last < first:
                raise ValueError
            out.extend(range(first, last + 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds are N or N-M, comma-separated, N <= M (got {text!r})") from None
    return out


def positive(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1 (got {text!r})")
    return int(text)


class NaiveBayes:
    """Bernoulli naive Bayes over the tasks of labelled frames: which words a frame lists and
    which it does not, add-half smoothed; the prior is the tasks' share of the frames."""

    def __init__(self, frames: list[dict]) -> None:
        self.index = {w: i for i, w in enumerate(sorted({w for x in frames for w in x["keywords"]}))}
        self.tasks = sorted({x["task"] for x in frames})
        row = {t: i for i, t in enumerate(self.tasks)}
        present = np.zeros((len(self.tasks), len(self.index)))
        counts = np.zeros(len(self.tasks))
        for x in frames:
            counts[row[x["task"]]] += 1
            present[row[x["task"]], [self.index[w] for w in set(x["keywords"])]] += 1
        p = (present + 0.5) / (counts[:, None] + 1.0)
        self.log_on, self.log_off = np.log(p), np.log1p(-p)
        self.base = self.log_off.sum(axis=1) + np.log(counts / counts.sum())

    def task(self, keywords: list[str]) -> str:
        on = [self.index[w] for w in set(keywords) if w in self.index]
        return self.tasks[int(np.argmax(self.base + (self.log_on[:, on] - self.log_off[:, on]).sum(axis=1)))]


def oracle(world_name: str, seed: int, oracle_streams: int) -> dict:
    world = make_world(SynthConfig(world=world_name, seed=seed))
    kind = {t.name: "known" for t in world.known} | {t.name: t.kind for t in world.novel}
    train = list(world.lines("train"))
    every_task = NaiveBayes(train + [x for s in range(oracle_streams) for x in world.lines("stream", 1000 + s)])
    kb_only = NaiveBayes(train)  # the known tasks from what a KB holds: which known task is it?
    scored = list(world.lines("stream", SCORED_SAMPLE))
    right = {c: [0, 0] for c in CLASSES}
    task_right = []
    for x in scored:
        truth = kind[x["task"]]
        right[truth][0] += kind[every_task.task(x["keywords"])] == truth
        right[truth][1] += 1
        if truth == "known":
            task_right.append(kb_only.task(x["keywords"]) == x["task"])
    recall = {c: (n / m if m else None) for c, (n, m) in right.items()}
    return {
        "world": f"{world_name} {seed}",
        "decision": sum(n for n, _ in right.values()) / len(scored),
        **recall,
        "known_task": float(np.mean(task_right)) if task_right else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="family", choices=("family", "activity", "pseudo"))
    parser.add_argument("--family", dest="seeds_family", type=seeds_of, help="family seeds, e.g. 24,47 or 0-39")
    parser.add_argument("--seeds", type=seeds_of, default=[0], help="seeds of --world, e.g. 0-4")
    parser.add_argument(
        "--oracle-streams", type=positive, default=10, help="streams of 600 frames the oracle learns from"
    )
    args = parser.parse_args()
    world = "family" if args.seeds_family else args.world
    seeds = args.seeds_family or args.seeds
    print(
        "| world | oracle decision | known | similar | unfamiliar | known task, from the KB's frames |\n"
        "| --- | ---: | ---: | ---: | ---: | ---: |"
    )
    rows = []
    for seed in seeds:
        r = oracle(world, seed, args.oracle_streams)
        rows.append(r)
        cells = [f"{r[c]:.3f}" if r[c] is not None else "-" for c in ("decision", *CLASSES, "known_task")]
        print(f"| {r['world']} | " + " | ".join(cells) + " |", flush=True)
    if len(rows) > 1:
        d = np.array([r["decision"] for r in rows])
        print(f"\nmedian {np.median(d):.3f}, worst {d.min():.3f} ({rows[int(np.argmin(d))]['world']})")


if __name__ == "__main__":
    main()
