"""The gradients through torch.compile: a run's update as a few fused loops instead of some 1,800 small calls.

One update of one run is mostly per-call cost on small tensors (docs/performance.md):
its matrix products take a third of it. `compiled_gradient` hands inductor the
loss, its gradient (torch.func, through the stacked networks' written-out
backward) and the per-member clipping as one frame; inductor fuses their
elementwise passes and reductions into generated C++ loops around the same
bmm calls. Against the plain path that halves the actor-critic step and cuts
the estimators' by a third; against compiling the loss alone and leaving its
backward to autograd, one run's whole cycle takes 0.87-0.88 of the time. The
numbers equal the plain torch path to float rounding (tests/test_compiled.py),
and a run gives the same numbers stacked or alone, compiled as uncompiled.

Compiling costs 25-70 s at a run's start, from one IAC run to 8 stacked PPDAC
runs (about 6 s when inductor's cache under the temporary folder holds it), so `ppdac_core.running.trainer`
compiles only runs long enough to gain from it, or as `PPDAC_COMPILE` says
(`ppdac_core.config.compiling`).
"""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    import torch

    from ppdac_core.maths.optim import Adam

F = TypeVar("F", bound=Callable[..., object])
T = TypeVar("T")


@functools.cache
def compiler_available() -> bool:
    """Whether inductor finds the C++ compiler it generates the loops for (g++, or $CXX)."""
    from torch._inductor.cpp_builder import get_cpp_compiler

    try:
        get_cpp_compiler()
    except Exception:  # inductor raises its own error types, which vary between torch versions
        return False
    return True


def compiled(fn: F) -> F:
    """`fn` through torch.compile, for fixed shapes (every update's are the same).

    Should inductor fail on a frame, torch runs that frame uncompiled rather
    than end the run: the plain path gives the same numbers, only slower.
    Inductor compiles with at most two helper processes (unless
    TORCHINDUCTOR_COMPILE_THREADS says otherwise): by default it would start as
    many as the machine has cores in every one of a sweep's workers, 16 x 16 on
    a 16-core node. Two took the cold compile test of tests/test_compiled.py from 31 s to 22 s here.
    """
    import torch

    torch._dynamo.config.suppress_errors = True
    if "TORCHINDUCTOR_COMPILE_THREADS" not in os.environ:
        torch._inductor.config.compile_threads = min(2, torch._inductor.config.compile_threads or 1)
    warnings.filterwarnings("ignore", message="Dynamo detected a call to a `functools.lru_cache`")
    return torch.compile(fn, dynamic=False)  # type: ignore[return-value]


def compiled_gradient(
    objective: Callable[..., tuple[torch.Tensor, T]], optimizer: Adam, max_norm: float
) -> Callable[..., T]:
    """`lambda *args: optimizer.gradient(objective, max_norm, *args)` as one compiled frame: the loss, its
    gradient with respect to every network's flat buffer, and the per-member clipping written into the
    gradient buffers.

    torch.func differentiates the objective with the networks' parameters
    taken as views of the flat buffers, so the compiled code holds the forward
    and the backward together: no autograd graph is built at run time, no
    gradient is accumulated parameter by parameter, and the clipping is fused
    into the loops that write the gradients. For a single run that per-call
    cost was about a third of the update (docs/performance.md, "One frame for
    the gradient"). `objective` must use the networks through their modules, whose
    parameters `functional_call` swaps for the views; any other tensor it reads
    (PPDAC's estimators, in the actor-critic loss) gets no gradient.
    """
    import torch
    from torch import nn

    from ppdac_core.maths.optim import clip_factor

    groups = optimizer.groups

    class Objective(nn.Module):
        """The optimiser's networks as one module whose forward is `objective`, for `functional_call`."""

        def __init__(self) -> None:
            super().__init__()
            self.networks = nn.ModuleList([group.network for group in groups])

        def forward(self, *args: object) -> tuple[torch.Tensor, T]:
            return objective(*args)

    module = Objective()
    names = [[f"networks.{i}.{name}" for name, _ in group.network.named_parameters()] for i, group in enumerate(groups)]

    def of_buffers(buffers: list[torch.Tensor], args: tuple) -> tuple[torch.Tensor, T]:
        params = {
            name: view
            for group, buffer, own in zip(groups, buffers, names, strict=True)
            for name, view in zip(own, group.views(buffer), strict=True)
        }
        return torch.func.functional_call(module, params, args)

    def gradient(buffers: list[torch.Tensor], *args: object) -> T:
        grads, aux = torch.func.grad(of_buffers, has_aux=True)(buffers, args)
        for group, grad in zip(groups, grads, strict=True):
            group.grad.copy_(grad * clip_factor(grad, max_norm)[0])
        return aux

    fast = compiled(gradient)
    return lambda *args: fast([group.data for group in groups], *args)
