"""KB build throughput: keyword-count increments per second into a SQLite file.

Generates observations of `--keywords` words each, writes them as JSONL, and times
`build_from_jsonl` (parse, normalise, store observations and links, upsert counts, one
transaction per batch) into a fresh WAL SQLite file; then times the idempotent re-run.
Goal: >= 100 000 increments per second.

    python benchmarks/build.py [--observations 50000] [--keywords 20] [--tasks 50]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from capa.kb.base import KnowledgeBase
from capa.services.build import build_from_jsonl


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--observations", type=int, default=50_000)
    ap.add_argument("--keywords", type=int, default=20)
    ap.add_argument("--tasks", type=int, default=50)
    ap.add_argument("--vocabulary", type=int, default=20_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "obs.jsonl"
        with src.open("w") as f:
            for i in range(args.observations):
                words = rng.choice(args.vocabulary, size=args.keywords, replace=False)
                f.write(
                    json.dumps(
                        {
                            "task": f"task {i % args.tasks}",
                            "keywords": [f"kw{w}" for w in words],
                            "source": f"clip{i // 30}.mp4",
                            "frame": i % 30,
                        }
                    )
                    + "\n"
                )
        kb = KnowledgeBase(f"sqlite:///{Path(tmp) / 'build.db'}")
        t0 = time.perf_counter()
        report = build_from_jsonl(kb, [src])
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        again = build_from_jsonl(kb, [src])
        second = time.perf_counter() - t0
        kb.close()
    inc = report.totals.increments
    rate = inc / first
    print(f"{args.observations:,} observations x {args.keywords} keywords = {inc:,} increments")
    print(f"first build: {first:.2f} s, {rate:,.0f} increments/s, {args.observations / first:,.0f} observations/s")
    print(f"re-run (all skipped: {again.totals.skipped:,}, added {again.totals.added}): {second:.2f} s")
    print(f"goal >= 100,000 increments/s: {'met' if rate >= 100_000 else 'MISSED'} ({rate / 100_000:.2f}x the goal)")


if __name__ == "__main__":
    main()
