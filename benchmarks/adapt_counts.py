"""Keeping the AKB current in `capa adapt`: per-observation time to get the counts matrix as it
is after the observation's writes, reading the store back (how adapt did it) against changing
the counts in memory (`capa.kb.live_counts.LiveCounts`), on a KB of `--tasks` x `--words`.
Goal (issue 14): >= 5x.

    python benchmarks/adapt_counts.py [--tasks 1000] [--words 100000] [--nnz 1700000] [--steps 20]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from capa.kb import adapt_store
from capa.kb.base import KnowledgeBase
from capa.kb.live_counts import LiveCounts
from capa.kb.queries import counts_snapshot
from capa.kb.store import bulk_insert, get_revision
from capa.novelty.matrix import CountsMatrix


def fill(kb: KnowledgeBase, tasks: int, words: int, nnz: int, rng) -> None:
    """Tasks, keywords and nnz random counts, written straight into the tables."""
    with kb.begin() as conn:
        bulk_insert(conn, "tasks", ("id", "name", "origin", "created_at"),
                    [(t + 1, f"task {t}", "isolated", "2026-12-16") for t in range(tasks)])
        bulk_insert(conn, "keywords", ("id", "word"), [(w + 1, f"kw{w}") for w in range(words)])
        keys = np.unique(rng.integers(0, tasks * words, size=nnz))
        rows = [(int(k // words) + 1, int(k % words) + 1, int(c)) for k, c in
                zip(keys, rng.integers(1, 100, size=len(keys)))]
        bulk_insert(conn, "task_keywords", ("task_id", "keyword_id", "count"), rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, default=1000)
    ap.add_argument("--words", type=int, default=100_000)
    ap.add_argument("--nnz", type=int, default=1_700_000)
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        kb = KnowledgeBase(f"sqlite:///{Path(tmp) / 'big.db'}")
        fill(kb, args.tasks, args.words, args.nnz, rng)
        with kb.begin() as conn:
            live = LiveCounts.read(conn)
        reread, in_memory = [], []
        for step in range(args.steps):
            task = int(rng.integers(args.tasks)) + 1
            keywords = Counter({f"kw{int(w)}": 1 for w in rng.choice(args.words, size=20, replace=False)})
            with kb.begin() as conn:  # an observation's writes, as adapt makes them
                ids = adapt_store.count(conn, task, keywords)
            t0 = time.perf_counter()
            with kb.begin() as conn:
                before = CountsMatrix.from_snapshot(counts_snapshot(conn))
            reread.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            live.words.update({ids[w]: w for w in keywords})
            live.add(task, {ids[w]: n for w, n in keywords.items()})
            after = CountsMatrix.from_snapshot(live.snapshot(kb.revision()))
            in_memory.append(time.perf_counter() - t0)
            if step == 0:
                assert np.array_equal(before.counts, after.counts) and before.vocab == after.vocab
        with kb.begin() as conn:
            nnz = len(counts_snapshot(conn).counts)
            revision = get_revision(conn)
        kb.close()
    a, b = statistics.median(reread), statistics.median(in_memory)
    print(f"KB: {args.tasks} tasks x {args.words:,} words, {nnz:,} nonzero counts (revision {revision})")
    print(f"per observation, median of {args.steps}: read back {a * 1000:.0f} ms, in memory {b * 1000:.0f} ms, "
          f"{a / b:.1f}x (goal >= 5x: {'met' if a / b >= 5 else 'MISSED'})")


if __name__ == "__main__":
    main()
