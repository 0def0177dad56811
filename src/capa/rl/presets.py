"""Presets built into capa: learner settings with the reason for each, line by line.

`seed001` is the reading of seed 001's text that its findings support best, settled by the
runs in docs/reproduction.md ("The readings"; run numbers there). Table 1's values are every
learner's defaults already; a line here is a setting the seed leaves open, a unit it does not
give, or - said where it is so - a departure from Table 1 that the seed's figures imply.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Entry:
    settings: dict[str, str]  # as `--set key=value` takes them
    why: dict[str, str] = field(default_factory=dict)  # per key: the reading and the runs behind it


BUILTIN: dict[str, dict[str, Entry]] = {
    "seed001": {
        "q": Entry(
            {"decay_every": "epoch"},
            {
                "decay_every": "Table 1's x0.999 read per epoch: per step no trial meets the rule in A1 either "
                "(0/30 both ways), and it takes the learning rate to its floor within 2 300 steps"
            },
        ),
        "ddqn": Entry(
            {"buffer": "2000"},
            {
                "buffer": "the replay is not in Table 1; with 2 000 transitions every trial relearns B (30/30), the "
                "seed's 'better after every inversion'; with 20 000 A1's transitions outweigh B's for "
                "hundreds of epochs and 3 of 30 relearn it"
            },
        ),
        "ac": Entry(
            {"hidden": "256", "lr": "0.001106", "gamma": "0.9411"},
            {
                "hidden": "the network is not in Table 1: 256 units, the best of `capa tune --learner ac --table1 "
                "--max-epochs 250` (study ac-a1-250)",
                "lr": "departs from Table 1's 0.00075: with it A1 ends at 75 steps after 250 epochs, where the seed's "
                "Fig. 6 shows A1 learned; the study's best setting reaches 165",
                "gamma": "departs from Table 1's 0.99, as lr, from the same study",
            },
        ),
        "ona": Entry(
            {"encoding": "buckets", "state": "tw", "feedback": "balance", "cycles": "5", "feedback_cycles": "5"},
            {
                "encoding": "the seed's own discretisation (its 4 buckets and their edges); a finer grid of angle and "
                "angular velocity (48 terms) and the signs-only relational terms (4) learned nothing in "
                "300 epochs (5 trials each, docs/reproduction.md's ONA encodings)",
                "state": "departs from the seed, which buckets all four variables (the literal reading, state=xvtw: "
                "256 terms, nothing learned in 150 epochs); the angle and angular velocity alone (16 terms) "
                "are what ONA learns A1 from",
                "feedback": "the seed does not say what ONA is told; 'balanced' (the seed's two centre angle "
                "buckets) is ONA's own cart-pole test's feedback, and 'alive' learns to fail in 9 steps",
                "cycles": "not in the seed: 5 after the state and goal, as ONA's Pong test; 10 learned less",
                "feedback_cycles": "5 after the feedback; 10, or a clock gap instead, learned less in 100 "
                "epochs, and 0 made each step 13 times slower (one step's events combine with the next's)",
            },
        ),
        "pg": Entry(
            {"estimator": "reinforce"},
            {
                "estimator": "REINFORCE; the policy gradient with a TD critic (Silver et al. 2014, which the seed "
                "cites) met the rule in 4 of 30 A1 trials with its critic tuned, REINFORCE in 18 of 30"
            },
        ),
    },
}
