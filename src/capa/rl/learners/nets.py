"""Networks for T independent trials at once: weights stacked along a leading trial axis.

`StackedMLP` holds T MLPs; a forward pass is one batched matmul (`torch.baddbmm`) per layer
for all trials. Gradients never mix across trials (each trial's loss touches only its own
slice), and Adam is elementwise, so one optimiser over the stacked tensors trains T networks
exactly as T separate optimisers would.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class StackedMLP(nn.Module):
    def __init__(self, trials: int, sizes: list[int], generator: torch.Generator, activation=torch.relu) -> None:
        super().__init__()
        self.activation = activation  # between layers
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default initialisation
            w = torch.empty(trials, fan_in, fan_out).uniform_(-bound, bound, generator=generator)
            b = torch.empty(trials, 1, fan_out).uniform_(-bound, bound, generator=generator)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))

    def forward(self, x: torch.Tensor, trials: torch.Tensor | None = None) -> torch.Tensor:
        """x: (T, N, in) -> (T, N, out); with `trials` (L,), x is (L, N, in) and only those
        trials' networks are computed (their gradients land in the stacked tensors' rows)."""
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if trials is not None:
                w, b = w[trials], b[trials]
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = self.activation(x)
        return x


def clip_grad_norm_per_trial(parameters, max_norm: float) -> None:
    """Clip each trial's gradient to `max_norm` on its own (a global norm would couple trials)."""
    grads = [p.grad for p in parameters if p.grad is not None]
    if not grads:
        return
    squares = sum(g.pow(2).reshape(g.shape[0], -1).sum(dim=1) for g in grads)
    scale = (max_norm / (squares.sqrt() + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(scale.view(-1, *([1] * (g.dim() - 1))))
