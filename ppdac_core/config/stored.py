"""A run's configuration as the database stores it, read back exactly, and the rule of which runs stack.

`RunConfig.to_json` is a run's identity: two runs are the same experiment exactly when their texts are equal,
so keys added later are left out while they hold the value older runs had (`ADDED_LATER`).
"""

from __future__ import annotations

import dataclasses
import json
import types
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ppdac_core.config.build import convert, short, as_table, build
from ppdac_core.config.algorithms import ALGO_CONFIGS, AlgoConfig
from ppdac_core.config.schema import (
    ENV_KINDS,
    NAME_PATTERN,
    PAPER,
    ConfigError,
    EnvConfig,
    TrainConfig,
)


ADDED_LATER: Mapping[str, Mapping[str, Any]] = types.MappingProxyType({
    "env": {"time_limit": "truncation", "rules": "2.0.0"},
    "train": {"value_targets": "matched"},
    "params": {"importance": "ratio", "shared_bootstrap": "learner", "estimate_rewards": "at_update",
               "pairing": "trajectories", "estimator_precision": "float32"},
})
"""Keys added after runs were stored, left out of a stored configuration while they hold the value
those runs had: a run of the paper's settings is stored as it always was, and matches them."""


@dataclass(frozen=True)
class RunConfig:
    """Everything one run needs, fully resolved."""

    algo: str
    env_name: str
    env: EnvConfig
    train: TrainConfig
    params: AlgoConfig
    settings: str = PAPER
    """The named settings the run was resolved under (`paper`, `authors`; docs/settings.md)."""

    def to_json(self) -> str:
        """The whole configuration as JSON, as stored in the results database."""
        sections = {
            name: {k: v for k, v in dataclasses.asdict(part).items() if (k, v) not in ADDED_LATER[name].items()}
            for name, part in (("env", self.env), ("train", self.train), ("params", self.params))
        }
        named = {} if self.settings == PAPER else {"settings": self.settings}
        return json.dumps(
            {"algo": self.algo, "env_name": self.env_name, "env_kind": self.env.kind, **sections, **named},
            sort_keys=True,
        )

    @classmethod
    def from_json(cls, text: str) -> RunConfig:
        """Re-create a stored configuration (the inverse of `to_json`).

        PPDAC runs stored before its local critic's weight became `value_coef`
        named it `params.local_critic_coef`; that value is the run's `value_coef`.
        LBF runs stored before `backend` existed ran on the lbforaging package.
        """
        where = "stored run config"
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ConfigError(f"{where}: not JSON ({err})") from None
        check_stored(data, where)
        env_cls = ENV_KINDS[data["env_kind"]]
        params = dict(data["params"])
        train = dict(data["train"])
        if "local_critic_coef" in params:
            train["value_coef"] = params.pop("local_critic_coef")
        env = dict(data["env"])
        if data["env_kind"] == "lbf":
            env.setdefault("backend", "lbforaging")
        return cls(
            algo=data["algo"],
            env_name=data["env_name"],
            env=build(env_cls, as_toml_env(env), where),
            train=build(TrainConfig, train, where),
            params=build(ALGO_CONFIGS[data["algo"]], params, where),
            settings=convert(data.get("settings", PAPER), str, "settings", where),
        )


STORED_KEYS = ("algo", "env_name", "env_kind", "env", "train", "params")
"""The keys of a stored run configuration (`RunConfig.to_json`)."""


def check_stored(data: Any, where: str) -> None:
    """The outline of a configuration read back from a database, checked before it is used: its keys, names that
    must be known, and an environment name that will be a file name (TensorBoard logs, figures)."""
    if not isinstance(data, dict) or not set(STORED_KEYS) <= set(data):
        raise ConfigError(f"{where}: not a run configuration; allowed: a JSON object with {', '.join(STORED_KEYS)}")
    for key, known in (("algo", ALGO_CONFIGS), ("env_kind", ENV_KINDS)):
        if not isinstance(data[key], str) or data[key] not in known:
            raise ConfigError(f"{where}: {key} = {short(data[key])}; allowed: {', '.join(known)}")
    if not isinstance(data["env_name"], str) or not NAME_PATTERN.fullmatch(data["env_name"]):
        raise ConfigError(f"{where}: env_name = {short(data['env_name'])}; allowed: a preset name (a file name)")
    for key in ("env", "train", "params"):
        as_table(data[key], key, where)


def as_toml_env(table: Mapping[str, Any]) -> dict[str, Any]:
    """Stored env dicts name lever distributions `own`; TOML names them `self`."""
    out = dict(table)
    if "levers" in out:
        out["levers"] = [{"self": lv["own"], "other": lv["other"]} for lv in out["levers"]]
    return out


PER_RUN_PARAMS = ("lam", "rho", "zeta")
"""Algorithm values that may differ between the runs of one stacked group."""


def group_key(config: RunConfig) -> str:
    """Runs with equal keys can be stacked: everything but the seed and PER_RUN_PARAMS agrees.

    A run under a privacy budget stacks with no other: its server may have no
    trajectory left to draw while another run's has, and a stack ranks together.
    """
    params = {k: v for k, v in dataclasses.asdict(config.params).items() if k not in PER_RUN_PARAMS}
    if params.get("max_epsilon", 0.0) > 0:
        return repr(config)
    train = dataclasses.replace(config.train, seed=0)
    return repr((config.algo, config.env_name, config.env, train, params, config.settings))
