"""A fleet of `capa serve` processes on one PostgreSQL knowledge base (issue 32, part 4).

Builds a KB from a synth train split (a trained policy), starts SERVICES real `capa serve`
processes on 127.0.0.1 over it, and has CLIENTS threads post stream observations, spread over
the services, for SECONDS. Prints requests per second, p50 / p99 latency, and the checks that
make the figures honest: every accepted observation is one step of the shared run, numbered
once; the counts equal the initial counts plus what the steps counted; no task was made twice.
With --kill, one service is SIGKILLed halfway: its clients' requests fail over to the others,
and the checks say what the kill left (a request in flight is either whole or not there).

    python benchmarks/fleet.py --db postgresql+psycopg://user@host/db [--services 3 --clients 8
        --seconds 20 --kill]

The database named is emptied first (its capa tables dropped): give it a scratch database.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import httpx
import numpy as np
from sqlalchemy import create_engine, func, select, text

from capa.kb import adapt_store
from capa.kb.base import KnowledgeBase
from capa.kb.models import Base, Task, TaskKeyword
from capa.rl.taskset import training as taskset
from capa.rl.taskset.policy import TaskSetConfig
from capa.services.build import build_from_jsonl
from capa.synth.world import SynthConfig, World


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _scratch(url: str) -> None:
    """Drop capa's tables (and its version row) so the run starts from nothing."""
    engine = create_engine(url)
    with engine.begin() as conn:
        for table in reversed(Base.metadata.sorted_tables):
            conn.execute(text(f'DROP TABLE IF EXISTS "{table.name}" CASCADE'))
        conn.execute(text("DROP TABLE IF EXISTS capa_version"))
    engine.dispose()


def _start(url: str, port: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", "from capa.cli import main; main()", "--db", url, "serve", "--port", str(port)],
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_up(port: int, seconds: float = 60) -> None:
    deadline = time.time() + seconds
    while time.time() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/health", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            time.sleep(0.2)
    raise SystemExit(f"service on port {port} did not start")


def _total(conn) -> int:
    return int(conn.scalar(select(func.coalesce(func.sum(TaskKeyword.count), 0))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", default=os.environ.get("CAPA_TEST_PG_URL"), help="a scratch PostgreSQL database URL")
    ap.add_argument("--services", type=int, default=3)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--kill", action="store_true", help="SIGKILL one service halfway")
    args = ap.parse_args()
    if not args.db:
        raise SystemExit("give --db postgresql+psycopg://... (or set CAPA_TEST_PG_URL)")
    _scratch(args.db)
    world = World(SynthConfig(seed=0, stream_size=20_000))
    with tempfile.TemporaryDirectory() as tmp:
        train = Path(tmp) / "train.jsonl"
        train.write_text("".join(json.dumps(x) + "\n" for x in world.lines("train")))
        kb = KnowledgeBase(args.db)
        build_from_jsonl(kb, [train])
        taskset.ensure(kb, TaskSetConfig(episodes=100))
        with kb.begin() as conn:
            before = _total(conn)
    frames = [list(x["keywords"]) for x in world.lines("stream", 1)]
    ports = [_free_port() for _ in range(args.services)]
    procs = [_start(args.db, p) for p in ports]
    for p in ports:
        _wait_up(p)
    alive = list(range(args.services))
    accepted: list[tuple[int, float]] = []  # (seq, latency)
    failed = Counter()
    lock = threading.Lock()
    stop_at = time.time() + args.seconds
    cursor = iter(range(len(frames)))

    def client(k: int) -> None:
        with httpx.Client(timeout=60) as http:
            n = 0
            while time.time() < stop_at:
                with lock:
                    i = next(cursor)
                    targets = list(alive)
                port = ports[targets[(k + n) % len(targets)]]
                n += 1
                t0 = time.perf_counter()
                try:
                    r = http.post(f"http://127.0.0.1:{port}/observations", json={"keywords": frames[i]})
                except httpx.HTTPError as err:
                    with lock:
                        failed[type(err).__name__] += 1
                    continue
                if r.status_code == 200:
                    with lock:
                        accepted.append((r.json()["seq"], time.perf_counter() - t0))
                else:
                    with lock:
                        failed[f"HTTP {r.status_code}"] += 1

    threads = [threading.Thread(target=client, args=(k,)) for k in range(args.clients)]
    start = time.time()
    for t in threads:
        t.start()
    killed = None
    if args.kill:
        time.sleep(args.seconds / 2)
        killed = args.services - 1
        with lock:
            alive.remove(killed)
        procs[killed].send_signal(signal.SIGKILL)
    for t in threads:
        t.join()
    wall = time.time() - start
    for i, proc in enumerate(procs):
        if i != killed:
            proc.send_signal(signal.SIGINT)
        proc.wait(30)
    latencies = np.array([lat for _, lat in accepted]) * 1e3
    print(
        f"{args.services} services x {args.clients} clients, {wall:.1f} s on {kb.engine.dialect.name}"
        + (f", service {killed} SIGKILLed at {args.seconds / 2:.0f} s" if killed is not None else "")
    )
    print(
        f"  accepted {len(accepted)} ({len(accepted) / wall:.0f} req/s), p50 {np.percentile(latencies, 50):.1f} ms, "
        f"p99 {np.percentile(latencies, 99):.1f} ms; failed requests: {dict(failed) or 0}"
    )
    with kb.begin() as conn:
        run_id = adapt_store.find_run(conn, {"serve": None})["id"]
        steps = adapt_store.steps(conn, run_id)
        counted = adapt_store.counted_by(conn, run_id)
        total = _total(conn)
        made = conn.scalar(select(func.count()).select_from(Task).where(Task.origin.in_(("transfer", "explore"))))
    seqs = sorted(seq for seq, _ in accepted)
    in_flight = len(steps) - len(accepted)  # stored, but the answer never reached its client (the kill)
    print(
        f"  steps stored {len(steps)}, numbered 0..{len(steps) - 1} once each: "
        f"{[s['seq'] for s in steps] == list(range(len(steps)))}; accepted seqs unique: {len(set(seqs)) == len(seqs)}; "
        f"stored but unanswered (in flight at the kill): {in_flight}"
    )
    print(
        f"  counts = initial + what the steps counted: {total == before + sum(counted.values())} "
        f"({total} = {before} + {sum(counted.values())}); tasks made {made}, steps that made one "
        f"{sum(1 for s in steps if s['new_task'] is not None)}"
    )
    kb.close()


if __name__ == "__main__":
    main()
