"""The losses through torch.compile: a run's update as a few fused loops instead of some 1,800 small calls.

One update of one run is mostly per-call cost on small tensors (docs/performance.md):
its matrix products take a third of it. torch's inductor fuses the losses'
elementwise passes and reductions, and the stacked networks' written-out
backward, into generated C++ loops around the same bmm calls, which halves
the actor-critic step and cuts the estimators' by a third. The numbers equal
the plain torch path to float rounding (tests/test_compiled.py), and a run
gives the same numbers stacked or alone, compiled as uncompiled.

Compiling costs 17-70 s at a run's start, from one IAC run to 8 stacked PPDAC
runs (about 6 s when inductor's cache under the temporary folder holds it), so `ppdac_core.running.trainer`
compiles only runs long enough to gain from it, or as `PPDAC_COMPILE` says
(`ppdac_core.config.compiling`).
"""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Callable
from typing import TypeVar

F = TypeVar("F", bound=Callable[..., object])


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
