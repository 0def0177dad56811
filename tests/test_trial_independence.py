"""Trials are independent (issue 26, part 1): each draws from its own streams, seeded by the
run's seed and its index alone, so its A1 is the same whatever B is, whichever trials run
beside it and however the run is split into parts."""

import numpy as np
import pytest

from capa.rl.aba import experiment as aba
from capa.rl.learners import make_config
from capa.rl.learners.streams import BLOCK, TrialStreams, trial_seeds

# Quick learners: learning from the first steps, small networks, a low bar so that trials
# leave A1 at different times and some are in B (dreaming, for capa) while others learn A1.
QUICK = {
    "ddqn": {"learning_starts": "32", "hidden": "16", "batch": "16"},
    "capa": {"learning_starts": "32", "hidden": "16", "batch": "16"},
    "q": {},
    "pg": {},
    "ac": {"hidden": "8"},
    "ppo": {"n_steps": "32", "minibatch": "16", "hidden": "8"},
}


def _run(name: str, change: str, trials: int = 3, first: int = 0, count: int | None = None) -> list[list[int]]:
    config = aba.ABAConfig(trials=trials, max_epochs=12, success_window=4, success_steps=25.0, change=change)
    state = aba.start(name, make_config(name, QUICK[name]), config, first, count)
    try:
        aba.advance(state)
    finally:
        aba.close(state)
    return [log.steps[0] for log in state.logs]


@pytest.mark.parametrize("name", sorted(QUICK))
def test_a_trials_a1_is_the_same_whatever_b_is_and_whoever_runs_beside_it(name):
    inverted = _run(name, "invert")
    offset = _run(name, "offset=0.1")
    assert inverted == offset  # B differs; no trial's A1 may notice
    assert len({len(s) for s in inverted}) > 1 or len({tuple(s) for s in inverted}) > 1  # trials do differ
    assert _run(name, "invert", first=1, count=1) == inverted[1:2]  # trial 1 alone, as a part of its own
    assert _run(name, "invert", trials=5)[:3] == inverted  # two more trials beside it


def test_streams_hand_each_trial_its_own_numbers_whoever_draws_with_it():
    seeds = trial_seeds(7, range(4))
    assert trial_seeds(7, [2]) == seeds[2:3]  # a trial's seed is its index's, not the run's size
    together, alone = TrialStreams(seeds, 0), TrialStreams(seeds[2:3], 0)
    mine = []
    for k in range(BLOCK // 3 + 5):  # across refills, with other trials drawing in between
        if k % 2:
            together.uniform(3, rows=np.array([0, 3]))  # others draw; trial 2's stream must not move
        mine.append(together.uniform(3, rows=np.array([2]))[0])
    theirs = [alone.uniform(3)[0] for _ in mine]
    assert np.array_equal(np.array(mine), np.array(theirs))
    ints = TrialStreams(seeds, 1).integers(np.array([1, 2, 3, 5]), 1000)
    assert all(set(np.unique(row)) == set(range(h)) for row, h in zip(ints, (1, 2, 3, 5)))
