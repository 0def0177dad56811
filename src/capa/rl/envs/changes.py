"""What phase B changes in the cart-pole: the seed's inversion, or another change to try a
learner on - the novelty suite (issue 17).

A change is written `KIND` or `KIND=VALUE`. Actuators:
- `invert`: both pushes reversed (seed 001's phase B);
- `force_right=K` (or `force=K`), `force_left=K`: that push's force times K (0: dead);
- `push=K`: both pushes times K (`push=0.95` is a harmless change);
- `delay=N`: each action takes effect N steps late (0 N for an epoch's first N steps).
Sensors (observation index I: 0 cart position, 1 cart velocity, 2 pole angle, 3 angular velocity):
- `swap=I,J`: readings I and J swapped; `flip=I`: reading I negated; `scale=I:K`: reading I times K;
- `offset=RAD`: the pole-angle reading is RAD more than the true angle.
Dynamics:
- `gravity=K`, `length=K` (the pole's), `masspole=K`: that quantity times K;
- `friction=MU`: Coulomb friction between cart and track, MU x the total weight against the
  cart's velocity (Barto, Sutton & Anderson 1983; 0 in the seed);
- `drift=K`: gravity ramps linearly from x1 to xK over B's first `DRIFT_STEPS` steps.
A sensor change alters what is read, never the physics or the failure test on the true state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from capa.errors import InputError
from capa.rl.envs.physics import Physics

OBS = 4  # physical readings a sensor change may touch (a phase signal is not one)
THETA = 2  # index of the pole angle in the observation
DRIFT_STEPS = 20_000  # steps of B over which `drift` ramps gravity (100 epochs of 200)
_FACTORS = ("force", "force_right", "force_left", "push", "gravity", "length", "masspole", "drift")
KINDS = ("invert", *_FACTORS, "delay", "swap", "flip", "scale", "offset", "friction")
# The largest factor or offset that still describes a cart-pole: beyond it the Euler steps
# overflow, or the first step ends every epoch, and a run would store nonsense.
LIMITS = {**dict.fromkeys(_FACTORS, 100.0), "scale": 100.0, "offset": 0.2095,  # offset: the 12 deg fail angle
          "friction": 10.0, "delay": 50}
_POSITIVE = ("gravity", "length", "masspole", "drift")
_HELP = {"swap": "swap=I,J", "flip": "flip=I", "scale": "scale=I:K", "delay": "delay=N"}


def _index(kind: str, raw: str) -> int:
    try:
        index = int(raw)
    except ValueError:
        raise InputError(f"--change {kind}: {raw!r} is not an observation index (0-{OBS - 1})") from None
    if not 0 <= index < OBS:
        raise InputError(f"--change {kind}: index {index} is not one of the readings 0-{OBS - 1}")
    return index


def _number(kind: str, raw: str) -> float:
    try:
        return float(raw)
    except ValueError:
        raise InputError(f"--change {kind}={raw}: {raw!r} is not a number") from None


@dataclass(frozen=True)
class Change:
    kind: str = "invert"
    args: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise InputError(f"unknown change {self.kind!r}; choose from {', '.join(KINDS)}")
        if not all(math.isfinite(a) for a in self.args):
            raise InputError(f"--change {self}: values must be finite numbers")
        value = self.value
        if self.kind in _POSITIVE and value <= 0:
            raise InputError(f"--change {self}: the factor must be positive")
        if self.kind in ("friction", "delay") and value < 0:
            raise InputError(f"--change {self}: must be 0 or more")
        if self.kind == "delay" and value != int(value):
            raise InputError(f"--change {self}: a whole number of steps")
        if self.kind == "scale" and self.args[1] == 0:
            raise InputError(f"--change {self}: a reading times 0 is no reading; give a non-zero factor")
        if self.kind == "swap" and self.args[0] == self.args[1]:
            raise InputError(f"--change {self}: swap two different readings")
        limit = LIMITS.get(self.kind)
        size = self.args[1] if self.kind == "scale" else value
        if limit is not None and abs(size) > limit:
            raise InputError(f"--change {self.kind}: at most {limit:g} in size")

    @property
    def value(self) -> float:
        return self.args[0] if self.args else 1.0

    @classmethod
    def parse(cls, text: str | Change) -> Change:
        if isinstance(text, Change):
            return text
        kind, _, raw = text.strip().partition("=")
        kind = kind.strip().replace("-", "_")
        if kind == "invert":
            if raw:
                raise InputError("--change invert takes no value")
            return cls("invert")
        if kind not in KINDS:
            raise InputError(f"unknown change {kind!r}; choose from {', '.join(KINDS)}")
        if not raw:
            raise InputError(f"--change {kind}: give a value, e.g. {_HELP.get(kind, kind + '=2')}")
        if kind == "swap":
            parts = raw.split(",")
            if len(parts) != 2:
                raise InputError(f"--change swap={raw}: give two readings, e.g. swap=0,2")
            return cls(kind, (float(_index(kind, parts[0])), float(_index(kind, parts[1]))))
        if kind == "flip":
            return cls(kind, (float(_index(kind, raw)),))
        if kind == "scale":
            index, sep, factor = raw.partition(":")
            if not sep:
                raise InputError(f"--change scale={raw}: give READING:FACTOR, e.g. scale=3:2")
            return cls(kind, (float(_index(kind, index)), _number(kind, factor)))
        return cls(kind, (_number(kind, raw),))

    def __str__(self) -> str:
        if self.kind == "invert":
            return "invert"
        if self.kind == "swap":
            return f"swap={int(self.args[0])},{int(self.args[1])}"
        if self.kind == "scale":
            return f"scale={int(self.args[0])}:{self.args[1]:g}"
        if self.kind in ("flip", "delay"):
            return f"{self.kind}={int(self.value)}"
        return f"{self.kind}={self.value:g}"

    # -- actuators -------------------------------------------------------------------------

    def force_factors(self, n_actions: int) -> np.ndarray:
        """Per action, what the change multiplies its force by."""
        factors = np.ones(n_actions)
        if self.kind == "invert":
            factors[:] = -1.0
        elif self.kind in ("force", "force_right"):
            factors[1] = self.value
        elif self.kind == "force_left":
            factors[0] = self.value
        elif self.kind == "push":
            factors[:] = self.value
        return factors

    @property
    def delay(self) -> int:
        """Steps by which an action takes effect late while the change is on."""
        return int(self.value) if self.kind == "delay" else 0

    # -- dynamics --------------------------------------------------------------------------

    def physics(self, p: Physics) -> Physics:
        """The physics while the change is on (the same object when it alters none; for
        `drift`, the physics at the ramp's end - `gravity_factor` gives it step by step)."""
        if self.kind in ("gravity", "drift"):
            return replace(p, gravity=p.gravity * self.value)
        if self.kind == "length":
            return replace(p, length=p.length * self.value)
        if self.kind == "masspole":
            return replace(p, masspole=p.masspole * self.value)
        if self.kind == "friction":
            return replace(p, friction=self.value)
        return p

    def gravity_factor(self, b_steps):
        """`drift`: gravity's factor after `b_steps` steps of B (scalar or array)."""
        return 1.0 + (self.value - 1.0) * np.minimum(1.0, np.asarray(b_steps) / DRIFT_STEPS)

    # -- sensors ---------------------------------------------------------------------------

    @property
    def rewires(self) -> bool:
        return self.kind in ("swap", "flip", "scale", "offset")

    def sensors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(order, gain, bias): while the change is on, reading i is true[order[i]] * gain[i] + bias[i]."""
        order = np.arange(OBS)
        gain = np.ones(OBS, dtype=np.float32)
        bias = np.zeros(OBS, dtype=np.float32)
        if self.kind == "swap":
            i, j = int(self.args[0]), int(self.args[1])
            order[i], order[j] = j, i
        elif self.kind == "flip":
            gain[int(self.value)] = -1.0
        elif self.kind == "scale":
            gain[int(self.args[0])] = self.args[1]
        elif self.kind == "offset":
            bias[THETA] = self.value
        return order, gain, bias

    def read(self, true: np.ndarray) -> np.ndarray:
        """The readings (..., 4) of true float32 states while the change is on."""
        if not self.rewires:
            return true
        order, gain, bias = self.sensors()
        return true[..., order] * gain + bias
