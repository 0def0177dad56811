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
from capa.rl.agent.sensors import Hold, Sensors, surprises


@dataclass
class Context:
    weights: np.ndarray  # (A, F, d) forward model, in the context's own action labels
    xtx: np.ndarray  # its sufficient statistics, to go on learning when reloaded
    xty: np.ndarray
    variance: np.ndarray  # (d,) prediction-error variance in this context
    threshold: float  # the detector's calibrated threshold in this context
    policy: list = field(default_factory=list)  # the policy's parameters for this trial
    # The policy coped there when the context was stored: reloaded, it is left alone again
    # until it stops coping (training it on a replay full of the other context's transitions
    # would undo it: A2 after a long B).
    settled: bool = False
    # Made when nothing stored explained a change (not the trial's first context) ...
    made: bool = False
    # ... and its inherited policy did not cope there: the trial acts by the planner (agent.planner).
    planned: bool = False


def all_permutations(n_actions: int) -> np.ndarray:
    """(n!, n): row k maps a context's action label u to the environment's action pi[u]."""
    return np.array(list(permutations(range(n_actions))), dtype=np.int64)


def surprise(
    weights: np.ndarray, variance: np.ndarray, obs: np.ndarray, labels: np.ndarray, next_obs: np.ndarray
) -> float:
    """Mean over the transitions of sum_i (prediction error_i)^2 / variance_i."""
    predicted = predict_rows(obs, weights[labels])
    return float(((next_obs - predicted) ** 2 / variance).sum(axis=1).mean())


def absorbed_surprise(ctx: Context, obs: np.ndarray, labels: np.ndarray, next_obs: np.ndarray, ridge: float) -> float:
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


def explain(
    contexts: list[Context],
    obs: np.ndarray,
    env_actions: np.ndarray,
    next_obs: np.ndarray,
    perms: np.ndarray,
    sensors: Sensors | None = None,
    hold: Hold = None,
) -> tuple[int, int, np.ndarray]:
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
