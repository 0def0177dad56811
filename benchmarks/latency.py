"""Detect latency at scale: 1 000 tasks x 100 000 words, 20-word observations.

Prints p50 / p99 of one detection (encode + Eq. 2 + decision) for both methods, beside a
naive per-word Python loop over dicts computing the same Eq. 2 in the same run, and the
ratio. Goal: p99 <= 2 ms and >= 50x the naive loop. With --db it also times loading the
matrix from a SQLite KB of that size cold (from SQL, then from the persisted snapshot, as a new
process would) and warm (a detection through the service with the matrix in memory).

    python benchmarks/latency.py [--tasks 1000] [--words 100000] [--queries 2000] [--db]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from capa.novelty import evidence, paper
from capa.novelty.core import Batch, Thresholds, verdicts
from capa.novelty.matrix import CountsMatrix


def make_kb(rng, n_tasks, n_words, per_task):
    """Zipf-shared vocabulary: common words in most tasks, the tail in few."""
    words = [f"w{i}" for i in range(n_words)]
    weights = 1.0 / np.arange(1, n_words + 1) ** 0.9
    weights /= weights.sum()
    rows, cols, counts = [], [], []
    for t in range(n_tasks):
        size = int(rng.integers(per_task // 2, per_task * 2))
        ids = np.unique(rng.choice(n_words, size=size, p=weights))
        rows.append(np.full(len(ids), t))
        cols.append(ids)
        counts.append(rng.integers(1, 200, size=len(ids)))
    rows, cols, counts = np.concatenate(rows), np.concatenate(cols), np.concatenate(counts)
    return [f"task {t}" for t in range(n_tasks)], words, rows, cols, counts


def naive_eq2(table, totals, vocab, words, early_exit=False):
    """Seed Eq. 1-6 with dicts, for each task for each word: the baseline.

    `totals` holds each N_i (a dict KB would keep them too). With `early_exit` a task's
    product stops at its first zero factor: the same numbers, a stronger baseline.
    """
    unique = list(dict.fromkeys(words))
    known = [w for w in unique if w in vocab]
    lik, jac = {}, {}
    for task, counts in table.items():
        n = totals[task]
        hits = sum(1 for w in unique if counts.get(w, 0) > 0)
        logp = 0.0
        for w in known:
            c = counts.get(w, 0)
            if c == 0:
                logp = -math.inf
                if early_exit:
                    break
            else:
                logp += math.log(c / n)
        lik[task], jac[task] = logp, hits / len(unique)
    top = max(lik.values())
    z = sum(math.exp(v - top) for v in lik.values() if v > -math.inf) if top > -math.inf else 0.0
    best, s_best = None, 0.0
    for task in table:
        s = jac[task] * (math.exp(lik[task] - top) / z if z else 0.0)
        if s > s_best:
            best, s_best = task, s
    return best, s_best


def percentiles(samples):
    a = np.array(samples) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, default=1000)
    ap.add_argument("--words", type=int, default=100_000)
    ap.add_argument("--per-task", type=int, default=2000, help="mean distinct words per task")
    ap.add_argument("--obs-words", type=int, default=20)
    ap.add_argument("--queries", type=int, default=2000)
    ap.add_argument("--naive-queries", type=int, default=100)
    ap.add_argument("--db", action="store_true", help="also time the SQLite load and the cached service")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    rng = np.random.default_rng(args.seed)
    names, words, rows, cols, counts = make_kb(rng, args.tasks, args.words, args.per_task)
    t0 = time.perf_counter()
    m = CountsMatrix.from_triples(names, words, rows, cols, counts)
    build_s = time.perf_counter() - t0
    print(
        f"KB: {m.n_tasks} tasks, {m.n_words} words in use of {args.words}, {len(m.counts):,} nonzero counts;"
        f" matrix built in {build_s:.2f} s"
    )

    # Observations: mostly one task's words plus a few random vocabulary words.
    queries = []
    for _ in range(args.queries):
        t = int(rng.integers(args.tasks))
        own = cols[rows == t]
        n_own = args.obs_words - 3
        picked = list(rng.choice(own, size=min(n_own, len(own)), replace=False)) + list(rng.integers(0, args.words, 3))
        queries.append([words[i] for i in picked])

    thresholds = Thresholds()
    results = {}
    for name, fn in (("paper", paper.scores), ("evidence", evidence.scores)):
        for q in queries[:50]:  # warm-up
            b = Batch.encode(m, [q])
            verdicts(m, b, fn(m, b), thresholds)
        times = []
        for q in queries:
            t0 = time.perf_counter()
            b = Batch.encode(m, [q])
            verdicts(m, b, fn(m, b), thresholds)
            times.append(time.perf_counter() - t0)
        results[name] = percentiles(times)

    table = {names[t]: {} for t in range(args.tasks)}
    for r, c, n in zip(rows, cols, counts):
        table[names[r]][words[c]] = int(n)
    totals = {task: float(sum(cs.values())) for task, cs in table.items()}
    vocab = {w for cs in table.values() for w in cs}
    baselines = {}
    for label, early in (("naive dict loop (Eq. 2)", False), ("naive, early exit at 0", True)):
        naive_times = []
        for q in queries[: args.naive_queries]:
            t0 = time.perf_counter()
            naive_eq2(table, totals, vocab, q, early_exit=early)
            naive_times.append(time.perf_counter() - t0)
        baselines[label] = percentiles(naive_times)
    naive = baselines["naive dict loop (Eq. 2)"]

    # The vectorised paper method and the naive loop must agree.
    for q in queries[:20]:
        b = Batch.encode(m, [q])
        r = verdicts(m, b, paper.scores(m, b), thresholds)[0]
        best, s = naive_eq2(table, totals, vocab, q)
        assert abs(r.similarity - s) < 1e-9 and (r.task == best or s == 0), (r, best, s)

    print(f"{'detector':<28}{'p50 ms':>10}{'p99 ms':>10}{'naive p50 / p50':>18}")
    for label, (p50, p99) in baselines.items():
        print(f"{label:<28}{p50:>10.3f}{p99:>10.3f}{naive[0] / p50:>17.1f}x")
    for name, (p50, p99) in results.items():
        print(f"{name:<28}{p50:>10.3f}{p99:>10.3f}{naive[0] / p50:>17.0f}x")
    p99 = max(p for _, p in results.values())
    ratio = naive[0] / max(p for p, _ in results.values())
    strong = baselines["naive, early exit at 0"][0] / max(p for p, _ in results.values())
    print(
        f"goal p99 <= 2 ms: {'met' if p99 <= 2 else 'MISSED'} ({p99:.3f} ms);"
        f" goal >= 50x naive: {'met' if ratio >= 50 else 'MISSED'} ({ratio:.0f}x;"
        f" {strong:.0f}x the early-exit loop)"
    )

    if args.db:
        time_db(names, words, rows, cols, counts, queries)


def write_kb(url, names, words, rows, cols, counts):
    """A KB at `url` holding exactly these counts (set-based inserts, one transaction)."""
    from sqlalchemy import insert

    from capa.kb.base import KnowledgeBase
    from capa.kb.models import Keyword, Task, TaskKeyword, utcnow
    from capa.kb.store import bump_revision

    kb = KnowledgeBase(url)
    with kb.begin() as conn:
        now = utcnow()
        conn.execute(
            insert(Task),
            [{"id": i + 1, "name": n, "origin": "isolated", "created_at": now} for i, n in enumerate(names)],
        )
        conn.execute(insert(Keyword), [{"id": i + 1, "word": w} for i, w in enumerate(words)])
        conn.execute(
            insert(TaskKeyword),
            [{"task_id": int(r) + 1, "keyword_id": int(c) + 1, "count": int(n)} for r, c, n in zip(rows, cols, counts)],
        )
        bump_revision(conn)
    return kb


def time_db(names, words, rows, cols, counts, queries) -> None:
    from capa.kb.base import KnowledgeBase
    from capa.novelty.methods import make_method
    from capa.services import detection

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        kb = write_kb(f"sqlite:///{Path(tmp) / 'big.db'}", names, words, rows, cols, counts)
        print(f"SQLite KB written in {time.perf_counter() - t0:.1f} s")
        url = kb.url
        t0 = time.perf_counter()
        first = detection.load_matrix(kb)
        sql_s = time.perf_counter() - t0
        print(f"cold, no snapshot yet: matrix read from SQLite (and persisted) in {sql_s:.2f} s")
        loads = []
        for _ in range(5):  # a new process each time: a fresh handle, nothing cached in memory
            fresh = KnowledgeBase(url)
            t0 = time.perf_counter()
            again = detection.load_matrix(fresh)
            loads.append(time.perf_counter() - t0)
            fresh.close()
        assert np.array_equal(again.counts, first.counts) and again.vocab == first.vocab
        cold = float(np.median(loads))
        print(
            f"cold, from the persisted snapshot: {cold:.3f} s (median of 5; {sql_s / cold:.0f}x faster); "
            f"goal <= 0.3 s: {'met' if cold <= 0.3 else 'MISSED'}"
        )
        method = make_method("evidence")
        choice = detection.ThresholdChoice(Thresholds(), "default")
        times = []
        for q in queries[:500]:
            t0 = time.perf_counter()
            detection.detect(kb, method, [q], choice)
            times.append(time.perf_counter() - t0)
        p50, p99 = percentiles(times)
        print(f"service detect, cached matrix + revision check: p50 {p50:.3f} ms, p99 {p99:.3f} ms")
        kb.close()


if __name__ == "__main__":
    main()
