"""What a run is made of: every section of a configuration as a frozen dataclass, each value with the check it must pass.

The checks are data (`field(metadata=check(...))`) that `config.build` applies when a table is read, so a
value's bounds are stated once, beside the value.
"""

from __future__ import annotations

import math
import re
import typing
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from ppdac_core.config import lbf_layout
from ppdac_core.maths.privacy import SMALLEST_ZETA


EFFECTS = ("coin", "bomb", "star", "nothing")
INT64 = (-(2**63), 2**63 - 1)
"""The integers a database column stores (SQLite's INTEGER and BIGINT elsewhere); no config integer goes beyond."""
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
"""Preset names: they become file names (figures, CSVs), so no separators, no leading dot."""
MOST_SEEDS = 1000
"""Seeds per value of a sweep or curve of a figure: each is a run, resolved before the first write."""
MOST_RUNS = 2000
"""Runs one sweep, grid or figure may plan: each is resolved, checked and recorded before the first trains
(a grid of 10^4 points x 3 seeds planned for minutes), and at most MOST_STACK of them share a job."""
MOST_STACK = 16
"""Runs stacked into one job: a stack's memory and checkpoint grow with it (1,000 stacked runs made 1.9 GB
checkpoints), and two processes of 8 are where a sweep's speed levels off."""
MOST_PROCESSES = 1024
"""Workers, processes or threads one command starts: beyond any machine, and a pool must be able to hold them."""
BombRule = Literal["block", "penalty"]
"""How a bomb cell treats an agent moving into it (docs/environments.md, docs/paper-vs-code.md)."""
LBFBackend = Literal["native", "lbforaging"]
"""Which implementation of lbforaging 2.0.0's rules steps an LBF setting."""
TimeLimit = Literal["truncation", "termination"]
"""What the end of a coin episode is to the critics: a cut they bootstrap over, or a true end."""
ValueTargets = Literal["matched", "broadcast"]
"""How values meet n-step targets in the critic loss and the advantages (docs/settings.md)."""
PAPER = "paper"
"""The settings of Table 1, which every run stored before named settings existed was trained under."""


class ConfigError(ValueError):
    """A bad configuration value; its message is one line meant for the user."""

    def __init__(self, message: str) -> None:
        super().__init__(message.replace("\r", "\\r").replace("\n", "\\n"))


def check(predicate: Callable[[Any], bool], allowed: str) -> dict[str, Any]:
    """Field metadata: `predicate` must hold for the value, `allowed` says what may be given."""
    return {"check": predicate, "allowed": allowed}


def positive(value: Any) -> bool:
    return value > 0


def non_negative(value: Any) -> bool:
    return value >= 0


def unit_interval(value: Any) -> bool:
    return 0.0 <= value <= 1.0


def zeta_value(value: Any) -> bool:
    """0 (no noise) or a probability the accountants can represent (see privacy.SMALLEST_ZETA)."""
    return value == 0.0 or SMALLEST_ZETA <= value <= 1.0


@dataclass(frozen=True)
class Lever:
    """One lever: effect distributions over (coin, bomb, star, nothing)."""

    own: tuple[float, ...]
    """Distribution of the effect on the puller's own room (`self` in TOML)."""
    other: tuple[float, ...]
    """Distribution of the single effect applied to every other room."""


@dataclass(frozen=True)
class CoinEnvConfig:
    """The coin-gathering game of docs/environments.md: one room per agent, shared levers."""

    agents: int = field(metadata=check(positive, "an integer >= 1"))
    """Number of agents, one room each."""
    width: int = field(metadata=check(positive, "an integer >= 1"))
    """Room width in cells."""
    height: int = field(metadata=check(lambda h: h >= 3, "an integer >= 3"))
    """Room height in cells; the middle row is height // 2."""
    levers: tuple[Lever, ...] = ()
    """The levers, each pulled by its own action 4 + k."""
    episode_length: int = field(default=100, metadata=check(positive, "an integer >= 1"))
    """Steps before the time limit truncates an episode."""
    bombs: BombRule = "penalty"
    """`block`: a bomb cell cannot be entered (the reference code, which made the paper's figures);
    `penalty`: entering one pays -0.5 and removes it (the paper's text). The default is the rule
    every run stored before this key existed was trained under."""
    time_limit: TimeLimit = "truncation"
    """How the episode's last step is reported: `truncation` (the critics bootstrap from the last
    observation, the paper's reading) or `termination` (no bootstrap: the authors' coin env).
    Applied by envs.make_vec_env for every kind."""

    kind: typing.ClassVar[str] = "coin"

    def __post_init__(self) -> None:
        if not 1 <= len(self.levers) <= self.height // 2:
            raise ConfigError(
                f"levers: {len(self.levers)} given; allowed: 1 to height // 2 = {self.height // 2}"
            )

    @property
    def obs_dim(self) -> int:
        return 8 + self.width

    @property
    def return_bounds(self) -> tuple[float, float]:
        """The least and most total return an episode can score: coins pay +1, and only a bomb entered under
        `penalty` pays less than nothing. Bands over seeds are drawn within these."""
        return (0.0 if self.bombs == "block" else -math.inf), math.inf

    @property
    def num_actions(self) -> int:
        return 4 + len(self.levers)


@dataclass(frozen=True)
class LBFEnvConfig:
    """Level-based foraging (docs/environments.md): lbforaging 2.0.0's rules, natively or through the package."""

    size: int = field(metadata=check(lambda s: s >= 5, "an integer >= 5"))
    """Side of the square grid."""
    players: int = field(metadata=check(positive, "an integer >= 1"))
    """Number of agents."""
    foods: int = field(metadata=check(positive, "an integer >= 1"))
    """Number of food items."""
    coop: bool = False
    """Whether every food needs all players to load it together."""
    episode_length: int = field(default=25, metadata=check(positive, "an integer >= 1"))
    """Steps before ppdac's time limit ends an episode."""
    time_limit: TimeLimit = "truncation"
    """How an episode cut by the limit is reported: `truncation` (the critics bootstrap) or `termination`
    (no bootstrap: the authors' env, whose own step limit of 25 sets done)."""
    rules: Literal["2.0.0", "1.1.1"] = "2.0.0"
    """The lbforaging version whose reset draws the food levels: 2.0.0 from 1 to S, 1.1.1 (the authors'
    runs) from 1 to S - 1, S the sum of the three lowest player levels; a coop food is S in both."""
    sight: int = field(default=0, metadata=check(non_negative, "an integer >= 0"))
    """Cells each agent sees in every direction; 0 is the whole grid (the presets; lbforaging's -2s ids use 2)."""
    penalty: float = field(default=0.0, metadata=check(non_negative, "a number >= 0"))
    """Taken from each loader's reward when a load fails (the presets: 0; lbforaging's -pen ids: 0.1)."""
    backend: LBFBackend = "native"
    """`native`: ppdac's vectorised env (envs/lbf_native.py); `lbforaging`: the package itself, the reference.
    Stored runs that predate this key ran on the package and decode to it."""

    kind: typing.ClassVar[str] = "lbf"

    def __post_init__(self) -> None:
        where = f"lbf {self.size}x{self.size} with {self.players} players and {self.foods} foods"
        if self.rules != "2.0.0" and self.backend != "native":
            raise ConfigError(f"{where}: rules = {self.rules!r} with backend = {self.backend!r}; allowed: backend = "
                              "\"native\" (the package backend runs the installed lbforaging 2.0.0)")
        problem = lbf_layout.layout_problem(self.size, self.players, self.foods)
        if problem:
            raise ConfigError(f"{where}: {problem}")
        if lbf_layout.may_start_short(self.size, self.players, self.foods):
            warnings.warn(
                f"{where}: the random food placement can get stuck and start some episodes with fewer foods; "
                "a larger grid avoids it",
                stacklevel=2,
            )

    @property
    def gym_id(self) -> str:
        """lbforaging's registered id of the full-sight, no-penalty setting."""
        coop = "-coop" if self.coop else ""
        return f"Foraging-{self.size}x{self.size}-{self.players}p-{self.foods}f{coop}-v3"

    @property
    def agents(self) -> int:
        return self.players

    @property
    def obs_dim(self) -> int:
        """(y, x, level) per food slot, then per player."""
        return 3 * (self.foods + self.players)

    @property
    def num_actions(self) -> int:
        """none, north, south, west, east, load."""
        return 6

    @property
    def return_bounds(self) -> tuple[float, float]:
        """The least and most total return an episode can score: the foods' levels, normalised, share out at most
        1 between the players, and only a failed load's `penalty` pays less than nothing."""
        return (0.0 if self.penalty == 0 else -math.inf), 1.0


JSONTable = typing.NewType("JSONTable", str)
"""A TOML table of keyword arguments, held as its canonical JSON text: a configuration stays hashable and is
stored exactly as it reads."""
ENTRY_PATTERN = re.compile(r"[A-Za-z_][\w.]*:[A-Za-z_][\w.]*")


class ProbedSpaces:
    """An environment whose spaces are read from one instance of its game (`spaces`): its agents, their largest
    flattened observation (smaller ones are padded with zeros) and their actions; nothing is known of its returns."""

    @property
    def spaces(self) -> Any:
        raise NotImplementedError

    @property
    def agents(self) -> int:
        return self.spaces.agents

    @property
    def obs_dim(self) -> int:
        return self.spaces.obs_dim

    @property
    def num_actions(self) -> int:
        return self.spaces.num_actions

    @property
    def return_bounds(self) -> tuple[float, float]:
        return -math.inf, math.inf


@dataclass(frozen=True)
class PettingZooEnvConfig(ProbedSpaces):
    """Any PettingZoo `ParallelEnv` (docs/environments.md): `entry` names the callable that makes one, `kwargs`
    its arguments. Its spaces are read from one instance (`ppdac_core/config/pettingzoo.py`)."""

    entry: str = field(metadata=check(ENTRY_PATTERN.fullmatch, "module.path:callable, e.g. mpe2.simple_spread_v3:parallel_env"))
    """The import path of the game's constructor."""
    kwargs: JSONTable = field(default=JSONTable("{}"))
    """Its keyword arguments, a table."""
    rewards: Literal["individual", "team"] = "individual"
    """`individual`: each agent's own reward (what PPDAC needs); `team`: one reward shared by all, for IAC and SEAC."""
    episode_length: int = field(default=0, metadata=check(non_negative, "an integer >= 0 (0: the game's own limit)"))
    """Steps after which ppdac cuts an episode as a truncation, if the game's own limit is longer or absent."""
    time_limit: TimeLimit = "truncation"
    """As for the native envs: how a time limit's end is reported to the critics."""
    version: str = ""
    """The game's package and version (`package==1.2.3`), filled in from what is installed when it is not given:
    a run is stored with it, so runs under another version never merge and never resume here."""

    kind: typing.ClassVar[str] = "pettingzoo"

    def __post_init__(self) -> None:
        if not self.version:
            from ppdac_core.config.pettingzoo import installed

            object.__setattr__(self, "version", installed(self.entry, self.kwargs))

    @property
    def spaces(self) -> Any:
        from ppdac_core.config.pettingzoo import probe

        return probe(self.entry, self.kwargs)


SCENARIO_PATTERN = re.compile(r"[a-z][a-z0-9_]{0,63}")


@dataclass(frozen=True)
class VmasEnvConfig(ProbedSpaces):
    """A scenario of VMAS, the vectorized multi-agent simulator (docs/environments.md), with discrete actions:
    every copy of a run is one batch of worlds stepped in torch. Its spaces are read from one world
    (`ppdac_core/config/vmas.py`)."""

    scenario: str = field(default="navigation", metadata=check(SCENARIO_PATTERN.fullmatch, "a VMAS scenario name, e.g. navigation"))
    """The scenario's name, as `vmas.make_env` takes it."""
    kwargs: JSONTable = field(default=JSONTable("{}"))
    """The scenario's own keyword arguments (e.g. n_agents, shared_rew), a table."""
    episode_length: int = field(default=100, metadata=check(positive, "an integer >= 1"))
    """Steps after which ppdac cuts an episode as a truncation (most scenarios never end by themselves)."""
    time_limit: TimeLimit = "truncation"
    """As for the native envs: how a time limit's end is reported to the critics."""
    version: str = ""
    """`vmas==1.2.3`, filled in from what is installed when it is not given: runs under another version never
    merge and never resume here."""

    kind: typing.ClassVar[str] = "vmas"

    def __post_init__(self) -> None:
        if not self.version:
            from ppdac_core.config.vmas import installed

            object.__setattr__(self, "version", installed())

    @property
    def spaces(self) -> Any:
        from ppdac_core.config.vmas import probe

        return probe(self.scenario, self.kwargs)


EnvConfig = CoinEnvConfig | LBFEnvConfig | PettingZooEnvConfig | VmasEnvConfig
ENV_KINDS: dict[str, type] = {
    "coin": CoinEnvConfig, "lbf": LBFEnvConfig, "pettingzoo": PettingZooEnvConfig, "vmas": VmasEnvConfig,
}


@dataclass(frozen=True)
class EnvPreset:
    """A named environment with its paper budget, evaluation interval and tuned values."""

    name: str
    env: EnvConfig
    budget: int
    """Default training steps (the paper's budget)."""
    eval_every: int
    """Default steps between evaluations."""
    train: Mapping[str, Any]
    """Training values this preset changes (e.g. lr 1e-4 on coin2)."""


@dataclass(frozen=True)
class TrainConfig:
    """Hyperparameters shared by every algorithm (docs/algorithms.md, Table 1)."""

    num_envs: int = field(default=4, metadata=check(positive, "an integer >= 1"))
    """Parallel environment copies collecting experience."""
    n_steps: int = field(default=25, metadata=check(positive, "an integer >= 1"))
    """Steps per copy per update; also the n of the n-step return."""
    gamma: float = field(default=0.99, metadata=check(unit_interval, "a number in [0, 1]"))
    """Discount factor."""
    lr: float = field(default=3e-4, metadata=check(positive, "a number > 0"))
    """Adam learning rate of every network."""
    adam_eps: float = field(default=1e-4, metadata=check(positive, "a number > 0"))
    """Adam epsilon."""
    max_grad_norm: float = field(default=0.5, metadata=check(positive, "a number > 0"))
    """Gradient-norm clip, applied per network and per agent."""
    value_coef: float = field(default=0.5, metadata=check(non_negative, "a number >= 0"))
    """Weight of the critic loss on local rewards (PPDAC's local critic too)."""
    entropy_coef: float = field(default=0.01, metadata=check(non_negative, "a number >= 0"))
    """Weight of the entropy bonus."""
    hidden: tuple[int, ...] = field(
        default=(64, 64), metadata=check(lambda h: len(h) > 0 and min(h) > 0, "a list of sizes >= 1")
    )
    """Hidden layer sizes of every MLP."""
    warmup_steps: int = field(default=1000, metadata=check(non_negative, "an integer >= 0"))
    """Environment steps collected before the first update."""
    steps: int = field(default=10_000_000, metadata=check(positive, "an integer >= 1"))
    """Total environment steps (all copies together)."""
    eval_every: int = field(default=10_000, metadata=check(positive, "an integer >= 1"))
    """Environment steps between evaluations."""
    eval_episodes: int = field(default=100, metadata=check(positive, "an integer >= 1"))
    """Episodes per evaluation, run in parallel copies."""
    seed: int = field(default=0, metadata=check(non_negative, "an integer >= 0"))
    """Seed of every random number generator of the run."""
    value_targets: ValueTargets = "matched"
    """`matched`: each value V(o_t) regresses on its own target Y_t, and A_t = Y_t - V(o_t);
    `broadcast`: every value meets every target of the batch, as the authors' (batch, 1) values
    minus (batch,) targets did, so the critic learns the batch's mean and A_t = Y_t - mean(Y)."""

    @property
    def batch_steps(self) -> int:
        """Environment steps per update."""
        return self.num_envs * self.n_steps


class AlgoSettings:
    """What every algorithm's own settings offer the configuration: a plot title and a check of a whole run.

    An algorithm's settings live beside its learner (`ppdac_core/algos/NAME_settings.py`). They are
    configuration, free of torch, so the commands that only read never import it.
    """

    title: typing.ClassVar[str]

    def check_run(self, train: TrainConfig, env_name: str, env: EnvConfig, where: str) -> None:
        """Refuse, with a ConfigError naming `where`, a run these settings could never train as they claim."""
