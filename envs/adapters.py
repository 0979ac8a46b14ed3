"""The coin-gathering env through the ecosystem's standard interfaces.

- `CoinParallelEnv`: a PettingZoo `ParallelEnv` over one copy of
  `CoinGatheringVecEnv`; agents are "agent_0", "agent_1", ...
- `CoinGatheringEnv`: a single-copy gymnasium `Env`, registered as
  "ppdac/CoinGathering-v0" when this module is imported (importing `envs`
  alone registers nothing, so that the training path never pulls the adapters
  in). Use it with

      import envs.adapters  # registers ppdac/CoinGathering-v0
      env = gymnasium.make("ppdac/CoinGathering-v0", preset="coin3")

  or, without the import, `gymnasium.make("envs.adapters:ppdac/CoinGathering-v0")`.

Both accept `preset=` (a coin preset of experiments.toml, read with
`load_experiments()`) or `config=` (a `CoinEnvConfig`). PettingZoo is the
optional `pettingzoo` extra: without it `CoinParallelEnv` still works, duck-typed.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from envs.coin import CoinGatheringVecEnv
from envs.draw import Picture
from ppdac_core.config import CoinEnvConfig, ConfigError, load_experiments

GYM_ID = "ppdac/CoinGathering-v0"

try:
    from pettingzoo import ParallelEnv as _ParallelBase
except ImportError:  # pragma: no cover - the optional extra is missing

    class _ParallelBase:  # type: ignore[no-redef]
        """What CoinParallelEnv uses of pettingzoo.ParallelEnv."""

        metadata: dict[str, Any] = {}

        @property
        def unwrapped(self) -> Any:
            return self

        @property
        def num_agents(self) -> int:
            return len(self.agents)

        @property
        def max_num_agents(self) -> int:
            return len(self.possible_agents)

        def close(self) -> None:
            pass


RENDER_MODES = ["rgb_array"]


def render_mode_of(mode: str | None) -> str | None:
    if mode is not None and mode not in RENDER_MODES:
        raise ConfigError(f"render_mode {mode!r}; allowed: None or {', '.join(map(repr, RENDER_MODES))}")
    return mode


class Rendered:
    """`render()` of the adapters: one copy's rooms and each agent's return in this episode so far, drawn on one
    `Picture` made at the first call (matplotlib loads only then)."""

    vec: CoinGatheringVecEnv
    config: CoinEnvConfig
    returns: np.ndarray
    render_mode: str | None
    _picture: Picture | None = None

    def render(self) -> np.ndarray | None:
        """With render_mode="rgb_array", the rooms and returns so far as an RGB array; else nothing."""
        if self.render_mode != "rgb_array":
            return None
        if self._picture is None:
            self._picture = Picture(self.config, self.vec.num_agents)
        state = {name: np.asarray(value[0]) for name, value in vars(self.vec.state).items()}
        return self._picture.draw(state, self.returns.tolist(), f"coin gathering · step {int(self.vec.state.t[0])}")


def coin_config(preset: str | None = "coin2", config: CoinEnvConfig | None = None) -> CoinEnvConfig:
    """`config` if given, else the coin preset `preset` of experiments.toml."""
    if config is not None:
        if not isinstance(config, CoinEnvConfig):
            raise ConfigError(f"config = {config!r}; allowed: a CoinEnvConfig")
        return config
    presets = load_experiments().envs
    coin = [name for name, p in presets.items() if isinstance(p.env, CoinEnvConfig)]
    if preset not in coin:
        raise ConfigError(f"preset = {preset!r}; allowed: {', '.join(coin)}")
    return presets[preset].env


class CoinParallelEnv(Rendered, _ParallelBase):
    """PettingZoo parallel API over one copy of the vectorised coin env.

    Observations are (8 + width,) float32 per agent, actions Discrete(4 + levers).
    Episodes end only by the time limit, so every agent is truncated together and
    `agents` is emptied then; the observation returned at that step is the
    episode's last one (the vec env has already reset the copy underneath: the
    next `reset()` starts a fresh episode anyway).
    """

    metadata = {"name": "ppdac_coin_gathering_v0", "render_modes": RENDER_MODES, "is_parallelizable": True,
                "render_fps": 5}

    def __init__(
        self, preset: str | None = "coin2", config: CoinEnvConfig | None = None, render_mode: str | None = None
    ) -> None:
        self.config = coin_config(preset, config)
        self.vec = CoinGatheringVecEnv(self.config, 1)
        self.possible_agents = [f"agent_{i}" for i in range(self.vec.num_agents)]
        self.agents: list[str] = []
        bound = self.vec.single_observation_space
        self._observation_space = spaces.Box(
            low=bound.low[0], high=bound.high[0], shape=(self.vec.obs_dim,), dtype=np.float32
        )
        self._action_space = spaces.Discrete(self.vec.num_actions)
        self.observation_spaces = dict.fromkeys(self.possible_agents, self._observation_space)
        self.action_spaces = dict.fromkeys(self.possible_agents, self._action_space)
        self.render_mode = render_mode_of(render_mode)
        self.returns = np.zeros(self.vec.num_agents)

    def observation_space(self, agent: str) -> spaces.Box:
        """The same object on every call, as PettingZoo requires (spaces are shared by all agents)."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self.action_spaces[agent]

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        obs, _ = self.vec.reset(seed=seed)
        self.agents = list(self.possible_agents)
        self.returns = np.zeros(self.vec.num_agents)
        return self._split(obs[0]), {a: {} for a in self.agents}

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        """Advance one step with an action for every live agent (there is no no-op action
        to fill in for a missing one: action 0 moves right)."""
        if not self.agents:
            raise RuntimeError("step() after the episode ended; call reset()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise KeyError(f"no action for {', '.join(missing)}")
        joint = np.array([[int(actions[a]) for a in self.possible_agents]], np.int64)
        obs, rewards, terminated, truncated, infos = self.vec.step(joint)
        self.returns += rewards[0]
        if "final_obs" in infos:
            obs = infos["final_obs"]
        agents = self.agents
        term, trunc = bool(terminated[0]), bool(truncated[0])
        result = (
            self._split(obs[0]),
            {a: float(rewards[0, i]) for i, a in enumerate(agents)},
            dict.fromkeys(agents, term),
            dict.fromkeys(agents, trunc),
            {a: {} for a in agents},
        )
        if term or trunc:
            self.agents = []
        return result

    def _split(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        return {a: obs[i].copy() for i, a in enumerate(self.possible_agents)}

    def close(self) -> None:
        pass

    def state(self) -> np.ndarray:
        """Every agent's current observation, concatenated (the rooms are the whole state
        but for the lever RNG)."""
        return self.vec.observe()[0].reshape(-1)


class CoinGatheringEnv(Rendered, gymnasium.Env):
    """One copy of the coin game as a gymnasium Env: the team is the single actor.

    Observation (N, 8 + width) float32, action MultiDiscrete([4 + levers] * N),
    reward the sum over agents (float) with the per-agent rewards in
    info["agent_rewards"]. Randomness is the vec env's counter-based stream,
    keyed by the seed of the last seeded `reset` (gymnasium's `np_random` is
    seeded alongside but not drawn from).
    """

    metadata = {"render_modes": RENDER_MODES, "render_fps": 5}

    def __init__(
        self, preset: str | None = "coin2", config: CoinEnvConfig | None = None, render_mode: str | None = None
    ) -> None:
        self.config = coin_config(preset, config)
        self.vec = CoinGatheringVecEnv(self.config, 1)
        self.observation_space = self.vec.single_observation_space
        self.action_space = self.vec.single_action_space
        self.render_mode = render_mode_of(render_mode)
        self.returns = np.zeros(self.vec.num_agents)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        obs, _ = self.vec.reset(seed=seed)  # seed=None continues the current streams
        self.returns = np.zeros(self.vec.num_agents)
        return obs[0], {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        joint = np.asarray(action, np.int64).reshape(1, self.vec.num_agents)
        obs, rewards, terminated, truncated, infos = self.vec.step(joint)
        self.returns += rewards[0]
        if "final_obs" in infos:  # the vec env already restarted; show the episode's end
            obs = infos["final_obs"]
        return (
            obs[0],
            float(rewards[0].sum()),
            bool(terminated[0]),
            bool(truncated[0]),
            {"agent_rewards": rewards[0].copy()},
        )


if GYM_ID not in gymnasium.registry:
    gymnasium.register(id=GYM_ID, entry_point="envs.adapters:CoinGatheringEnv")
