"""Vectorised multi-agent environments: arrays are (envs, agents, ...)."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from ppdac_core.config import CoinEnvConfig, EnvConfig, PettingZooEnvConfig, VmasEnvConfig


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
    env = _build(config, num_envs)
    return TimeLimitEnds(env) if config.time_limit == "termination" else env


def _build(config: EnvConfig, num_envs: int) -> VecEnv:
    if isinstance(config, CoinEnvConfig):
        from envs.coin import CoinGatheringVecEnv

        return CoinGatheringVecEnv(config, num_envs)
    if isinstance(config, PettingZooEnvConfig):
        from envs.pettingzoo import PettingZooVecEnv

        return PettingZooVecEnv(config, num_envs)
    if isinstance(config, VmasEnvConfig):
        from envs.vmas import VmasVecEnv

        return VmasVecEnv(config, num_envs)
    if config.backend == "native":
        from envs.lbf_native import NativeLBFVecEnv

        return NativeLBFVecEnv(config, num_envs)
    from envs.lbf import LBFVecEnv

    return LBFVecEnv(config, num_envs)


class TimeLimitEnds:
    """An env whose time-limit truncations are reported as terminations (`time_limit = "termination"`).

    The authors' envs end an episode at its step limit with done and no
    truncation flag, so their critics never bootstrap there (docs/settings.md).
    Everything but `step` is the wrapped env's.
    """

    def __init__(self, env: VecEnv) -> None:
        self.env = env

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        obs, rewards, terminated, truncated, infos = self.env.step(actions)
        return obs, rewards, terminated | truncated, np.zeros_like(truncated), infos
