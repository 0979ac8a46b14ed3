"""A multi-agent gymnasium env as a PettingZoo `ParallelEnv`, so `kind = "pettingzoo"` trains it by configuration.

Some multi-agent games are one gymnasium env whose observation and action spaces are Tuples, one entry an agent,
and whose reward is a list: the multi-robot warehouse (rware) and the lbforaging package's own envs among them.

    entry = "envs.gymnasium_parallel:parallel_env"
    kwargs = { id = "rware:rware-tiny-2ag-v2" }      # "module:id" imports the module that registers the id

The agents are `agent_0`, `agent_1`, ... in the Tuple's order. The env's one `terminated` and one `truncated`
flag are every agent's, and so is its info; a scalar reward is every agent's too (a team reward). The run's
recorded version is that of the game's own package (`source`), not this adapter's.
"""

from __future__ import annotations

import importlib
from typing import Any

import gymnasium
from gymnasium import spaces
from pettingzoo import ParallelEnv

from ppdac_core.config import ConfigError


def _spec(env_id: str) -> gymnasium.envs.registration.EnvSpec:
    module, _, name = env_id.rpartition(":")
    try:
        if module:
            importlib.import_module(module)
        return gymnasium.spec(name)
    except (ImportError, gymnasium.error.Error) as err:
        raise ConfigError(f"id = {env_id!r}: {err}; allowed: a registered gymnasium id, as module:id when a module "
                          "registers it") from None


def source(id: str, **_: Any) -> str:  # noqa: A002  (gymnasium's own name for it)
    """The module of the game the id makes, whose package's version a run records: the module that registers
    the id when it is named (`rware:...`, nothing imported), else the registered entry point's."""
    module = id.rpartition(":")[0]
    if module:
        return module
    entry = _spec(id).entry_point
    return entry if isinstance(entry, str) else f"{entry.__module__}:{entry.__qualname__}"


class GymnasiumParallelEnv(ParallelEnv):
    """One multi-agent gymnasium env, its agents named and its flags and rewards given per agent."""

    metadata = {"name": "gymnasium_parallel", "render_modes": ["rgb_array"]}

    def __init__(self, id: str, **kwargs: Any) -> None:  # noqa: A002
        self.env = gymnasium.make(_spec(id), disable_env_checker=True, **kwargs)
        observations, actions = self.env.observation_space, self.env.action_space
        if not (isinstance(observations, spaces.Tuple) and isinstance(actions, spaces.Tuple)
                and len(observations.spaces) == len(actions.spaces)):
            raise ConfigError(f"id = {id!r} observes {type(observations).__name__} and acts in "
                              f"{type(actions).__name__}; allowed: a Tuple of both, one entry per agent")
        self.possible_agents = [f"agent_{i}" for i in range(len(actions.spaces))]
        self.agents: list[str] = []
        self._observation_spaces = dict(zip(self.possible_agents, observations.spaces, strict=True))
        self._action_spaces = dict(zip(self.possible_agents, actions.spaces, strict=True))
        self.render_mode = getattr(self.env, "render_mode", None)

    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        observations, info = self.env.reset(seed=seed, options=options)
        self.agents = list(self.possible_agents)
        return dict(zip(self.agents, observations, strict=True)), {agent: dict(info) for agent in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        agents = self.agents
        observations, rewards, terminated, truncated, info = self.env.step(tuple(actions[a] for a in agents))
        shared = not isinstance(rewards, (list, tuple))
        out = (
            dict(zip(agents, observations, strict=True)),
            {a: float(rewards if shared else rewards[i]) for i, a in enumerate(agents)},
            {a: bool(terminated) for a in agents},
            {a: bool(truncated) for a in agents},
            {a: dict(info) for a in agents},
        )
        if terminated or truncated:
            self.agents = []
        return out

    def render(self) -> Any:
        return self.env.render()

    def close(self) -> None:
        self.env.close()


def parallel_env(id: str, **kwargs: Any) -> GymnasiumParallelEnv:  # noqa: A002
    """The ParallelEnv of gymnasium id `id`, made with `kwargs`."""
    return GymnasiumParallelEnv(id, **kwargs)


parallel_env.source = source  # type: ignore[attr-defined]
