"""Level-based foraging (docs/environments.md) through the real `lbforaging` package, as a VecEnv (`backend = "lbforaging"`).

`LBFVecEnv` steps B copies of lbforaging's raw `ForagingEnv` in a plain loop
(no gymnasium wrappers: the package's own step costs ~80 us, so a process pool
would only add overhead at the 4 copies training uses) and returns the same
arrays as the coin env: observations (B, N, obs_dim) float32, rewards (B, N),
terminated (B,), truncated (B,), with gymnasium's same-step autoreset.

Facts about lbforaging 2.0.0 this relies on (read from its source):

- Each copy is built exactly as the package registers `config.gym_id`
  (player levels 1-2, food levels from 1 up to the sum of the three lowest
  player levels, or exactly that sum with `coop`, vector observations; the
  presets have full sight and no penalty), except for `max_episode_steps`.
- The package folds its own step limit into `done` and always returns
  `truncated=False`. Its limit is set to `sys.maxsize` here, so `done` can only
  mean "every food was eaten": that is the termination. ppdac counts the steps
  itself and reports `config.episode_length` (25) as truncation. An episode
  that clears the field on its last allowed step is terminated, not truncated
  (the two flags are never both set).
- Observation of agent i: (y, x, level) per food slot, food in row-major order
  of the grid (eaten food drops out, so slots shift), then (y, x, level) per
  player with agent i first and the others in index order; empty slots are
  (-1, -1, 0). Coordinates are absolute when sight covers the whole grid.
- Seeding: `ForagingEnv.reset(seed=s)` reseeds its gymnasium `np_random`;
  `reset()` continues the stream. `LBFVecEnv.reset(seed)` takes one seed, or
  one seed per run for copies laid out run by run (as the coin env and the
  trainer's stacked runs do); copy j of the run seeded `s` gets
  `copy_seeds(s, copies)[j]`, 64-bit words of `SeedSequence(s)`: runs with
  seeds 0 and 1 share no copy stream, and a copy's stream depends neither on
  the number of copies nor on which other runs are stacked beside it.
  Autoresets continue each copy's stream.
- Rewards are normalised by the food spawned: a team's rewards over one
  episode sum to at most 1.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import numpy as np
from gymnasium import spaces

from ppdac_core.config import LBFEnvConfig

NUM_ACTIONS = 6
"""none, north, south, west, east, load."""


def foraging_kwargs(config: LBFEnvConfig) -> dict:
    """Constructor arguments of lbforaging's `ForagingEnv` for `config`.

    The same values `lbforaging/__init__.py` registers for `config.gym_id`, so any
    size, player or food count works, registered or not; only the package's own
    step limit is raised out of the way (ppdac applies `config.episode_length`).
    `sight` 0 is the whole grid, as the registered full-sight ids have it.
    """
    return {
        "players": config.players,
        "min_player_level": 1,
        "max_player_level": 2,
        "field_size": (config.size, config.size),
        "min_food_level": 1,
        "max_food_level": None,
        "max_num_food": config.foods,
        "sight": config.sight or config.size,
        "max_episode_steps": sys.maxsize,
        "force_coop": config.coop,
        "grid_observation": False,
        "penalty": config.penalty,
    }


def copy_seeds(seed: int | Sequence[int], num_envs: int) -> list[int]:
    """The seed `LBFVecEnv.reset(seed)` gives each of `num_envs` copies.

    `seed` is one int, or one per run with the copies laid out run by run
    (num_envs / len(seed) each). Copy j's seed does not depend on how many copies
    its run has, nor on the other runs.
    """
    seeds = [int(s) for s in np.atleast_1d(np.asarray(seed)).reshape(-1)]
    if not seeds or num_envs % len(seeds):
        raise ValueError(f"{len(seeds)} seeds do not divide {num_envs} copies")
    copies = num_envs // len(seeds)
    out: list[int] = []
    for s in seeds:
        out.extend(int(w) for w in np.random.SeedSequence(s).generate_state(copies, np.uint64))
    return out


class LBFVecEnv:
    """B synchronous copies of one lbforaging setting."""

    def __init__(self, config: LBFEnvConfig, num_envs: int) -> None:
        from lbforaging.foraging.environment import ForagingEnv

        self.config = config
        self.num_envs = num_envs
        self.num_agents = config.players
        self.episode_length = config.episode_length
        kwargs = foraging_kwargs(config)
        self.envs = [ForagingEnv(**kwargs) for _ in range(num_envs)]
        agent_space = self.envs[0].observation_space[0]
        self.obs_dim = int(agent_space.shape[0])
        self.num_actions = NUM_ACTIONS
        self.single_observation_space = spaces.Box(
            low=np.tile(agent_space.low, (self.num_agents, 1)),
            high=np.tile(agent_space.high, (self.num_agents, 1)),
            dtype=np.float32,
        )
        self.single_action_space = spaces.MultiDiscrete([NUM_ACTIONS] * self.num_agents)
        self._steps = [0] * num_envs
        self._action_shape = (num_envs, self.num_agents)

    def reset(self, seed: int | Sequence[int] | None = None) -> tuple[np.ndarray, dict]:
        """Start every copy afresh. `seed` fixes all randomness that follows: one int for all
        copies, or one seed per run for copies laid out run by run (num_envs / len(seed) each)."""
        seeds = copy_seeds(seed, self.num_envs) if seed is not None else [None] * self.num_envs
        obs = np.empty((self.num_envs, self.num_agents, self.obs_dim), np.float32)
        for b, env in enumerate(self.envs):
            obs[b] = env.reset(seed=seeds[b])[0]
        self._steps = [0] * self.num_envs
        return obs, {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Advance every copy one step with `actions` (B, N) of ints.

        Returns observations (B, N, obs_dim), rewards (B, N), terminated (B,),
        truncated (B,) and infos; copies that ended are already reset, their last
        observations in infos["final_obs"] where infos["_final_obs"] is set.
        """
        actions = np.asarray(actions)
        if actions.shape != self._action_shape:
            raise ValueError(f"actions of shape {actions.shape}; expected {self._action_shape}")
        acts = actions.tolist()  # Python ints: what lbforaging's Action(a) lookups want
        num_envs, limit, steps = self.num_envs, self.episode_length, self._steps
        # fresh output arrays every step (callers keep them), filled in place
        obs = np.empty((num_envs, self.num_agents, self.obs_dim), np.float32)
        rewards = np.empty((num_envs, self.num_agents), np.float32)
        terminated = np.zeros(num_envs, bool)
        truncated = np.zeros(num_envs, bool)
        ended: list[int] = []
        for b, env in enumerate(self.envs):
            nobs, rew, done, _, _ = env.step(acts[b])
            rewards[b] = rew
            obs[b] = nobs  # a tuple of N (obs_dim,) arrays: numpy copies it in one call
            steps[b] += 1
            if done:
                terminated[b] = True
                ended.append(b)
            elif steps[b] >= limit:
                truncated[b] = True
                ended.append(b)
        infos: dict = {}
        if ended:
            infos["final_obs"] = obs.copy()
            mask = terminated | truncated
            infos["_final_obs"] = mask
            for b in ended:
                obs[b] = self.envs[b].reset()[0]
                steps[b] = 0
        return obs, rewards, terminated, truncated, infos

    def state_dict(self) -> dict:
        """Every copy's game state and random-stream position, as tensors and plain values."""
        import torch

        copies = []
        for env in self.envs:
            copies.append({
                "field": torch.from_numpy(env.field.copy()),
                "players": torch.tensor([[*p.position, p.level] for p in env.players], dtype=torch.int64),
                "scores": [float(p.score) for p in env.players],
                "rewards": [float(p.reward) for p in env.players],
                "current_step": int(env.current_step),
                "game_over": bool(env._game_over),
                "food_spawned": float(env._food_spawned),
                "rng": env.np_random.bit_generator.state,
            })
        return {"copies": copies, "steps": list(self._steps)}

    def load_state_dict(self, state: dict) -> None:
        for env, saved in zip(self.envs, state["copies"], strict=True):
            env.field = saved["field"].numpy().copy()
            for player, (y, x, level), score, reward in zip(
                env.players, saved["players"].tolist(), saved["scores"], saved["rewards"], strict=True
            ):
                player.setup((y, x), level, env.field_size)
                player.score, player.reward = score, reward
            env.current_step, env._game_over = saved["current_step"], saved["game_over"]
            env._food_spawned = saved["food_spawned"]
            env.np_random.bit_generator.state = saved["rng"]
            env._gen_valid_moves()
        self._steps = list(state["steps"])

    @property
    def t(self) -> np.ndarray:
        """(B,) steps taken in each copy's current episode."""
        return np.array(self._steps, np.int64)

    def close(self) -> None:
        for env in self.envs:
            env.close()
