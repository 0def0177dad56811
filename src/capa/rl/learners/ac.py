"""One-step actor-critic (Konda and Tsitsiklis 2000) for T trials; seed 001's settings:
learning rate 0.00075 (Adam), discount 0.99.

The seed leaves the networks open; here actor and critic are separate MLPs with one hidden
layer of 128 ReLU units, both updated every step from the TD error
delta = r + gamma V(s') - V(s) (no bootstrap past a failure): the critic by delta^2, the actor
by -log pi(a|s) delta.

Why numpy and gradients written out: this learner updates on every step from one transition
per trial, so its networks are tiny and a step is some forty small array operations. Through
torch's autograd and optimiser each operation cost 5-10 microseconds of dispatch, about 2 ms
a step for 30 trials, most of the ABA protocol's time; here the same arithmetic (float32,
the same Adam) runs in a fraction of that (`benchmarks/aba_speed.py`), and the backward pass
is short enough to read: a test checks it against torch's autograd.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from capa.rl.learners.base import LearnerDefaults, mlp_bytes
from capa.rl.learners.streams import POLICY, TrialStreams, init_rngs


@dataclass(frozen=True)
class ACConfig:
    lr: float = 0.00075  # Adam step size, actor and critic
    gamma: float = 0.99  # discount factor
    hidden: int = 128  # units in the hidden layer of each network


BETA1, BETA2, EPS = 0.9, 0.999, 1e-8  # Adam's defaults (Kingma and Ba 2015), as torch's


class StackedNet:
    """T one-hidden-layer ReLU networks, weights stacked along a leading trial axis, all in one
    flat float32 vector (so Adam updates every layer in a few operations). Initialised as
    torch's `nn.Linear`: uniform in +-1/sqrt(fan_in). W1 is (T, in, hidden) and W2
    (T, out, hidden): both gradients are then outer products whose last axis is the hidden
    one, which numpy broadcasts several times faster than a last axis of 1 or 2 outputs."""

    def __init__(self, rngs: Sequence[np.random.Generator], trials: int, n_in: int, hidden: int, n_out: int) -> None:
        """`rngs`: one per trial, so a trial's initial weights are its own."""
        self.shapes = [(trials, n_in, hidden), (trials, hidden), (trials, n_out, hidden), (trials, n_out)]
        fans = [n_in, n_in, hidden, hidden]
        self.theta = np.concatenate(
            [
                np.stack([r.uniform(-1 / math.sqrt(f), 1 / math.sqrt(f), size=s[1:]) for r in rngs]).ravel()
                for s, f in zip(self.shapes, fans)
            ]
        ).astype(np.float32)

    def split(self, flat: np.ndarray) -> list[np.ndarray]:
        """W1, b1, W2, b2 as views of `flat` (the parameters, or a gradient laid out like them)."""
        views, start = [], 0
        for shape in self.shapes:
            size = math.prod(shape)
            views.append(flat[start : start + size].reshape(shape))
            start += size
        return views

    def forward(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x (T, in) -> the hidden activations (T, hidden) and the outputs (T, out)."""
        w1, b1, w2, b2 = self.split(self.theta)
        h = np.maximum(np.matmul(x[:, None, :], w1)[:, 0] + b1, 0.0)
        return h, np.matmul(w2, h[:, :, None])[:, :, 0] + b2

    def backward(self, x: np.ndarray, h: np.ndarray, grad_out: np.ndarray, into: np.ndarray) -> None:
        """Write d loss / d theta into `into`, given d loss / d outputs (T, out) of `forward(x)`."""
        w2 = self.split(self.theta)[2]
        g_w1, g_b1, g_w2, g_b2 = self.split(into)
        np.multiply(grad_out[:, :, None], h[:, None, :], out=g_w2)
        g_b2[:] = grad_out
        g_pre = np.matmul(grad_out[:, None, :], w2)[:, 0] * (h > 0)  # back through W2, then the ReLU
        np.multiply(x[:, :, None], g_pre[:, None, :], out=g_w1)
        g_b1[:] = g_pre


class ACLearner(LearnerDefaults):
    name = "ac"

    @classmethod
    def least_memory(cls, config: ACConfig, trials: int, obs_dim: int, n_actions: int) -> int:
        # Actor and critic, each with its gradient and Adam's two moments.
        return mlp_bytes([obs_dim, config.hidden, n_actions], trials, copies=4) + mlp_bytes(
            [obs_dim, config.hidden, 1], trials, copies=4
        )

    def __init__(self, config: ACConfig, trials: int, obs_dim: int, n_actions: int, seeds: Sequence[int]) -> None:
        c = self.config = config
        self.trials = trials
        self.sampling = TrialStreams(seeds, POLICY)  # each trial's own draws (`streams`)
        init = init_rngs(seeds)
        self.actor = StackedNet(init, trials, obs_dim, c.hidden, n_actions)
        self.critic = StackedNet(init, trials, obs_dim, c.hidden, 1)
        size = self.actor.theta.size + self.critic.theta.size
        self.grad = np.zeros(size, np.float32)  # actor's, then critic's
        self.exp_avg = np.zeros(size, np.float32)
        self.exp_avg_sq = np.zeros(size, np.float32)
        self.work = np.zeros(size, np.float32)  # scratch for the update
        self.steps = 0
        self._acted: tuple | None = None  # (obs, hidden, probs) of the last act, for its observe

    def act(self, obs: np.ndarray) -> np.ndarray:
        hidden, logits = self.actor.forward(obs)
        probs = softmax(logits)
        self._acted = (obs, hidden, probs)
        # Inverse CDF: the first action whose cumulative probability exceeds a uniform draw.
        return (self.sampling.uniform()[:, None] >= probs.cumsum(axis=1)[:, :-1]).sum(axis=1)

    def value(self, obs: np.ndarray) -> np.ndarray:
        return self.critic.forward(obs)[1][:, 0]

    def observe(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        c = self.config
        h_critic, value = self.critic.forward(obs)
        target = rewards.astype(np.float32) + c.gamma * self.value(next_obs) * ~terminated
        delta = target - value[:, 0]
        if self._acted is not None and self._acted[0] is obs:  # the actor's pass from act(obs)
            h_actor, grad_logits = self._acted[1], self._acted[2].copy()
        else:
            h_actor, logits = self.actor.forward(obs)
            grad_logits = softmax(logits)
        self._acted = None
        # Loss per trial: delta^2 (critic) - log pi(a|s) * delta (actor, delta held constant);
        # summed over trials, so each trial's networks get their own gradient.
        # d/dV delta^2 = -2 delta;  d/dlogits -log softmax(logits)[a] = softmax(logits) - onehot(a).
        grad_logits[np.arange(self.trials), actions] -= 1.0
        split = self.actor.theta.size
        self.actor.backward(obs, h_actor, grad_logits * delta[:, None], self.grad[:split])
        self.critic.backward(obs, h_critic, (-2.0 * delta)[:, None], self.grad[split:])
        self.adam_step()

    def adam_step(self) -> None:
        """Adam as torch computes it: the moments, their bias corrections, then
        theta -= lr m^ / (sqrt(v^) + eps); in place, each line one pass over the parameters."""
        self.steps += 1
        g, m, v, work = self.grad, self.exp_avg, self.exp_avg_sq, self.work
        m *= BETA1
        m += np.multiply(g, 1 - BETA1, out=work)
        v *= BETA2
        np.multiply(g, g, out=work)
        v += np.multiply(work, 1 - BETA2, out=work)
        bias1, bias2 = 1 - BETA1**self.steps, 1 - BETA2**self.steps
        np.sqrt(v, out=work)
        work *= 1 / math.sqrt(bias2)
        work += EPS
        np.divide(m, work, out=work)
        work *= self.config.lr / bias1
        split = self.actor.theta.size
        self.actor.theta -= work[:split]
        self.critic.theta -= work[split:]

    def end_epoch(self, done: np.ndarray) -> None:
        pass  # nothing decays per epoch


def softmax(logits: np.ndarray) -> np.ndarray:
    e = np.exp(logits - logits.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)
