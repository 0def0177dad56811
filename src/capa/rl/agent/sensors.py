"""Which rewiring of the sensors makes a stored context predict new transitions again.

A sensor map g turns the readings the environment gives into the coordinates a context was
learned in: g(o)_i = o[order_i] * gain_i + bias_i. The identity is the world as it was;
a swap of two readings, a negated one (a sensor mounted the other way round), a rescaled or
offset one are all such maps. Given probe transitions (o, a, o'), a context explains them
under g if its model predicts g(o') from g(o) within its threshold.

The search is cheap by construction:
- Discrete maps (signed permutations) are tried only on the readings whose prediction errors
  are out of line (`suspects`): a negated angular velocity shows in the angle and the angular
  velocity, and the other two readings are left alone. Four suspects give 4! x 2^4 = 384 maps,
  scored in one batched prediction per (context, action relabelling).
- A continuous correction (gain and bias per suspect reading) is fitted only for the few best
  discrete maps, by damped Gauss-Newton on the probe's normalised errors, the Jacobian taken
  from one batched prediction of all perturbed maps.
Held inputs (those that never varied while the agent first learned, e.g. a phase signal) are
never remapped, and the search treats them as the agent does: held at their value.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import permutations, product

import numpy as np

from capa.rl.agent.forward import features

MAX_SUSPECTS = 5  # more would make the discrete search 5! x 2^5 = 3 840 maps and up
GAIN_RANGE = (0.05, 20.0)  # a fitted gain beyond this reads almost nothing, or almost only noise
PRIOR = 0.3  # weight of the pull to "no correction", against the probe's normalised errors (about 1 each)


@dataclass(frozen=True)
class Sensors:
    order: tuple[int, ...]
    gain: tuple[float, ...]
    bias: tuple[float, ...]

    @classmethod
    def identity(cls, d: int) -> Sensors:
        return cls(tuple(range(d)), (1.0,) * d, (0.0,) * d)

    @property
    def is_identity(self) -> bool:
        return self == Sensors.identity(len(self.order))

    def read(self, obs: np.ndarray) -> np.ndarray:
        """The readings `obs` (..., d) in the context's coordinates."""
        return obs[..., list(self.order)] * np.asarray(self.gain, obs.dtype) + np.asarray(self.bias, obs.dtype)

    @property
    def altered(self) -> int:
        """How many readings the map changes."""
        return sum((src, g, b) != (i, 1.0, 0.0) for i, (src, g, b) in enumerate(zip(self.order, self.gain, self.bias)))

    def describe(self) -> str:
        """E.g. `0=2,2=0` (readings 0 and 2 swapped), `3=-3`, `1=1x0.5`, `2=2-0.05`; or identity."""
        parts = []
        for i, (src, g, b) in enumerate(zip(self.order, self.gain, self.bias)):
            if (src, g, b) != (i, 1.0, 0.0):
                parts.append(
                    f"{i}={'-' if g < 0 else ''}{src}"
                    + (f"x{abs(g):.3g}" if abs(g) != 1.0 else "")
                    + (f"{b:+.3g}" if b else "")
                )
        return ",".join(parts) or "identity"


Hold = tuple[np.ndarray, np.ndarray] | None  # (mask, value) of the held inputs


def signed_permutations(d: int, dims: list[int]) -> list[Sensors]:
    """Every map that permutes and negates the readings in `dims` (the identity first)."""
    out = []
    for perm in permutations(dims):
        for signs in product((1.0, -1.0), repeat=len(dims)):
            order, gain = list(range(d)), [1.0] * d
            for target, source, sign in zip(dims, perm, signs):
                order[target], gain[target] = source, sign
            out.append(Sensors(tuple(order), tuple(gain), (0.0,) * d))
    return out


def readings(
    sensors: list[Sensors], obs: np.ndarray, next_obs: np.ndarray, hold: Hold
) -> tuple[np.ndarray, np.ndarray]:
    """(G, N, d) inputs and targets under each map, held inputs held (as the agent sees them)."""
    order = np.array([s.order for s in sensors])
    gain = np.array([s.gain for s in sensors])[:, None, :]
    bias = np.array([s.bias for s in sensors])[:, None, :]
    x = obs[:, order].transpose(1, 0, 2) * gain + bias
    y = next_obs[:, order].transpose(1, 0, 2) * gain + bias
    if hold is not None and hold[0].any():
        mask, value = hold
        moved = (next_obs - obs)[None, :, mask]
        x[:, :, mask] = value[mask]
        y[:, :, mask] = value[mask] + moved
    return x, y


def errors(
    weights: np.ndarray,
    variance: np.ndarray,
    labels: np.ndarray,
    obs: np.ndarray,
    next_obs: np.ndarray,
    sensors: list[Sensors],
    hold: Hold = None,
) -> np.ndarray:
    """(G, N, d) normalised prediction errors of the context's model under each map."""
    x, y = readings(sensors, obs.astype(np.float64), next_obs.astype(np.float64), hold)
    g, n, d = x.shape
    phi = features(x.reshape(g * n, d)).reshape(g, n, -1)
    predicted = x + np.einsum("gnf,nfd->gnd", phi, weights[labels])
    return (y - predicted) / np.sqrt(variance)


def surprises(
    weights: np.ndarray,
    variance: np.ndarray,
    labels: np.ndarray,
    obs: np.ndarray,
    next_obs: np.ndarray,
    sensors: list[Sensors],
    hold: Hold = None,
) -> np.ndarray:
    """(G,) mean over the transitions of sum_i error_i^2 / variance_i, per map."""
    return (errors(weights, variance, labels, obs, next_obs, sensors, hold) ** 2).sum(axis=2).mean(axis=1)


def suspects(per_reading: np.ndarray, free: np.ndarray) -> list[int]:
    """The readings whose mean normalised squared error is out of line: above 1 (what a right
    model gives) and within three orders of magnitude of the worst (normalised by a
    simulator's tiny error variances, a rewired reading's errors are millions). At most
    MAX_SUSPECTS of them, the worst."""
    worst = float(per_reading[free].max()) if free.any() else 0.0
    out = [int(i) for i in np.argsort(-per_reading) if free[i] and per_reading[i] > max(1.0, 1e-3 * worst)]
    return sorted(out[:MAX_SUSPECTS])


def fit_affine(
    weights: np.ndarray,
    variance: np.ndarray,
    labels: np.ndarray,
    obs: np.ndarray,
    next_obs: np.ndarray,
    base: Sensors,
    dims: list[int],
    hold: Hold = None,
    iterations: int = 12,
    biases: bool = True,
) -> tuple[Sensors, float]:
    """`base` with a gain and a bias per reading in `dims` fitted to the probe (damped
    Gauss-Newton), and its surprise; `biases` False fits the gains alone."""
    d = len(base.order)
    theta = np.array([1.0] * len(dims) + [0.0] * len(dims) * biases)  # gain factors, then biases

    def make(params: np.ndarray) -> Sensors:
        gain, bias = list(base.gain), list(base.bias)
        for i, dim in enumerate(dims):
            gain[dim] = base.gain[dim] * float(np.clip(params[i], *GAIN_RANGE))
            if biases:
                bias[dim] = base.bias[dim] + float(params[len(dims) + i])
        return Sensors(base.order, tuple(gain), tuple(bias))

    scale = np.maximum(np.abs(obs[:, [base.order[i] for i in dims]]).mean(axis=0), 1e-3)
    units = np.concatenate([np.ones(len(dims)), scale if biases else []])  # a gain in 1s, a bias in the reading's size
    start = theta.copy()

    def residuals(params_list: list[np.ndarray]) -> np.ndarray:
        data = errors(weights, variance, labels, obs, next_obs, [make(p) for p in params_list], hold).reshape(
            len(params_list), -1
        )
        # A weak pull to no correction: what the probe cannot tell (where the cart stands:
        # nothing in the dynamics depends on it) stays uncorrected.
        prior = PRIOR * (np.array(params_list) - start) / units
        return np.concatenate([data, prior], axis=1)

    def value(r: np.ndarray) -> float:  # the probe's surprise, without the prior's terms
        return float((r[: len(obs) * d] ** 2).sum() / len(obs))

    step = 1e-4 * units
    damping = 1e-3
    r0 = residuals([theta])[0]
    current, objective = value(r0), float((r0**2).sum())
    for _ in range(iterations):
        probes = [theta] + [theta + step[i] * np.eye(len(theta))[i] for i in range(len(theta))]
        r = residuals(probes)
        jac = ((r[1:] - r[0]) / step[:, None]).T  # (residuals, params)
        lhs = jac.T @ jac
        rhs = jac.T @ r[0]
        candidate = theta - np.linalg.solve(lhs + damping * np.diag(np.diag(lhs) + 1e-12), rhs)
        r1 = residuals([candidate])[0]
        if float((r1**2).sum()) < objective:
            theta, current, objective, damping = candidate, value(r1), float((r1**2).sum()), damping / 3
        else:
            damping *= 10
            if damping > 1e6:
                break
    return make(theta), current
