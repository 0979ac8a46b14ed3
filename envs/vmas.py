"""A VMAS scenario as a VecEnv (`kind = "vmas"`): each run's copies are one batch of worlds, stepped in torch.

VMAS, the vectorized multi-agent simulator, steps a batch of worlds as tensors, as ppdac's native envs step
arrays: one call advances every copy of a run. What ppdac adds is the layout the training loop takes:
observations (B, N, obs_dim) float32 (each agent's padded with zeros to the largest), rewards (B, N), each
agent's own, terminated (B,) where the scenario says done, truncated (B,) at `episode_length`, so the critics
bootstrap there, and gymnasium's same-step autoreset with the last observations in infos["final_obs"].

- Streams: VMAS draws every world's randomness from one state it keeps for the whole process
  (`Environment.vmas_random_state`), away from the global ones. Here each run's batch has a state of its own,
  made from the run's seed and swapped in around every call, so a run's episodes depend on its seed alone,
  whichever runs it is stacked with.
- Checkpoints keep each batch's random state and each copy's episode count. A world's bodies are not saved:
  a resumed run starts new episodes from the saved state, as a PettingZoo game's copies do.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from gymnasium import spaces as gym_spaces

from ppdac_core.config import ConfigError, VmasEnvConfig
from ppdac_core.config.vmas import installed, make, probe


def seeded_state(seed: int) -> list[Any]:
    """VMAS's random state (torch, numpy, Python) as `torch.manual_seed(seed)` and its twins would leave it."""
    generator = torch.Generator().manual_seed(seed)
    return [generator.get_state(), np.random.RandomState(seed % 2**32).get_state(), random.Random(seed).getstate()]


def _state_tensors(state: list[Any]) -> dict[str, torch.Tensor]:
    """A random state as tensors, for a checkpoint that loads without unpickling."""
    _, keys, pos, has_gauss, gauss = state[1]
    version, words, py_gauss = state[2]
    return {"torch": state[0].clone(), "numpy": torch.from_numpy(keys.astype(np.int64)),
            "numpy_rest": torch.tensor([pos, has_gauss, gauss], dtype=torch.float64),
            "python": torch.tensor([version, *words], dtype=torch.int64),
            "python_gauss": torch.tensor([np.nan if py_gauss is None else py_gauss], dtype=torch.float64)}


def _state_from(saved: dict[str, torch.Tensor]) -> list[Any]:
    pos, has_gauss, gauss = saved["numpy_rest"].tolist()
    version, *words = saved["python"].tolist()
    py_gauss = saved["python_gauss"].item()
    return [saved["torch"].clone(),
            ("MT19937", saved["numpy"].numpy().astype(np.uint32), int(pos), int(has_gauss), gauss),
            (version, tuple(words), None if np.isnan(py_gauss) else py_gauss)]


class VmasVecEnv:
    """B copies of one VMAS scenario, laid out run by run, each run's copies one batch of worlds."""

    def __init__(self, config: VmasEnvConfig, num_envs: int) -> None:
        here = installed()
        if config.version != here:
            raise ConfigError(f"the run was recorded under {config.version} and {here} is installed; "
                              "allowed: the version the run was trained with")
        self.config = config
        self.num_envs = num_envs
        spaces = probe(config.scenario, config.kwargs)
        self.num_agents, self.obs_dim, self.num_actions = spaces.agents, spaces.obs_dim, spaces.num_actions
        self._dims = spaces.obs_dims
        self.single_observation_space = gym_spaces.Box(-np.inf, np.inf, (self.num_agents, self.obs_dim), np.float32)
        self.single_action_space = gym_spaces.MultiDiscrete([self.num_actions] * self.num_agents)
        self._batches: list[Any] = []
        self._states: list[list[Any]] = []
        self._steps = np.zeros(num_envs, np.int64)
        self._episodes = np.zeros(num_envs, np.int64)
        self.restarted: np.ndarray | None = None
        """After `load_state_dict`: the first observations of the episodes the copies started."""

    def _within(self, k: int, call: Callable[..., Any], *args: Any) -> Any:
        """`call` with batch k's random state as VMAS's own, kept for its next call."""
        from vmas.simulator.environment.environment import Environment

        shared = Environment.vmas_random_state
        shared[:] = self._states[k]
        try:
            return call(*args)
        finally:
            self._states[k] = list(shared)

    def _build(self, states: list[list[Any]]) -> np.ndarray:
        """One batch of worlds per run, each from its own state; their first observations."""
        if self.num_envs % len(states):
            raise ValueError(f"{self.num_envs} copies cannot be split between {len(states)} runs")
        per = self.num_envs // len(states)
        self._states = states
        self._batches = [self._within(k, make, self.config.scenario, self.config.kwargs, per) for k in range(len(states))]
        self._steps[:] = 0
        return np.concatenate([self._layout(self._within(k, batch.reset)) for k, batch in enumerate(self._batches)])

    def _layout(self, per_agent: Sequence[torch.Tensor]) -> np.ndarray:
        """(copies, N, obs_dim) float32 from VMAS's per-agent (copies, dim) tensors."""
        out = np.zeros((per_agent[0].shape[0], self.num_agents, self.obs_dim), np.float32)
        for i, (obs, dim) in enumerate(zip(per_agent, self._dims, strict=True)):
            out[:, i, :dim] = obs.numpy()
        return out

    def reset(self, seed: int | Sequence[int] | None = None) -> tuple[np.ndarray, dict]:
        """Start every copy afresh: one seed for all copies, or one per run for copies laid out run by run."""
        seeds = list(seed) if isinstance(seed, Sequence) else [seed or 0]
        self._episodes[:] = 0
        return self._build([seeded_state(int(s)) for s in seeds]), {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Advance every copy one step with `actions` (B, N) of ints; copies that ended are already reset."""
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, self.num_agents):
            raise ValueError(f"actions of shape {actions.shape}; expected {(self.num_envs, self.num_agents)}")
        per = self.num_envs // len(self._batches)
        chosen = torch.as_tensor(actions, dtype=torch.long)
        obs, rewards, terminated = [], [], []
        for k, batch in enumerate(self._batches):
            mine = chosen[k * per:(k + 1) * per]
            o, r, done, _ = self._within(k, batch.step, [mine[:, i] for i in range(self.num_agents)])
            obs.append(self._layout(o))
            rewards.append(torch.stack(r, dim=1).numpy())
            terminated.append(done.numpy())
        self._steps += 1
        observations = np.concatenate(obs)
        ended_by_game = np.concatenate(terminated).astype(bool)
        truncated = ~ended_by_game & (self._steps >= self.config.episode_length)
        ended = ended_by_game | truncated
        infos: dict = {}
        if ended.any():
            infos["final_obs"], infos["_final_obs"] = observations.copy(), ended
            for k, batch in enumerate(self._batches):
                mine = ended[k * per:(k + 1) * per]
                if mine.all():  # one call for the whole batch, as when every copy reaches the limit together
                    observations[k * per:(k + 1) * per] = self._layout(self._within(k, batch.reset))
                else:
                    for j in np.flatnonzero(mine):
                        observations[k * per + j] = self._layout(self._within(k, batch.reset_at, int(j)))[j]
            self._steps[ended] = 0
            self._episodes[ended] += 1
        return observations, np.concatenate(rewards).astype(np.float32), ended_by_game, truncated, infos

    def state_dict(self) -> dict:
        """Each batch's random state and each copy's episode count: what a resumed run plays on with."""
        return {"states": [_state_tensors(s) for s in self._states], "episodes": torch.from_numpy(self._episodes.copy())}

    def load_state_dict(self, state: dict) -> None:
        """Take up each copy at the start of a new episode from the saved streams (the worlds are not saved)."""
        self._episodes = state["episodes"].numpy().copy() + 1
        self.restarted = self._build([_state_from(s) for s in state["states"]])

    @property
    def t(self) -> np.ndarray:
        """(B,) steps taken in each copy's current episode."""
        return self._steps.copy()

    def close(self) -> None:
        self._batches = []
