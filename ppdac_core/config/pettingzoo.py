"""What a PettingZoo game is, read from one instance of it: its agents and spaces, or one line on what ppdac cannot
train. Imported only for a `kind = "pettingzoo"` preset, so the other commands never load the game's package."""

from __future__ import annotations

import functools
import importlib
import importlib.metadata
import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ppdac_core.config.schema import ConfigError


@dataclass(frozen=True)
class Spaces:
    agents: int
    obs_dim: int
    """The largest flattened observation (smaller ones are padded with zeros)."""
    num_actions: int
    obs_dims: tuple[int, ...]
    """Each agent's own flattened observation size, in `possible_agents` order."""


def constructor(entry: str) -> Callable[..., Any]:
    """The callable `module.path:name` names, or a one-line ConfigError."""
    module_name, _, attribute = entry.partition(":")
    try:
        target: Any = importlib.import_module(module_name)
        for part in attribute.split("."):
            target = getattr(target, part)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f"entry = {entry!r}: cannot be imported ({type(err).__name__}: {err}); allowed: the "
                          "import path of a callable that makes a PettingZoo ParallelEnv") from None
    if not callable(target):
        raise ConfigError(f"entry = {entry!r} is not callable; allowed: a callable that makes a ParallelEnv")
    return target


@functools.cache
def installed(entry: str, kwargs: str = "{}") -> str:
    """`distribution==version` of the package that provides the game's top-level module ("module" when no
    installed distribution does, as for a game defined in a local file).

    The game is `entry`'s own, except for an adapter in ppdac's `envs` package, whose constructor names the game
    it wraps with a `source(**kwargs)` attribute (envs/gymnasium_parallel.py: the warehouse's version, not
    ppdac's). Only then is anything imported: every command that reads experiments.toml asks this of every preset.
    The distribution usually bears the module's name, which is one quick look-up; only otherwise are all
    installed distributions mapped to their modules (a third of a second with this project's).
    """
    if entry.partition(":")[0].split(".")[0] == "envs":
        game = getattr(constructor(entry), "source", None)
        if callable(game):
            entry = game(**json.loads(kwargs))
    top = entry.partition(":")[0].split(".")[0]
    try:
        return f"{top}=={importlib.metadata.version(top)}"
    except importlib.metadata.PackageNotFoundError:
        pass
    for name in importlib.metadata.packages_distributions().get(top, []):
        try:
            return f"{name}=={importlib.metadata.version(name)}"
        except importlib.metadata.PackageNotFoundError:
            continue
    return top


def make(entry: str, kwargs: str) -> Any:
    """One instance of the game, made as the config says."""
    factory = constructor(entry)
    try:
        return factory(**json.loads(kwargs))
    except TypeError as err:
        raise ConfigError(f"entry = {entry!r} with kwargs = {kwargs}: {err}") from None


@functools.cache
def probe(entry: str, kwargs: str) -> Spaces:
    """The game's agents and spaces, from one instance; a one-line ConfigError for what ppdac does not support."""
    from gymnasium import spaces

    env = make(entry, kwargs)
    try:
        agents = list(getattr(env, "possible_agents", []))
        if not agents or not hasattr(env, "observation_space") or not hasattr(env, "step"):
            raise ConfigError(f"entry = {entry!r} made a {type(env).__name__}, not a PettingZoo ParallelEnv with agents")
        dims, actions = [], []
        for agent in agents:
            obs, act = env.observation_space(agent), env.action_space(agent)
            if not isinstance(obs, spaces.Box):
                raise ConfigError(f"{entry}: agent {agent!r} observes a {type(obs).__name__} space; allowed: a Box "
                                  "(flattened), as ppdac's networks take vectors")
            if not isinstance(act, spaces.Discrete):
                raise ConfigError(f"{entry}: agent {agent!r} acts in a {type(act).__name__} space; allowed: Discrete "
                                  "(ppdac's actors choose among actions)")
            dims.append(int(np.prod(obs.shape)))
            actions.append(int(act.n))
        if len(set(actions)) > 1:
            raise ConfigError(f"{entry}: its agents have {sorted(set(actions))} actions; allowed: the same number for "
                              "every agent (their actors are stacked)")
        return Spaces(len(agents), max(dims), actions[0], tuple(dims))
    finally:
        close = getattr(env, "close", None)
        if callable(close):
            close()
