"""What phase B changes in the cart-pole: the seed's inversion, or another change to try a
learner on - the novelty suite (issue 17).

A change is written `KIND` or `KIND=VALUE`. Actuators:
- `invert`: both pushes reversed (seed 001's phase B);
- `force_right=K` (or `force=K`), `force_left=K`: that push's force times K (0: dead);
- `push=K`: both pushes times K (`push=0.95` is a harmless change);
- `delay=N`: each action takes effect N steps late (0 N for an epoch's first N steps).
Sensors (observation index I: 0 cart position, 1 cart velocity, 2 pole angle, 3 angular velocity):
- `swap=I,J`: readings I and J swapped; `flip=I`: reading I negated; `scale=I:K`: reading I times K;
- `offset=RAD`: the pole-angle reading is RAD more than the true angle; `bias=I:B`: reading I
  is B more than the true value.
Dynamics:
- `gravity=K`, `length=K` (the pole's), `masspole=K`: that quantity times K;
- `friction=MU`: Coulomb friction between cart and track, MU x the total weight against the
  cart's velocity (Barto, Sutton & Anderson 1983; 0 in the seed);
Ramps (gradual changes): `drift=K` (gravity), `drift_masspole=K`, `drift_length=K`,
`drift_push=K` (both pushes): that quantity ramps linearly from x1 to xK over B's first
`ramp_steps` steps (`--change-steps`, default `DRIFT_STEPS`), then stays at xK.
A sensor change alters what is read, never the physics or the failure test on the true state.

Several changes at once (`Changes`, written `invert+swap=0,2`; `--change` given twice) apply
together: force factors multiply, delays add, physics changes apply in turn, and sensor
changes compose in the order given (the second reads what the first made of the readings).
Each kind comes once, but a sensor kind once per reading (`scale=0:2+scale=3:0.5`).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace
from functools import cache, cached_property
from typing import TYPE_CHECKING

import numpy as np

from capa.core.errors import InputError
from capa.rl.envs.physics import Physics

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

OBS = 4  # physical readings a sensor change may touch (a phase signal is not one)
THETA = 2  # index of the pole angle in the observation
DRIFT_STEPS = 20_000  # default steps of B over which a ramp runs (100 epochs of 200)
MAX_RAMP_STEPS = 1_000_000
# A ramp and the physics quantity (or "push") it ramps.
RAMPS = {"drift": "gravity", "drift_masspole": "masspole", "drift_length": "length", "drift_push": "push"}
_FACTORS = ("force", "force_right", "force_left", "push", "gravity", "length", "masspole", *RAMPS)
KINDS = ("invert", *_FACTORS, "delay", "swap", "flip", "scale", "offset", "bias", "friction")
# The largest factor or offset that still describes a cart-pole: beyond it the Euler steps
# overflow, or the first step ends every epoch, and a run would store nonsense.
LIMITS = {
    **dict.fromkeys(_FACTORS, 100.0),
    "scale": 100.0,
    "offset": 0.2095,  # offset: the 12 deg fail angle
    "bias": 2.4,
    "friction": 10.0,
    "delay": 50,
}  # bias: the track's half-length
_POSITIVE = ("gravity", "length", "masspole", *RAMPS)
_HELP = {"swap": "swap=I,J", "flip": "flip=I", "scale": "scale=I:K", "bias": "bias=I:B", "delay": "delay=N"}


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
        size = self.args[1] if self.kind in ("scale", "bias") else value
        if limit is not None and abs(size) > limit:
            why = " (the pole counts as fallen at 0.2095 rad, 12 degrees)" if self.kind == "offset" else ""
            low = "0" if self.kind in ("friction", "delay") else f"-{limit:g}"
            bounds = f"from 0 (excluded) to {limit:g}" if self.kind in _POSITIVE else f"from {low} to {limit:g}"
            raise InputError(f"--change {self}: out of range; {self.kind} takes {bounds}{why}")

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
        if kind in ("scale", "bias"):
            index, sep, amount = raw.partition(":")
            if not sep:
                what = "FACTOR, e.g. scale=3:2" if kind == "scale" else "AMOUNT, e.g. bias=1:0.2"
                raise InputError(f"--change {kind}={raw}: give READING:{what}")
            return cls(kind, (float(_index(kind, index)), _number(kind, amount)))
        return cls(kind, (_number(kind, raw),))

    def __str__(self) -> str:
        if self.kind == "invert":
            return "invert"
        if self.kind == "swap":
            return f"swap={int(self.args[0])},{int(self.args[1])}"
        if self.kind in ("scale", "bias"):
            return f"{self.kind}={int(self.args[0])}:{self.args[1]:g}"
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
    def ramp(self) -> str | None:
        """The quantity a gradual change ramps (None: the change is there at once)."""
        return RAMPS.get(self.kind)

    def ramp_factor(self, b_steps: ArrayLike, ramp_steps: int = DRIFT_STEPS) -> np.ndarray:
        """A ramp's factor after `b_steps` steps of B (scalar or array): 1 at the start, the
        change's value from `ramp_steps` on."""
        return 1.0 + (self.value - 1.0) * np.minimum(1.0, np.asarray(b_steps) / ramp_steps)

    @property
    def delay(self) -> int:
        """Steps by which an action takes effect late while the change is on."""
        return int(self.value) if self.kind == "delay" else 0

    # -- dynamics --------------------------------------------------------------------------

    def physics(self, p: Physics) -> Physics:
        """The physics while the change is on (the same object when it alters none; for
        a ramp, the physics at the ramp's end - `Changes.dynamics` gives it step by step)."""
        if self.kind in ("gravity", "drift"):
            return replace(p, gravity=p.gravity * self.value)
        if self.kind in ("length", "drift_length"):
            return replace(p, length=p.length * self.value)
        if self.kind in ("masspole", "drift_masspole"):
            return replace(p, masspole=p.masspole * self.value)
        if self.kind == "friction":
            return replace(p, friction=self.value)
        return p

    # -- sensors ---------------------------------------------------------------------------

    @property
    def rewires(self) -> bool:
        return self.kind in ("swap", "flip", "scale", "offset", "bias")

    @property
    def readings(self) -> frozenset[int]:
        """The readings a sensor change alters (none for any other change)."""
        if self.kind == "swap":
            return frozenset(int(a) for a in self.args)
        if self.kind in ("flip", "scale", "bias"):
            return frozenset((int(self.args[0]),))
        return frozenset((THETA,)) if self.kind == "offset" else frozenset()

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
        elif self.kind == "bias":
            bias[int(self.args[0])] = self.args[1]
        return order, gain, bias

    def read(self, true: np.ndarray) -> np.ndarray:
        """The readings (..., 4) of true float32 states while the change is on."""
        return _read(self, true)


def _read(change: Change | Changes, true: np.ndarray) -> np.ndarray:
    """What the sensors read of true states (..., 4) under `change`'s (order, gain, bias)."""
    if not change.rewires:
        return true
    order, gain, bias = change.sensors()
    return true[..., order] * gain + bias


@cache
def _ramp_starts(changes: Changes, p: Physics) -> tuple[tuple[Change, float | None], ...]:
    """Each ramp of `changes` with the value its quantity starts from, as the other changes
    leave it (None: a push ramp, a factor on the force). Asked every step, the same each time."""
    out = []
    for c in changes.ramps:
        start = p
        for other in changes.parts:
            start = start if other is c else other.physics(start)
        out.append((c, None if c.ramp == "push" else float(getattr(start, str(c.ramp)))))
    return tuple(out)


@dataclass(frozen=True)
class Changes:
    """What B changes: one change or several at once, and how long a ramp takes."""

    parts: tuple[Change, ...] = (Change(),)
    ramp_steps: int = DRIFT_STEPS

    def __post_init__(self) -> None:
        if not self.parts:
            raise InputError("--change: give at least one change")
        for i, c in enumerate(self.parts):
            for d in self.parts[:i]:
                if c.kind != d.kind:
                    continue
                if not c.readings:
                    raise InputError(f"--change {self}: each kind of change at most once")
                # One sensor kind may alter several readings (gains on two readings); a reading
                # altered twice by one kind (two gains on the angle) is one change written twice.
                if both := sorted(c.readings & d.readings):
                    raise InputError(
                        f"--change {self}: reading {both[0]} altered twice by {c.kind}; "
                        f"give each reading's {c.kind} once"
                    )
        if not 1 <= self.ramp_steps <= MAX_RAMP_STEPS:
            raise InputError(f"--change-steps {self.ramp_steps}: out of range; from 1 to {MAX_RAMP_STEPS:,} steps")
        if self.delay > LIMITS["delay"]:
            raise InputError(f"--change {self}: delays add up to {self.delay}; at most {LIMITS['delay']} steps")

    @classmethod
    def parse(cls, text: str | Change | Changes, ramp_steps: int = DRIFT_STEPS) -> Changes:
        """`invert`, `invert+swap=0,2`, or a list of them; a `Change` or `Changes` as they are."""
        if isinstance(text, Changes):
            return text if text.ramp_steps == ramp_steps else replace(text, ramp_steps=ramp_steps)
        if isinstance(text, Change):
            return cls((text,), ramp_steps)
        # '+' joins changes; a '+' inside a value (offset=+0.1) is not followed by a letter.
        pieces = [p for p in re.split(r"\+(?=\s*[A-Za-z])", text) if p.strip()]
        return cls(tuple(Change.parse(p) for p in pieces) or (Change.parse(text),), ramp_steps)

    def __str__(self) -> str:
        return "+".join(str(c) for c in self.parts)

    @property
    def kind(self) -> str:
        return self.parts[0].kind if len(self.parts) == 1 else "several"

    def force_factors(self, n_actions: int) -> np.ndarray:
        return np.prod([c.force_factors(n_actions) for c in self.parts], axis=0)

    @property
    def delay(self) -> int:
        return sum(c.delay for c in self.parts)

    def physics(self, p: Physics) -> Physics:
        for c in self.parts:
            p = c.physics(p)
        return p

    @cached_property  # asked on every step of a vectorised env
    def ramps(self) -> tuple[Change, ...]:
        return tuple(c for c in self.parts if c.ramp)

    def dynamics(self, p: Physics, b_steps: ArrayLike) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """For envs `b_steps` (array) into B: the physics quantities that ramp, per env, and the
        factor on each env's push (1 without a push ramp)."""
        b = np.asarray(b_steps)
        values: dict[str, np.ndarray] = {}
        push = np.ones(b.shape)
        for c, start in _ramp_starts(self, p):
            factor = c.ramp_factor(b, self.ramp_steps)
            if start is None:
                push = push * factor
            else:
                values[str(c.ramp)] = start * factor
        return values, push

    @property
    def rewires(self) -> bool:
        return any(c.rewires for c in self.parts)

    def sensors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(order, gain, bias) of all sensor changes composed: reading i is true[order[i]] *
        gain[i] + bias[i]. Composing r1 = t[o1] g1 + b1 with r2 = r1[o2] g2 + b2 gives order
        o1[o2], gain g1[o2] g2, bias b1[o2] g2 + b2."""
        order = np.arange(OBS)
        gain = np.ones(OBS, dtype=np.float32)
        bias = np.zeros(OBS, dtype=np.float32)
        for c in self.parts:
            o, g, b = c.sensors()
            order, gain, bias = order[o], gain[o] * g, bias[o] * g + b
        return order, gain, bias

    def read(self, true: np.ndarray) -> np.ndarray:
        return _read(self, true)
