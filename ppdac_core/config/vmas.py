"""What a VMAS scenario is, read from one world of it: its agents and spaces, or one line on what ppdac cannot
train. Imported only for a `kind = "vmas"` preset; the simulator itself is imported only to read the spaces."""

from __future__ import annotations

import functools
import importlib.metadata
import json
import warnings
from typing import Any

from ppdac_core.config.pettingzoo import Spaces
from ppdac_core.config.schema import ConfigError

SET_BY_PPDAC = ("num_envs", "device", "continuous_actions", "seed", "max_steps", "dict_spaces", "wrapper",
                "multidiscrete_actions", "terminated_truncated", "grad_enabled", "clamp_actions", "scenario")
"""`vmas.make_env` arguments that ppdac sets itself: copies, device, discrete actions, streams and time limits."""


@functools.cache
def installed() -> str:
    """`vmas==version`, or "vmas" where it is not installed (experiments.toml still loads; making a world says
    which extra to install)."""
    try:
        return f"vmas=={importlib.metadata.version('vmas')}"
    except importlib.metadata.PackageNotFoundError:
        return "vmas"


def make(scenario: str, kwargs: str, copies: int) -> Any:
    """A batch of `copies` worlds of the scenario with discrete actions, on the CPU."""
    try:
        import vmas
    except ImportError:
        raise ConfigError('kind = "vmas" needs the simulator: pip install -e ".[vmas]"') from None

    own = json.loads(kwargs)
    clash = sorted(set(own) & set(SET_BY_PPDAC))
    if clash:
        raise ConfigError(f"vmas kwargs {', '.join(clash)}: set by ppdac; allowed: the scenario's own arguments")
    known = [*vmas.scenarios, *vmas.mpe_scenarios]
    if scenario not in known:
        raise ConfigError(f"scenario = {scenario!r}: not a VMAS scenario; allowed: {', '.join(known)}")
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="Scenario kwargs", category=UserWarning)
        try:
            return vmas.make_env(scenario=scenario, num_envs=copies, device="cpu", continuous_actions=False, **own)
        except (TypeError, UserWarning) as err:  # VMAS only warns of arguments its scenario does not take
            raise ConfigError(f"scenario = {scenario!r} with kwargs = {kwargs}: {str(err).partition(' This will')[0]}") from None


@functools.cache
def probe(scenario: str, kwargs: str) -> Spaces:
    """The scenario's agents and spaces, from one world; a one-line ConfigError for what ppdac does not support."""
    env = make(scenario, kwargs, 1)  # VMAS draws from its own state, never from the global streams
    dims, actions = [], []
    for agent, obs, act in zip(env.agents, env.observation_space, env.action_space, strict=True):
        if type(obs).__name__ != "Box" or len(obs.shape) != 1:
            raise ConfigError(f"vmas {scenario}: agent {agent.name!r} observes a {type(obs).__name__}; allowed: a "
                              "flat Box, as ppdac's networks take vectors")
        if type(act).__name__ != "Discrete":
            raise ConfigError(f"vmas {scenario}: agent {agent.name!r} acts in a {type(act).__name__} space; allowed: "
                              "Discrete (ppdac's actors choose among actions)")
        dims.append(int(obs.shape[0]))
        actions.append(int(act.n))
    if len(set(actions)) > 1:
        raise ConfigError(f"vmas {scenario}: its agents have {sorted(set(actions))} actions; allowed: the same "
                          "number for every agent (their actors are stacked)")
    return Spaces(len(dims), max(dims), actions[0], tuple(dims))
