"""The ABA protocol's FLOP floor: the matrix products its learners must do, at this machine's rate.

For each stored run: its trial-steps x the multiply-adds a learner does per trial-step in its
networks (acting, and its updates spread over the steps between them), then divided by a
measured rate of the same kind of product (float32, one thread: a (30 x 64 x 64) batch of
64 x 64 matrices, as the learners batch their trials) and by the workers. The floor is what
the protocol would take if only that arithmetic cost time; the wall time's ratio to it is how
far the code is from the machine. Counted per learner (cart-pole: 4 readings, 2 actions):
- ddqn: per step one forward to act; every `train_every` steps an update of `batch`
  transitions: online on s and s', target on s' (3 forwards) and the backward pass (2 more);
- capa: as ddqn, its policy (its forward model is a ridge on ~20 features, negligible), though
  a settled trial stops updating, so this floor is above capa's own;
- ac: per step the actor to act, then actor and critic forward and backward on the step;
- ppo: per step actor and critic forward; per rollout `update_epochs` passes over it, each a
  forward and backward of both;
- pg, q: linear or tabular, nothing a matrix product costs.

    python benchmarks/aba_floor.py --db protocol.db [--workers 2]
"""

from __future__ import annotations

import argparse
import time

import torch

from capa.core.config import db_url
from capa.kb.aba_store import list_runs, load_run
from capa.kb.base import KnowledgeBase

OBS, ACTIONS = 4, 2


def mlp(*sizes: int) -> float:
    """FLOPs of one forward pass of one sample: 2 per multiply-add."""
    return 2.0 * sum(a * b for a, b in zip(sizes, sizes[1:]))


def flops_per_step(learner: str, config: dict) -> float:
    if learner in ("ddqn", "capa"):
        h = int(config.get("hidden", 64))
        net = mlp(OBS, h, h, ACTIONS)
        return net + int(config.get("batch", 64)) * 5 * net / int(config.get("train_every", 4))
    if learner == "ac":
        h = int(config.get("hidden", 128))
        actor, critic = mlp(OBS, h, ACTIONS), mlp(OBS, h, 1)
        return actor + 3 * actor + 4 * critic  # act; actor fwd+bwd; critic on s and s', fwd+bwd
    if learner == "ppo":
        h = int(config.get("hidden", 64))
        both = mlp(OBS, h, ACTIONS) + mlp(OBS, h, 1)
        return both + int(config.get("update_epochs", 4)) * 3 * both
    return 0.0


def matmul_rate(seconds: float = 1.0) -> float:
    """FLOP/s of float32 batched 64 x 64 products on one thread."""
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        a, b = torch.randn(30, 64, 64), torch.randn(30, 64, 64)
        for _ in range(20):
            torch.bmm(a, b)
        n, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            for _ in range(50):
                torch.bmm(a, b)
            n += 50
        return n * 2 * 30 * 64**3 / (time.perf_counter() - start)
    finally:
        torch.set_num_threads(saved)


def floor(runs: list[dict], workers: int, rate: float | None = None) -> dict:
    rate = rate or matmul_rate()
    per_learner: dict[str, float] = {}
    for run in runs:
        flops = run["steps"] * flops_per_step(run["learner"], run.get("learner_config") or {})
        per_learner[run["learner"]] = per_learner.get(run["learner"], 0.0) + flops
    total = sum(per_learner.values())
    return {
        "rate_gflops": rate / 1e9,
        "flops": total,
        "seconds": total / rate / workers,
        "per_learner_seconds": {k: v / rate for k, v in per_learner.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", default="protocol.db")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    with KnowledgeBase(db_url(args.db)) as kb, kb.begin() as conn:
        runs = [load_run(conn, r["id"]) for r in list_runs(conn) if r["status"] == "done"]
    print_floor(floor(runs, args.workers), sum(r["seconds"] for r in runs), args.workers)


def print_floor(found: dict, run_seconds: float, workers: int, wall: float | None = None) -> None:
    print(
        f"FLOP floor: {found['flops'] / 1e12:.2f} TFLOP at {found['rate_gflops']:.1f} GFLOP/s a core "
        f"(float32 batched 64x64 products): {found['seconds'] / 60:.1f} min on {workers} workers"
    )
    for learner, s in sorted(found["per_learner_seconds"].items(), key=lambda kv: -kv[1]):
        print(f"  {learner:5s} {s:8.0f} s of one core")
    ratio = (wall if wall is not None else run_seconds / workers) / max(found["seconds"], 1e-9)
    what = "wall time" if wall is not None else "run time / workers"
    print(f"{what} / floor: {ratio:.1f}x")


if __name__ == "__main__":
    main()
