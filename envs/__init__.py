"""Vectorised multi-agent environments: arrays are (envs, agents, ...)."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from ppdac_core.config import CoinEnvConfig, EnvConfig


class VecEnv(Protocol):
    """What the training loop needs of an environment: gymnasium's vector names, per-agent arrays.

    `reset(seed)` takes one seed, or one per run for copies laid out run by run,
    and a copy's random stream may depend only on its run's seed and its index.
    """

    num_envs: int
    num_agents: int
    obs_dim: int
    num_actions: int

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict[str, Any]]: ...

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]: ...

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly, as tensors and plain values (for checkpoints)."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


def make_vec_env(config: EnvConfig, num_envs: int) -> VecEnv:
    """Build `num_envs` synchronous copies of the environment `config` describes."""
    if isinstance(config, CoinEnvConfig):
        from envs.coin import CoinGatheringVecEnv

        return CoinGatheringVecEnv(config, num_envs)
    if config.backend == "native":
        from envs.lbf_native import NativeLBFVecEnv

        return NativeLBFVecEnv(config, num_envs)
    from envs.lbf import LBFVecEnv

    return LBFVecEnv(config, num_envs)
