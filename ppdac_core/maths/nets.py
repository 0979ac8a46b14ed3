"""Stacked networks: G independent MLPs (agents, or runs x agents) evaluated as one batched product.

A stacked layer holds weights of shape (G, in, out); input (G, batch, in) gives
(G, batch, out) through one `torch.baddbmm`. Member g's output depends only on
member g's parameters and inputs, so summing the members' losses gives every
member exactly the gradient it would get alone.

A `StackedMLP`'s forward and backward are written out (`_ReluChain`) rather
than left to autograd's generic per-layer graph: that saves a pass over every
activation per layer (the bias broadcast of baddbmm, relu's separate output)
and takes a skinny last layer's products in their fast orientation: its weight
gradient as (1 x S) @ (S x H) rather than (H x S) @ (S x 1), and for a single
output column (critics, estimators) its forward as (1 x H) @ (H x S) and its
input gradient as a broadcast multiply, each giving the same numbers.
"""

from __future__ import annotations

from itertools import pairwise
import math
from collections.abc import Sequence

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


CHUNK_BYTES = 2**19
"""On the CPU, members go through the layers a few at a time, each chunk's widest product operand at most this size.

A chunk's activations then stay in a core's L2 cache from one layer (and one
elementwise pass) to the next; eight stacked PPDAC runs' estimators have 8 MB
per layer, and passing over them in memory cost more than their products.
Counted in the products' dtype, bfloat16 products go through twice as many
members a call as float32's (6 against 3 at the estimators' shape), which
took 5-7% off an update of 7 or 8 stacked runs beside another process
(docs/performance.md).
"""


class _ReluChain(torch.autograd.Function):
    """y = L_k(relu(... relu(L_1(x)))) for stacked affine layers L_i(h) = h @ W_i + b_i.

    Saves each chunk's layer inputs (the previous layer's relu output, which is
    zero exactly where relu's gradient is zero) and the weights; nothing else.
    With `products` (a dtype, or None for x's own) the products take their
    operands in that dtype, rounded as they enter, and everything else stays in
    x's: so bfloat16 products save their inputs and weights at half the size.
    Every tensor is made fresh and the chunks' results are joined by `torch.cat`,
    never written into slices of a larger tensor, so that torch.compile traces
    it without copying whole buffers for each slice (ppdac_core/maths/compiled.py).
    Equals autograd through plain `h @ W + b` and `relu` layers: tests/test_nets.py
    `test_written_out_backward_equals_autograd_of_the_layers` and `..._passes_gradcheck`.
    """

    @staticmethod
    def forward(x: torch.Tensor, products: torch.dtype | None, *params: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The output, then every chunk's layer inputs and the weights in the products' dtype (for `setup_context`
        to save; no gradient flows into them)."""
        low = products or x.dtype
        weights = [w.to(low).view_as(w) for w in params[0::2]]  # a view where no cast is made: torch.func saves no input
        biases = params[1::2]
        saved, outs = [], []
        for c in _chunks(x, weights):
            h = x[c]
            for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
                h = h.to(low)
                saved.append(h)
                h = _product(h, w[c]).to(x.dtype).add_(b[c])
                if i < len(weights) - 1:
                    h.clamp_(min=0)
            outs.append(h)
        return (_joined(outs), *saved, *weights)

    @staticmethod
    def setup_context(ctx: torch.autograd.function.FunctionCtx, inputs: tuple, output: tuple) -> None:
        """Save what `forward` returned beside its output: the forward of torch.func's transforms (which
        `compiled_gradient` differentiates through) may not touch ctx itself."""
        x, _, *params = inputs
        ctx.chunks = _chunks(x, output[-(len(params) // 2):])
        ctx.mark_non_differentiable(*output[1:])
        ctx.save_for_backward(*output[1:])

    @staticmethod
    def backward(
        ctx: torch.autograd.function.FunctionCtx, grad: torch.Tensor, *_: torch.Tensor
    ) -> tuple[torch.Tensor | None, ...]:
        chunks = ctx.chunks
        saved = ctx.saved_tensors
        layers = len(saved) // (len(chunks) + 1)
        weights = saved[len(chunks) * layers:]
        weight_grads: list[list[torch.Tensor]] = [[] for _ in weights]
        bias_grads: list[list[torch.Tensor]] = [[] for _ in weights]
        input_grads = []
        grad = grad.contiguous()
        for k, c in enumerate(chunks):
            inputs = saved[k * layers:(k + 1) * layers]
            d = grad[c]
            ones = d.new_ones(d.shape[0], 1, d.shape[1])
            for i in reversed(range(layers)):
                a = inputs[i]
                bias_grads[i].append(torch.bmm(ones, d))  # a sum over samples that rounds alike in any chunk
                low = d.to(a.dtype)
                if d.shape[-1] < a.shape[-1]:
                    weight_grads[i].append(torch.bmm(low.transpose(1, 2), a).transpose(1, 2).to(d.dtype))
                else:
                    weight_grads[i].append(torch.bmm(a.transpose(1, 2), low).to(d.dtype))
                if i > 0 or ctx.needs_input_grad[0]:
                    d = _input_grad(low, weights[i][c], d.dtype)
                    if i > 0:
                        d = torch.ops.aten.threshold_backward(d, a, 0)
            input_grads.append(d)
        input_grad = _joined(input_grads) if ctx.needs_input_grad[0] else None
        pairs = zip(weight_grads, bias_grads, strict=True)
        return (input_grad, None, *(_joined(g) for pair in pairs for g in pair))


def _product(h: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """h @ w; a single output column (the critics', the estimators') as the row (w^T @ h^T)^T, which MKL
    computes 2.5-3 times faster than the (S x H) @ (H x 1) product and, on the AVX-512 EPYC measured, to the same
    bits (docs/performance.md, "Skinny layers")."""
    if w.shape[-1] == 1:
        return torch.bmm(w.transpose(1, 2), h.transpose(1, 2)).transpose(1, 2)
    return torch.bmm(h, w)


def _input_grad(d: torch.Tensor, w: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """d @ w^T in `dtype`. Back from a single output column each entry is one product, which a broadcast multiply
    rounds exactly as the matrix product does and in float32 takes a tenth of its time; bfloat16 products
    keep the matrix product, which rounds its output alike and is faster than bfloat16's multiply here."""
    if w.shape[-1] == 1 and d.dtype == dtype:
        return d * w.transpose(1, 2)
    return torch.bmm(d, w.transpose(1, 2)).to(dtype)


def _joined(parts: list[torch.Tensor]) -> torch.Tensor:
    """The chunks' results as one tensor along the member dimension (a single chunk's as it is)."""
    return parts[0] if len(parts) == 1 else torch.cat(parts)


def _chunks(x: torch.Tensor, weights: Sequence[torch.Tensor]) -> list[slice]:
    """Slices of the member dimension to process together: all at once off the CPU, else CHUNK_BYTES each.

    A lone last member joins the chunk before it: a product of one member goes
    through another kernel than a batched one and rounds differently, so a run
    whose last estimator sat alone in a chunk (ensemble_size 2 stacked) got other
    numbers stacked than alone. Chunks of two members or more agree whatever their size.
    """
    members, samples = x.shape[:2]
    if x.device.type != "cpu":
        return [slice(0, members)]
    widest = max(w.shape[-1] for w in weights)
    step = max(1, CHUNK_BYTES // (samples * widest * weights[0].element_size()))
    bounds = [*range(0, members, step), members]
    if step > 1 and len(bounds) > 2 and bounds[-1] - bounds[-2] == 1:
        del bounds[-2]
    return [slice(lo, hi) for lo, hi in pairwise(bounds)]


TORCH_BATCH = 32
"""From this many samples per member up, `numpy_forward` multiplies with torch's bmm rather than numpy.

numpy's stacked matmul goes member by member; for evaluation's 100 episodes
of 15 stacked runs torch's batched product is 2.5 times faster, while for
training's 4 copies numpy's lower per-call cost wins. The choice depends on
the batch alone, never on how many members are stacked, so a run acts the
same stacked or alone.
"""


class StackedMLP(nn.Module):
    """G MLPs with ReLU hidden layers; every layer orthogonal with gain sqrt 2 and zero bias (docs/algorithms.md).

    Equals G separate plain MLPs, member by member: tests/test_nets.py `test_stacked_mlp_matches_each_member_as_a_plain_mlp`.
    """

    def __init__(
        self,
        members: int,
        fan_in: int,
        hidden: Sequence[int],
        fan_out: int,
        products: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        sizes = [fan_in, *hidden]
        layers: list[nn.Module] = []
        for a, b in pairwise(sizes):
            layers += [StackedLinear(members, a, b, gain=math.sqrt(2)), nn.ReLU()]
        layers.append(StackedLinear(members, sizes[-1], fan_out, gain=math.sqrt(2)))
        self.net = nn.Sequential(*layers)
        self.members = members
        self.products = products
        """The dtype its matrix products take in training and `forward` (None: the inputs' own); the parameters,
        biases, activations between layers and gradients stay in the inputs' dtype."""
        self.linears = [layer for layer in layers if isinstance(layer, StackedLinear)]
        self._numpy_views: tuple[int, list[tuple[np.ndarray, np.ndarray]]] | None = None
        self._numpy_hidden: tuple[tuple[int, ...], list[np.ndarray]] | None = None
        """The hidden layers' outputs of `numpy_forward`, written in place for each step's batch shape rather than
        allocated (2.3 of 12.4 us a step for one run's actor); the output is always a new array."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (G, batch, in) -> (G, batch, out); the same map as `self.net(x)`, faster.

        Without gradients (bootstrap values, rankings, r̂) the layers are plain
        baddbmm calls, which give the same numbers as the chain's bmm and add
        without its per-call bookkeeping.
        """
        if torch.is_grad_enabled():
            params = (p for layer in self.linears for p in (layer.weight, layer.bias))
            return _ReluChain.apply(x, self.products, *params)[0]
        return self._torch_forward(x)

    def numpy_forward(self, x: np.ndarray) -> np.ndarray:
        """The same map in numpy on views of the parameters, for acting on the CPU.

        Per environment step the batch is tiny and numpy's per-call cost is a
        fraction of torch's; the views share memory with the parameters, so they
        always see the latest update. They are made once per parameter memory
        (making them cost more than the products). Not for gradients, nor for
        two threads at once on one network (the hidden layers' arrays are shared).
        Equals `forward` without gradients: tests/test_nets.py `test_numpy_forward_matches_torch_and_follows_updates`.
        Batches of TORCH_BATCH samples or more go through torch's bmm instead.
        """
        if x.shape[1] >= TORCH_BATCH:
            return self._torch_forward(torch.from_numpy(x)).numpy()
        where = self.linears[0].weight.data_ptr()
        if self._numpy_views is None or self._numpy_views[0] != where:
            views = [(layer.weight.detach().numpy(), layer.bias.detach().numpy()) for layer in self.linears]
            self._numpy_views = (where, views)
        views = self._numpy_views[1]
        if self._numpy_hidden is None or self._numpy_hidden[0] != x.shape[:2]:
            self._numpy_hidden = (x.shape[:2], [np.empty((*x.shape[:2], w.shape[-1]), w.dtype) for w, _ in views[:-1]])
        for (weight, bias), h in zip(views[:-1], self._numpy_hidden[1], strict=True):
            x = np.matmul(x, weight, out=h)
            x += bias
            np.maximum(x, 0, out=x)
        out = x @ views[-1][0]
        out += views[-1][1]
        return out

    @torch.no_grad()
    def _torch_forward(self, x: torch.Tensor) -> torch.Tensor:
        low = self.products
        for i, layer in enumerate(self.linears):
            if low is None:
                x = layer.forward(x)
            else:
                x = torch.bmm(x.to(low), layer.weight.to(low)).to(layer.bias.dtype).add_(layer.bias)
            if i < len(self.linears) - 1:
                x.clamp_(min=0)
        return x
