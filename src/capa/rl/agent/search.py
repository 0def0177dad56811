"""The context search after an alarm: which stored context, under which relabelling of the
actions, rewiring of the sensors and delay of the actions, predicts the probe.

The hypotheses, all scored on the same probe by each context's forward model:
- the actions relabelled (every permutation: an inversion is one);
- the suspect readings rewired (`capa.rl.agent.sensors`: signed permutations of the readings
  the current explanation mispredicts, at most MAX_ALTERED of them, and each suspect swapped
  with any other reading);
- each action taking effect 1 to MAX_DELAY steps late (the probe's transition i then moved by
  the action sent at i - delay; only transitions with that many predecessors in the same
  epoch are scored);
and, if none of those explains the probe, a gain and a bias fitted per suspect reading
(`refine`). Of the explanations that predict about as well, the simplest is kept, and the one
the agent has now unless another predicts `keep` times better.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from capa.rl.agent.contexts import Context
from capa.rl.agent.sensors import Hold, Sensors, errors, fit_affine, signed_permutations, surprises, suspects

# Readings a sensor map may alter: a fault rewires, negates or rescales one or two. (Every
# reading negated is the cart-pole's mirror image: with the actions kept, it explains
# inverted forces as well as the actions swapped do, and would be found instead now and then.)
MAX_ALTERED = 2
MAX_DELAY = 6  # steps an action may take effect late (a probe of 20 still scores 14 transitions)
MIN_SCORED = 10  # transitions a hypothesis is scored on, at least


@dataclass(frozen=True)
class Explanation:
    context: int
    perm: int  # row of the permutation table
    sensors: Sensors
    surprise: float
    delay: int = 0  # steps between sending an action and its effect

    def key(self) -> tuple:
        return self.context, self.perm, self.sensors, self.delay


@dataclass(frozen=True)
class Probe:
    """Consecutive transitions (raw readings, the env's actions as sent) gathered after an alarm."""

    obs: np.ndarray
    env_actions: np.ndarray
    next_obs: np.ndarray

    def follows(self) -> np.ndarray:
        """Per transition: it continues the one before (the same epoch)."""
        follows = np.zeros(len(self.obs), dtype=bool)
        follows[1:] = (self.obs[1:] == self.next_obs[:-1]).all(axis=1)
        return follows

    def _preceding(self) -> np.ndarray:
        """Per transition: how many others of its epoch come before it in the probe."""
        follows = self.follows()
        run = np.zeros(len(self.obs), dtype=np.int64)
        for i in range(1, len(run)):
            run[i] = run[i - 1] + 1 if follows[i] else 0
        return run

    def rows(self, delay: int) -> np.ndarray:
        """Transitions preceded by at least `delay` others of the same epoch."""
        return np.flatnonzero(self._preceding() >= delay)

    def scorable(self, delay: int) -> int:
        """`delay`, or the longest shorter one that leaves the probe a transition to score: with
        epochs shorter than the delay (a delayed policy failing fast) none is preceded by
        `delay` others of its epoch, and the current explanation is scored as near as it can be."""
        return min(delay, int(self._preceding().max(initial=0)))

    def after(self, n: int) -> Probe:
        """The transitions gathered after the first `n`."""
        return Probe(self.obs[n:], self.env_actions[n:], self.next_obs[n:])

    def part(self, perm: np.ndarray, delay: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(obs, the context's labels of the actions that moved them, next obs) under `delay`."""
        rows = self.rows(delay)
        return self.obs[rows], np.argsort(perm)[self.env_actions[rows - delay]], self.next_obs[rows]


def search(
    contexts: list[Context],
    probe: Probe,
    perms: np.ndarray,
    current: Explanation,
    free: np.ndarray,
    hold: Hold = None,
    keep: float = 10.0,
) -> tuple[Explanation, list[Explanation], list[int]]:
    """Every stored context under every hypothesis above. Returns the chosen explanation, the
    others (best first, for `refine`), and the suspect readings.

    A suspect reading takes any suspect's source, negated or not; the others keep the current
    map, so undoing a rewiring and adding one are both in the search."""
    ctx = contexts[current.context]
    obs, labels, nxt = probe.part(perms[current.perm], probe.scorable(current.delay))
    per_reading = (errors(ctx.weights, ctx.variance, labels, obs, nxt, [current.sensors], hold)[0] ** 2).mean(axis=0)
    dims = suspects(per_reading, free)
    maps = _candidate_maps(current.sensors, dims, free)
    if current.sensors not in maps:  # a fitted gain or bias: keep it among the choices
        maps.insert(0, current.sensors)
    found = []
    for delay in range(MAX_DELAY + 1):
        if len(probe.rows(delay)) < max(len(probe.obs) // 2, MIN_SCORED):
            continue  # too few transitions to tell (a delay fits 5 transitions as well as any map)
        for k, c in enumerate(contexts):
            for j, perm in enumerate(perms):
                obs, labels, nxt = probe.part(perm, delay)
                values = surprises(c.weights, c.variance, labels, obs, nxt, maps, hold)
                found += [Explanation(k, j, maps[g], float(values[g]), delay) for g in np.argsort(values)[:3]]
    found.sort(key=lambda e: e.surprise)
    # The simplest of those that predict about as well: the cart-pole is its own mirror image,
    # so inverted forces are explained as well by every reading negated (same actions) as by
    # the actions swapped; one change is more likely than four.
    near = [e for e in found if e.surprise <= 2 * found[0].surprise]
    chosen = min(near, key=lambda e: (complexity(e, perms), e.surprise))
    # And what the agent has now unless another predicts `keep` times better: a change of
    # explanation must be earned (the mirror image fits a model's blind spots differently).
    mine = [e for e in found if e.key() == current.key()]
    if mine and mine[0].surprise <= keep * found[0].surprise:
        chosen = mine[0]
    return chosen, [e for e in found if e is not chosen], dims


def complexity(e: Explanation, perms: np.ndarray) -> int:
    """How many things the explanation changes: readings, the actions' labels, their timing."""
    return e.sensors.altered + int(not (perms[e.perm] == np.arange(perms.shape[1])).all()) + int(e.delay > 0)


def _candidate_maps(current: Sensors, dims: list[int], free: np.ndarray) -> list[Sensors]:
    """The maps the search scores: the suspects rewired among themselves, and each suspect
    swapped (signs as well) with any other reading. A swap's partner need not look wrong:
    with the cart's position and velocity swapped only the position's prediction errs much
    (x' = x + 0.02 x-dot), and such a swap was otherwise out of the search's reach."""
    pairs = {tuple(sorted((int(i), int(j)))) for i in dims for j in np.flatnonzero(free) if j != i}
    sets = [dims] + [list(p) for p in sorted(pairs) if not set(p) <= set(dims)]
    found = (m for group in sets for m in _relative_maps(current, group) if m.altered <= MAX_ALTERED)
    return list(dict.fromkeys(found))  # each map once, in the order found


def _relative_maps(current: Sensors, dims: list[int]) -> list[Sensors]:
    sources = [current.order[i] for i in dims]
    out = []
    for m in signed_permutations(len(current.order), list(range(len(dims)))) if dims else [None]:
        order, gain, bias = list(current.order), list(current.gain), list(current.bias)
        if m is not None:
            for slot, dim in enumerate(dims):
                order[dim], gain[dim], bias[dim] = sources[m.order[slot]], m.gain[slot], 0.0
        out.append(Sensors(tuple(order), tuple(gain), tuple(bias)))
    return out


def refine(
    contexts: list[Context],
    probe: Probe,
    perms: np.ndarray,
    candidates: list[Explanation],
    dims: list[int],
    enough: float,
    hold: Hold = None,
    tries: int = 3,
    free: np.ndarray | None = None,
    altered: tuple[int, ...] = (1, MAX_ALTERED),
    start: Explanation | None = None,
) -> Explanation | None:
    """The first `tries` candidates with a gain and a bias fitted (`sensors.fit_affine`) for
    one reading at a time, the suspects first, then, if none of those brings the surprise to
    `enough`, for two at a time (MAX_ALTERED), each with a suspect: the fewest corrections
    that explain the probe (a rescaled velocity also spoils the position's predictions, and
    needs no correction of its own). The fault need not be on a suspect: an offset cart
    velocity (or pole angular velocity) is read back in the next velocity and cancels there,
    and shows only in the position's prediction (x' = x + 0.02 x-dot), so the position alone
    is out of line. Never more than two: a gain of 1.1 on every reading imitates a heavier
    pole's slower motion, and a dynamics change is not a sensor fault.
    A later candidate wins only if it predicts twice as well: the cart-pole's mirror image
    (every reading negated, the actions swapped) fits as well, and the plainer map is kept.
    A fit whose bias is beyond belief (`_plausible`) is fitted again with its gains alone: the
    offset of a reading nothing depends on cannot be told, its scale can (a rescaled cart
    position's fit drifted to offsets of 13-36 m, its gain right at 0.53). `altered` names the
    levels fitted (readings at a time); `start` is the best fit of the levels before, to go on
    from (`refine(altered=(1,))` then `refine(altered=(2,), start=...)` is `refine()`)."""
    if not dims:
        return None
    free = np.ones(len(candidates[0].sensors.order), dtype=bool) if free is None else free
    others = [int(i) for i in np.flatnonzero(free) if i not in dims]
    pairs = list(combinations(dims, MAX_ALTERED)) + [(d, o) for d in dims for o in others]
    levels = {1: [[d] for d in dims + others], MAX_ALTERED: [list(pair) for pair in pairs]}
    best = start
    for level in (levels[n] for n in altered):
        for subset in level:
            for e in candidates[:tries]:
                ctx = contexts[e.context]
                obs, labels, nxt = probe.part(perms[e.perm], e.delay)
                fitted, value = fit_affine(ctx.weights, ctx.variance, labels, obs, nxt, e.sensors, subset, hold)
                if not _plausible(fitted, obs):
                    fitted, value = fit_affine(
                        ctx.weights, ctx.variance, labels, obs, nxt, e.sensors, subset, hold, biases=False
                    )
                if best is None or value < best.surprise / 2:
                    best = Explanation(e.context, e.perm, fitted, value, e.delay)
        if best is not None and best.surprise <= enough:
            break  # every single reading was tried before any pair
    return best


def _plausible(sensors: Sensors, obs: np.ndarray) -> bool:
    """No fitted bias beyond three times the largest reading of the probe: where nothing in
    the dynamics depends on a reading (where the cart stands), a fit can drift to any offset."""
    reach = 3 * np.abs(obs).max(axis=0)
    return all(abs(b) <= reach[src] for src, b in zip(sensors.order, sensors.bias))
