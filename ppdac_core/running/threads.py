"""How many threads numpy's BLAS runs, set apart from torch so that a process without a trainer can set it too.

Every trainer sets it (`ppdac_core.running.trainer.build_algorithm`); `ppdac
bench` sets it before it times the bare env, so that the env runs as it does in training.
"""

from __future__ import annotations

import ctypes
import os

BLAS_THREAD_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads", "openblas_set_num_threads64_",
                       "openblas_set_num_threads", "MKL_Set_Num_Threads")
"""What numpy's BLAS library calls the function that sets its thread count, in the builds numpy ships with."""
CHOSEN_BY_USER = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
"""The libraries' own variables: where one is set, its value stands."""


def match_blas_threads(threads: int) -> None:
    """Give numpy's BLAS as many threads as torch's intra-op pool: `threads`, one by default.

    The environments' products (the coin env's running count of free cells) and
    acting's small ones go through numpy's BLAS, which by default starts
    a thread per core. Beside a sweep's other workers, one per core already,
    those threads only wait for each other: 10 stacked coin3 runs' evaluation
    took 1.5-3.2 s with them and 0.46-0.75 s without; on an idle machine the
    same either way (docs/performance.md). Where OPENBLAS_NUM_THREADS or
    MKL_NUM_THREADS is set, the user has chosen, and where no such library is
    loaded (not Linux, or a numpy without one), this does nothing.
    """
    if any(os.environ.get(name) for name in CHOSEN_BY_USER):
        return
    try:
        with open("/proc/self/maps") as maps:
            loaded = {line.split()[-1] for line in maps if "blas" in line.lower() or "mkl_rt" in line}
    except OSError:
        return
    for path in sorted(p for p in loaded if p.startswith("/")):
        try:
            library = ctypes.CDLL(path)
        except OSError:
            continue
        for name in BLAS_THREAD_SETTERS:
            setter = getattr(library, name, None)
            if setter is not None:
                setter(threads)
                break
