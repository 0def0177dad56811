"""A randomly drawn novelty suite: cases from the classes of change, parameters from stated
ranges (`benchmarks/novelty_suite.py --draw N --draw-seed S`).

A fixed suite tests what its author thought of; a draw tests the classes. Each case draws its
class uniformly, then its parameters uniformly from the ranges below (a learner is judged on
seeds nobody tuned it on).

Classes and ranges:
- relabelling: invert; swap=I,J; flip=I; scale=I:K, K in [0.3, 0.7] or [1.5, 3];
  offset=RAD in [0.02, 0.15]; bias=I:B, I in {0, 1, 3}, abs(B) in [0.1, 0.5];
- dynamics: force_left / force_right=K in [0, 0.5]; masspole=K in [2, 10]; length=K in
  [0.5, 0.7] or [1.5, 2.5]; gravity=K in [1.5, 4]; friction=MU in [0.1, 0.5]; delay=1 or 2;
- noise onset: push=1 with sensor noise of std in [0.01, 0.1] in B only;
- ramp: drift=K in [1.8, 4] (gravity), drift_masspole=K in [3, 10], drift_push=K in
  [0.2, 0.5]; over N in [5 000, 40 000] steps;
- out of range: delay=N, N in 3-6; scale=I:K, K in [4, 8]; offset=RAD in [0.15, 0.19];
- pair: two changes at once, one of relabelling and one of dynamics, of different kinds;
- harmless: push=K in [0.93, 0.98]; offset=RAD in [0.001, 0.006].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from capa.rl.envs.changes import DRIFT_STEPS, Changes

CLASSES = ("relabelling", "dynamics", "noise onset", "ramp", "out of range", "pair", "harmless")
RAMP_ONSET = 1.5  # a ramp "begins" when its quantity has moved this far from its start (x1.5, or /1.5)


@dataclass(frozen=True)
class Case:
    klass: str
    change: str
    noise: float = 0.0  # sensor noise's std, in B only
    change_steps: int = DRIFT_STEPS

    @property
    def label(self) -> str:
        extra = f" noise {self.noise:.3f}" if self.noise else ""
        ramp = f" over {self.change_steps}" if Changes.parse(self.change).ramps else ""
        return f"{self.change}{extra}{ramp}"

    def onset_steps(self) -> int:
        """Steps into B at which the change is there: 0, or for a ramp the step at which its
        quantity has moved RAMP_ONSET times from its start."""
        ramps = Changes.parse(self.change, self.change_steps).ramps
        if not ramps:
            return 0
        k = ramps[0].value
        target = RAMP_ONSET if k > 1 else 1 / RAMP_ONSET
        if (k - 1) == 0 or not min(1.0, k) <= target <= max(1.0, k):
            return self.change_steps
        return int(np.ceil(round((target - 1) / (k - 1) * self.change_steps, 6)))  # round: 6000.0000001 is 6000


def _u(rng: np.random.Generator, lo: float, hi: float, digits: int = 3) -> float:
    return round(float(rng.uniform(lo, hi)), digits)


def _either(rng: np.random.Generator, *ranges: tuple[float, float]) -> float:
    return _u(rng, *ranges[int(rng.integers(len(ranges)))])


def _relabelling(rng: np.random.Generator) -> str:
    kind = ("invert", "swap", "flip", "scale", "offset", "bias")[int(rng.integers(6))]
    if kind == "swap":
        i, j = sorted(int(x) for x in rng.choice(4, 2, replace=False))
        return f"swap={i},{j}"
    if kind == "flip":
        return f"flip={int(rng.integers(4))}"
    if kind == "scale":
        return f"scale={int(rng.integers(4))}:{_either(rng, (0.3, 0.7), (1.5, 3.0))}"
    if kind == "offset":
        return f"offset={_u(rng, 0.02, 0.15)}"
    if kind == "bias":
        return f"bias={int(rng.choice([0, 1, 3]))}:{_u(rng, 0.1, 0.5) * (1 if rng.random() < 0.5 else -1):g}"
    return "invert"


def _dynamics(rng: np.random.Generator) -> str:
    kind = ("force_left", "force_right", "masspole", "length", "gravity", "friction", "delay")[int(rng.integers(7))]
    if kind in ("force_left", "force_right"):
        return f"{kind}={_u(rng, 0.0, 0.5)}"
    if kind == "masspole":
        return f"masspole={_u(rng, 2.0, 10.0)}"
    if kind == "length":
        return f"length={_either(rng, (0.5, 0.7), (1.5, 2.5))}"
    if kind == "gravity":
        return f"gravity={_u(rng, 1.5, 4.0)}"
    if kind == "friction":
        return f"friction={_u(rng, 0.1, 0.5)}"
    return f"delay={int(rng.integers(1, 3))}"


def _case(rng: np.random.Generator, klass: str) -> Case:
    if klass == "relabelling":
        return Case(klass, _relabelling(rng))
    if klass == "dynamics":
        return Case(klass, _dynamics(rng))
    if klass == "noise onset":
        return Case(klass, "push=1", noise=_u(rng, 0.01, 0.1))
    if klass == "ramp":
        kind = ("drift", "drift_masspole", "drift_push")[int(rng.integers(3))]
        value = {"drift": (1.8, 4.0), "drift_masspole": (3.0, 10.0), "drift_push": (0.2, 0.5)}[kind]
        return Case(klass, f"{kind}={_u(rng, *value)}", change_steps=int(rng.integers(5_000, 40_001)))
    if klass == "out of range":
        which = int(rng.integers(3))
        if which == 0:
            return Case(klass, f"delay={int(rng.integers(3, 7))}")
        if which == 1:
            return Case(klass, f"scale={int(rng.integers(4))}:{_u(rng, 4.0, 8.0)}")
        return Case(klass, f"offset={_u(rng, 0.15, 0.19)}")
    if klass == "pair":
        while True:
            first, second = _relabelling(rng), _dynamics(rng)
            pair = [first, second] if rng.random() < 0.5 else [second, first]
            if first.split("=")[0] != second.split("=")[0]:
                return Case(klass, "+".join(pair))
    if rng.random() < 0.5:
        return Case(klass, f"push={_u(rng, 0.93, 0.98)}")
    return Case(klass, f"offset={_u(rng, 0.001, 0.006)}")


def draw(n: int, seed: int) -> list[Case]:
    """n cases, the same for the same seed; every case parses (its change is a valid one)."""
    rng = np.random.default_rng([seed, 26])
    cases = []
    for _ in range(n):
        case = _case(rng, CLASSES[int(rng.integers(len(CLASSES)))])
        Changes.parse(case.change, case.change_steps)  # a drawn case outside capa's ranges stops here
        cases.append(case)
    return cases
