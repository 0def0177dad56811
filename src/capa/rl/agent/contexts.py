"""Which stored context explains a handful of new transitions, and under which relabelling of
the actions.

A context is what an agent knew about one situation: its forward model (in its own action
labels), that model's error variance and calibrated threshold, and its policy. Given probe
transitions (s, a, s') with the actions as the environment took them, every stored context is
scored under every permutation pi of the actions - the context's label u = pi^-1(a) - by the
mean surprise of its predictions. Nothing here knows what the change was: an inversion of
the forces is one permutation among n!, and most changes are explained by none.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import permutations

import numpy as np

from capa.rl.agent.forward import features, predict_rows
from capa.rl.agent.sensors import Hold, Sensors, errors, fit_affine, signed_permutations, surprises, suspects


@dataclass
class Context:
    weights: np.ndarray  # (A, F, d) forward model, in the context's own action labels
    xtx: np.ndarray  # its sufficient statistics, to go on learning when reloaded
    xty: np.ndarray
    variance: np.ndarray  # (d,) prediction-error variance in this context
    threshold: float  # the detector's calibrated threshold in this context
    policy: list = field(default_factory=list)  # the policy's parameters for this trial


def all_permutations(n_actions: int) -> np.ndarray:
    """(n!, n): row k maps a context's action label u to the environment's action pi[u]."""
    return np.array(list(permutations(range(n_actions))), dtype=np.int64)


def surprise(weights: np.ndarray, variance: np.ndarray, obs: np.ndarray, labels: np.ndarray,
             next_obs: np.ndarray) -> float:
    """Mean over the transitions of sum_i (prediction error_i)^2 / variance_i."""
    predicted = predict_rows(obs, weights[labels])
    return float(((next_obs - predicted) ** 2 / variance).sum(axis=1).mean())


def absorbed_surprise(ctx: Context, obs: np.ndarray, labels: np.ndarray, next_obs: np.ndarray,
                      ridge: float) -> float:
    """The probe's surprise once the context's model has learned from the probe too.

    A model that was only extrapolating absorbs new states: they pull its fit where it had
    little data (high leverage). A model whose world changed cannot: where the probe overlaps
    what it knew, its old data outweighs 20 new transitions and the errors stay. (A test for a
    structural break, in the spirit of Chow's.)"""
    phi = features(obs.astype(np.float64))
    delta = (next_obs - obs).astype(np.float64)
    xtx, xty = ctx.xtx.copy(), ctx.xty.copy()
    np.add.at(xtx, labels, phi[:, :, None] * phi[:, None, :])
    np.add.at(xty, labels, phi[:, :, None] * delta[:, None, :])
    weights = np.linalg.solve(xtx + np.eye(xtx.shape[-1]) * ridge, xty)
    return surprise(weights, ctx.variance, obs, labels, next_obs)


def explain(contexts: list[Context], obs: np.ndarray, env_actions: np.ndarray, next_obs: np.ndarray,
            perms: np.ndarray, sensors: Sensors | None = None, hold: Hold = None) -> tuple[int, int, np.ndarray]:
    """The (context, permutation) whose model predicts the probe best under one sensor map
    (the identity by default), and the whole (contexts x permutations) table of surprises."""
    sensors = sensors or Sensors.identity(obs.shape[1])
    table = np.empty((len(contexts), len(perms)))
    for k, ctx in enumerate(contexts):
        for j, perm in enumerate(perms):
            inverse = np.argsort(perm)  # env action -> the context's label
            table[k, j] = surprises(ctx.weights, ctx.variance, inverse[env_actions], obs, next_obs, [sensors], hold)[0]
    best = np.unravel_index(int(np.argmin(table)), table.shape)
    return int(best[0]), int(best[1]), table


# Readings a sensor map may alter: a fault rewires, negates or rescales one or two. (Every
# reading negated is the cart-pole's mirror image: with the actions kept, it explains
# inverted forces as well as the actions swapped do, and would be found instead now and then.)
MAX_ALTERED = 2


@dataclass(frozen=True)
class Explanation:
    context: int
    perm: int  # row of the permutation table
    sensors: Sensors
    surprise: float


def search(contexts: list[Context], obs: np.ndarray, env_actions: np.ndarray, next_obs: np.ndarray,
           perms: np.ndarray, current: Explanation, free: np.ndarray, hold: Hold = None, keep: float = 10.0
           ) -> tuple[Explanation, list[Explanation], list[int]]:
    """Every stored context under every action relabelling and every signed permutation of the
    suspect readings (those the current explanation mispredicts, `sensors.suspects`).

    Returns the best explanation, the runners-up (best first, for `refine`), and the suspects.
    A suspect reading takes any suspect's source, negated or not; the others keep the current
    map, so undoing a rewiring and adding one are both in the search."""
    ctx = contexts[current.context]
    inverse = np.argsort(perms[current.perm])
    per_reading = (errors(ctx.weights, ctx.variance, inverse[env_actions], obs, next_obs, [current.sensors],
                          hold)[0] ** 2).mean(axis=0)
    dims = suspects(per_reading, free)
    maps = [m for m in _relative_maps(current.sensors, dims) if m.altered <= MAX_ALTERED]
    if current.sensors not in maps:  # a fitted gain or bias: keep it among the choices
        maps.insert(0, current.sensors)
    found = []
    for k, c in enumerate(contexts):
        for j, perm in enumerate(perms):
            labels = np.argsort(perm)[env_actions]
            values = surprises(c.weights, c.variance, labels, obs, next_obs, maps, hold)
            found += [Explanation(k, j, maps[g], float(values[g])) for g in np.argsort(values)[:3]]
    found.sort(key=lambda e: e.surprise)
    # The simplest of those that predict about as well: the cart-pole is its own mirror image,
    # so inverted forces are explained as well by every reading negated (same actions) as by
    # the actions swapped; one change is more likely than four.
    near = [e for e in found if e.surprise <= 2 * found[0].surprise]
    simplest = min(near, key=lambda e: (_complexity(e, perms), e.surprise))
    # And what the agent has now unless another predicts `keep` times better: a change of
    # explanation must be earned (the mirror image fits a model's blind spots differently).
    mine = [e for e in found if (e.context, e.perm, e.sensors) == (current.context, current.perm, current.sensors)]
    if mine and mine[0].surprise <= keep * found[0].surprise:
        simplest = mine[0]
    return simplest, [e for e in found if e is not simplest], dims


def _complexity(e: Explanation, perms: np.ndarray) -> int:
    return e.sensors.altered + int(not (perms[e.perm] == np.arange(perms.shape[1])).all())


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


def refine(contexts: list[Context], obs: np.ndarray, env_actions: np.ndarray, next_obs: np.ndarray,
           perms: np.ndarray, candidates: list[Explanation], dims: list[int], enough: float,
           hold: Hold = None, tries: int = 3) -> Explanation | None:
    """The first `tries` candidates with a gain and a bias fitted (`sensors.fit_affine`) for
    one suspect reading at a time, then, if none of those brings the surprise to `enough`,
    for all suspects together: the fewest corrections that explain the probe (a rescaled
    velocity also spoils the position's predictions, and needs no correction of its own).
    A later candidate wins only if it predicts twice as well: the cart-pole's mirror image
    (every reading negated, the actions swapped) fits as well, and the plainer map is kept."""
    if not dims:
        return None
    best = None
    for subset in [[d] for d in dims] + ([dims] if len(dims) > 1 else []):
        if best is not None and best.surprise <= enough:
            break
        for e in candidates[:tries]:
            ctx = contexts[e.context]
            labels = np.argsort(perms[e.perm])[env_actions]
            fitted, value = fit_affine(ctx.weights, ctx.variance, labels, obs, next_obs, e.sensors, subset, hold)
            if best is None or value < best.surprise / 2:
                best = Explanation(e.context, e.perm, fitted, value)
    return best
