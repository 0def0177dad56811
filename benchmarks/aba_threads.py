"""Torch threads for one ABA run: README command 1's learner (DDQN, 30 trials, invsig) for a
fixed number of lock-steps with 1 and with 2 intra-op threads, on a quiet machine and with the
other core kept busy by a spinning process, all in this run. capa runs a single learner on the
thread count this benchmark favours (`capa.rl.aba.runs.THREADS`).

    python benchmarks/aba_threads.py [--steps 1500] [--trials 30]
"""

from __future__ import annotations

import argparse
import multiprocessing
import time

import torch

from capa.rl.aba import experiment as aba
from capa.rl.learners import make_config


def _spin(stop) -> None:
    while not stop.is_set():
        sum(i * i for i in range(10_000))


def timed(threads: int, trials: int, steps: int) -> float:
    torch.set_num_threads(threads)
    config = aba.ABAConfig(condition="invsig", trials=trials, max_epochs=10**6, seed=0)
    state = aba.start("ddqn", make_config("ddqn", {}), config)
    start = time.perf_counter()
    count = 0

    def stop_after() -> bool:
        nonlocal count
        count += 1
        return count > steps

    aba.advance(state, should_stop=stop_after)
    return time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--trials", type=int, default=30)
    args = ap.parse_args()
    rows = []
    for load in ("quiet", "other core busy"):
        stop = multiprocessing.Event()
        spinner = multiprocessing.Process(target=_spin, args=(stop,)) if load != "quiet" else None
        if spinner:
            spinner.start()
        try:
            one, two = timed(1, args.trials, args.steps), timed(2, args.trials, args.steps)
        finally:
            if spinner:
                stop.set()
                spinner.join()
        rows.append((load, one, two))
    print(f"{'machine':<16} {'1 thread s':>11} {'2 threads s':>12} {'2 / 1':>7}")
    for load, one, two in rows:
        print(f"{load:<16} {one:11.2f} {two:12.2f} {two / one:7.2f}")


if __name__ == "__main__":
    main()
