"""Any PettingZoo `ParallelEnv` as a VecEnv (`kind = "pettingzoo"`): B copies stepped in a plain loop.

A game named only by its constructor cannot be stepped as one array program,
so each copy is its own instance; what ppdac adds is the vector layout the
training loop takes, the same as the native envs': observations (B, N,
obs_dim) float32 (each agent's flattened, padded with zeros to the largest),
rewards (B, N), terminated (B,), truncated (B,), with gymnasium's same-step
autoreset and the last observations in infos["final_obs"].

- Agents are in `possible_agents` order. An agent that leaves while others
  play on is refused at that step with one line: every agent acts at every
  step of an episode here.
- An episode ends when every agent is terminated or truncated; it is a
  termination only if none was truncated, so a time limit is a truncation and
  the critics bootstrap over it. `episode_length` > 0 cuts episodes there too.
- Seeding: copy j of the run seeded s gets `copy_seeds(s, copies)[j]` (as LBF's
  package backend), and its k-th episode is reset with a seed drawn from that
  copy's stream, so a copy's episodes depend on nothing but its seed.
- A game's inner state cannot be saved without pickling it, so a checkpoint
  keeps each copy's seed and episode count: a resumed run starts its copies'
  episodes afresh (the next ones they would have played), where a native env
  continues mid-episode exactly.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces as gym_spaces

from envs.lbf import copy_seeds
from ppdac_core.config import ConfigError, PettingZooEnvConfig
from ppdac_core.config.pettingzoo import installed, make, probe


class AgentLeft(RuntimeError):
    """A game removed an agent while others played on: ppdac needs every agent at every step of an episode."""


class PettingZooVecEnv:
    """B synchronous copies of one PettingZoo game."""

    def __init__(self, config: PettingZooEnvConfig, num_envs: int) -> None:
        if config.version != installed(config.entry, config.kwargs):
            raise ConfigError(f"{config.entry} was recorded under {config.version} and "
                              f"{installed(config.entry, config.kwargs)} is "
                              "installed; allowed: the version the run was trained with")
        self.config = config
        self.num_envs = num_envs
        spaces = probe(config.entry, config.kwargs)
        self.num_agents, self.obs_dim, self.num_actions = spaces.agents, spaces.obs_dim, spaces.num_actions
        self.envs = [make(config.entry, config.kwargs) for _ in range(num_envs)]
        self.single_observation_space = gym_spaces.Box(-np.inf, np.inf, (self.num_agents, self.obs_dim), np.float32)
        self.single_action_space = gym_spaces.MultiDiscrete([self.num_actions] * self.num_agents)
        self.agents = list(self.envs[0].possible_agents)
        self._dims = spaces.obs_dims
        self._steps = np.zeros(num_envs, np.int64)
        self._episodes = np.zeros(num_envs, np.int64)
        self._seeds = [0] * num_envs
        self.restarted: np.ndarray | None = None
        """After `load_state_dict`: the first observations of the episodes the copies started (the trainer acts on
        these, not on the saved ones of the episodes that were cut)."""

    def _episode_seed(self, b: int) -> int:
        """The seed of copy b's current episode: the copy's k-th word of its own stream."""
        return int(np.random.SeedSequence(self._seeds[b]).generate_state(int(self._episodes[b]) + 1, np.uint64)[-1])

    def _start(self, b: int) -> np.ndarray:
        obs, _ = self.envs[b].reset(seed=self._episode_seed(b))
        self._steps[b] = 0
        return self._flat(obs, b)

    def _flat(self, obs: dict[str, Any], b: int) -> np.ndarray:
        out = np.zeros((self.num_agents, self.obs_dim), np.float32)
        for i, (agent, dim) in enumerate(zip(self.agents, self._dims, strict=True)):
            if agent not in obs:
                raise self._left(agent, b)
            out[i, :dim] = np.asarray(obs[agent], np.float32).reshape(-1)
        return out

    def _left(self, agent: str, b: int) -> AgentLeft:
        return AgentLeft(f"{self.config.entry}: agent {agent!r} left copy {b} at step {self._steps[b]} while others "
                         "played on; allowed: games whose agents all stay until the episode ends")

    def reset(self, seed: int | Sequence[int] | None = None) -> tuple[np.ndarray, dict]:
        """Start every copy afresh: one seed for all copies, or one per run for copies laid out run by run."""
        self._seeds = copy_seeds(seed if seed is not None else 0, self.num_envs)
        self._episodes[:] = 0
        return np.stack([self._start(b) for b in range(self.num_envs)]), {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Advance every copy one step with `actions` (B, N) of ints; copies that ended are already reset."""
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, self.num_agents):
            raise ValueError(f"actions of shape {actions.shape}; expected {(self.num_envs, self.num_agents)}")
        obs = np.empty((self.num_envs, self.num_agents, self.obs_dim), np.float32)
        rewards = np.zeros((self.num_envs, self.num_agents), np.float32)
        terminated = np.zeros(self.num_envs, bool)
        truncated = np.zeros(self.num_envs, bool)
        chosen = actions.tolist()
        for b, env in enumerate(self.envs):
            nobs, rew, term, trunc, _ = env.step(dict(zip(self.agents, chosen[b], strict=True)))
            self._steps[b] += 1
            rewards[b] = [float(rew.get(agent, 0.0)) for agent in self.agents]
            done = {agent: bool(term.get(agent, False)) or bool(trunc.get(agent, False)) for agent in self.agents}
            if all(done.values()):
                cut = any(bool(trunc.get(agent, False)) for agent in self.agents)
                terminated[b], truncated[b] = not cut, cut
                obs[b] = self._flat(nobs, b) if all(a in nobs for a in self.agents) else 0.0
            elif any(done.values()):
                raise self._left(next(agent for agent, d in done.items() if d), b)
            else:
                obs[b] = self._flat(nobs, b)
                if self.config.episode_length and self._steps[b] >= self.config.episode_length:
                    truncated[b] = True
        infos: dict = {}
        ended = terminated | truncated
        if ended.any():
            infos["final_obs"] = obs.copy()
            infos["_final_obs"] = ended
            for b in np.flatnonzero(ended):
                self._episodes[b] += 1
                obs[b] = self._start(int(b))
        return obs, rewards, terminated, truncated, infos

    def state_dict(self) -> dict:
        """Each copy's seed and episode count: what a resumed run needs to play on with the same streams."""
        import torch

        return {"seeds": torch.tensor(np.array(self._seeds, np.uint64).view(np.int64)),
                "episodes": torch.from_numpy(self._episodes.copy())}

    def load_state_dict(self, state: dict) -> None:
        """Take up each copy at the start of its next episode (a game's inner state is not saved)."""
        self._seeds = [int(s) for s in state["seeds"].numpy().view(np.uint64)]
        self._episodes = state["episodes"].numpy().copy() + 1
        self.restarted = np.stack([self._start(b) for b in range(self.num_envs)])

    @property
    def t(self) -> np.ndarray:
        """(B,) steps taken in each copy's current episode."""
        return self._steps.copy()

    def close(self) -> None:
        for env in self.envs:
            env.close()
