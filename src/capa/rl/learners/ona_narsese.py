"""How the cart-pole is told to ONA: the state as one Narsese event, and the feedback.

Four encodings of the state (`ONAConfig.encoding`), compared by runs in docs/reproduction.md:

- `buckets` - the seed's: each chosen variable (`state`, letters of x, v, t, w) in 4 buckets
  split at the seed's edges, the atoms joined in one product: `<(t2 * w3) --> state>`.
- `fine` - angle and angular velocity on a finer grid (8 x 6 buckets, `FINE_EDGES`), so a
  state tells near-upright from leaning and a slow swing from a fast one.
- `relational` - which side the pole leans to and whether it is falling further or coming
  back, from the signs of theta and omega alone: `<(left * falling) --> pole>`.
- `banded` - the relational terms and whether the pole is inside the balanced band the
  feedback rewards (|theta| <= 0.02 rad): `<((left * near) * falling) --> pole>`.

Under InvSIG the phase signal joins the product as `p0` / `p1`. The feedback is the same for
every encoding: `good. :|:` when the pole ends the step in the seed's centre angle buckets
(|theta| <= 0.02 rad, `BALANCED`), `good. :|: %0%` when not (ONA's own cart-pole test);
`feedback=alive` gives `good` on every step the pole stays up.
"""

from __future__ import annotations

from bisect import bisect_left, bisect_right

import numpy as np

ENCODINGS = ("buckets", "fine", "relational", "banded")
FEEDBACK = ("balance", "alive")

# The seed's edges (rad, rad/s, m, m/s): [-, e0[, [e0, e1[, [e1, e2], ]e2, -] -> 0..3.
EDGES = {"x": (-0.2, 0.0, 0.2), "v": (-0.3, 0.0, 0.3), "t": (-0.02, 0.0, 0.02), "w": (-0.01, 0.0, 0.01)}
# The finer grid: the angle resolves the balanced band (0.005 rad) up to near the failure
# angle (0.21 rad); the angular velocity a still pole (0.15 rad/s) from a swing (0.5 rad/s).
FINE_EDGES = {"t": (-0.06, -0.02, -0.005, 0.0, 0.005, 0.02, 0.06), "w": (-0.5, -0.15, 0.0, 0.15, 0.5)}
BALANCED = EDGES["t"][2]  # rad: the seed's two centre angle buckets


def bucket(value: float, edges: tuple[float, ...]) -> int:
    """The seed's ONA discretisation, for any edges: with the seed's (e0, e1, e2) it is
    [-, e0[, [e0, e1[, [e1, e2], ]e2, -] -> 0..3. A value on an edge belongs to the bucket on its
    zero side, and 0 to the first bucket above it."""
    return bisect_left(edges, value) if value > 0 else bisect_right(edges, value)


def product(atoms: list[str]) -> str:
    """ONA's products are binary: nest them, pairs first: ((a * b) * (c * d))."""
    while len(atoms) > 1:
        atoms = [f"({a} * {b})" for a, b in zip(atoms[::2], atoms[1::2])] + (atoms[-1:] if len(atoms) % 2 else [])
    return atoms[0]


def encode(obs: np.ndarray, variables: str = "xvtw", encoding: str = "buckets") -> str:
    """The state event of one observation (4 readings, a fifth under InvSIG)."""
    theta, omega = float(obs[2]), float(obs[3])
    if encoding in ("relational", "banded"):
        side = "left" if theta < 0 else "right"
        # falling: moving further to the side it leans to, or still (gravity pulls it over)
        motion = "falling" if omega == 0 or (omega < 0) == (theta < 0) else "rising"
        atoms = [side, "near" if abs(theta) <= BALANCED else "far"] if encoding == "banded" else [side]
        state, copula = product(atoms + [motion]), "pole"
    else:
        if encoding == "fine":
            atoms = [f"t{bucket(theta, FINE_EDGES['t'])}", f"w{bucket(omega, FINE_EDGES['w'])}"]
        else:
            atoms = [f"{k}{bucket(float(obs['xvtw'.index(k)]), EDGES[k])}" for k in variables]
        state, copula = product(atoms), "state"
    if len(obs) > 4:  # InvSIG
        state = f"({state} * p{int(obs[4] > 0.5)})"
    return f"<{state} --> {copula}>. :|:"


def feedback(next_obs: np.ndarray, terminated: bool, kind: str) -> str:
    good = not terminated and (kind == "alive" or abs(float(next_obs[2])) <= BALANCED)
    return "good. :|:" if good else "good. :|: %0%"
