"""Acting by looking ahead with the forward model, where the inherited policy does not cope
with a world nothing stored explains.

A new context's policy was learned in another world: its values are of the old dynamics, and
relearning them takes as many epochs as a DDQN would (the harmful responses of draws 7136 and
2026 were such trials). Its forward model, though, learns the new dynamics from a few hundred
transitions (a regression: no gradient steps, no replay). So there the trial acts by model
predictive control: sequences of `horizon` actions are rolled out through the model from the
current reading, the first action of the cheapest is taken, and the next step plans again.

The cost knows nothing of cart-poles; it is what the agent has seen. The readings after every
step it survived span an envelope (`Imagination.lo`, `hi`) whose middle is where its epochs
lasted; a step's cost is the squared distance of the predicted reading from that middle in
units of the envelope's half-width, summed over the readings that varied. That is the seed's
task - reward for every step the pole stays up - read from experience, not given. (Treating
the envelope's edge as the epoch's end did worse: the readings survived while learning A1 span
less than the task allows - the cart rarely went further than a metre - so a planner kept
inside them fought a wall that is not there; with a pole 2.3 times longer, 150 steps an epoch
against 172 without the wall, constructed in the unchanged world's envelope.)

The search is a tree shared by all trials: each level extends every kept prefix by every
action, one batched regression for all, and beyond `beam` prefixes only the cheapest `beam` go
on (a beam search). Horizon 12 with a beam of 64 predicts about 1 500 states a trial a step
where the whole tree is 8 190, and chose as well on constructed cases (docs/reproduction.md).
"""

from __future__ import annotations

import numpy as np

from capa.rl.agent.forward import features

BOUND = 1e6  # |reading| beyond which a predicted state is no longer followed


def plan(weights: np.ndarray, obs: np.ndarray, lo: np.ndarray, hi: np.ndarray, horizon: int, beam: int) -> np.ndarray:
    """The first action of each row's cheapest `horizon`-step sequence found.

    weights (N, A, F, d): each row's forward model per action; obs (N, d): where each row is;
    lo, hi (N, d): the envelope of its survived readings. Returns (N,) action labels."""
    n, n_actions, n_features, d = weights.shape
    varied = np.isfinite(lo) & np.isfinite(hi) & (hi > lo)  # a held input, or one never seen, costs nothing
    lo, hi = np.where(varied, lo, 0.0), np.where(varied, hi, 1.0)
    middle = ((lo + hi) / 2)[:, None, :]  # where nothing varied the scale is 0: it counts for nothing
    scale = np.where(varied, 2.0 / (hi - lo), 0.0)[:, None, :]
    by_action = weights.transpose(0, 2, 1, 3).reshape(n, n_features, n_actions * d)
    states = obs.astype(np.float64)[:, None, :]  # (N, prefixes, d)
    cost = np.zeros((n, 1))
    first = np.zeros((n, 1), dtype=np.int64)  # each prefix's first action
    for h in range(horizon):
        k = states.shape[1]
        phi = features(states.reshape(n * k, d)).reshape(n, k, n_features)
        states = (states[:, :, None, :] + (phi @ by_action).reshape(n, k, n_actions, d)).reshape(n, k * n_actions, d)
        # A young model's quadratic terms can run away from states it never saw: such a
        # sequence is held where it left any sensible range, and costs that much.
        states = np.clip(np.nan_to_num(states, nan=BOUND, posinf=BOUND, neginf=-BOUND), -BOUND, BOUND)
        cost = np.repeat(cost, n_actions, axis=1) + (((states - middle) * scale) ** 2).sum(axis=2)
        first = np.repeat(first, n_actions, axis=1) if h else np.tile(np.arange(n_actions), (n, 1))
        if states.shape[1] > beam:
            keep = np.argpartition(cost, beam, axis=1)[:, :beam]
            cost, first = np.take_along_axis(cost, keep, axis=1), np.take_along_axis(first, keep, axis=1)
            states = np.take_along_axis(states, keep[:, :, None], axis=1)
    return np.take_along_axis(first, np.argmin(cost, axis=1)[:, None], axis=1)[:, 0]


class PlannerRecord:
    """Whether the planner copes, per trial and context: after `judge` epochs it acted in, it
    must have run at least half of them to the time limit - the bar a settled policy is held to
    (`agent.coping`) - or the policy acts again. The planner reads the readings as the contexts
    it learned in did, and a reading the probe could not correct breaks that: with the angle
    read 0.123 rad off and friction, planned epochs ran 63 steps on constructed cases, where the
    inherited policy, learning, meets the rule."""

    def __init__(self, trials: int, judge: int) -> None:
        self.judge = judge
        self.epochs = np.zeros(trials, dtype=np.int64)  # epochs the planner acted in, this context
        self.full = np.zeros(trials, dtype=np.int64)  # ... of which ran to the time limit
        self.dropped = np.zeros(trials, dtype=bool)  # judged and found wanting, in this context

    def reset(self, t: int) -> None:
        """Trial t is in another context: its planner is judged afresh."""
        self.epochs[t] = self.full[t] = 0
        self.dropped[t] = False

    def end_epochs(self, planned: np.ndarray, done: np.ndarray, truncated: np.ndarray) -> np.ndarray:
        """Epochs ended (`done`), those the planner acted in (`planned`): the trials whose
        planner is judged now and did not cope."""
        ended = planned & done
        self.epochs += ended
        self.full += ended & truncated
        dropped = ended & (self.epochs == self.judge) & (2 * self.full < self.judge)
        self.dropped |= dropped
        return dropped
