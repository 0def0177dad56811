"""Double DQN (van Hasselt et al. 2016) for T trials at once; seed 001's settings.

Table 1: learning rate 0.001 (Adam), exploration 1.0 x0.99 per epoch down to 0.01, discount
0.99. What the seed leaves open is chosen here and documented in `DDQNConfig`. The target
of a transition is r + gamma Q_target(s', argmax_a Q_online(s', a)), not bootstrapped past a
failure (bootstrapped past the 200-step truncation); the online network is updated every
`train_every` steps from a uniform replay batch.

How the open settings were chosen (A1 only, 8 seeded trials, 500 epochs; the table is in
docs/reproduction.md): an update every step (Huber loss, hard target copy every 500 steps)
brought no trial to the success rule; an update every 4 steps, as in Mnih et al. (2015), none
within 500 epochs either; with a squared TD error instead of the Huber loss 6 of 8. The Huber
loss caps each sample's gradient at 1 while cart-pole's values grow towards 1 / (1 - gamma)
= 100, so the values are learned slowly. A soft target (tau 0.005 every step) got 2 of 8; a
100 000 replay 7 of 8, within noise of 20 000, which was kept (the replay's size decides how
long A1's transitions outweigh B's: see the sensitivity runs in docs/reproduction.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from capa.core.errors import InputError
from capa.rl.learners.base import LearnerDefaults, check_decay_every, decay, mlp_bytes
from capa.rl.learners.streams import EXPLORE, REPLAY, TrialStreams, init_generators
from capa.rl.nn.stacked import StackedMLP, clip_grad_norm_per_trial, gather_rows


@dataclass(frozen=True)
class DDQNConfig:
    lr: float = 0.001  # Adam step size
    er: float = 1.0  # exploration rate epsilon
    er_decay: float = 0.99  # per epoch
    er_min: float = 0.01
    gamma: float = 0.99  # discount factor
    hidden: int = 64  # units in each of the two hidden layers
    buffer: int = 20_000  # replay capacity per trial (transitions)
    batch: int = 64  # replay batch per trial and update
    learning_starts: int = 500  # steps before the first update
    train_every: int = 4  # steps between updates (Mnih et al. 2015)
    target_every: int = 250  # steps between target updates
    tau: float = 1.0  # target <- tau * online + (1 - tau) * target at each update (1: a copy)
    loss: str = "mse"  # "mse" or "huber" (smooth L1) on the TD error
    max_grad_norm: float = 10.0  # each trial's gradient is clipped to this norm
    decay_every: str = "epoch"  # exploration's decay: "epoch" (Table 1's reading here) or "step"

    def __post_init__(self) -> None:
        check_decay_every(self.decay_every)
        if self.loss not in ("mse", "huber"):
            raise InputError(f"--set loss={self.loss}: choose mse or huber")
        if not 0.0 < self.tau <= 1.0:
            raise InputError(f"--set tau={self.tau}: must be in (0, 1]")
        if min(self.train_every, self.target_every, self.batch, self.buffer, self.hidden) < 1:
            raise InputError("--set train_every, target_every, batch, buffer and hidden must be positive")


class DDQNLearner(LearnerDefaults):
    name = "ddqn"

    def __init__(self, config: DDQNConfig, trials: int, obs_dim: int, n_actions: int, seeds: Sequence[int]) -> None:
        c = self.config = config
        self.trials, self.n_actions = trials, n_actions
        self.exploring = TrialStreams(seeds, EXPLORE)  # each trial's own draws (`streams`)
        self.sampling = TrialStreams(seeds, REPLAY)
        sizes = [obs_dim, c.hidden, c.hidden, n_actions]
        init = init_generators(seeds)
        self.online = StackedMLP(trials, sizes, init)
        self.target = StackedMLP(trials, sizes, init)
        self.target.load_state_dict(self.online.state_dict())
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=c.lr, fused=True)
        # One row per transition: s, s', action, reward, failed (float32; actions are small
        # integers, exact in it). A random draw reads one 44-byte row, where five buffers
        # took five scattered reads and five gathers.
        self.obs_dim = obs_dim
        self.replay = torch.zeros(trials, c.buffer, 2 * obs_dim + 3)
        self.size = self.cursor = self.steps = 0
        self.er = np.full(trials, c.er)
        self._rows = torch.arange(trials)
        self.live = np.ones(trials, dtype=bool)  # finished trials are no longer trained

    @classmethod
    def least_memory(cls, config: DDQNConfig, trials: int, obs_dim: int, n_actions: int) -> int:
        nets = mlp_bytes([obs_dim, config.hidden, config.hidden, n_actions], trials, copies=5)
        return nets + 4 * trials * config.buffer * (2 * obs_dim + 3)

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            greedy = self.online(torch.from_numpy(obs)[:, None, :])[:, 0].argmax(dim=1).numpy()
        explore = self.exploring.uniform() < self.er
        return np.where(explore, self.exploring.integers(self.n_actions), greedy)

    def observe(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        c, i = self.config, self.cursor
        row = np.concatenate([obs, next_obs, actions[:, None], rewards[:, None], terminated[:, None]], axis=1)
        self.replay[:, i] = torch.from_numpy(row.astype(np.float32))
        self.cursor = (i + 1) % c.buffer
        self.size = min(self.size + 1, c.buffer)
        self.steps += 1
        if c.decay_every == "step":
            self.er = np.maximum(self.er * c.er_decay, c.er_min)
        if self.steps >= c.learning_starts and self.steps % c.train_every == 0:
            self.update()
        if self.steps % c.target_every == 0:
            with torch.no_grad():
                for t, o in zip(self.target.parameters(), self.online.parameters()):
                    t.lerp_(o, c.tau)

    def update(self) -> None:
        """One gradient step on a uniform replay batch per live trial, each drawn from that
        trial's own stream."""
        if self.live.all():
            rows, trials = self._rows, None
            idx = torch.from_numpy(self.sampling.integers(self.size, self.config.batch))
        else:  # only the live trials' networks are computed: the update costs what they do
            live = np.flatnonzero(self.live)
            rows = trials = torch.from_numpy(live)
            idx = torch.from_numpy(self.sampling.integers(self.size, self.config.batch, rows=live))
        obs, actions, rewards, next_obs, terminal = self.transitions(gather_rows(self.replay, idx, rows))
        self.learn(obs, actions, rewards, next_obs, terminal, trials=trials)

    def transitions(self, rows: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Replay rows (..., 2 obs + 3) -> obs, actions, rewards, next_obs, terminal."""
        d = self.obs_dim
        return (
            rows[..., :d],
            rows[..., 2 * d].long(),
            rows[..., 2 * d + 1],
            rows[..., d : 2 * d],
            rows[..., 2 * d + 2],
        )

    @torch.no_grad()
    def learn(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        rewards: torch.Tensor,
        next_obs: torch.Tensor,
        terminal: torch.Tensor,
        weight: torch.Tensor | None = None,
        trials: torch.Tensor | None = None,
    ) -> None:
        """One gradient step on the given (T, B, ...) transitions; `weight` (T,) scales each
        trial's loss (0: that trial's gradient is zero). With `trials` (L,), the transitions are
        those trials' only (L, B, ...) and only their networks are computed.

        The loss per trial is the mean over its batch of the TD error's square (or Huber), summed
        over trials, so every trial gets its own gradient. The gradient is written out
        (`StackedMLP.backward`; a test checks it against autograd): an update is a dozen batched
        matmuls, and autograd's bookkeeping around them had cost as much as the products."""
        c, batch = self.config, obs.shape[1]
        # s and s' through the online network in one pass; s' only picks the target's action,
        # so the backward pass below takes the s half alone.
        kept = self.online.forward_keeping(torch.cat([obs, next_obs], dim=1), trials)
        target = self.td_target(rewards, next_obs, terminal, trials, online_next=kept[-1][:, batch:])
        kept = [k[:, :batch] for k in kept]
        error = kept[-1].gather(2, actions[..., None]).squeeze(2) - target
        # d loss / d q: mse 2e / B; Huber (smooth L1, beta 1) clamp(e, -1, 1) / B.
        grad_q = (error.clamp(-1.0, 1.0) if c.loss == "huber" else 2.0 * error) / error.shape[1]
        if weight is not None:
            grad_q *= (weight if trials is None else weight[trials])[:, None]
        grad_out = torch.zeros_like(kept[-1]).scatter_(2, actions[..., None], grad_q[..., None])
        grads = self.online.backward(kept, grad_out, trials)
        for p, g in zip(self.online.parameters(), grads):
            if trials is None:
                p.grad = g
            else:  # the other trials' gradients are zero, as autograd would leave them
                p.grad = torch.zeros_like(p)
                p.grad[trials] = g
        clip_grad_norm_per_trial(self.online.parameters(), c.max_grad_norm)
        self.optimizer.step()

    @torch.no_grad()
    def td_target(
        self,
        rewards: torch.Tensor,
        next_obs: torch.Tensor,
        terminal: torch.Tensor,
        trials: torch.Tensor | None = None,
        online_next: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """r + gamma Q_target(s', argmax_a Q_online(s', a)): the online network picks the action,
        the target network values it (plain DQN would take max_a Q_target and overestimate).
        `online_next`: Q_online(s'), when the caller has it already."""
        if online_next is None:
            online_next = self.online(next_obs, trials)
        best = online_next.argmax(dim=2, keepdim=True)
        future = self.target(next_obs, trials).gather(2, best).squeeze(2)
        return rewards + self.config.gamma * future * (1.0 - terminal)

    def retire(self, trials: np.ndarray) -> None:
        """Finished trials' networks are no longer updated (they still act, unused, in the lock-step)."""
        self.live[trials] = False

    def end_epoch(self, done: np.ndarray) -> None:
        c = self.config
        if c.decay_every == "epoch":
            self.er = decay(self.er, c.er_decay, c.er_min, done)
