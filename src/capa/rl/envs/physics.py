"""Cart-pole dynamics, shared by the scalar and the vectorised environment.

The equations are Gymnasium's (Florian 2005, "Correct equations for the dynamics of the
cart-pole system"), integrated with explicit Euler. The seed (001, Algorithm 1) splits each
0.02 s step into 20 sub-steps of 1 ms; Gymnasium takes one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from typing import Any

Num = float | np.ndarray  # the equations work on one env's scalars or on arrays of envs


@dataclass(frozen=True)
class Physics:
    gravity: float = 9.81  # m/s^2
    masscart: float = 1.0  # kg
    masspole: float = 0.1  # kg
    length: float = 0.5  # m, half the pole's length
    force_mag: float = 10.0  # N
    tau: float = 0.02  # s per step
    substeps: int = 20  # Euler sub-steps per step (seed's Algorithm 1)
    theta_threshold: float = 12 * 2 * math.pi / 360  # rad: the pole has fallen beyond this
    x_threshold: float = 2.4  # m: the cart has left the track beyond this
    max_steps: int = 200  # steps before an epoch is truncated (Gymnasium v0's limit)
    failure_reward: float = -1.0  # reward of the step on which the pole falls
    friction: float = 0.0  # cart-track Coulomb friction: this x the total weight (N), against the velocity

    @property
    def total_mass(self) -> float:
        return self.masspole + self.masscart

    @property
    def polemass_length(self) -> float:
        return self.masspole * self.length


PRESETS = {
    "seed": Physics(),
    # Gymnasium's CartPole-v1, step for step: g 9.8, one Euler step, 500 steps, reward 1 always.
    "gym": replace(Physics(), gravity=9.8, substeps=1, max_steps=500, failure_reward=1.0),
}


def integrate(x: Num, x_dot: Num, theta: Num, theta_dot: Num, force: Num, p: Physics) -> tuple[Num, Num, Num, Num]:
    """One step of `p.tau` seconds in `p.substeps` Euler sub-steps; works on scalars or arrays."""
    dt = p.tau / p.substeps
    g = p.gravity
    drag = p.friction * p.total_mass * g  # N, the Coulomb friction's size (0 in the seed)
    for _ in range(p.substeps):
        costheta, sintheta = np.cos(theta), np.sin(theta)
        push = force - drag * np.sign(x_dot) if drag else force
        temp = (push + p.polemass_length * theta_dot**2 * sintheta) / p.total_mass
        thetaacc = (g * sintheta - costheta * temp) / (p.length * (4.0 / 3.0 - p.masspole * costheta**2 / p.total_mass))
        xacc = temp - p.polemass_length * thetaacc * costheta / p.total_mass
        x = x + dt * x_dot
        x_dot = x_dot + dt * xacc
        theta = theta + dt * theta_dot
        theta_dot = theta_dot + dt * thetaacc
    return x, x_dot, theta, theta_dot


def failed(x: Num, theta: Num, p: Physics) -> Any:
    return (x < -p.x_threshold) | (x > p.x_threshold) | (theta < -p.theta_threshold) | (theta > p.theta_threshold)


def _step_all(
    state: np.ndarray,
    force: np.ndarray,
    gravity: np.ndarray,
    masscart: float,
    masspoles: np.ndarray,
    lengths: np.ndarray,
    tau: float,
    substeps: int,
    friction: float,
) -> None:  # pragma: no cover - jitted
    """`integrate` for every row of `state` (n, 4) in place, row i under gravity[i], pole mass
    masspoles[i] and half-length lengths[i] (a ramp): the same operations in the same order,
    compiled, because 20 sub-steps of small numpy operations cost more in call overhead than in
    arithmetic."""
    dt = tau / substeps
    for i in range(state.shape[0]):
        x, x_dot, theta, theta_dot = state[i, 0], state[i, 1], state[i, 2], state[i, 3]
        f = force[i]
        g = gravity[i]
        masspole, length = masspoles[i], lengths[i]
        total_mass = masspole + masscart
        polemass_length = masspole * length
        drag = friction * total_mass * g
        for _ in range(substeps):
            costheta, sintheta = np.cos(theta), np.sin(theta)
            push = f - drag * np.sign(x_dot) if drag else f
            temp = (push + polemass_length * theta_dot**2 * sintheta) / total_mass
            thetaacc = (g * sintheta - costheta * temp) / (length * (4.0 / 3.0 - masspole * costheta**2 / total_mass))
            xacc = temp - polemass_length * thetaacc * costheta / total_mass
            x = x + dt * x_dot
            x_dot = x_dot + dt * xacc
            theta = theta + dt * theta_dot
            theta_dot = theta_dot + dt * thetaacc
        state[i, 0], state[i, 1], state[i, 2], state[i, 3] = x, x_dot, theta, theta_dot


try:
    from numba import njit

    _step_all = njit(cache=True, nogil=True)(_step_all)
except ImportError:  # pragma: no cover - numba is a dependency; keep a slow path for odd platforms
    pass


def integrate_rows(
    state: np.ndarray, force: np.ndarray, p: Physics, per_row: dict[str, np.ndarray] | None = None
) -> None:
    """`integrate` for every row of `state` in place; `per_row` ({"gravity": ..., "masspole":
    ..., "length": ...}, any of them, one value per row: a ramp) overrides `p`'s."""
    per_row = per_row or {}

    def column(name: str) -> np.ndarray:
        given = per_row.get(name)
        return np.full(len(state), getattr(p, name)) if given is None else np.ascontiguousarray(given, dtype=np.float64)

    _step_all(
        state,
        np.ascontiguousarray(force, dtype=np.float64),
        column("gravity"),
        p.masscart,
        column("masspole"),
        column("length"),
        p.tau,
        p.substeps,
        p.friction,
    )
