"""experiments.toml: defaults, algorithm values, environment presets, sweeps and named settings, read and
checked once, then resolved into runs (`Experiments.resolve`) with `--set` overrides on top.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import types
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ppdac_core.config.build import convert, short, as_table, build
from ppdac_core.config.algorithms import ALGO_CONFIGS, AlgoConfig
from ppdac_core.config.schema import (
    ENV_KINDS,
    MOST_SEEDS,
    NAME_PATTERN,
    PAPER,
    ConfigError,
    EnvPreset,
    TrainConfig,
    check,
    non_negative,
    positive,
)
from ppdac_core.config.stored import RunConfig, as_toml_env


SWEEP_PARAMS = {"lambda": "lam", "trajectory-length": "trajectory_length", "rho": "rho", "zeta": "zeta"}
"""Sweepable parameters as the user names them, and the PPDAC config key each sets."""


@dataclass(frozen=True)
class SweepConfig:
    """One ablation of Appendix B: a PPDAC value varied on one environment, the rest fixed."""

    param: str
    """The name the user gives (lambda, trajectory-length, rho, zeta)."""
    values: tuple[float, ...] = field(
        metadata=check(lambda v: len(v) > 0 and len(set(v)) == len(v), "a non-empty list of distinct numbers")
    )
    """The values to try."""
    env: str = "coin2"
    """Environment preset."""
    seeds: int = field(default=3, metadata=check(lambda s: 1 <= s <= MOST_SEEDS, f"an integer from 1 to {MOST_SEEDS}"))
    """Seeds per value (1, 2, ... seeds)."""
    eval_every: int = field(default=1000, metadata=check(positive, "an integer >= 1"))
    """Steps between evaluations."""
    steps: int = field(default=10_000_000, metadata=check(positive, "an integer >= 1"))
    """Steps per run."""
    settings: str = PAPER
    """The named settings every run of the sweep is resolved under."""
    keep_every: int = field(default=0, metadata=check(non_negative, "0 (every evaluation) or an integer >= 1"))
    """Make only the evaluations `ppdac thin --every keep_every` would keep (multiples of it and each run's last
    20, with the numbers the whole grid gives them); 0: every one. Not part of a run's identity: a run that
    made every evaluation serves a sweep that keeps fewer, as its thinned copy would."""

    @property
    def key(self) -> str:
        return SWEEP_PARAMS[self.param]


@dataclass(frozen=True)
class TensorBoardConfig:
    """Live TensorBoard logs of every run, on by default when `dir` is set (`--tensorboard DIR` overrides)."""

    dir: str = ""
    """Folder of the logs, one TensorBoard run per ppdac run; empty: off."""


@dataclass(frozen=True)
class SettingRule:
    """Values a named setting gives the runs of some algorithms on some environments (all when left empty)."""

    values: Mapping[str, Any]
    """Keys as `--set` takes them (`lr`, `env.time_limit`) and their values."""
    algos: tuple[str, ...] = ()
    envs: tuple[str, ...] = ()
    """Preset names or environment kinds (`coin`, `lbf`)."""
    source: str = ""
    """Where the values come from, for docs and for the reader of experiments.toml."""

    def applies(self, algo: str, preset: EnvPreset) -> bool:
        return (not self.algos or algo in self.algos) and (
            not self.envs or preset.name in self.envs or preset.env.kind in self.envs)


@dataclass(frozen=True)
class Experiments:
    """The contents of experiments.toml: defaults, algorithms and environment presets."""

    path: Path
    train: TrainConfig
    algos: Mapping[str, AlgoConfig]
    envs: Mapping[str, EnvPreset]
    sweeps: Mapping[str, SweepConfig] = field(default_factory=dict)
    tensorboard: TensorBoardConfig = TensorBoardConfig()
    settings: Mapping[str, tuple[SettingRule, ...]] = field(default_factory=lambda: {PAPER: ()})
    """Named settings: rules applied over the presets, before `--set` (docs/settings.md)."""

    def resolve(
        self, algo: str, env: str, overrides: Mapping[str, Any] = types.MappingProxyType({}), settings: str = PAPER
    ) -> RunConfig:
        """Combine defaults, the preset's values, the named settings' rules and user overrides into one RunConfig.

        Override keys are `name` (a training or algorithm value), `train.name`,
        `algo.name` or `env.name`; values are TOML literals or already typed.
        """
        if algo not in self.algos:
            raise ConfigError(f"unknown algorithm {algo!r}; allowed: {', '.join(self.algos)}")
        if env not in self.envs:
            raise ConfigError(f"unknown environment {env!r}; allowed: {', '.join(self.envs)}")
        if settings not in self.settings:
            raise ConfigError(f"unknown settings {settings!r}; allowed: {', '.join(self.settings)}")
        preset = self.envs[env]
        train = dataclasses.asdict(self.train) | {"steps": preset.budget, "eval_every": preset.eval_every}
        train |= dict(preset.train)
        params = dataclasses.asdict(self.algos[algo])
        env_table = as_toml_env(dataclasses.asdict(preset.env))
        sections = {"train": train, "algo": params, "env": env_table}
        rules = [rule.values for rule in self.settings[settings] if rule.applies(algo, preset)]
        for values in [*rules, overrides]:
            for key, value in values.items():
                section, name = _override_target(key, train, params, env_table, algo)
                sections[section][name] = value
        where = "command line" if overrides else str(self.path)
        if settings != PAPER:
            where = f"{'command line or ' if overrides else ''}{self.path}, settings.{settings}"
        config = RunConfig(
            algo=algo,
            env_name=env,
            env=build(type(preset.env), env_table, where, "env."),
            train=build(TrainConfig, train, where),
            params=build(ALGO_CONFIGS[algo], params, where),
            settings=settings,
        )
        config.params.check_run(config.train, env, config.env, where)
        return config


def _override_target(
    key: str, train: dict, params: dict, env_table: dict, algo: str
) -> tuple[str, str]:
    section, _, name = key.rpartition(".")
    if section in ("train", "algo", "env"):
        known = {"train": train, "algo": params, "env": env_table}[section]
        if name in known:
            return section, name
        raise ConfigError(f"--set {key}: unknown key {name!r}; allowed: {', '.join(sorted(known))}")
    if section == "" and key in train:
        return "train", key
    if section == "" and key in params:
        return "algo", key
    allowed = sorted(train) + sorted(params) + [f"env.{k}" for k in sorted(env_table)]
    raise ConfigError(f"--set {key}: unknown key for {algo}; allowed: {', '.join(allowed)}")


def parse_assignment(text: str) -> tuple[str, Any]:
    """Parse `key=value` from the command line; the value is read as a TOML literal."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"--set {text!r}: expected key=value")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.strip(), value


def default_experiments_path() -> Path:
    """`$PPDAC_EXPERIMENTS` (unless empty), else ./experiments.toml, else the one beside the package."""
    if os.environ.get("PPDAC_EXPERIMENTS"):
        return Path(os.environ["PPDAC_EXPERIMENTS"])
    local = Path("experiments.toml")
    if local.exists():
        return local
    return Path(__file__).resolve().parents[2] / "experiments.toml"


MAX_CONFIG_BYTES = 2**20
"""The largest experiments.toml read: the bundled one is 5 KB."""


def load_experiments(path: Path | None = None) -> Experiments:
    """Read and validate experiments.toml; every problem is a one-line ConfigError."""
    from_env = path is None and bool(os.environ.get("PPDAC_EXPERIMENTS"))
    path = path or default_experiments_path()
    where = f"PPDAC_EXPERIMENTS={str(path)!r}" if from_env else str(path)
    try:
        if not path.is_file():  # a FIFO or a device would block, or never end
            kind = "a folder" if path.is_dir() else "missing" if not path.exists() else "not a regular file"
            raise ConfigError(f"{where}: cannot read ({kind}); allowed: a TOML file")
        if path.stat().st_size > MAX_CONFIG_BYTES:
            raise ConfigError(f"{where}: {path.stat().st_size:,} bytes; allowed: a TOML file of at most "
                              f"{MAX_CONFIG_BYTES:,} bytes")
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise ConfigError(f"{where}: cannot read ({err.strerror})") from None
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"{where}: byte {err.object[err.start]:#04x} at offset {err.start} is not UTF-8; allowed: UTF-8 text (TOML)"
        ) from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{where}: not valid TOML ({err})") from None
    allowed_top = {"train", "algos", "envs", "sweeps", "tensorboard", "settings"}
    for key in data:
        if key not in allowed_top:
            raise ConfigError(f"{where}: unknown table [{key}]; allowed: {', '.join(sorted(allowed_top))}")
    tables = {key: as_table(data.get(key, {}), key, where) for key in allowed_top}
    train = build(TrainConfig, tables["train"], where, "train.")
    for name in tables["algos"]:
        if name not in ALGO_CONFIGS:
            raise ConfigError(f"{where}: unknown algorithm [algos.{name}]; allowed: {', '.join(ALGO_CONFIGS)}")
    algos = {
        name: build(cls, as_table(tables["algos"].get(name, {}), f"algos.{name}", where), where, f"algos.{name}.")
        for name, cls in ALGO_CONFIGS.items()
    }
    envs = {
        name: _preset(name, as_table(table, f"envs.{name}", where), train, where)
        for name, table in tables["envs"].items()
    }
    if not envs:
        raise ConfigError(f"{where}: no [envs.*] presets; at least one is needed")
    sweeps = {
        name: _sweep(name, as_table(table, f"sweeps.{name}", where), envs, where)
        for name, table in tables["sweeps"].items()
    }
    tensorboard = build(TensorBoardConfig, tables["tensorboard"], where, "tensorboard.")
    experiments = Experiments(path=path, train=train, algos=algos, envs=envs, sweeps=sweeps, tensorboard=tensorboard)
    named = {PAPER: ()} | {
        name: _settings(name, rules, experiments, where) for name, rules in tables["settings"].items()
    }
    return dataclasses.replace(experiments, settings=types.MappingProxyType(named))


def _settings(name: str, rules: Any, experiments: Experiments, where: str) -> tuple[SettingRule, ...]:
    """The rules of [[settings.NAME]], each checked: known algorithms, environments and keys."""
    if name == PAPER or not NAME_PATTERN.fullmatch(name):
        raise ConfigError(f"{where}: [settings.{short(name)}]: bad name; allowed: a name other than {PAPER!r} "
                          "(Table 1's values, which need no rules), of letters, digits, '_', '.' or '-'")
    if not isinstance(rules, list):
        raise ConfigError(f"{where}: settings.{name} = {short(rules)}; allowed: an array of tables [[settings.{name}]]")
    kinds = {preset.env.kind for preset in experiments.envs.values()}
    out = []
    for i, table in enumerate(rules):
        at = f"settings.{name}[{i}]"
        table = dict(as_table(table, at, where))
        unknown = sorted(set(table) - {"algos", "envs", "set", "source"})
        if unknown:
            raise ConfigError(f"{where}: unknown key {at}.{unknown[0]}; allowed: algos, envs, set, source")
        algos = convert(table.get("algos", []), tuple[str, ...], f"{at}.algos", where)
        envs = convert(table.get("envs", []), tuple[str, ...], f"{at}.envs", where)
        for algo in algos:
            if algo not in ALGO_CONFIGS:
                raise ConfigError(f"{where}: {at}.algos: {algo!r}; allowed: {', '.join(ALGO_CONFIGS)}")
        for env in envs:
            if env not in experiments.envs and env not in kinds:
                raise ConfigError(f"{where}: {at}.envs: {env!r}; allowed: a preset ({', '.join(experiments.envs)}) "
                                  f"or a kind ({', '.join(sorted(kinds))})")
        values = _flat_keys(as_table(table.get("set", {}), f"{at}.set", where))
        rule = SettingRule(values=types.MappingProxyType(values), algos=algos, envs=envs,
                           source=convert(table.get("source", ""), str, f"{at}.source", where))
        train = dataclasses.asdict(experiments.train)
        for algo in algos or tuple(ALGO_CONFIGS):
            params = dataclasses.asdict(experiments.algos[algo])
            for preset in experiments.envs.values():
                if rule.applies(algo, preset):
                    env_table = as_toml_env(dataclasses.asdict(preset.env))
                    for key in values:
                        try:
                            _override_target(key, train, params, env_table, algo)
                        except ConfigError as err:
                            raise ConfigError(f"{where}: {at}.set: {str(err).removeprefix('--set ')}") from None
        out.append(rule)
    return tuple(out)


def _flat_keys(table: Mapping[str, Any]) -> dict[str, Any]:
    """TOML reads `env.time_limit = ...` as a nested table; rules name it by its dotted key, as --set does."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        if key in ("train", "algo", "env") and isinstance(value, dict):
            out |= {f"{key}.{inner}": v for inner, v in value.items()}
        else:
            out[key] = value
    return out


def _sweep(name: str, table: Mapping[str, Any], envs: Mapping[str, EnvPreset], where: str) -> SweepConfig:
    if name not in SWEEP_PARAMS:
        raise ConfigError(f"{where}: unknown sweep [sweeps.{name}]; allowed: {', '.join(SWEEP_PARAMS)}")
    sweep = build(SweepConfig, dict(table) | {"param": name}, where, f"sweeps.{name}.")
    if sweep.env not in envs:
        raise ConfigError(f"{where}: sweeps.{name}.env = {sweep.env!r}; allowed: {', '.join(envs)}")
    return sweep


def _preset(name: str, table: Mapping[str, Any], train: TrainConfig, where: str) -> EnvPreset:
    prefix = f"envs.{name}."
    if not NAME_PATTERN.fullmatch(name):
        raise ConfigError(
            f"{where}: [envs.{short(name)}]: bad preset name; allowed: up to 64 letters, digits, '_', '.' or '-', "
            "starting with a letter or digit"
        )
    table = dict(table)
    kind = table.pop("kind", None)
    if not isinstance(kind, str) or kind not in ENV_KINDS:
        raise ConfigError(f"{where}: {prefix}kind = {short(kind)}; allowed: {', '.join(ENV_KINDS)}")
    counts = {}
    for name, default in (("budget", train.steps), ("eval_every", train.eval_every)):
        counts[name] = convert(table.pop(name, default), int, prefix + name, where)
        if counts[name] <= 0:
            raise ConfigError(f"{where}: {prefix}{name} = {counts[name]}; allowed: an integer >= 1")
    budget, eval_every = counts["budget"], counts["eval_every"]
    overrides = as_table(table.pop("train", {}), prefix + "train", where)
    build(TrainConfig, dataclasses.asdict(train) | overrides, where, prefix + "train.")
    env = build(ENV_KINDS[kind], table, where, prefix)
    return EnvPreset(name=name, env=env, budget=budget, eval_every=eval_every, train=overrides)
