"""Speed of the ABA harness: batched DDQN against a plain per-trial loop; the vector env
against Gymnasium's CartPoleVectorEnv. Both pairs run in this process, one after the other.

1. capa's DDQN stepping 30 trials at once (stacked networks, one batched update per step)
   against the plain way: one env, one network, a replay buffer, an update every step, for one
   trial (30 trials in a row take 30 times as long). Same hyper-parameters. Goal >= 10x
   aggregate steps/s.
2. `CartPoleABAVector` (20 Euler sub-steps a step) against Gymnasium's CartPoleVectorEnv (one
   sub-step), random actions. Goal >= 1x env-steps/s.
3. capa's actor-critic (numpy, gradients written out) against the same one-step actor-critic
   through torch's autograd and `torch.optim.Adam` (stacked networks, batched: how capa ran it
   before), both for 30 trials with Table 1's settings. Goal >= 3x trial-steps/s.

    python benchmarks/aba_speed.py [--steps 3000] [--trials 30]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from capa.rl.envs import CartPoleABA, CartPoleABAVector
from capa.rl.envs.physics import Physics
from capa.rl.learners import make_config, make_learner
from capa.rl.learners.base import step
from capa.rl.nn.threads import torch_threads


def batched_ddqn(trials: int, steps: int, train_every: int) -> float:
    env = CartPoleABAVector(trials)
    obs, _ = env.reset(seed=0)
    config = make_config("ddqn", {"learning_starts": "100", "train_every": str(train_every)})
    learner = make_learner("ddqn", config, trials, 4, 2, seed=0)
    t0 = None
    for i in range(steps + 200):
        if i == 200:
            t0 = time.perf_counter()  # after warm-up and the first updates
        obs, _, _, _, done = step(learner, env, obs)
        learner.end_epoch(done)
    return trials * steps / (time.perf_counter() - t0)


def plain_ddqn(steps: int) -> float:
    """The textbook loop for one trial, as one would write it without batching."""
    c = make_config("ddqn", {})
    env = CartPoleABA()
    torch.manual_seed(0)
    rng = np.random.default_rng(0)

    def net():
        return nn.Sequential(
            nn.Linear(4, c.hidden), nn.ReLU(), nn.Linear(c.hidden, c.hidden), nn.ReLU(), nn.Linear(c.hidden, 2)
        )

    online, target = net(), net()
    target.load_state_dict(online.state_dict())
    opt = torch.optim.Adam(online.parameters(), lr=c.lr)
    buf_obs, buf_next = np.zeros((c.buffer, 4), np.float32), np.zeros((c.buffer, 4), np.float32)
    buf_a, buf_r, buf_d = np.zeros(c.buffer, np.int64), np.zeros(c.buffer, np.float32), np.zeros(c.buffer, np.float32)
    obs, _ = env.reset(seed=0)
    size = cursor = 0
    eps = 1.0
    t0 = None
    for i in range(steps + 200):
        if i == 200:
            t0 = time.perf_counter()
        if rng.random() < eps:
            action = int(rng.integers(2))
        else:
            with torch.no_grad():
                action = int(online(torch.from_numpy(obs)).argmax())
        nxt, r, term, trunc, _ = env.step(action)
        buf_obs[cursor], buf_next[cursor], buf_a[cursor], buf_r[cursor], buf_d[cursor] = obs, nxt, action, r, term
        cursor, size = (cursor + 1) % c.buffer, min(size + 1, c.buffer)
        if i >= 100:
            idx = rng.integers(size, size=c.batch)
            o, n = torch.from_numpy(buf_obs[idx]), torch.from_numpy(buf_next[idx])
            with torch.no_grad():
                best = online(n).argmax(dim=1, keepdim=True)
                y = torch.from_numpy(buf_r[idx]) + c.gamma * target(n).gather(1, best).squeeze(1) * (
                    1 - torch.from_numpy(buf_d[idx])
                )
            q = online(o).gather(1, torch.from_numpy(buf_a[idx])[:, None]).squeeze(1)
            loss = F.mse_loss(q, y) if c.loss == "mse" else F.smooth_l1_loss(q, y)
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(online.parameters(), c.max_grad_norm)
            opt.step()
        if i % c.target_every == 0:
            target.load_state_dict(online.state_dict())
        obs = nxt
        if term or trunc:
            obs, _ = env.reset()
            eps = max(eps * c.er_decay, c.er_min)
    return steps / (time.perf_counter() - t0)


def numpy_ac(trials: int, steps: int) -> float:
    learner = make_learner("ac", make_config("ac", {}), trials, 4, 2, seed=0)
    return _drive(learner.act, learner.observe, trials, steps)


def torch_ac(trials: int, steps: int) -> float:
    """The one-step actor-critic as one writes it with autograd: stacked (batched) networks."""
    c = make_config("ac", {})
    torch.manual_seed(0)

    def stacked(n_out: int) -> list[torch.Tensor]:
        shapes = [(trials, 4, c.hidden), (trials, 1, c.hidden), (trials, c.hidden, n_out), (trials, 1, n_out)]
        return [(torch.rand(s) * 0.2 - 0.1).requires_grad_() for s in shapes]

    def forward(p: list[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
        h = torch.relu(torch.baddbmm(p[1], x[:, None, :], p[0]))
        return torch.baddbmm(p[3], h, p[2])[:, 0]

    actor, critic = stacked(2), stacked(1)
    opt = torch.optim.Adam(actor + critic, lr=c.lr, fused=True)

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            probs = torch.softmax(forward(actor, torch.from_numpy(obs)), dim=1)
        return torch.multinomial(probs, 1)[:, 0].numpy()

    def observe(obs, actions, rewards, next_obs, terminated, truncated) -> None:
        s, s2 = torch.from_numpy(obs), torch.from_numpy(next_obs)
        value = forward(critic, s)[:, 0]
        with torch.no_grad():
            target = torch.from_numpy(rewards.astype(np.float32)) + c.gamma * forward(critic, s2)[
                :, 0
            ] * torch.from_numpy((~terminated).astype(np.float32))
        delta = target - value
        chosen = torch.log_softmax(forward(actor, s), dim=1).gather(1, torch.from_numpy(actions)[:, None])[:, 0]
        opt.zero_grad(set_to_none=True)
        (delta.pow(2) - chosen * delta.detach()).sum().backward()
        opt.step()

    return _drive(act, observe, trials, steps)


def _drive(act, observe, trials: int, steps: int) -> float:
    env = CartPoleABAVector(trials)
    obs, _ = env.reset(seed=0)
    t0 = None
    for i in range(steps + 200):
        if i == 200:
            t0 = time.perf_counter()
        actions = act(obs)
        nxt, rewards, terminated, truncated, info = env.step(actions)
        done = terminated | truncated
        final = np.where(done[:, None], info["final_obs"], nxt) if done.any() else nxt
        observe(obs, actions, rewards, final, terminated, truncated)
        obs = nxt
    return trials * steps / (time.perf_counter() - t0)


def env_rate(make, n: int, steps: int) -> float:
    env = make(n)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.integers(2, size=(steps, n))
    env.step(actions[0])
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    return n * steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--trials", type=int, default=30)
    args = ap.parse_args()
    default = make_config("ddqn", {}).train_every
    batched = batched_ddqn(args.trials, args.steps, default)
    same = batched_ddqn(args.trials, args.steps, 1)
    plain = plain_ddqn(args.steps)
    print(f"DDQN, {args.trials} trials batched, capa's update every {default} steps: {batched:9,.0f} trial-steps/s")
    print(f"DDQN, {args.trials} trials batched, update every step:        {same:9,.0f} trial-steps/s")
    print(f"DDQN, plain per-trial loop, update every step:           {plain:9,.0f} steps/s")
    print(
        f"  capa default vs plain {batched / plain:.1f}x   goal >= 10x: {'met' if batched / plain >= 10 else 'MISSED'}"
    )
    print(f"  like for like (both update every step): batching alone {same / plain:.1f}x")
    with torch_threads():  # one thread, as capa trains
        ours_ac, autograd_ac = numpy_ac(args.trials, args.steps), torch_ac(args.trials, args.steps)
    print(
        f"AC, {args.trials} trials: capa (numpy) {ours_ac:9,.0f} trial-steps/s; torch autograd {autograd_ac:9,.0f}; "
        f"ratio {ours_ac / autograd_ac:.1f}x   goal >= 3x: {'met' if ours_ac >= 3 * autograd_ac else 'MISSED'}"
    )
    for n in (args.trials, 256):
        ours = env_rate(lambda k: CartPoleABAVector(k), n, 20_000 // max(1, n // 30))
        theirs = env_rate(
            lambda k: gym.make_vec("CartPole-v1", num_envs=k, vectorization_mode="vector_entry_point"),
            n,
            20_000 // max(1, n // 30),
        )
        if n == args.trials:  # the goal is set at the experiment's own size
            print(
                f"env, {n} envs: capa (20 sub-steps) {ours:11,.0f} steps/s; Gymnasium CartPoleVectorEnv"
                f" (1 sub-step) {theirs:11,.0f}; ratio {ours / theirs:.2f}x   goal >= 1x:"
                f" {'met' if ours >= theirs else 'MISSED'}"
            )
        else:  # 20 compiled sub-steps against one is no like-for-like race: per sub-step, no goal
            sub = Physics().substeps
            print(
                f"env, {n} envs, per sub-step: capa {ours * sub:11,.0f} sub-steps/s; Gymnasium {theirs:11,.0f};"
                f" ratio {ours * sub / theirs:.2f}x (no goal)"
            )


if __name__ == "__main__":
    main()
