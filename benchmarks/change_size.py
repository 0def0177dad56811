"""How large is a change, physically? The relative change it makes to one step of the cart-pole.

From the same states, under the same actions, one step in the unchanged world and one in the
changed one; the size is |delta_changed - delta_unchanged| / |delta_unchanged| over the four
state variables (the median over the steps of `--envs` starts). The actions are a hand-written
balancing controller's (bang-bang on the pole's angle and speed, as a learnt policy is), with
`--flip` of them flipped at random so states off its path are visited too. Sensor changes
(offset, scale, swap, flip) move nothing physical and read 0; a ramp (`drift=K`) reads its
start, where it has not moved yet.

Used in docs/reproduction.md to ask whether a size separates the drawn suite's harmless class
(pushes 0.95-1) from the dynamics changes a policy copes with: it does not (gravity x2.4 is
smaller than a 5 % weaker push).

    python benchmarks/change_size.py push=0.95 gravity=2.435 friction=0.121 masspole=5
"""

from __future__ import annotations

import argparse

import numpy as np

from capa.core.errors import InputError
from capa.rl.envs import CartPoleABAVector


def change_size(change: str, envs: int = 64, steps: int = 300, flip: float = 0.1, seed: int = 0) -> float:
    """The median relative change of one step's state change under `change`."""
    rng = np.random.default_rng(seed)
    before, after = CartPoleABAVector(envs, change=change), CartPoleABAVector(envs, change=change)
    obs, _ = before.reset(seed=list(range(seed, seed + envs)))
    after.reset(seed=list(range(seed, seed + envs)))
    after.set_changed(True, obs)
    sizes = []
    for _ in range(steps):
        x, v, theta, omega = before.state.T
        push = (theta + 0.4 * omega + 0.02 * x + 0.08 * v > 0).astype(np.int64)
        actions = np.where(rng.random(envs) < flip, 1 - push, push)
        start = before.state.copy()
        after.state = start.copy()
        _, _, term, trunc, _ = before.step(actions)
        _, _, term_after, trunc_after, _ = after.step(actions)
        alive = ~(term | trunc | term_after | trunc_after)
        unchanged, changed = (before.state - start)[alive], (after.state - start)[alive]
        sizes.append(np.linalg.norm(changed - unchanged, axis=1) / np.linalg.norm(unchanged, axis=1))
    return float(np.median(np.concatenate(sizes)))


def _count(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 100_000:
        raise argparse.ArgumentTypeError(f"must be a whole number from 1 to 100000 (got {text!r})")
    return int(text)


def _share(text: str) -> float:
    try:
        share = float(text)
    except ValueError:
        share = float("nan")
    if not 0.0 <= share <= 1.0:  # NaN fails too
        raise argparse.ArgumentTypeError(f"must be a share from 0 to 1 (got {text!r})")
    return share


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("changes", nargs="+", help="as --change takes them: push=0.95, gravity=2.435, ...")
    ap.add_argument("--envs", type=_count, default=64, help="starts stepped side by side")
    ap.add_argument("--steps", type=_count, default=300, help="steps from each start")
    ap.add_argument("--flip", type=_share, default=0.1, help="share of the controller's actions flipped at random")
    args = ap.parse_args()
    for change in args.changes:
        try:
            size = change_size(change, args.envs, args.steps, args.flip)
        except InputError as err:  # a typo in a change: one line, as the command line says it
            ap.error(str(err))
        print(f"{change:24s} {size:.4f}")


if __name__ == "__main__":
    main()
