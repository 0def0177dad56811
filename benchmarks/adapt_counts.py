"""Keeping the AKB current in `capa adapt`: per-observation time to have the counts matrix as it
is after the observation's writes, on a KB of `--tasks` x `--words`, three ways: reading the
store back (how adapt first did it), rebuilding the matrix from the counts kept in memory
(`LiveCounts`, issue 14), and changing the matrix in place (`LiveAKB`, issue 27: goal <= 40 ms
at 1 000 x 100 000). Each observation's whole step - its SQL writes under the adapt lock, then
the matrix - is timed too, and the in-place matrix is checked against a fresh read.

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
from sqlalchemy import select

from capa.adapt.akb import LiveAKB
from capa.kb import adapt_store
from capa.kb.base import KnowledgeBase
from capa.kb.live_counts import LiveCounts
from capa.kb.models import Keyword
from capa.kb.queries import counts_snapshot
from capa.kb.store import bulk_insert, get_revision
from capa.novelty.matrix import CountsMatrix


def fill(kb: KnowledgeBase, tasks: int, words: int, nnz: int, rng) -> None:
    """Tasks, keywords and nnz random counts, written straight into the tables."""
    with kb.begin() as conn:
        bulk_insert(
            conn,
            "tasks",
            ("id", "name", "origin", "created_at"),
            [(t + 1, f"task {t}", "isolated", "2026-12-16") for t in range(tasks)],
        )
        bulk_insert(conn, "keywords", ("id", "word"), [(w + 1, f"kw{w}") for w in range(words)])
        keys = np.unique(rng.integers(0, tasks * words, size=nnz))
        rows = [
            (int(k // words) + 1, int(k % words) + 1, int(c))
            for k, c in zip(keys, rng.integers(1, 100, size=len(keys)))
        ]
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
        akb = LiveAKB(kb)
        with kb.begin() as conn:
            adapt_store.lock(conn)
            akb.current(conn)
        reread, rebuilt, in_place, whole = [], [], [], []
        for step in range(args.steps):
            task = int(rng.integers(args.tasks)) + 1
            # Half the words a task has counted already, half new to it (some new to every task).
            keywords = Counter({f"kw{int(w)}": 1 for w in rng.choice(args.words, size=20, replace=False)})
            if step % 5 == 4:
                keywords[f"fresh{step}"] = 2
            t_step = time.perf_counter()
            akb.begin_step()
            with kb.begin() as conn:  # an observation's writes, as adapt makes them
                adapt_store.lock(conn)
                akb.current(conn)
                akb.count(conn, task, keywords)
                akb.finish(conn)
            t0 = time.perf_counter()
            akb.committed()
            in_place.append(time.perf_counter() - t0)
            whole.append(time.perf_counter() - t_step)
            with kb.begin() as conn:
                ids = {
                    w: i for w, i in conn.execute(select(Keyword.word, Keyword.id).where(Keyword.word.in_(keywords)))
                }
            t0 = time.perf_counter()
            live.words.update({ids[w]: w for w in keywords})
            live.add(task, {ids[w]: n for w, n in keywords.items()})
            from_memory = CountsMatrix.from_snapshot(live.snapshot(kb.revision()))
            rebuilt.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            with kb.begin() as conn:
                fresh = CountsMatrix.from_snapshot(counts_snapshot(conn))
            reread.append(time.perf_counter() - t0)
            if step in (0, args.steps - 1):
                mine = akb.matrix
                assert mine is not None and mine.vocab == fresh.vocab and list(mine.vocab) == list(fresh.vocab)
                for name in ("indptr", "task_index", "counts", "totals", "sizes", "word_totals"):
                    assert np.array_equal(getattr(mine, name), getattr(fresh, name)), name
                    assert np.array_equal(getattr(from_memory, name), getattr(fresh, name)), name
        with kb.begin() as conn:
            nnz = len(counts_snapshot(conn).counts)
            revision = get_revision(conn)
        kb.close()
    a, b, c, w = (statistics.median(x) * 1000 for x in (reread, rebuilt, in_place, whole))
    print(
        f"KB: {args.tasks} tasks x {args.words:,} words, {nnz:,} nonzero counts (revision {revision}); "
        f"whole reads by the adapter: {akb.reads}"
    )
    print(
        f"matrix after an observation, median of {args.steps}: read back {a:.0f} ms, rebuilt from memory {b:.0f} ms, "
        f"changed in place {c:.1f} ms ({a / c:.0f}x the read, {b / c:.0f}x the rebuild); equal to a fresh read: yes"
    )
    print(
        f"the whole step (writes under the lock + the matrix): {w:.1f} ms "
        f"(goal <= 40 ms: {'met' if w <= 40 else 'MISSED'})"
    )


if __name__ == "__main__":
    main()
