"""benchmarks/aba_floor.py's arithmetic, worked by hand."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

from aba_floor import floor, flops_per_step  # noqa: E402


def test_flops_per_trial_step_by_hand():
    net = 2 * (4 * 64 + 64 * 64 + 64 * 2)  # 8 960: a forward pass of DDQN's 2x64 MLP
    assert flops_per_step("ddqn", {}) == net + 64 * 5 * net / 4
    assert flops_per_step("capa", {"hidden": 64, "batch": 64, "train_every": 4}) == flops_per_step("ddqn", {})
    actor, critic = 2 * (4 * 128 + 128 * 2), 2 * (4 * 128 + 128 * 1)
    assert flops_per_step("ac", {}) == 4 * actor + 4 * critic
    both = 2 * (4 * 64 + 64 * 2) + 2 * (4 * 64 + 64 * 1)
    assert flops_per_step("ppo", {}) == both + 4 * 3 * both
    assert flops_per_step("q", {}) == flops_per_step("pg", {}) == 0


def test_the_floor_divides_the_runs_flops_by_the_rate_and_the_workers():
    runs = [{"learner": "ddqn", "steps": 1000, "learner_config": {}}, {"learner": "q", "steps": 10**9}]
    found = floor(runs, workers=2, rate=1e9)
    assert found["flops"] == 1000 * flops_per_step("ddqn", {})
    assert found["seconds"] == found["flops"] / 1e9 / 2
