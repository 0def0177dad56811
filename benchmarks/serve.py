"""`capa serve` throughput: keyword observations against a real uvicorn server on 127.0.0.1.

Builds a KB from a synth train split (14 tasks, a trained policy), starts the server in a
thread of this process, and posts stream observations from another process (so the load's own
HTTP work does not share the server's interpreter) at concurrency 1 and 8 with httpx. Prints
requests per second, the p50 / p99 latency and how many observations shared a transaction,
for one transaction per request (the code before group commit, `--most 1`) and for group
commit, in the same run. Then the counts are checked exact: every observation the server
stored is replayed one at a time, in the order the server numbered them, on a copy of the KB
as it was before serving; the counts and decisions must be equal.

    python benchmarks/serve.py [--requests 400]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import shutil
import tempfile
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
from sqlalchemy import text

from capa.adapt.session import ServeSession
from capa.kb.base import KnowledgeBase
from capa.rl.taskset import training as taskset
from capa.rl.taskset.policy import TaskSetConfig
from capa.serve.app import create_app
from capa.serve.background import BackgroundServer
from capa.serve.service import Service
from capa.services.build import build_from_jsonl
from capa.synth.world import SynthConfig, World


def load(url: str, frames: list[list[str]], workers: int, out) -> None:
    """In its own process: post `frames` with `workers` threads; (latencies ms, wall s)."""
    with httpx.Client(limits=httpx.Limits(max_connections=workers)) as client:

        def post(words: list[str]) -> float:
            t0 = time.perf_counter()
            client.post(f"{url}/observations", json={"keywords": words}).raise_for_status()
            return time.perf_counter() - t0

        start = time.perf_counter()
        with ThreadPoolExecutor(workers) as pool:
            latencies = [x * 1e3 for x in pool.map(post, frames)]
        out.put((latencies, time.perf_counter() - start))


def steps(kb: KnowledgeBase) -> list[tuple[Counter, str]]:
    """The server's observations in the order it numbered them, and each one's decision."""
    with kb.begin() as conn:
        rows = conn.execute(
            text(
                "SELECT s.seq, s.decision, k.word, ok.count FROM adapt_steps s "
                "JOIN observation_keywords ok ON ok.observation_id = s.observation_id "
                "JOIN keywords k ON k.id = ok.keyword_id ORDER BY s.seq"
            )
        ).all()
    by_seq: dict[int, tuple[Counter, str]] = {}
    for seq, decision, word, count in rows:
        by_seq.setdefault(seq, (Counter(), decision))[0][word] = count
    return [by_seq[s] for s in sorted(by_seq)]


def counts(kb: KnowledgeBase) -> set[tuple]:
    with kb.begin() as conn:
        return set(
            conn.execute(
                text(
                    "SELECT t.name, k.word, tk.count FROM task_keywords tk JOIN tasks t ON t.id = tk.task_id "
                    "JOIN keywords k ON k.id = tk.keyword_id"
                )
            ).all()
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--requests", type=int, default=400)
    args = ap.parse_args()
    world = World(SynthConfig(seed=0, stream_size=args.requests * 5))
    frames = [list(x["keywords"]) for x in world.lines("stream", 1)]
    ctx = multiprocessing.get_context("spawn")
    print(f"{'writes':<28}{'concurrency':>12}{'requests/s':>12}{'p50 ms':>10}{'p99 ms':>10}{'per group':>10}")
    with tempfile.TemporaryDirectory() as tmp:
        train = Path(tmp) / "train.jsonl"
        train.write_text("".join(json.dumps(x) + "\n" for x in world.lines("train")))
        db = Path(tmp) / "serve.db"
        kb = KnowledgeBase(f"sqlite:///{db}")
        build_from_jsonl(kb, [train])
        taskset.ensure(kb, TaskSetConfig(episodes=100))
        kb.close()
        shutil.copy(db, Path(tmp) / "before.db")
        kb = KnowledgeBase(f"sqlite:///{db}")
        offset = 0
        for label, most in (("one transaction a request", 1), ("group commit", 64)):
            service = Service(kb, group_most=most)
            server = BackgroundServer(create_app(service))
            try:
                with httpx.Client() as client:
                    for f in frames[offset : offset + 20]:  # warm-up: the counts matrix, the first transactions
                        client.post(f"{server.url}/observations", json={"keywords": f}).raise_for_status()
                offset += 20
                for workers in (1, 8):
                    batch = frames[offset : offset + args.requests]
                    offset += args.requests
                    service.writes.groups = service.writes.jobs = 0
                    out = ctx.Queue()
                    proc = ctx.Process(target=load, args=(server.url, batch, workers, out))
                    proc.start()
                    latencies, wall = out.get()
                    proc.join()
                    lat = np.array(latencies)
                    print(
                        f"{label:<28}{workers:>12}{len(batch) / wall:>12.0f}{np.percentile(lat, 50):>10.1f}"
                        f"{np.percentile(lat, 99):>10.1f}{service.writes.jobs / max(service.writes.groups, 1):>10.1f}"
                    )
            finally:
                server.stop()
        served = steps(kb)
        after = counts(kb)
        kb.close()
        replay = KnowledgeBase(f"sqlite:///{Path(tmp) / 'before.db'}")
        session = ServeSession(replay)
        decisions = [session.observe(keywords)["decision"] for keywords, _ in served]
        exact = counts(replay) == after and decisions == [d for _, d in served]
        replay.close()
        print(
            f"counts exact: {'yes' if exact else 'NO'} ({len(served)} observations replayed one at a time "
            "in the server's order on the KB as it was before)"
        )


if __name__ == "__main__":
    main()
