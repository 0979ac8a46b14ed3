"""Counter-based random numbers: a draw is a hash of (stream key, counter, site, index).

Each environment copy (and each run's action noise) owns a key derived from its
run's seed. A draw depends only on that key, the copy's own step counter and
where in the step it is made, never on how many other copies share the batch or
whether they drew anything. That is what lets several runs be stacked into one
batched computation and still see exactly the random numbers they would see
alone.
"""

from __future__ import annotations

import math

import numpy as np

_M64 = (1 << 64) - 1
_K1, _K2, _K3 = 0x9E3779B97F4A7C15, 0xBF58476D1CE4E5B9, 0x94D049BB133111EB
_S30, _S27, _S31, _S11 = (np.uint64(s) for s in (30, 27, 31, 11))
_U1, _U2, _U3 = np.uint64(_K1), np.uint64(_K2), np.uint64(_K3)


def mix(x: np.ndarray) -> np.ndarray:
    """The SplitMix64 finaliser: a bijective, well-mixing map of uint64 arrays."""
    x = x ^ (x >> _S30)
    x = x * _U2
    x = x ^ (x >> _S27)
    x = x * _U3
    return x ^ (x >> _S31)


def _scalar(value: int) -> np.uint64:
    """A Python int wrapped to 64 bits (numpy warns on scalar uint64 overflow, arrays wrap silently)."""
    return np.uint64(value & _M64)


def stream_keys(seeds: np.ndarray | list[int], copies: int, purpose: int) -> np.ndarray:
    """Keys (len(seeds) * copies,) uint64: copy b of run r gets a key from (seeds[r], b, purpose)."""
    seeds = np.asarray(seeds, dtype=np.uint64)
    base = mix(seeds * _U1 + _scalar(purpose * _K2))
    return mix(base[:, None] + (np.arange(copies, dtype=np.uint64) + np.uint64(1)) * _U1).reshape(-1)


_INNER: dict[tuple[int, int], np.ndarray] = {}
_INNER_SITES: dict[tuple[int, int], np.ndarray] = {}


def uniform(keys: np.ndarray, counters: np.ndarray, site: int, shape: tuple[int, ...] = ()) -> np.ndarray:
    """Uniform [0, 1) draws of shape (len(keys), *shape), one independent stream per key.

    `counters` (len(keys),) is each stream's position (e.g. its step count);
    `site` tells apart the different draws made within one step. Each draw is
    the SplitMix64 output of key + counter·K1 + site·K2 + index·K3.
    """
    size = math.prod(shape)
    inner = _INNER.get((site, size))
    if inner is None:
        inner = _INNER[site, size] = np.arange(size, dtype=np.uint64) * _U3 + _scalar(site * _K2)
    return _draw(keys, counters, inner).reshape(len(keys), *shape)


def uniform_sites(keys: np.ndarray, counters: np.ndarray, sites: int, shape: tuple[int, ...] = ()) -> np.ndarray:
    """`uniform` at sites 0 .. sites - 1 in one call: (len(keys), sites, *shape), [:, s] being site s's draws."""
    size = math.prod(shape)
    inner = _INNER_SITES.get((sites, size))
    if inner is None:
        inner = _INNER_SITES[sites, size] = (
            np.arange(size, dtype=np.uint64) * _U3 + np.arange(sites, dtype=np.uint64)[:, None] * _U2
        ).reshape(-1)
    return _draw(keys, counters, inner).reshape(len(keys), sites, *shape)


def _draw(keys: np.ndarray, counters: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """Uniform [0, 1) floats (len(keys), len(inner)) from the SplitMix64 output of key + counter·K1 + inner."""
    outer = keys + counters.astype(np.uint64, copy=False) * _U1
    bits = mix(outer[:, None] + inner)
    return (bits >> _S11).astype(np.float64) * (1.0 / 9007199254740992.0)
