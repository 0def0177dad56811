"""PPO's update (Schulman et al. 2017), written once: the ABA learner (`learners/ppo.py`, T
trials batched) and the task-set policy (`taskset.py`, one masked policy) both call it.

Shapes: the last axis is time (or the minibatch), any leading axes are independent trials;
losses are means over the last axis, summed over the trials, so each trial's networks get the
gradient of their own mean loss.

Seed 000's settings (`learners.ppo.PPOConfig`) give the policy and the value network learning
rates of their own, so each has its own Adam (`Optimisers`). The value coefficient (0.0418)
then has no effect: the critic's gradient comes from the value loss alone, and Adam divides
each parameter's step by the running RMS of its gradient, so a constant factor on that loss
cancels (up to Adam's epsilon). It would act through a shared trunk or a global gradient-norm
clip, neither of which the seed describes; it is kept so that every setting the seed states
is stated here too.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn


def gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    failed: torch.Tensor,
    ended: torch.Tensor,
    gamma: float,
    lam: float,
) -> torch.Tensor:
    """Generalised advantage estimates along the last axis.

    delta_k = r_k + gamma V(s'_k) [not failed] - V(s_k); the trace stops where an epoch ended
    (`ended`), and a truncated epoch (ended, not failed) bootstraps from its last state's value."""
    deltas = rewards + gamma * next_values * (1 - failed) - values
    advantages = torch.zeros_like(deltas)
    running = torch.zeros(deltas.shape[:-1])
    for k in range(deltas.shape[-1] - 1, -1, -1):
        running = deltas[..., k] + gamma * lam * (1 - ended[..., k]) * running
        advantages[..., k] = running
    return advantages


def normalised(advantages: torch.Tensor) -> torch.Tensor:
    """Mean 0 and standard deviation 1 along the last axis (a single one is left as it is)."""
    if advantages.shape[-1] < 2:
        return advantages
    centred = advantages - advantages.mean(dim=-1, keepdim=True)
    return centred / (advantages.std(dim=-1, keepdim=True) + 1e-8)


def clipped_loss(
    dist: torch.distributions.Categorical,
    actions: torch.Tensor,
    old_logp: torch.Tensor,
    advantages: torch.Tensor,
    values: torch.Tensor,
    returns: torch.Tensor,
    *,
    clip: float,
    ent_coef: float,
    vf_coef: float,
) -> torch.Tensor:
    """The clipped surrogate, minus the entropy bonus, plus the squared value error (halved)."""
    ratio = torch.exp(dist.log_prob(actions) - old_logp)
    clipped = torch.clamp(ratio, 1 - clip, 1 + clip)
    policy_loss = -torch.min(ratio * advantages, clipped * advantages).mean(dim=-1).sum()
    entropy = dist.entropy().mean(dim=-1).sum()
    value_loss = 0.5 * (values - returns).pow(2).mean(dim=-1).sum()
    return policy_loss - ent_coef * entropy + vf_coef * value_loss


class Optimisers:
    """An Adam for the policy and one for the value network, stepped together."""

    def __init__(
        self, policy: Iterable[nn.Parameter], value: Iterable[nn.Parameter], policy_lr: float, value_lr: float
    ) -> None:
        # fused: one kernel per optimiser; the per-tensor loop had cost more than the small nets.
        self.policy = torch.optim.Adam(policy, lr=policy_lr, fused=True)
        self.value = torch.optim.Adam(value, lr=value_lr, fused=True)

    def step(self, loss: torch.Tensor) -> None:
        self.policy.zero_grad(set_to_none=True)
        self.value.zero_grad(set_to_none=True)
        loss.backward()
        self.policy.step()
        self.value.step()
