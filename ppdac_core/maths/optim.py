"""Adam on flat buffers: the update of `torch.optim.Adam` (no AMSGrad, no weight decay) through its fused kernel.

Own code rather than torch.optim because constructing any torch optimiser
imports torch._dynamo, which costs about a second of every run's start-up; the
kernel itself (`torch._fused_adam_`) is an operator and imports nothing.
Each network's parameters live as views of one (members, size) buffer and
their gradients as views of another (`FlatParameters`), so zeroing, per-member
clipping and the Adam update are a few operations per network, not a few per
tensor: for a single run's small networks those per-call costs were most of
the optimiser's time.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Callable, Sequence
from typing import TypeVar

import torch

T = TypeVar("T")

warnings.filterwarnings("ignore", message="grad and param do not obey the gradient layout contract")
"""Autograd warns once when it adds into a `.grad` that is not laid out like a lone tensor would be; the
views of `FlatParameters` are such gradients on purpose."""


ROW_ALIGN = 64
"""Each member's row of a flat buffer is padded with zeros to a multiple of this many floats.

The fused Adam kernel takes a buffer in vectors of up to 16 floats and its
last few elements one by one, which rounds differently; unpadded, the last
member's last parameters met the scalar tail alone but the vector loop in a
stack, and a run drifted from itself stacked. Padded, every parameter sits in
the same vector lane whatever the stack, and the tail holds only zeros, which
stay zero (no gradient, no step).
"""


class FlatParameters:
    """One network's parameters (leading dimension: the member) as views of one (members, size) buffer.

    Row g of `data` is member g's parameters, in parameter order, then zeros up
    to a multiple of ROW_ALIGN; `grad` is laid out the same way and every
    parameter's `.grad` is a view of it, so autograd accumulates straight into it.
    """

    def __init__(self, network: torch.nn.Module) -> None:
        self.network = network
        self.bind()

    def bind(self) -> None:
        """Build the buffers from the parameters' current values, where they are (again after `Module.to`,
        which may have replaced the parameter objects)."""
        self.params = list(self.network.parameters())
        members = self.params[0].shape[0]
        rows = [p.detach().reshape(members, -1) for p in self.params]
        self.width = sum(r.shape[1] for r in rows)
        """Parameters per member, before the padding."""
        rows.append(rows[0].new_zeros(members, -self.width % ROW_ALIGN))
        self.data = torch.cat(rows, 1)
        self.grad = torch.zeros_like(self.data)
        for p, view in zip(self.params, self.views(self.data), strict=True):
            p.data = view
        self.grads = self.views(self.grad)
        self.zero_grad()

    def views(self, buffer: torch.Tensor) -> list[torch.Tensor]:
        """Every parameter's view of a (members, size) buffer laid out like `data`: the parameters themselves
        for `data`, their gradients for `grad`, and for `compiled_gradient` (compiled.py) the buffer it
        differentiates."""
        views, offset = [], 0
        for p in self.params:
            size = p[0].numel()
            views.append(buffer[:, offset:offset + size].view(p.shape))
            offset += size
        return views

    def __deepcopy__(self, memo: dict) -> FlatParameters:
        """A copy over the copied network: copying the buffers and the parameters apart would part them."""
        return FlatParameters(copy.deepcopy(self.network, memo))

    def zero_grad(self) -> None:
        """Zero the gradient buffer and point every `.grad` at its view (whatever set it elsewhere)."""
        self.grad.zero_()
        for p, g in zip(self.params, self.grads, strict=True):
            p.grad = g

    def clip_per_member(self, max_norm: float) -> torch.Tensor:
        """Scale each member's gradient to norm at most `max_norm`, as if each were its own network.

        Returns the members' norms before clipping, shape (members,).
        """
        factor, norms = clip_factor(self.grad, max_norm)
        self.grad.mul_(factor)
        return norms


def clip_factor(grad: torch.Tensor, max_norm: float) -> tuple[torch.Tensor, torch.Tensor]:
    """What each member's row of a flat gradient (members, size) is multiplied by to have norm at most
    `max_norm`, (members, 1), and the rows' norms (members,): torch's clip_grad_norm_, member by member."""
    norms = torch.linalg.vector_norm(grad, dim=1)
    return (max_norm / (norms + 1e-6)).clamp(max=1.0)[:, None], norms


class Adam:
    """Adam (Kingma and Ba) with bias correction, eps added outside the square root as torch does.

    Each of `networks` is one flat buffer and is clipped on its own. Equals torch.optim.Adam on the separate
    parameters, step for step: tests/test_optim.py `test_matches_torch_adam_over_several_steps`.
    """

    def __init__(
        self,
        networks: Sequence[torch.nn.Module],
        lr: float,
        eps: float = 1e-8,
        betas: tuple[float, float] = (0.9, 0.999),
    ) -> None:
        self.groups = [FlatParameters(network) for network in networks]
        self.lr, self.eps, self.betas = lr, eps, betas
        self.steps = 0
        self.exp_avg = [torch.zeros_like(g.data) for g in self.groups]
        self.exp_avg_sq = [torch.zeros_like(g.data) for g in self.groups]

    def to(self, device: torch.device) -> None:
        """Move the moment estimates beside parameters that moved to `device`, and rebuild the flat buffers there."""
        self.exp_avg = [m.to(device) for m in self.exp_avg]
        self.exp_avg_sq = [v.to(device) for v in self.exp_avg_sq]
        for group in self.groups:
            group.bind()

    def zero_grad(self) -> None:
        for group in self.groups:
            group.zero_grad()

    def clip_per_member(self, max_norm: float) -> list[torch.Tensor]:
        """Clip every network's gradient per member; each network's norms before clipping."""
        return [group.clip_per_member(max_norm) for group in self.groups]

    def gradient(self, objective: Callable[..., tuple[torch.Tensor, T]], max_norm: float, *args: object) -> T:
        """Differentiate `objective`'s loss (a scalar) into every network's gradient buffer, clip it per member to
        `max_norm`, and return `objective`'s second value; `step` then applies it.

        Autograd's way; `ppdac_core.maths.compiled.compiled_gradient` does the same in one compiled frame.
        """
        loss, aux = objective(*args)
        self.zero_grad()
        loss.backward()
        self.clip_per_member(max_norm)
        return aux

    @torch.no_grad()
    def step(self) -> None:
        """One Adam step of every network, through the kernel behind `torch.optim.Adam(fused=True)`.

        One pass over each buffer instead of the six of the update written in
        tensor operations (ten times faster on eight stacked runs' estimators);
        it takes the bias-corrected step torch's Adam takes, to rounding.
        """
        self.steps += 1
        beta1, beta2 = self.betas
        count = torch.full((), float(self.steps), device=self.exp_avg[0].device)
        torch._fused_adam_(
            [g.data for g in self.groups], [g.grad for g in self.groups], self.exp_avg, self.exp_avg_sq, [],
            [count] * len(self.groups), lr=self.lr, beta1=beta1, beta2=beta2, weight_decay=0.0, eps=self.eps,
            amsgrad=False, maximize=False,
        )

    def state_dict(self) -> dict:
        return {"steps": self.steps, "exp_avg": self.exp_avg, "exp_avg_sq": self.exp_avg_sq}

    def load_state_dict(self, state: dict) -> None:
        """Moments saved unpadded (before ROW_ALIGN) load into the padded rows' leading columns."""
        saved = state["exp_avg"] + state["exp_avg_sq"]
        mine = self.exp_avg + self.exp_avg_sq
        widths = [g.width for g in self.groups] * 2
        if len(saved) != len(mine) or any(
            a.dim() != 2 or a.shape[0] != b.shape[0] or a.shape[1] not in (width, b.shape[1])
            for b, a, width in zip(mine, saved, widths, strict=True)
        ):
            raise ValueError("optimizer state of another layout")
        self.steps = state["steps"]
        for m, s in zip(mine, saved, strict=True):
            m.zero_()
            m[:, :s.shape[1]].copy_(s)
