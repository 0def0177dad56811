"""Networks for T independent trials at once: weights stacked along a leading trial axis.

`StackedMLP` holds T MLPs; a forward pass is one batched matmul (`torch.baddbmm`) per layer
for all trials. Gradients never mix across trials (each trial's loss touches only its own
slice), and Adam is elementwise, so one optimiser over the stacked tensors trains T networks
exactly as T separate optimisers would.

Layout: the hidden layers' weights are (T, in, out) and the output layer's (T, out, in), so the
wide (hidden) axis is always the last one. A batched matmul whose result has a last axis of 1
or 2 (the actions, or a value) runs 3-5x slower than the same product transposed (measured
for 30 trials of 64 rows: 190 against 40 us), forward and in the weight's gradient alike.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch
from torch import nn

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable


class StackedMLP(nn.Module):
    def __init__(
        self,
        trials: int,
        sizes: list[int],
        generators: Sequence[torch.Generator],
        activation: Callable[[torch.Tensor], torch.Tensor] = torch.relu,
    ) -> None:
        """`generators`: one per trial (`streams.init_generators`), so a trial's initial
        weights are its own whatever trials are stacked beside it."""
        if len(generators) != trials:
            raise ValueError(f"one generator per trial ({trials}), got {len(generators)}")
        super().__init__()
        self.activation = activation  # between layers
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        last = len(sizes) - 2
        for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default initialisation
            w = torch.stack([torch.empty(fan_in, fan_out).uniform_(-bound, bound, generator=g) for g in generators])
            b = torch.stack([torch.empty(1, fan_out).uniform_(-bound, bound, generator=g) for g in generators])
            if i == last:  # the output layer: (T, out, in), the same draws transposed
                w, b = w.transpose(1, 2).contiguous(), b.transpose(1, 2).contiguous()
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))
        # The same parameters as a plain list: a ParameterList is walked through nn.Module's
        # attribute machinery, a few microseconds a layer on every pass.
        self._pairs = list(zip(self.weights, self.biases))

    def forward(self, x: torch.Tensor, trials: torch.Tensor | None = None) -> torch.Tensor:
        """x: (T, N, in) -> (T, N, out); with `trials` (L,), x is (L, N, in) and only those
        trials' networks are computed (their gradients land in the stacked tensors' rows)."""
        return self.forward_keeping(x, trials)[-1]

    def forward_keeping(self, x: torch.Tensor, trials: torch.Tensor | None = None) -> list[torch.Tensor]:
        """The input, every layer's activations and the output: what `backward` needs."""
        kept, last = [x], len(self._pairs) - 1
        for i, (w, b) in enumerate(self.layers(trials)):
            if i < last:  # in place: a hidden layer's activations are a megabyte, worth one pass less
                x = _IN_PLACE[self.activation](torch.baddbmm(b, x, w))
            else:  # (out, in) @ (in, N) -> (out, N), then (N, out); argmax is slow on the bare view
                x = torch.baddbmm(b, w, x.mT).mT.contiguous()
            kept.append(x)
        return kept

    def layers(self, trials: torch.Tensor | None = None) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return self._pairs if trials is None else [(w[trials], b[trials]) for w, b in self._pairs]

    @torch.no_grad()
    def backward(
        self, kept: list[torch.Tensor], grad_out: torch.Tensor, trials: torch.Tensor | None = None
    ) -> list[torch.Tensor]:
        """d loss / d (every weight and bias), in `parameters()`'s order (weights, then biases),
        given d loss / d output (T or L, N, out) of `forward_keeping`; written out, as autograd
        would compute it, for networks that update often on small batches, where autograd's
        bookkeeping costs more than the products (`learners/ddqn.py`)."""
        through_activation = _BACKWARDS[self.activation]
        layers, last = self.layers(trials), len(self._pairs) - 1
        g_w, g_b = [torch.empty(0)] * len(layers), [torch.empty(0)] * len(layers)
        g = grad_out
        for i in range(last, -1, -1):
            w, x = layers[i][0], kept[i]
            if i == last:  # out = (w @ x^T)^T + b with w (out, in)
                g_w[i], g_b[i] = torch.bmm(g.mT, x), g.sum(dim=1, keepdim=True).mT
                g_x = torch.bmm(g, w) if i else None
            else:  # out = act(x @ w + b) with w (in, out); g is already through the activation
                g_w[i], g_b[i] = torch.bmm(x.mT, g), g.sum(dim=1, keepdim=True)
                g_x = torch.bmm(g, w.mT) if i else None
            if g_x is not None:
                g = through_activation(g_x, x)  # x is the previous layer's activation output
        return [*g_w, *g_b]


_IN_PLACE: dict[Callable[[torch.Tensor], torch.Tensor], Callable[[torch.Tensor], torch.Tensor]] = {
    torch.relu: torch.relu_,
    torch.tanh: torch.tanh_,
}
_BACKWARDS: dict[
    Callable[[torch.Tensor], torch.Tensor], Callable[..., torch.Tensor]
] = {  # g -> g * activation'(pre), from the activation's output y: autograd's own kernels
    torch.relu: lambda g, y: torch.ops.aten.threshold_backward(g, y, 0),
    torch.tanh: lambda g, y: torch.ops.aten.tanh_backward(g, y),
}


def gather_rows(buffer: torch.Tensor, index: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """buffer[rows[:, None], index] for a (T, capacity, ...) buffer and an (L, B) index of the
    trials `rows` (L,): one `index_select` on the flattened buffer, several times faster than
    the two-axis advanced index."""
    capacity = buffer.shape[1]
    flat = (index + rows[:, None] * capacity).reshape(-1)
    picked = buffer.reshape(-1, *buffer.shape[2:]).index_select(0, flat)
    return picked.reshape(*index.shape, *buffer.shape[2:])


def clip_grad_norm_per_trial(parameters: Iterable[torch.nn.Parameter], max_norm: float) -> None:
    """Clip each trial's gradient to `max_norm` on its own (a global norm would couple trials)."""
    grads = [p.grad for p in parameters if p.grad is not None]
    if not grads:
        return
    norms = torch.stack([torch.linalg.vector_norm(g.reshape(g.shape[0], -1), dim=1) for g in grads])
    scale = (max_norm / (torch.linalg.vector_norm(norms, dim=0) + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(scale.view(-1, *([1] * (g.dim() - 1))))
