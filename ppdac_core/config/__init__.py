"""Typed, validated, frozen configuration loaded from experiments.toml.

Every value a run uses is resolved here once, so a run's full configuration can
be stored as JSON and re-created exactly. Validation happens at load time and
raises `ConfigError` with one line naming the file, the key and what is allowed.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import tomllib
import types
import typing
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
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


EnvConfig = CoinEnvConfig | LBFEnvConfig
ENV_KINDS: dict[str, type] = {"coin": CoinEnvConfig, "lbf": LBFEnvConfig}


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


@dataclass(frozen=True)
class IACConfig:
    """IAC has nothing beyond the shared hyperparameters."""

    title: typing.ClassVar[str] = "IAC"


@dataclass(frozen=True)
class SEACConfig:
    """SEAC's shared-experience weight (docs/algorithms.md)."""

    title: typing.ClassVar[str] = "SEAC"

    shared_coef: float = field(default=1.0, metadata=check(non_negative, "a number >= 0"))
    """Weight of the losses on the other agents' experience."""
    importance: Literal["ratio", "target"] = "ratio"
    """Weight of agent k's sample in agent i's losses: `ratio` π_i(a|o) / π_k(a|o) (SEAC's), or `target`
    π_i(a|o) alone (the authors' code never stored π_k's probability, so its denominator was 1)."""
    shared_bootstrap: Literal["learner", "owner"] = "learner"
    """Whose critic bootstraps agent k's n-step targets in agent i's losses: the learner i's, or the
    owner k's (the authors' code computed them in k's buffer with k's values)."""


@dataclass(frozen=True)
class PPDACConfig:
    """PPDAC's own hyperparameters (docs/algorithms.md)."""

    title: typing.ClassVar[str] = "PPDAC"

    lam: float = field(default=0.5, metadata=check(non_negative, "a number >= 0"))
    """Cooperation factor λ weighting the cooperation advantage."""
    zeta: float = field(default=0.0, metadata=check(zeta_value, f"0, or a number from {SMALLEST_ZETA:g} to 1"))
    """Randomized-response probability ζ."""
    rho: float = field(default=0.25, metadata=check(non_negative, "a number >= 0"))
    """Similarity threshold ρ below which two trajectories tie."""
    trajectory_length: int = field(default=10, metadata=check(positive, "an integer >= 1"))
    """Consecutive steps m of one env copy per trajectory."""
    server_capacity: int = field(default=10_000, metadata=check(positive, "an integer >= 1"))
    """Most recent environment steps whose ids the trajectory server keeps."""
    pairs_per_update: int = field(default=32, metadata=check(positive, "an integer >= 1"))
    """Disjoint trajectory pairs ranked per update."""
    ensemble_size: int = field(default=3, metadata=check(positive, "an integer >= 1"))
    """Reward estimators per agent."""
    coop_critic_coef: float = field(default=0.25, metadata=check(non_negative, "a number >= 0"))
    """Weight of the cooperation critic loss."""
    delta: float = field(default=1e-6, metadata=check(lambda d: 0 < d < 1, "a number in (0, 1)"))
    """δ of the tight ε(δ) the run records for its most-ranked trajectory (privacy accounting only)."""
    max_epsilon: float = field(default=0.0, metadata=check(non_negative, "a number >= 0 (0: no budget)"))
    """Privacy budget per trajectory: ε(δ) a trajectory may spend before the server retires it; 0: none."""
    accountant: Literal["pld", "rdp", "basic"] = "pld"
    """How the budget is charged: the tight PLD accountant, Rényi DP, or basic composition k·ε."""
    estimate_rewards: Literal["at_update", "at_collection"] = "at_update"
    """When r̂ of a rollout's steps is computed: after the update's estimator step, or with the
    estimators the steps were collected under (the authors stored r̂ with each sample)."""
    pairing: Literal["trajectories", "rows"] = "trajectories"
    """`trajectories`: distinct trajectories of any copies are paired; `rows`: the server keeps rows
    of m ids shared by every copy and pairs pairs_per_update / num_envs rows against as many, each
    row over every copy, so a pair is one copy in two windows, and the row being overwritten can be
    drawn (the authors' server)."""


AlgoConfig = IACConfig | SEACConfig | PPDACConfig
ALGO_CONFIGS: dict[str, type] = {"iac": IACConfig, "seac": SEACConfig, "ppdac": PPDACConfig}
"""Every algorithm's name, its own values and the name plots give it: the one list of algorithms
(`ppdac_core.algos.ALGORITHMS` holds a learner under each name; `ppdac_core.algos.register` adds one)."""


ADDED_LATER: Mapping[str, Mapping[str, Any]] = types.MappingProxyType({
    "env": {"time_limit": "truncation", "rules": "2.0.0"},
    "train": {"value_targets": "matched"},
    "params": {"importance": "ratio", "shared_bootstrap": "learner", "estimate_rewards": "at_update",
               "pairing": "trajectories"},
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
        _check_stored(data, where)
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
            env=build(env_cls, _env_table(env), where),
            train=build(TrainConfig, train, where),
            params=build(ALGO_CONFIGS[data["algo"]], params, where),
            settings=_convert(data.get("settings", PAPER), str, "settings", where),
        )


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


STORED_KEYS = ("algo", "env_name", "env_kind", "env", "train", "params")
"""The keys of a stored run configuration (`RunConfig.to_json`)."""


def _check_stored(data: Any, where: str) -> None:
    """The outline of a configuration read back from a database, checked before it is used: its keys, names that
    must be known, and an environment name that will be a file name (TensorBoard logs, figures)."""
    if not isinstance(data, dict) or not set(STORED_KEYS) <= set(data):
        raise ConfigError(f"{where}: not a run configuration; allowed: a JSON object with {', '.join(STORED_KEYS)}")
    for key, known in (("algo", ALGO_CONFIGS), ("env_kind", ENV_KINDS)):
        if not isinstance(data[key], str) or data[key] not in known:
            raise ConfigError(f"{where}: {key} = {_short(data[key])}; allowed: {', '.join(known)}")
    if not isinstance(data["env_name"], str) or not NAME_PATTERN.fullmatch(data["env_name"]):
        raise ConfigError(f"{where}: env_name = {_short(data['env_name'])}; allowed: a preset name (a file name)")
    for key in ("env", "train", "params"):
        _table(data[key], key, where)


def _env_table(table: Mapping[str, Any]) -> dict[str, Any]:
    """Stored env dicts name lever distributions `own`; TOML names them `self`."""
    out = dict(table)
    if "levers" in out:
        out["levers"] = [{"self": lv["own"], "other": lv["other"]} for lv in out["levers"]]
    return out


def _convert(value: Any, annotation: Any, key: str, where: str) -> Any:
    """Coerce a TOML value to the field's type, or raise a one-line ConfigError."""
    origin = typing.get_origin(annotation)
    if annotation is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: {key} = {value!r}; allowed: true or false")
    if annotation is int:
        number = value
        if isinstance(value, float) and value.is_integer():
            number = int(value)
        if isinstance(number, int) and not isinstance(number, bool):
            if INT64[0] <= number <= INT64[1]:
                return number
            raise ConfigError(f"{where}: {key} = {_short(value)}; allowed: an integer from -2**63 to 2**63 - 1")
        raise ConfigError(f"{where}: {key} = {_short(value)}; allowed: an integer")
    if annotation is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            try:
                number = float(value)
            except OverflowError:
                number = math.inf
            if math.isfinite(number):
                return number
        raise ConfigError(f"{where}: {key} = {_short(value)}; allowed: a finite number")
    if annotation is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: {key} = {value!r}; allowed: a string")
    if origin is Literal:
        choices = typing.get_args(annotation)
        if isinstance(value, str) and value in choices:
            return value
        raise ConfigError(f"{where}: {key} = {_short(value)}; allowed: {' or '.join(json.dumps(c) for c in choices)}")
    if origin is tuple:
        (item_type, _ellipsis) = typing.get_args(annotation)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: {key} = {value!r}; allowed: a list")
        if item_type is Lever:
            return tuple(_lever(item, f"{key}[{i}]", where) for i, item in enumerate(value))
        return tuple(_convert(item, item_type, key, where) for item in value)
    raise TypeError(f"unsupported config annotation {annotation!r}")


def _short(value: Any) -> str:
    """repr of a value, cut short (TOML integers may have hundreds of digits)."""
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _table(value: Any, key: str, where: str) -> dict[str, Any]:
    """`value` if it is a TOML table, else a one-line ConfigError."""
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: {key} = {_short(value)}; allowed: a table")
    return value


def _distribution(value: Any, key: str, where: str) -> tuple[float, ...]:
    probs = _convert(value, tuple[float, ...], key, where)
    if len(probs) != len(EFFECTS) or min(probs) < 0 or abs(sum(probs) - 1.0) > 1e-6:
        raise ConfigError(
            f"{where}: {key} = {list(value)!r}; allowed: 4 probabilities >= 0 of "
            f"[{', '.join(EFFECTS)}] summing to 1"
        )
    return probs


def _lever(value: Any, key: str, where: str) -> Lever:
    if not isinstance(value, Mapping) or set(value) != {"self", "other"}:
        raise ConfigError(f"{where}: {key} = {value!r}; allowed: a table with keys self and other")
    return Lever(
        own=_distribution(value["self"], f"{key}.self", where),
        other=_distribution(value["other"], f"{key}.other", where),
    )


def build(cls: type, table: Mapping[str, Any], where: str, prefix: str = "") -> Any:
    """Construct dataclass `cls` from a TOML table, checking keys, types and bounds."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key {prefix}{unknown[0]}; allowed: {', '.join(sorted(fields))}"
        )
    values: dict[str, Any] = {}
    for name, spec in fields.items():
        if name not in table:
            if spec.default is dataclasses.MISSING and spec.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{where}: missing key {prefix}{name}")
            continue
        value = _convert(table[name], hints[name], prefix + name, where)
        if "check" in spec.metadata and not spec.metadata["check"](value):
            raise ConfigError(
                f"{where}: {prefix}{name} = {_short(table[name])}; allowed: {spec.metadata['allowed']}"
            )
        values[name] = value
    try:
        return cls(**values)
    except ConfigError as err:
        raise ConfigError(f"{where}: {prefix}{err}") from None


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
        env_table = _env_table(dataclasses.asdict(preset.env))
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
        if algo == "ppdac" and config.env.agents < 2:
            raise ConfigError(
                f"{where}: ppdac on {env} with {config.env.agents} agent; allowed: an environment with >= 2 agents "
                "(each agent ranks the others' trajectories)"
            )
        if algo == "ppdac":
            _check_protocol_can_run(config, where)
        return config


def _answers_within_budget(p: PPDACConfig) -> float:
    """How many rankings a trajectory may receive under the run's budget (the accountant is imported only then)."""
    if p.max_epsilon == 0:
        return math.inf
    from ppdac_core.maths.accounting import most_answers_within

    return most_answers_within(p.zeta, p.max_epsilon, p.delta, p.accountant)


def _check_protocol_can_run(config: RunConfig, where: str) -> None:
    """Refuse a PPDAC run whose trajectory server could never draw its pairs: it would train as IAC, silently.

    The server cuts each copy's last max(server_capacity // num_envs, m) steps
    into trajectories of m steps and draws 2 * pairs_per_update distinct ones;
    the run must also collect that many before its budget ends.
    """
    train, p = config.train, config.params
    assert isinstance(p, PPDACConfig)
    copies, m, needed = train.num_envs, p.trajectory_length, 2 * p.pairs_per_update
    if p.pairing == "rows" and p.pairs_per_update % copies:
        raise ConfigError(
            f"{where}: pairing = \"rows\" asks each pair of rows of all {copies} copies, so pairs_per_update = "
            f"{p.pairs_per_update} cannot be met; allowed: a multiple of num_envs = {copies}"
        )
    if p.pairing == "rows" and p.max_epsilon > 0:
        raise ConfigError(
            f"{where}: pairing = \"rows\" with max_epsilon = {p.max_epsilon:g}: the rows server keeps no budget; "
            "allowed: max_epsilon = 0, or pairing = \"trajectories\""
        )
    if p.max_epsilon > 0 and _answers_within_budget(p) < 1:
        from ppdac_core.maths.accounting import spent

        allowed = "zeta > 0, or max_epsilon = 0 (no budget)" if p.zeta == 0 else (
            f"max_epsilon >= {spent(p.accountant, p.zeta, 1, p.delta):.4g}, the ε of one answer at zeta = {p.zeta:g} "
            f"({p.accountant} accountant)"
        )
        raise ConfigError(f"{where}: ppdac would never rank: max_epsilon = {p.max_epsilon:g} allows no answer; "
                          f"allowed: {allowed}")
    window = max(p.server_capacity // copies, m)
    held = window // m * copies
    if held < needed:
        raise ConfigError(
            f"{where}: ppdac would never rank: with trajectory_length = {m}, server_capacity = {p.server_capacity} "
            f"and num_envs = {copies} the server holds {held} trajectories, and pairs_per_update = "
            f"{p.pairs_per_update} needs {needed}; allowed: server_capacity >= "
            f"{copies * m * math.ceil(needed / copies)}, or pairs_per_update <= {held // 2}"
        )
    last_update = math.ceil(train.steps / train.batch_steps) * train.batch_steps
    if last_update < train.warmup_steps:
        raise ConfigError(
            f"{where}: ppdac would never rank: steps = {train.steps} ends before the first update at warmup_steps = "
            f"{train.warmup_steps}; allowed: steps >= warmup_steps"
        )
    per_copy = last_update // copies
    collected = per_copy // m * copies
    if collected < needed:
        raise ConfigError(
            f"{where}: ppdac would never rank: steps = {train.steps} gives each of {copies} copies {per_copy} steps, "
            f"{collected} trajectories of {m}, and pairs_per_update = {p.pairs_per_update} needs {needed}; "
            f"allowed: steps >= {m * math.ceil(needed / copies) * copies}"
        )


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
    return Path(__file__).resolve().parents[1] / "experiments.toml"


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
    tables = {key: _table(data.get(key, {}), key, where) for key in allowed_top}
    train = build(TrainConfig, tables["train"], where, "train.")
    for name in tables["algos"]:
        if name not in ALGO_CONFIGS:
            raise ConfigError(f"{where}: unknown algorithm [algos.{name}]; allowed: {', '.join(ALGO_CONFIGS)}")
    algos = {
        name: build(cls, _table(tables["algos"].get(name, {}), f"algos.{name}", where), where, f"algos.{name}.")
        for name, cls in ALGO_CONFIGS.items()
    }
    envs = {
        name: _preset(name, _table(table, f"envs.{name}", where), train, where)
        for name, table in tables["envs"].items()
    }
    if not envs:
        raise ConfigError(f"{where}: no [envs.*] presets; at least one is needed")
    sweeps = {
        name: _sweep(name, _table(table, f"sweeps.{name}", where), envs, where)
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
        raise ConfigError(f"{where}: [settings.{_short(name)}]: bad name; allowed: a name other than {PAPER!r} "
                          "(Table 1's values, which need no rules), of letters, digits, '_', '.' or '-'")
    if not isinstance(rules, list):
        raise ConfigError(f"{where}: settings.{name} = {_short(rules)}; allowed: an array of tables [[settings.{name}]]")
    kinds = {preset.env.kind for preset in experiments.envs.values()}
    out = []
    for i, table in enumerate(rules):
        at = f"settings.{name}[{i}]"
        table = dict(_table(table, at, where))
        unknown = sorted(set(table) - {"algos", "envs", "set", "source"})
        if unknown:
            raise ConfigError(f"{where}: unknown key {at}.{unknown[0]}; allowed: algos, envs, set, source")
        algos = _convert(table.get("algos", []), tuple[str, ...], f"{at}.algos", where)
        envs = _convert(table.get("envs", []), tuple[str, ...], f"{at}.envs", where)
        for algo in algos:
            if algo not in ALGO_CONFIGS:
                raise ConfigError(f"{where}: {at}.algos: {algo!r}; allowed: {', '.join(ALGO_CONFIGS)}")
        for env in envs:
            if env not in experiments.envs and env not in kinds:
                raise ConfigError(f"{where}: {at}.envs: {env!r}; allowed: a preset ({', '.join(experiments.envs)}) "
                                  f"or a kind ({', '.join(sorted(kinds))})")
        values = _flat_keys(_table(table.get("set", {}), f"{at}.set", where))
        rule = SettingRule(values=types.MappingProxyType(values), algos=algos, envs=envs,
                           source=_convert(table.get("source", ""), str, f"{at}.source", where))
        train = dataclasses.asdict(experiments.train)
        for algo in algos or tuple(ALGO_CONFIGS):
            params = dataclasses.asdict(experiments.algos[algo])
            for preset in experiments.envs.values():
                if rule.applies(algo, preset):
                    env_table = _env_table(dataclasses.asdict(preset.env))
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
            f"{where}: [envs.{_short(name)}]: bad preset name; allowed: up to 64 letters, digits, '_', '.' or '-', "
            "starting with a letter or digit"
        )
    table = dict(table)
    kind = table.pop("kind", None)
    if not isinstance(kind, str) or kind not in ENV_KINDS:
        raise ConfigError(f"{where}: {prefix}kind = {_short(kind)}; allowed: {', '.join(ENV_KINDS)}")
    counts = {}
    for name, default in (("budget", train.steps), ("eval_every", train.eval_every)):
        counts[name] = _convert(table.pop(name, default), int, prefix + name, where)
        if counts[name] <= 0:
            raise ConfigError(f"{where}: {prefix}{name} = {counts[name]}; allowed: an integer >= 1")
    budget, eval_every = counts["budget"], counts["eval_every"]
    overrides = _table(table.pop("train", {}), prefix + "train", where)
    build(TrainConfig, dataclasses.asdict(train) | overrides, where, prefix + "train.")
    env = build(ENV_KINDS[kind], table, where, prefix)
    return EnvPreset(name=name, env=env, budget=budget, eval_every=eval_every, train=overrides)
