"""`capa serve` throughput: keyword observations against a real uvicorn server on 127.0.0.1.

Builds a KB from a synth train split (14 tasks, a trained policy), starts the server in this
process's thread, and posts stream observations at concurrency 1 and 8 with httpx. Prints
requests per second and the p50 / p99 latency of each. Writes are one at a time (one lock, one
transaction each), so concurrency buys overlap of parsing and HTTP, not parallel writes.

    python benchmarks/serve.py [--requests 400]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

from capa.kb.base import KnowledgeBase
from capa.rl.taskset import TaskSetConfig
from capa.serve.app import Service, create_app
from capa.serve.background import BackgroundServer
from capa.services import taskset
from capa.services.build import build_from_jsonl
from capa.synth import SynthConfig, World


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--requests", type=int, default=400)
    args = ap.parse_args()
    world = World(SynthConfig(seed=0, stream_size=args.requests * 2))
    with tempfile.TemporaryDirectory() as tmp:
        train = Path(tmp) / "train.jsonl"
        train.write_text("".join(json.dumps(x) + "\n" for x in world.lines("train")))
        kb = KnowledgeBase(f"sqlite:///{Path(tmp) / 'serve.db'}")
        build_from_jsonl(kb, [train])
        taskset.ensure(kb, TaskSetConfig(episodes=100))
        frames = [list(x["keywords"]) for x in world.lines("stream", 1)]
        server = BackgroundServer(create_app(Service(kb)))
        try:
            with httpx.Client() as client:
                for f in frames[:20]:  # warm-up: the counts matrix, the first transactions
                    client.post(f"{server.url}/observations", json={"keywords": f})
                print(f"{'concurrency':>12}{'requests/s':>12}{'p50 ms':>10}{'p99 ms':>10}")
                offset = 20
                for workers in (1, 8):
                    batch = frames[offset : offset + args.requests]
                    offset += args.requests

                    def post(words: list[str]) -> float:
                        t0 = time.perf_counter()
                        r = client.post(f"{server.url}/observations", json={"keywords": words})
                        r.raise_for_status()
                        return time.perf_counter() - t0

                    start = time.perf_counter()
                    with ThreadPoolExecutor(workers) as pool:
                        latencies = np.array(list(pool.map(post, batch))) * 1e3
                    wall = time.perf_counter() - start
                    print(f"{workers:>12}{len(batch) / wall:>12.0f}{np.percentile(latencies, 50):>10.1f}"
                          f"{np.percentile(latencies, 99):>10.1f}")
        finally:
            server.stop()
            kb.close()


if __name__ == "__main__":
    main()
