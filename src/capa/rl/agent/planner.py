"""Acting by looking ahead with the forward model, where the inherited policy does not cope
with a world nothing stored explains.

A new context's policy was learned in another world: its values are of the old dynamics, and
relearning them takes as many epochs as a DDQN would (the harmful responses of draws 7136 and
2026 were such trials). Its forward model, though, learns the new dynamics from a few hundred
transitions (a regression: no gradient steps, no replay). So there the trial acts by model
predictive control: sequences of `horizon` actions are rolled out through the model from the
current reading, the first action of the cheapest is taken, and the next step plans again.

The cost knows nothing of cart-poles; it is what the agent has seen and what its model says.
The readings after every step it survived span an envelope (`Imagination.lo`, `hi`), whose
half-widths are the cost's units; a step's cost is the squared distance of the predicted
reading from the context's balance point (`balance`: the state some mixture of the actions
holds still, nearest the envelope's middle), summed over the readings that varied. That is
the seed's task - reward for every step the pole stays up - read from experience, not given.
(Steering to the envelope's middle itself failed where a reading is read off by an offset no
probe corrected: the middle is then not upright. Treating the envelope's edge as the epoch's
end did worse: the readings survived while learning A1 span less than the task allows - the
cart rarely went further than a metre - so a planner kept inside them fought a wall that is
not there; with a pole 2.3 times longer, 150 steps an epoch against 172 without the wall,
constructed in the unchanged world's envelope.)

The search is a tree shared by all trials: each level extends every kept prefix by every
action, one batched regression for all, and beyond `beam` prefixes only the cheapest `beam` go
on (a beam search). Horizon 12 with a beam of 64 predicts about 1 500 states a trial a step
where the whole tree is 8 190, and chose as well on constructed cases (docs/reproduction.md).
"""

from __future__ import annotations

import numpy as np

from capa.rl.agent.forward import features, jacobians

BOUND = 1e6  # |reading| beyond which a predicted state is no longer followed
BALANCE_STEPS = 30  # Gauss-Newton steps of the balance point's search
BALANCE_TOLERANCE = 1e-6  # most change a balance point may leave, in half-widths a step
BALANCE_REACH = 2.0  # half-widths from the envelope's middle a balance point may lie


def plan(
    weights: np.ndarray,
    obs: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    horizon: int,
    beam: int,
    centre: np.ndarray | None = None,
) -> np.ndarray:
    """The first action of each row's cheapest `horizon`-step sequence found.

    weights (N, A, F, d): each row's forward model per action; obs (N, d): where each row is;
    lo, hi (N, d): the envelope of its survived readings, whose half-widths are the cost's
    units; centre (N, d): where the cost is 0 (`balance`; None: the envelope's middle).
    Returns (N,) action labels."""
    n, n_actions, n_features, d = weights.shape
    varied, middle, half = _envelope(lo, hi)  # a held input, or one never seen, costs nothing
    middle = (middle if centre is None else np.where(varied, centre, 0.0))[:, None, :]
    scale = np.where(varied, 1.0 / half, 0.0)[:, None, :]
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


def balance(weights: np.ndarray, obs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Each row's balance point: the state nearest the envelope's middle that some mixture of
    the actions, taken in turn, holds still by the row's model - the upright pole at rest, in
    the readings as they are read. Where the model has none within BALANCE_REACH half-widths
    (a young model's spurious root, or none at all), the envelope's middle.

    Why not the middle: a reading read off by an offset no probe corrected (the angle 0.123 rad
    off, with friction beside it hiding the offset from the search) puts the true upright off
    the middle, and a planner holding the reading there leans the pole and runs the cart off
    the track (56 steps an epoch on constructed cases; 200 centred on the balance point). The
    balance point is the model's, so it moves with whatever the readings now mean.

    Found by Gauss-Newton on the mixture's predicted change (in half-widths) over the varied
    readings and the mixture's weights (summing to 1, each in [0, 1]); a reading nothing
    depends on (where the cart stands) stays at the middle by a vanishing ridge. obs gives the
    readings that never varied (held), which stay as they are."""
    n, n_actions, _, d = weights.shape
    varied, middle, half = _envelope(lo, hi)
    middle = np.where(varied, middle, obs).astype(np.float64)
    s, p = middle.copy(), np.full((n, n_actions), 1.0 / n_actions)
    unknowns = d + n_actions
    for _ in range(BALANCE_STEPS):
        change, jac = _changes(weights, s)
        residual = np.concatenate([(p[:, :, None] * change).sum(axis=1) / half, p.sum(axis=1, keepdims=True) - 1], 1)
        jacobian = np.zeros((n, d + 1, unknowns))
        jacobian[:, :d, :d] = np.einsum("na,nadk->ndk", p, jac) / half[:, :, None] * (half * varied)[:, None, :]
        jacobian[:, :d, d:] = change.transpose(0, 2, 1) / half[:, :, None]
        jacobian[:, d, d:] = 1.0
        normal = jacobian.transpose(0, 2, 1) @ jacobian
        ridge = 1e-9 * np.trace(normal, axis1=1, axis2=2)[:, None, None] / unknowns + 1e-12
        step = np.linalg.solve(normal + ridge * np.eye(unknowns), -(jacobian.transpose(0, 2, 1) @ residual[:, :, None]))
        # A search running away (a young model's quadratic terms) is held in range, not NaN:
        # it is judged by what it leaves, below.
        s = np.clip(np.nan_to_num(s + np.where(varied, step[:, :d, 0] * half, 0.0), nan=BOUND), -BOUND, BOUND)
        p = np.clip(np.nan_to_num(p + step[:, d:, 0]), 0.0, 1.0)
    change, _ = _changes(weights, s)
    left = np.abs(np.where(varied, (p[:, :, None] * change).sum(axis=1) / half, 0.0)).max(axis=1)
    near = (np.abs(s - middle) / half <= BALANCE_REACH).all(axis=1)
    found = np.isfinite(s).all(axis=1) & (left <= BALANCE_TOLERANCE) & near
    return np.where(found[:, None], s, middle)


def _envelope(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(varied, middle, half-width) of the survived readings' envelope; where a reading never
    varied (held, or never seen) its middle is 0 and its half-width 1, so nothing divides by 0."""
    varied = np.isfinite(lo) & np.isfinite(hi) & (hi > lo)
    lo, hi = np.where(varied, lo, 0.0), np.where(varied, hi, 0.0)
    return varied, (lo + hi) / 2, np.where(varied, (hi - lo) / 2, 1.0)


def _changes(weights: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each action's predicted change at s (N, A, d) and its Jacobian (N, A, d, d)."""
    n, n_actions, n_features, d = weights.shape
    with np.errstate(all="ignore"):  # a diverging search is judged by its result, not warned of
        change = np.einsum("nf,nafd->nad", features(s), weights)
        flat = jacobians(np.repeat(s, n_actions, axis=0), weights.reshape(n * n_actions, n_features, d))
    return change, (flat - np.eye(d)).reshape(n, n_actions, d, d)


class Centres:
    """Each trial's balance point, found again only when its model's weights have changed (a
    refit every 100 steps; the search takes 3 ms for 10 trials, the plan 1 ms a step)."""

    def __init__(self, weights_shape: tuple[int, ...]) -> None:
        self.of = np.full(weights_shape, np.nan)  # the weights each centre was found for
        self.value = np.zeros((weights_shape[0], weights_shape[-1]))

    def get(self, rows: np.ndarray, weights: np.ndarray, obs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """The centres of trials `rows`, whose models are `weights` (len(rows), A, F, d)."""
        stale = ~(self.of[rows] == weights).all(axis=(1, 2, 3))
        if stale.any():
            found = rows[stale]
            self.value[found] = balance(weights[stale], obs[stale], lo[stale], hi[stale])
            self.of[found] = weights[stale]
        return self.value[rows]


class PlannerRecord:
    """Whether the planner copes, per trial and context: after `judge` epochs it acted in, it
    must have run at least half of them to the time limit - the bar a settled policy is held to
    (`agent.coping`) - or the policy acts again, and learns as a DDQN would. A model can be
    wrong where the planner goes (a young model's quadratic terms, a dead push it cannot
    steer with): before the balance point, with the angle read 0.123 rad off and friction,
    planned epochs ran 63 steps on constructed cases, where the inherited policy, learning,
    met the rule."""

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
