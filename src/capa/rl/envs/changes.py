"""What phase B changes in the cart-pole: the seed's inversion, or another change to try a
learner on (issue 6: one action's force scaled, gravity or pole length changed, a sensor
offset).

A change is written `KIND` or `KIND=VALUE`:
- `invert`: both pushes reversed (seed 001's phase B);
- `force=K`: the right push's force times K (the left push is untouched);
- `gravity=K`: gravity times K;
- `length=K`: the pole's length times K;
- `offset=RAD`: the pole-angle sensor reads RAD more than the true angle (the physics, and
  the failure test on the true angle, are unchanged).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from capa.errors import InputError
from capa.rl.envs.physics import Physics

KINDS = ("invert", "force", "gravity", "length", "offset")
# The largest factor or offset that still describes a cart-pole: beyond it the Euler steps
# overflow, or the first step ends every epoch, and a run would store nonsense.
LIMITS = {"force": 100.0, "gravity": 100.0, "length": 100.0, "offset": 0.2095}  # offset: the 12 deg fail angle
THETA = 2  # index of the pole angle in the observation


@dataclass(frozen=True)
class Change:
    kind: str = "invert"
    value: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise InputError(f"unknown change {self.kind!r}; choose from {', '.join(KINDS)}")
        if not math.isfinite(self.value):
            raise InputError(f"--change {self.kind}={self.value}: must be a finite number")
        if self.kind in ("gravity", "length") and self.value <= 0:
            raise InputError(f"--change {self.kind}={self.value:g}: the factor must be positive")
        limit = LIMITS.get(self.kind)
        if limit is not None and abs(self.value) > limit:
            raise InputError(f"--change {self.kind}={self.value:g}: at most {limit:g} in size")

    @classmethod
    def parse(cls, text: str | Change) -> Change:
        if isinstance(text, Change):
            return text
        kind, _, raw = text.strip().partition("=")
        if kind == "invert":
            if raw:
                raise InputError("--change invert takes no value")
            return cls("invert")
        if not raw:
            raise InputError(f"--change {kind}: give a value, e.g. {kind}=2" if kind in KINDS
                             else f"unknown change {kind!r}; choose from {', '.join(KINDS)}")
        try:
            value = float(raw)
        except ValueError:
            raise InputError(f"--change {text}: {raw!r} is not a number") from None
        return cls(kind, value)

    def __str__(self) -> str:
        return self.kind if self.kind == "invert" else f"{self.kind}={self.value:g}"

    def force_factors(self, n_actions: int) -> np.ndarray:
        """Per action, what the change multiplies its force by."""
        factors = np.ones(n_actions)
        if self.kind == "invert":
            factors[:] = -1.0
        elif self.kind == "force":
            factors[1] = self.value
        return factors

    def physics(self, p: Physics) -> Physics:
        """The physics while the change is on (the same object when it alters none)."""
        if self.kind == "gravity":
            return replace(p, gravity=p.gravity * self.value)
        if self.kind == "length":
            return replace(p, length=p.length * self.value)
        return p

    def sensor_offset(self, obs_dim: int) -> np.ndarray:
        """Added to the observation of the state while the change is on."""
        offset = np.zeros(obs_dim, dtype=np.float32)
        if self.kind == "offset":
            offset[THETA] = self.value
        return offset
