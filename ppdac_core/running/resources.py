"""What a configuration will need of the machine, estimated from the config alone, before anything is written.

A setting such as coin2 with `env.height = 100000` needs some 149 GiB (the
coin env's cells x cells spawn table); without this check it is refused by the
allocator only after its run row exists. The estimate counts the arrays that
grow with the setting (environments, rollout buffer, networks with their Adam
state, PPDAC's private history and ranking queries); it is rough, meant to
catch settings orders of magnitude too large, not to budget tightly.
"""

from __future__ import annotations

from itertools import pairwise
import os
from collections.abc import Sequence

from ppdac_core.config import (
    MOST_STACK, CoinEnvConfig, ConfigError, EnvConfig, LBFEnvConfig, PPDACConfig, RunConfig, group_key,
)

FLOAT = 4
"""Bytes of a float32 (observations, rewards, weights)."""
INT = 8
"""Bytes of an int64 (ids, actions, positions)."""


def env_bytes(env: EnvConfig, copies: int) -> int:
    """Peak bytes of one vectorised env of `copies` copies."""
    if isinstance(env, CoinEnvConfig):
        from envs.coin import TABLE_ENTRIES, room_states  # envs builds on config: import at use

        cells = env.width * env.height
        # The (cells, cells) triangular matrix that spawns count free cells with, built through a temporary.
        upper = 2 * cells * cells * FLOAT
        per_copy = env.agents * (4 * cells * FLOAT + (env.obs_dim + env.width) * FLOAT + 6 * INT)
        tables = 0
        if room_states(env) * 4 * cells <= TABLE_ENTRIES:
            tables = room_states(env) * (4 * cells + env.num_actions + 8) * INT
        return upper + copies * per_copy + tables
    if not isinstance(env, LBFEnvConfig):  # a PettingZoo game: its own objects, of which only the arrays are known
        return copies * env.agents * env.obs_dim * FLOAT * 4
    if env.backend == "native":
        from envs.lbf_native import memory_bytes

        return memory_bytes(env, copies)
    return copies * env.size * env.size * INT * 4


def network_bytes(inputs: int, hidden: Sequence[int], outputs: int, batch: int) -> int:
    """Weights, gradients and Adam's two moments of one MLP, and its activations on `batch` samples."""
    sizes = [inputs, *hidden, outputs]
    weights = sum((a + 1) * b for a, b in pairwise(sizes))
    return 4 * weights * FLOAT + 2 * batch * sum(sizes) * FLOAT


def memory_parts(configs: Sequence[RunConfig]) -> dict[str, int]:
    """Estimated bytes by part for training `configs` together as one stacked group."""
    first, runs = configs[0], len(configs)
    env, train = first.env, first.train
    agents = env.agents
    members = runs * agents
    obs_dim, actions = env.obs_dim, env.num_actions
    batch = train.num_envs * train.n_steps
    parts = {
        "training envs": env_bytes(env, runs * train.num_envs),
        "evaluation envs": env_bytes(env, runs * train.eval_episodes),
        # Acting on every evaluation copy at once: observations, two layers' activations, logits, and the
        # float64 noise with its Gumbel transform and the noisy logits (coin2 at 200,000 episodes measured
        # 491 MB in evaluation against 164 MB for its envs alone).
        "evaluation acting": runs * train.eval_episodes * agents * (
            (obs_dim + 2 * max(train.hidden, default=0) + actions) * FLOAT + 3 * actions * INT
        ),
        "rollout buffer": batch * members * (2 * obs_dim * FLOAT + INT + FLOAT + 2) + batch * INT,
        "networks": 3 * members * network_bytes(obs_dim, train.hidden, max(actions, 1), batch),
    }
    params = first.params
    if isinstance(params, PPDACConfig):
        window = max(params.server_capacity // train.num_envs, params.trajectory_length) * train.num_envs
        queried = params.pairs_per_update * 2 * params.trajectory_length
        parts["PPDAC history"] = members * window * (obs_dim * FLOAT + INT + FLOAT) + runs * window * 2 * INT
        parts["PPDAC rankings"] = 2 * members * queried * (obs_dim * FLOAT + INT + FLOAT)
        parts["networks"] += members * params.ensemble_size * network_bytes(
            obs_dim + actions, train.hidden, 1, queried
        )
    return parts


def available_memory() -> int | None:
    """Bytes this machine can give a new process now (MemAvailable), or None where that is unknown."""
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(configs: Sequence[RunConfig], workers: int = 1) -> None:
    """Refuse, with the estimate and what is available, runs that cannot fit in memory.

    The runs are trained `workers` jobs at a time, each a stack of up to
    MOST_STACK runs that can share one computation, so the largest such stack,
    that many times over, must fit in what the machine has available now.
    """
    available = available_memory()
    if available is None or not configs:
        return
    groups: dict[str, list[RunConfig]] = {}
    for c in configs:
        groups.setdefault(group_key(c), []).append(c)
    stacks = [group[:MOST_STACK] for group in groups.values()]
    parallel = min(workers, len(configs))
    stack, parts = max(((s, memory_parts(s)) for s in stacks), key=lambda item: sum(item[1].values()))
    config = stack[0]
    need = parallel * sum(parts.values())
    if need > available:
        part, size = max(parts.items(), key=lambda item: item[1])
        per = f" per stack of {len(stack)} runs" if len(stack) > 1 else " per run"
        largest = f"{part}: {_gib(size)}" + (f"{per}, {parallel} at once" if parallel > 1 or len(stack) > 1 else "")
        raise ConfigError(
            f"{config.algo} on {config.env_name} ({_setting(config.env)}) needs about {_gib(need)} of memory "
            f"({largest}); this machine has {_gib(available)} available; "
            "allowed: a setting that fits (smaller env, num_envs, eval_episodes, hidden or PPDAC sizes)"
        )


def _setting(env: EnvConfig) -> str:
    if isinstance(env, CoinEnvConfig):
        return f"{env.agents} agents, width {env.width}, height {env.height}"
    if isinstance(env, LBFEnvConfig):
        return f"{env.players} players, size {env.size}, {env.foods} foods"
    return f"{env.agents} agents of {env.entry}"


def _gib(size: int) -> str:
    return f"{size / 2**30:,.1f} GiB"


def cpu_flags() -> set[str] | None:
    """The CPU's feature flags as Linux lists them in /proc/cpuinfo; None where there is no such list."""
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return None


def emulated_bfloat16(configs: Sequence[RunConfig], device: str, flags: set[str] | None = None) -> str | None:
    """A warning for runs that ask bfloat16 estimator products of a CPU that has none of its own: there they are
    emulated, some 20 times slower than float32 (docs/performance.md); None otherwise, or where the flags are
    unknown."""
    flags = cpu_flags() if flags is None else flags
    asked = any(getattr(c.params, "estimator_precision", "float32") == "bfloat16" for c in configs)
    if not asked or device != "cpu" or flags is None or flags & {"avx512_bf16", "amx_bf16"}:
        return None
    return ('estimator_precision = "bfloat16" on a CPU without native bfloat16 products (no avx512_bf16 or amx_bf16 '
            'in /proc/cpuinfo): they are emulated, far slower than float32; leave it at "float32" here')
