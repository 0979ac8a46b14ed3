"""Stacked networks: G independent MLPs (agents, or runs x agents) evaluated as one batched product.

A stacked layer holds weights of shape (G, in, out); input (G, batch, in) gives
(G, batch, out) through one `torch.baddbmm`. Member g's output depends only on
member g's parameters and inputs, so summing the members' losses gives every
member exactly the gradient it would get alone.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np
import torch
from torch import nn


class StackedLinear(nn.Module):
    """G independent affine maps, initialised like `nn.init.orthogonal_` per member."""

    def __init__(self, members: int, fan_in: int, fan_out: int, gain: float) -> None:
        super().__init__()
        weight = torch.empty(members, fan_out, fan_in)
        for g in range(members):
            nn.init.orthogonal_(weight[g], gain=gain)
        self.weight = nn.Parameter(weight.transpose(1, 2).contiguous())
        self.bias = nn.Parameter(torch.zeros(members, 1, fan_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (G, batch, in) -> (G, batch, out)."""
        return torch.baddbmm(self.bias, x, self.weight)


class StackedMLP(nn.Module):
    """G MLPs with ReLU hidden layers; every layer orthogonal with gain sqrt 2 and zero bias (SPEC 2)."""

    def __init__(
        self,
        members: int,
        fan_in: int,
        hidden: Sequence[int],
        fan_out: int,
        out_activation: nn.Module | None = None,
    ) -> None:
        super().__init__()
        sizes = [fan_in, *hidden]
        layers: list[nn.Module] = []
        for a, b in zip(sizes[:-1], sizes[1:]):
            layers += [StackedLinear(members, a, b, gain=math.sqrt(2)), nn.ReLU()]
        layers.append(StackedLinear(members, sizes[-1], fan_out, gain=math.sqrt(2)))
        if out_activation is not None:
            layers.append(out_activation)
        self.net = nn.Sequential(*layers)
        self.members = members

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (G, batch, in) -> (G, batch, out)."""
        return self.net(x)

    def numpy_forward(self, x: np.ndarray) -> np.ndarray:
        """The same map in numpy on views of the parameters, for acting on the CPU.

        Per environment step the batch is tiny and numpy's per-call cost is a
        fraction of torch's; the views share memory with the parameters, so they
        always see the latest update. Not for an output activation or gradients.
        """
        layers = [m for m in self.net if isinstance(m, StackedLinear)]
        for i, layer in enumerate(layers):
            x = x @ layer.weight.detach().numpy() + layer.bias.detach().numpy()
            if i < len(layers) - 1:
                np.maximum(x, 0, out=x)
        return x


def clip_grad_norm_per_member(params: Iterable[nn.Parameter], max_norm: float) -> torch.Tensor:
    """Clip each member's gradient (leading dim G) to `max_norm`, as if each were its own network.

    Returns the members' norms before clipping, shape (G,).
    """
    grads = [p.grad for p in params if p.grad is not None]
    flat = torch.cat([g.flatten(1) for g in grads], 1)
    norms = torch.linalg.vector_norm(flat, dim=1)
    scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(scale.view(-1, *([1] * (g.dim() - 1))))
    return norms
