"""Grids: the Cartesian product of several parameters' values, each point with several seeds, as one sweep.

`ppdac sweep grid --param lam=0,0.5,1 --param zeta=0,0.4` varies any training,
algorithm or environment value that `ppdac run --set` accepts. A grid is a
row in the sweeps table (param "grid", its axes in a JSON column) and each run
belongs to it with its point's index as its swept value, so planning the same
grid again resumes it the way a one-parameter sweep resumes. Runs that differ
only in seed, λ, ρ or ζ are stacked; points that differ in anything else
train as separate jobs.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from ppdac_core.config import PAPER, SWEEP_PARAMS, ConfigError, Experiments, RunConfig, parse_assignment
from ppdac_core.records.storage import Database, Sweep
from ppdac_core.running.sweep import Plan, plan_runs

GRID = "grid"
"""The name a grid goes by where a sweep has its parameter (`ppdac sweep grid`, the sweeps table)."""
NOT_AXES = {"seed": "--seeds", "steps": "--steps", "eval_every": "--eval-every"}
"""Values a grid cannot vary, and the option that sets each: seeds are its runs, and its curves share their steps."""
SECTIONS = {"train": "train", "algo": "params", "env": "env"}
"""Where a `section.name` key lives in a stored configuration."""


@dataclass(frozen=True)
class GridConfig:
    """A grid: its axes (key and values, in the order given), the environment, seeds and budget."""

    axes: tuple[tuple[str, tuple[Any, ...]], ...]
    env: str
    seeds: int
    steps: int | None = None
    """Steps per run; None: the environment preset's budget."""
    eval_every: int | None = None
    algo: str = "ppdac"
    settings: str = PAPER
    """The named settings every point is resolved under, before its own values."""

    @property
    def points(self) -> list[dict[str, Any]]:
        """Every combination of the axes' values, the last axis varying fastest."""
        keys = [key for key, _ in self.axes]
        return [dict(zip(keys, values, strict=True)) for values in itertools.product(*(values for _, values in self.axes))]


def parse_axis(text: str) -> tuple[str, tuple[Any, ...]]:
    """`--param key=v1,v2,...`: the key (a named sweep's name becomes its key: lambda → lam) and distinct values.

    Each value is read as a TOML literal, as `--set` reads it, so numbers,
    booleans and bare words all work; the configuration checks them later.
    Numbers are kept as floats, so `lam=0` and `lam=0.0` name the same grid.
    """
    allowed = "allowed: key=value,value,... such as lam=0,0.5,1 or env.width=5,7"
    name, sep, raw = text.partition("=")
    name = name.strip()
    items = [item.strip() for item in raw.split(",") if item.strip()]
    if not sep or not name or not items:
        raise ConfigError(f"--param {text!r}; {allowed}")
    key = SWEEP_PARAMS.get(name, name)
    bare = key.rpartition(".")[2]
    if bare in NOT_AXES:
        raise ConfigError(f"--param {text!r}: {bare} is not a grid axis; allowed: {NOT_AXES[bare]} sets it for every run")
    values = tuple(_number(parse_assignment(f"{key}={item}")[1]) for item in items)
    for i, value in enumerate(values):
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"--param {text!r}: {items[i]} is not finite; {allowed}")
        if value in values[:i]:
            raise ConfigError(f"--param {text!r}: {items[i]} is repeated; allowed: distinct values")
    return key, values


def _number(value: Any) -> Any:
    """A number as a float (an integer field takes a whole float), anything else as it is."""
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else value


def show(value: Any) -> str:
    """An axis value as the user would type it: 0.5, 5, true, penalty."""
    if isinstance(value, bool):
        return str(value).lower()
    return f"{value:g}" if isinstance(value, float) else str(value)


def parse_axes(texts: Sequence[str]) -> tuple[tuple[str, tuple[Any, ...]], ...]:
    """Every `--param`, each key once."""
    if not texts:
        raise ConfigError("ppdac sweep grid needs --param; allowed: one or more, e.g. --param lam=0,0.5,1 --param zeta=0,0.4")
    axes = tuple(parse_axis(text) for text in texts)
    keys = [key for key, _ in axes]
    twice = [key for i, key in enumerate(keys) if key in keys[:i]]
    if twice:
        raise ConfigError(f"--param {twice[0]} is given twice; allowed: each parameter once, with all its values")
    return axes


def grid_configs(experiments: Experiments, grid: GridConfig) -> list[tuple[float, RunConfig]]:
    """Every (point index, seed) run, fully resolved: an unknown key or a bad value fails here, naming its --param."""
    base = {"steps": grid.steps, "eval_every": grid.eval_every}
    base = {k: v for k, v in base.items() if v is not None}
    wanted = []
    for index, point in enumerate(grid.points):
        for seed in range(1, grid.seeds + 1):
            try:
                config = experiments.resolve(grid.algo, grid.env, {**base, "seed": seed, **point}, grid.settings)
            except ConfigError as err:
                message = str(err).removeprefix("command line: ")
                if message.startswith("--set "):  # an unknown key, the same at every point
                    raise ConfigError(f"--param {message.removeprefix('--set ')}") from None
                where = ", ".join(f"{k}={show(v)}" for k, v in point.items())
                raise ConfigError(f"--param at {where}: {message}") from None
            wanted.append((float(index), config))
    return wanted


def fingerprint(config: RunConfig, keys: Sequence[str]) -> str:
    """Digest of a grid run's configuration without its seed and its axes' values: what all the grid's runs share."""
    data = json.loads(config.to_json())
    data["train"].pop("seed")
    for key in keys:
        section, _, name = key.rpartition(".")
        if section:
            data[SECTIONS[section]].pop(name)
        else:
            data["train" if name in data["train"] else "params"].pop(name)
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def plan_grid(experiments: Experiments, db: Database, grid: GridConfig, workers: int, stack: bool = True) -> Plan:
    """Find or create the grid's sweep row and plan its unfinished runs (resuming checkpointed ones) for `workers`."""
    wanted = grid_configs(experiments, grid)
    first = wanted[0][1]
    sweep_id = db.sweep_id(Sweep(
        param=GRID, key=GRID, algo=grid.algo, env=grid.env, values=[float(i) for i in range(len(grid.points))],
        seeds=list(range(1, grid.seeds + 1)), steps=first.train.steps,
        fingerprint=fingerprint(first, [key for key, _ in grid.axes]),
        axes=[[key, list(values)] for key, values in grid.axes],
    ))
    return plan_runs(db, wanted, sweep_id, workers, stack)


def stored_points(axes: Sequence[Sequence[Any]]) -> list[dict[str, Any]]:
    """A recorded grid's points, from its sweep row's axes ([[key, [values...]], ...]), in index order."""
    return GridConfig(tuple((key, tuple(values)) for key, values in axes), env="", seeds=1).points


def point_label(axes: Sequence[Sequence[Any]], index: int) -> str:
    """A grid point as `lam=0.5 zeta=0.4`, from a sweep row's axes and the point's index."""
    return " ".join(f"{k}={show(v)}" for k, v in stored_points(axes)[index].items())
