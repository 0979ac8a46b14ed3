"""Property-based tests (hypothesis) of config loading and --set overrides.

Random experiments.toml texts and random `--set key=value` assignments either
load into exactly the configuration they describe, or raise `ConfigError` whose
message is one line, names the file (for files) and names an offending key; never
any other exception. An oracle written here from docs/environments.md and the documented bounds
of every field (not from the loader's code) decides which of the two must happen,
and which keys are at fault.

The inputs that once broke the loader (non-tables where tables belong, unhashable
kinds, integers beyond the float range, newlines in key names, distributions that
sum to 1 only within rounding) are generated too, and pinned by tests at the end.
"""


from __future__ import annotations

import dataclasses
import json
import math
import re
import tempfile
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, note, settings
from hypothesis import strategies as st

from envs.coin import CoinGatheringVecEnv
from ppdac_core.maths import rng
from ppdac_core.config import (
    CoinEnvConfig,
    ConfigError,
    Experiments,
    Lever,
    load_experiments,
    parse_assignment,
)
from tests.conftest import MINIMAL_TOML

SETTINGS = dict(deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
RIGHT = 0
"""The coin env's move-right action."""


# =========================================================================== oracle

INT, FLOAT, INTLIST, CHOICE = "int", "float", "intlist", "choice"


class _Bad:
    def __repr__(self) -> str:
        return "BAD"


BAD: Any = _Bad()
"""The oracle's verdict for a value the loader must reject."""


@dataclass(frozen=True)
class Spec:
    """One config field: its kind, the documented bound, and a strategy of valid values."""

    kind: str
    ok: Callable[[Any], bool]
    valid: st.SearchStrategy


def int_at_least(lo: int, hi: int) -> Spec:
    """An integer >= lo; valid draws lo..hi, sometimes written as an integral float."""
    ints = st.integers(lo, hi)
    return Spec(INT, lambda v: v >= lo, st.one_of(ints, ints.map(float)))


def number(ok: Callable[[float], bool], lo: float, hi: float) -> Spec:
    """A number; valid draws lo..hi, integers too where the range holds some."""
    floats = st.floats(lo, hi)
    if math.ceil(lo) > math.floor(hi):
        return Spec(FLOAT, ok, floats)
    return Spec(FLOAT, ok, st.one_of(floats, st.integers(math.ceil(lo), math.floor(hi))))


POSITIVE = lambda v: v > 0  # noqa: E731
NON_NEGATIVE = lambda v: v >= 0  # noqa: E731
UNIT = lambda v: 0 <= v <= 1  # noqa: E731
NOISE = lambda v: v == 0 or 1e-300 <= v <= 1  # noqa: E731  (below 1e-300 the privacy accountants fail; docs/privacy.md)

TRAIN_FIELDS: dict[str, Spec] = {
    "num_envs": int_at_least(1, 16),
    "n_steps": int_at_least(1, 50),
    "gamma": number(UNIT, 0, 1),
    "lr": number(POSITIVE, 1e-6, 1),
    "adam_eps": number(POSITIVE, 1e-8, 1e-2),
    "max_grad_norm": number(POSITIVE, 1e-3, 10),
    "value_coef": number(NON_NEGATIVE, 0, 2),
    "entropy_coef": number(NON_NEGATIVE, 0, 1),
    "hidden": Spec(
        INTLIST, lambda v: len(v) >= 1 and min(v) >= 1, st.lists(st.integers(1, 128), min_size=1, max_size=3)
    ),
    "warmup_steps": int_at_least(0, 5000),
    "steps": int_at_least(1, 10**8),
    "eval_every": int_at_least(1, 10**5),
    "eval_episodes": int_at_least(1, 200),
    "seed": int_at_least(0, 2**31),
}
TRAIN_DEFAULT_STEPS, TRAIN_DEFAULT_EVAL_EVERY = 10_000_000, 10_000

ALGO_FIELDS: dict[str, dict[str, Spec]] = {
    "iac": {},
    "seac": {"shared_coef": number(NON_NEGATIVE, 0, 3)},
    "ppdac": {
        "lam": number(NON_NEGATIVE, 0, 3),
        "zeta": number(NOISE, 0, 1),
        "rho": number(NON_NEGATIVE, 0, 3),
        "trajectory_length": int_at_least(1, 50),
        "server_capacity": int_at_least(1, 10**5),
        "pairs_per_update": int_at_least(1, 64),
        "ensemble_size": int_at_least(1, 5),
        "coop_critic_coef": number(NON_NEGATIVE, 0, 2),
    },
}

COIN_FIELDS: dict[str, Spec] = {
    "agents": Spec(INT, lambda v: v >= 1, st.integers(1, 4)),
    "width": Spec(INT, lambda v: v >= 1, st.integers(1, 6)),
    "height": Spec(INT, lambda v: v >= 3, st.integers(3, 12)),
    "episode_length": int_at_least(1, 200),
    "bombs": Spec(CHOICE, lambda v: v in ("block", "penalty"), st.sampled_from(["block", "penalty"])),
}
COIN_DEFAULTS = {"episode_length": 100, "bombs": "penalty"}
"""The coin keys a preset may leave out, and what they then are."""
LBF_FIELDS = {"size", "players", "foods", "coop", "episode_length", "sight", "penalty", "backend"}
PRESET_KEYS = {"kind", "budget", "eval_every", "train", "levers"} | set(COIN_FIELDS)
BUDGET = int_at_least(1, 10**8)

MAX_INT64 = 2**63 - 1


def as_int(raw: Any) -> Any:
    """An integer a database column can hold (int64), from an int or a whole float; else BAD."""
    value = BAD
    if type(raw) is int:
        value = raw
    elif type(raw) is float and math.isfinite(raw) and raw == math.floor(raw):
        value = int(raw)
    return value if value is BAD or -MAX_INT64 - 1 <= value <= MAX_INT64 else BAD


def as_float(raw: Any) -> Any:
    if type(raw) in (int, float):
        try:
            value = float(raw)
        except OverflowError:
            return BAD
        return value if math.isfinite(value) else BAD
    return BAD


def expect_value(spec: Spec, raw: Any) -> Any:
    """The value the loader must produce from `raw`, or BAD."""
    if spec.kind == CHOICE:
        return raw if type(raw) is str and spec.ok(raw) else BAD
    if spec.kind == INTLIST:
        if type(raw) is not list:
            return BAD
        value: Any = tuple(as_int(x) for x in raw)
        if any(x is BAD for x in value):
            return BAD
    else:
        value = (as_int if spec.kind == INT else as_float)(raw)
        if value is BAD:
            return BAD
    return value if spec.ok(value) else BAD


def expect_distribution(raw: Any) -> Any:
    """docs/environments.md: 4 probabilities >= 0 of [coin, bomb, star, nothing] summing to 1."""
    if type(raw) is not list:
        return BAD
    probs = tuple(as_float(p) for p in raw)
    if len(probs) != 4 or any(p is BAD for p in probs) or min(probs) < 0 or abs(math.fsum(probs) - 1) > 1e-6:
        return BAD
    return probs


def expect_levers(raw: Any, key: str) -> tuple[Any, list[str]]:
    """(tuple of Lever, []) or (BAD, patterns of the offending keys)."""
    if type(raw) is not list:
        return BAD, [key_pattern(key)]
    levers, problems = [], []
    for i, lever in enumerate(raw):
        at = f"{key}[{i}]"
        if type(lever) is not dict or set(lever) != {"self", "other"}:
            problems.append(key_pattern(at))
            continue
        own, other = expect_distribution(lever["self"]), expect_distribution(lever["other"])
        if own is BAD:
            problems.append(key_pattern(at + ".self"))
        if other is BAD:
            problems.append(key_pattern(at + ".other"))
        levers.append(Lever(own=own, other=other))
    return (BAD, problems) if problems else (tuple(levers), [])


def key_pattern(key: str) -> str:
    """A regex matching `key` as a whole dotted name (not part of a longer one)."""
    return r"(?<![\w.\-])" + re.escape(key) + r"(?![\w\[.])"


def assert_one_line_error(err: ConfigError, where: str | None, patterns: list[str]) -> None:
    message = str(err)
    assert type(err) is ConfigError
    assert len(message.splitlines()) == 1, f"not one line: {message!r}"
    if where is not None:
        assert where in message, f"{message!r} does not name the file {where}"
    head = message.split("; allowed")[0]
    if where is not None:
        head = head.replace(where, "")
    assert any(re.search(p, head) for p in patterns), f"{message!r} names none of the bad keys {patterns}"


def assert_same(actual: Any, expected: Any, what: str) -> None:
    """Equal, and of the same type (an int field gives an int, a float field a float)."""
    if isinstance(expected, Lever):
        assert isinstance(actual, Lever), what
        assert_same(actual.own, expected.own, what + ".self")
        assert_same(actual.other, expected.other, what + ".other")
        return
    assert type(actual) is type(expected), f"{what}: {actual!r} is not a {type(expected).__name__}"
    if isinstance(expected, tuple):
        assert len(actual) == len(expected), f"{what}: {actual!r} != {expected!r}"
        for i, (a, e) in enumerate(zip(actual, expected, strict=True)):
            assert_same(a, e, f"{what}[{i}]")
    else:
        assert actual == expected, f"{what}: {actual!r} != {expected!r}"


# =========================================================================== TOML writing


def toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else toml_string(key)


def toml_string(text: str) -> str:
    return json.dumps(text).replace("\x7f", "\\u007f")


def toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{toml_key(k)} = {toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(value)


def render(doc: dict[str, dict]) -> str:
    """Top-level tables; `algos` and `envs` hold one sub-table each."""
    lines: list[str] = []
    for top, body in doc.items():
        tables = body.items() if top in ("algos", "envs") else [(None, body)]
        for name, table in tables:
            lines.append(f"[{top}]" if name is None else f"[{top}.{toml_key(name)}]")
            lines += [f"{toml_key(k)} = {toml_value(v)}" for k, v in table.items()]
            lines.append("")
    return "\n".join(lines)


# =========================================================================== raw value strategies

JUNK_TEXT = st.text(st.sampled_from("XYZ19 .-\n\t'\"\u00e9\\"), max_size=4)
JUNK = st.one_of(
    st.booleans(),
    JUNK_TEXT,
    st.lists(st.integers(-2, 3), max_size=2),
    st.dictionaries(st.sampled_from(["A", "B"]), st.integers(0, 2), max_size=1),
    st.sampled_from([math.nan, math.inf, -math.inf]),
)
"""Wrong types for a number: bools, strings, lists, tables, non-finite floats."""

BIG_INTS = st.integers(-MAX_INT64 - 1, MAX_INT64)
RAW_INT = st.one_of(
    st.booleans(),
    st.integers(-3, 12),
    BIG_INTS,
    st.integers(-3, 12).map(float),
    st.floats(-4, 13, allow_nan=False),
    st.sampled_from([1e20, -0.0, 0.5, 2.5]),
    JUNK,
)
RAW_FLOAT = st.one_of(
    st.booleans(),
    st.floats(-2, 2, allow_nan=False),
    st.integers(-3, 5),
    BIG_INTS,
    st.sampled_from([0.0, -0.0, 1.0, 5e-324, 1e300, -1e-300]),
    JUNK,
)
RAW_INTLIST = st.one_of(
    st.lists(st.one_of(st.integers(-2, 100), st.sampled_from([2.0, 1.5, True, "X", 0])), max_size=3),
    JUNK,
)
RAW_CHOICE = st.one_of(st.sampled_from(["block", "penalty", "Block", "PENALTY", "penalty ", "blocking", ""]), JUNK)
RAW = {INT: RAW_INT, FLOAT: RAW_FLOAT, INTLIST: RAW_INTLIST, CHOICE: RAW_CHOICE}
RAW = {k: st.one_of(v, st.integers(10**308, 10**400)) for k, v in RAW.items()}  # beyond the float range

UNKNOWN_KEY = st.from_regex(r"[a-z][a-z_]{0,7}", fullmatch=True)


class Faults:
    """Where a generated input goes wrong: nowhere, at exactly one site, or anywhere.

    Every place that could hold a mistake is a site; `here(draw, odds)` says whether
    this site gets one. In mode "one" only the `target`-th site does (a target past the
    last site leaves the input valid), so a single wrong value cannot hide behind
    another one that the loader happens to report first.
    """

    def __init__(self, mode: str, target: int = 0) -> None:
        self.mode, self.target, self.sites = mode, target, 0

    @classmethod
    def draw(cls, draw: Callable, sites: int) -> Faults:
        """Modes valid, one, one, dirty; the one mistake at a site 1..`sites` (about the typical count)."""
        mode = draw(st.sampled_from(["valid", "one", "one", "dirty"]))
        return cls(mode, draw(st.integers(1, sites)) if mode == "one" else 0)

    def here(self, draw: Callable, odds: int) -> bool:
        """In mode dirty: a mistake with probability 1/odds."""
        self.sites += 1
        if self.mode == "one":
            return self.sites == self.target
        return self.mode == "dirty" and draw(st.integers(1, odds)) == 1


TYPICAL_MISTAKES = {
    INT: [True, False, "3", [1], {"A": 1}, math.nan, math.inf, 2.5, 1e-300, -1, 0, 1, 2],
    FLOAT: [True, False, "0.1", [0.1], {"A": 1}, math.nan, math.inf, -math.inf, -1e-300, -0.5, 0, 1.0000001, 1.5],
    INTLIST: [[], [0], [-1], [1.5], [True], ["64"], 64, "64", [[64]], {"A": 1}, [64, 0]],
    CHOICE: ["Block", "blocked", "", "none", 1, True, ["block"], {"A": 1}],
}
"""Wrong types and values at the bounds, for the one mistake of mode "one" (valid ones are dropped)."""


def draw_value(draw: Callable, faults: Faults, spec: Spec) -> Any:
    if not faults.here(draw, 4):
        return draw(spec.valid)
    if faults.mode == "one":  # the one mistake: make it a real one
        typical = [v for v in TYPICAL_MISTAKES[spec.kind] if expect_value(spec, v) is BAD]
        return draw(st.one_of(st.sampled_from(typical), RAW[spec.kind].filter(lambda v: expect_value(spec, v) is BAD)))
    return draw(RAW[spec.kind])


def draw_table(
    draw: Callable, faults: Faults, fields: dict[str, Spec], prefix: str, favour: tuple[str, ...] = ()
) -> tuple[dict, dict, list[str]]:
    """Some of `fields` (each of `favour` with even odds) with values, and maybe an unknown key.

    Returns the raw table, the expected converted values and the bad keys' patterns.
    """
    table, expected, problems = {}, {}, []
    names = draw(st.lists(st.sampled_from(sorted(fields)), unique=True, max_size=3)) if fields else []
    names += [name for name in favour if name not in names and draw(st.booleans())]
    for name in names:
        table[name] = draw_value(draw, faults, fields[name])
        value = expect_value(fields[name], table[name])
        if value is BAD:
            problems.append(key_pattern(prefix + name))
        else:
            expected[name] = value
    if faults.here(draw, 5):
        extra = draw(UNKNOWN_KEY.filter(lambda k: k not in fields and k not in LBF_FIELDS))
        table[extra] = draw(st.integers(0, 3))
        problems.append(key_pattern(prefix + extra))
    return table, expected, problems


@st.composite
def distributions(draw: Callable, faults: Faults) -> Any:
    weights = draw(st.lists(st.integers(0, 4), min_size=4, max_size=4))
    weights[draw(st.integers(0, 3))] += 1
    probs: list[Any] = [w / sum(weights) for w in weights]
    probs = [int(p) if p in (0.0, 1.0) and draw(st.booleans()) else p for p in probs]
    if not faults.here(draw, 2):
        return probs
    mistake = draw(st.integers(0, 5))
    if mistake == 0:  # just outside (or, in mode dirty, within) the rounding tolerance
        i = max(range(4), key=lambda j: probs[j])
        eps = [3e-6, -3e-6] + ([5e-7, -5e-7] if faults.mode == "dirty" else [])
        probs[i] = float(probs[i]) + draw(st.sampled_from(eps))
    elif mistake == 1:  # does not sum to 1
        factor = draw(st.sampled_from([0.0, 0.5, 0.9, 1.5, 2.0]))
        probs = [p * factor for p in probs]
    elif mistake == 2:  # wrong length, still summing to 1
        probs = probs + [0] if draw(st.booleans()) else probs[:2] + [probs[2] + probs[3]]
    elif mistake == 3:  # sums to 1 with a negative entry
        probs = draw(st.permutations([1.5, -0.5, 0, 0]))
    elif mistake == 4:  # a wrong-typed entry
        probs[draw(st.integers(0, 3))] = draw(JUNK)
    else:  # not a list at all
        return draw(st.one_of(st.integers(0, 1), JUNK_TEXT, st.just({"coin": 1})))
    return probs


@st.composite
def levers_values(draw: Callable, faults: Faults, height: int) -> Any:
    most = min(max(height // 2, 1), 6)  # heights may be huge integers: keep the lists small
    if faults.here(draw, 4):
        count = draw(st.sampled_from([0, most + 1]) if faults.mode == "one" else st.integers(0, most + 1))
    else:
        count = draw(st.integers(1, most))
    levers = []
    for _ in range(count):
        lever: Any = {"self": draw(distributions(faults)), "other": draw(distributions(faults))}
        if faults.here(draw, 5):
            shape = draw(st.integers(0, 2))
            if shape == 0:
                del lever[draw(st.sampled_from(["self", "other"]))]
            elif shape == 1:
                lever["both"] = [0, 0, 0, 1]
            else:
                lever = draw(st.one_of(st.integers(0, 3), JUNK_TEXT, st.just([[0, 0, 0, 1]])))
        levers.append(lever)
    if faults.here(draw, 15):
        return draw(st.one_of(st.integers(0, 2), JUNK_TEXT, st.just({"self": [0, 0, 0, 1]})))
    return levers


MISSING: Any = object()


@dataclass
class Case:
    """A generated input with the oracle's verdict: `problems` empty means it must load."""

    text: str
    problems: list[str] = field(default_factory=list)
    expected: dict = field(default_factory=dict)
    mode: str = ""


@st.composite
def coin_presets(draw: Callable, faults: Faults, prefix: str) -> tuple:
    """(raw table, expected preset, problem patterns) of one [envs.NAME] table.

    The expected preset leaves out budget and eval_every where the table does (they
    default to [train]'s values, drawn later)."""
    table: dict[str, Any] = {}
    problems: list[str] = []
    bad_kinds = ["lbf", "maze", "Coin", 1, True, 2.5, MISSING, [], {"A": 1}]
    kind = draw(st.sampled_from(bad_kinds)) if faults.here(draw, 8) else "coin"
    if kind is not MISSING:
        table["kind"] = kind
    env: dict[str, Any] = dict(COIN_DEFAULTS)
    for name, spec in COIN_FIELDS.items():
        if name in COIN_DEFAULTS and draw(st.booleans()):
            continue  # optional
        if name not in COIN_DEFAULTS and faults.here(draw, 10):
            problems.append(key_pattern(prefix + name))  # a required key left out
            continue
        table[name] = draw_value(draw, faults, spec)
        env[name] = expect_value(spec, table[name])
        if env[name] is BAD:
            problems.append(key_pattern(prefix + name))
    height = env.get("height", BAD)
    if faults.here(draw, 10):
        env["levers"] = ()  # left out
    else:
        table["levers"] = draw(levers_values(faults, height if height is not BAD else 6))
        env["levers"], lever_problems = expect_levers(table["levers"], prefix + "levers")
        problems += lever_problems
    if env["levers"] is not BAD and height is not BAD and not 1 <= len(env["levers"]) <= height // 2:
        problems.append(key_pattern(prefix + "levers"))
    budgets = {}
    for name in ("budget", "eval_every"):
        if draw(st.booleans()):
            continue
        table[name] = draw_value(draw, faults, BUDGET)
        budgets[name] = as_int(table[name])
        if budgets[name] is BAD:
            problems.append(key_pattern(prefix + name))
        elif budgets[name] <= 0:
            problems.append(key_pattern(prefix + name))
    train: dict[str, Any] = {}
    if draw(st.booleans()):
        if faults.here(draw, 10):  # a preset `train` that is not a table
            table["train"] = draw(st.one_of(st.integers(0, 3), JUNK_TEXT, st.just([1])))
            problems.append(key_pattern(prefix + "train"))
        else:
            table["train"], train, train_problems = draw_table(draw, faults, TRAIN_FIELDS, prefix + "train.")
            problems += train_problems
    if faults.here(draw, 5):
        extra = draw(UNKNOWN_KEY.filter(lambda k: k not in PRESET_KEYS and k not in LBF_FIELDS))
        table[extra] = draw(st.integers(0, 3))
        problems.append(key_pattern(prefix + extra))
    if kind == "lbf":  # an LBF preset without size/players/foods, with coin keys
        problems += [key_pattern(prefix + k) for k in ("size", "players", "foods")]
        problems += [key_pattern(prefix + k) for k in table if k in COIN_FIELDS and k not in LBF_FIELDS]
    elif kind != "coin":
        problems.append(key_pattern(prefix + "kind"))
    preset = {"env": env, "train_raw": table.get("train", {}), "train": train, **budgets}
    return table, preset, problems


@st.composite
def documents(draw: Callable) -> Case:
    """A whole experiments.toml: presets first (the sites that matter most come early,
    where a single mistake lands most often), then [train], [algos.*], stray tables."""
    faults = Faults.draw(draw, sites=32)
    doc: dict[str, dict] = {}
    case = Case(text="", mode=faults.mode)
    count = 0 if faults.here(draw, 8) else draw(st.integers(1, 2))
    preset_names = draw(
        st.lists(st.from_regex(r"[a-z][a-z0-9_]{0,5}", fullmatch=True), min_size=count, max_size=count, unique=True)
    )
    presets = {}
    if count == 0:
        case.problems.append(re.escape("[envs.*]"))
    else:
        doc["envs"] = {}
    for name in preset_names:
        doc["envs"][name], presets[name], problems = draw(coin_presets(faults, f"envs.{name}."))
        case.problems += problems
    train: dict[str, Any] = {}
    if draw(st.booleans()):
        doc["train"], train, problems = draw_table(draw, faults, TRAIN_FIELDS, "train.", ("steps", "eval_every"))
        case.problems += problems
    for preset in presets.values():  # budget and eval_every default to [train]'s steps and eval_every
        preset.setdefault("budget", train.get("steps", TRAIN_DEFAULT_STEPS))
        preset.setdefault("eval_every", train.get("eval_every", TRAIN_DEFAULT_EVAL_EVERY))
    algos: dict[str, dict] = {}
    names = draw(st.lists(st.sampled_from(sorted(ALGO_FIELDS)), unique=True, max_size=2))
    if faults.here(draw, 10):
        names.append(draw(st.sampled_from(["dqn", "IAC", "ppo"])))
        case.problems.append(key_pattern(f"algos.{names[-1]}"))
    if names:
        doc["algos"] = {}
    for name in names:
        fields = ALGO_FIELDS.get(name, {})
        doc["algos"][name], algos[name], problems = draw_table(draw, faults, fields, f"algos.{name}.")
        case.problems += problems
    if faults.here(draw, 10):
        extra = draw(st.sampled_from(["sweep", "env", "Train", "extra", "algo"]))
        doc[extra] = {"x": 1}
        case.problems.append(key_pattern(extra))
    order = draw(st.permutations(list(doc)))
    case.text = render({k: doc[k] for k in order})
    case.expected = {"train": train, "algos": algos, "envs": presets}
    return case


@pytest.fixture(scope="module")
def tmp_dir():
    with tempfile.TemporaryDirectory(prefix="ppdac_props_") as name:
        yield Path(name)


# =========================================================================== property 1a: files

TINY = MINIMAL_TOML
"""A minimal valid file (and the base of the known-bug tests)."""



@settings(max_examples=250, **SETTINGS)
@given(case=documents())
def test_random_experiments_files_load_exactly_or_give_one_line_errors(tmp_dir: Path, case: Case) -> None:
    path = tmp_dir / "experiments.toml"
    path.write_text(case.text)
    note(case.text)
    note(f"oracle's bad keys: {case.problems}")
    try:
        experiments = load_experiments(path)
    except ConfigError as err:
        assert case.problems, f"a valid file was rejected: {err}"
        assert_one_line_error(err, str(path), case.problems)
        event(f"rejected (bad input), mode {case.mode}")
        return
    assert not case.problems, f"accepted although the oracle expected an error naming one of {case.problems}"
    event(f"loaded (valid input), mode {case.mode}")
    expected = case.expected
    for name, value in expected["train"].items():
        assert_same(getattr(experiments.train, name), value, f"train.{name}")
    for algo, values in expected["algos"].items():
        for name, value in values.items():
            assert_same(getattr(experiments.algos[algo], name), value, f"algos.{algo}.{name}")
    assert set(experiments.envs) == set(expected["envs"])
    for name, preset in expected["envs"].items():
        got = experiments.envs[name]
        assert isinstance(got.env, CoinEnvConfig)
        for key, value in preset["env"].items():
            assert_same(getattr(got.env, key), value, f"envs.{name}.{key}")
        assert_same(got.budget, preset["budget"], f"envs.{name}.budget")
        assert_same(got.eval_every, preset["eval_every"], f"envs.{name}.eval_every")
        assert dict(got.train) == preset["train_raw"]
        run = experiments.resolve("iac", name)
        assert run.env == got.env
        resolved_train = expected["train"] | {"steps": preset["budget"], "eval_every": preset["eval_every"]}
        for key, value in (resolved_train | preset["train"]).items():
            assert_same(getattr(run.train, key), value, f"resolved train.{key} of {name}")
        refusal = ppdac_refusal(run.train, experiments.algos["ppdac"], got.env.agents)
        try:
            ppdac = experiments.resolve("ppdac", name)
        except ConfigError as err:
            assert refusal is not None and refusal in str(err), str(err)
            continue
        assert refusal is None, f"ppdac accepted although it {refusal}"
        for key, value in expected["algos"].get("ppdac", {}).items():
            assert_same(getattr(ppdac.params, key), value, f"resolved ppdac.{key}")


@pytest.mark.parametrize("height", range(3, 13))
def test_lever_count_bounds_for_every_height(tmp_dir: Path, height: int) -> None:
    """docs/environments.md: at least one lever, at most height // 2; every count from 0 to one too many."""
    lever = "{ self = [0, 0, 0, 1], other = [1, 0, 0, 0] }"
    for count in range(height // 2 + 2):
        path = tmp_dir / f"levers_{height}_{count}.toml"
        path.write_text(
            f'[envs.e]\nkind = "coin"\nagents = 1\nwidth = 2\nheight = {height}\n'
            f"levers = [{', '.join([lever] * count)}]\n"
        )
        if 1 <= count <= height // 2:
            assert len(load_experiments(path).envs["e"].env.levers) == count
        else:
            with pytest.raises(ConfigError) as err:
                load_experiments(path)
            assert_one_line_error(err.value, str(path), [key_pattern("envs.e.levers")])


@pytest.mark.parametrize("side", ["self", "other"])
@pytest.mark.parametrize(
    ("probs", "valid"),
    [
        ("[0, 0, 0, 1]", True),
        ("[0.25, 0.25, 0.25, 0.25]", True),
        ("[0.1, 0.2, 0.3, 0.4]", True),
        ("[1.0, 0, 0, 0.0]", True),
        ("[0.5, 0.5, 0, 0.0000005]", True),  # within the rounding tolerance
        ("[0.5, 0.5, 0, 0.000003]", False),
        ("[0.5, 0.5, 0, 0.1]", False),
        ("[0, 0, 0, 0]", False),
        ("[1.5, -0.5, 0, 0]", False),
        ("[0.5, 0.5, 0]", False),
        ("[0.5, 0.5, 0, 0, 0]", False),
        ("[]", False),
        ("[true, false, false, false]", False),
        ('["1", 0, 0, 0]', False),
        ("[nan, 0, 0, 1]", False),
        ("[inf, 0, 0, 0]", False),
        ("[[1], 0, 0, 0]", False),
        ("1", False),
        ("{ coin = 1 }", False),
    ],
)
def test_distribution_rules(tmp_dir: Path, side: str, probs: str, valid: bool) -> None:
    """docs/environments.md: each lever distribution is 4 probabilities >= 0 of [coin, bomb, star, nothing] summing to 1."""
    path = tmp_dir / "distribution.toml"
    own, other = (probs, "[1, 0, 0, 0]") if side == "self" else ("[1, 0, 0, 0]", probs)
    lever = f"{{ self = {own}, other = {other} }}"
    path.write_text(TINY.replace("{ self = [0, 0, 0, 1], other = [1, 0, 0, 0] }", lever))
    raw = tomllib.loads(path.read_text())["envs"]["tiny"]["levers"][0][side]
    assert (expect_distribution(raw) is not BAD) == valid, "the oracle disagrees with this table"
    if valid:
        got = load_experiments(path).envs["tiny"].env.levers[0]
        assert_same(got.own if side == "self" else got.other, expect_distribution(raw), side)
    else:
        with pytest.raises(ConfigError) as err:
            load_experiments(path)
        assert_one_line_error(err.value, str(path), [key_pattern(f"envs.tiny.levers[0].{side}")])


@pytest.mark.parametrize(
    ("value", "expected"),
    [('"block"', "block"), ('"penalty"', "penalty"), (None, "penalty"), ('"Block"', BAD), ('"blocking"', BAD),
     ('""', BAD), ("1", BAD), ("true", BAD), ('["block"]', BAD), ("{ rule = 1 }", BAD)],
)
def test_bombs_rule_values(tmp_dir: Path, value: str | None, expected: Any) -> None:
    """bombs is "block" or "penalty" (left out: "penalty"); anything else is a one-line error naming it."""
    path = tmp_dir / "bombs.toml"
    path.write_text(TINY + ("" if value is None else f"bombs = {value}\n"))
    if expected is BAD:
        with pytest.raises(ConfigError) as err:
            load_experiments(path)
        assert_one_line_error(err.value, str(path), [key_pattern("envs.tiny.bombs")])
        assert str(err.value).endswith('allowed: "block" or "penalty"')
    else:
        assert load_experiments(path).envs["tiny"].env.bombs == expected


# =========================================================================== property 1b: --set

BASE = """
[train]
seed = 3

[algos.ppdac]
zeta = 0.1

[envs.tiny]
kind = "coin"
agents = 2
width = 3
height = 7
budget = 1000
eval_every = 100
train = { lr = 1e-4 }
levers = [
    { self = [0, 0, 0, 1], other = [1, 0, 0, 0] },
    { self = [0.5, 0.5, 0, 0], other = [0, 0, 1, 0] },
]
"""
BASE_HEIGHT, BASE_LEVERS = 7, 2
LEVERS_SPEC = Spec("levers", lambda v: True, st.nothing())

NOT_TOML = ["abc", "1 2", "", "[1,", "0x", "1__0", "fast", "--1", "1e", "{", "'open", "64,64", "2024-13-45"]
"""Values that are no TOML literal: parse_assignment keeps them as the (stripped) text."""
TOML_LITERALS = [
    ("1_000", 1000),
    ("0x10", 16),
    ("1e3", 1000.0),
    ("+5", 5),
    ("true", True),
    ('"3"', "3"),
    ("'lit'", "lit"),
    ("[64, 64]", [64, 64]),
    ("[ ]", []),
    ("-inf", -math.inf),
]


def override_catalog(algo: str) -> list[tuple[str, str | None, str, Spec | None]]:
    """(key, section or None for an unknown key, field name, spec) of keys a user may type."""
    out: list[tuple[str, str | None, str, Spec | None]] = []
    for name, spec in TRAIN_FIELDS.items():
        out += [(name, "train", name, spec), (f"train.{name}", "train", name, spec)]
    for name, spec in ALGO_FIELDS[algo].items():
        out += [(name, "algo", name, spec), (f"algo.{name}", "algo", name, spec)]
    for other in ALGO_FIELDS:
        for name in ALGO_FIELDS[other]:
            if name not in ALGO_FIELDS[algo]:
                out += [(name, None, name, None), (f"algo.{name}", None, name, None)]
    for name, spec in COIN_FIELDS.items():
        out.append((f"env.{name}", "env", name, spec))
        out.append((name, None, name, None))  # env keys need the env. prefix
    out.append(("env.levers", "env", "levers", LEVERS_SPEC))
    for key in ["nope", "env.kind", "env.budget", "train.nope", "algo.nope", "x.lr", "train.train.lr",
                "budget", "levers", "env.", "train.", "env.train.lr", "Lr", "env.size"]:
        out.append((key, None, key, None))
    return out


@st.composite
def assignment_sets(draw: Callable) -> tuple[str, list[str], Case]:
    """(algo, --set texts, verdict) for the BASE file."""
    algo = draw(st.sampled_from(sorted(ALGO_FIELDS)))
    catalog = override_catalog(algo)
    faults = Faults.draw(draw, sites=6)
    known = [c for c in catalog if c[1] is not None]
    unknown_keys = [c for c in catalog if c[1] is None]
    texts, values = [], {}
    for _ in range(draw(st.integers(1, 3))):
        key, section, name, spec = draw(st.sampled_from(unknown_keys if faults.here(draw, 4) else known))
        if spec is LEVERS_SPEC:
            raw = draw(levers_values(faults, BASE_HEIGHT))
            literal = toml_value(raw)
        elif spec is not None and not faults.here(draw, 4):
            raw = draw_value(draw, faults, spec)
            literal = toml_value(raw)
        else:  # text that is no TOML, an unusual literal, or any number or junk
            pick = draw(st.integers(0, 2))
            if pick == 0:
                literal = draw(st.sampled_from(NOT_TOML))
                raw = literal
            elif pick == 1:
                literal, raw = draw(st.sampled_from(TOML_LITERALS))
            else:
                raw = draw(RAW_FLOAT)
                literal = toml_value(raw)
        pad = st.sampled_from(["", " ", "  "])
        texts.append(f"{draw(pad)}{key}{draw(pad)}={draw(pad)}{literal}{draw(pad)}")
        values[key] = (section, name, spec, raw)  # a repeated key keeps its place, takes the new value
    case = Case(text="\n".join(texts), mode=faults.mode)
    unknown = [key for key, (section, *_rest) in values.items() if section is None]
    if unknown:  # rejected before any value is looked at
        case.problems = [key_pattern(key) for key in unknown]
        return algo, texts, case
    final: dict[tuple[str, str], tuple[Spec, Any]] = {}
    for section, name, spec, raw in values.values():
        final[section, name] = (spec, raw)
    expected: dict[tuple[str, str], Any] = {}
    for (section, name), (spec, raw) in final.items():
        shown = f"env.{name}" if section == "env" else name
        if spec is LEVERS_SPEC:
            value, problems = expect_levers(raw, "env.levers")
        else:
            value = expect_value(spec, raw)
            problems = [key_pattern(shown)] if value is BAD else []
        case.problems += problems
        if value is not BAD:
            expected[section, name] = value
    height = expected.get(("env", "height"), BASE_HEIGHT if ("env", "height") not in final else BAD)
    levers = expected.get(("env", "levers"), (None,) * BASE_LEVERS if ("env", "levers") not in final else BAD)
    if height is not BAD and levers is not BAD and not 1 <= len(levers) <= height // 2:
        case.problems.append(key_pattern("env.levers"))
    case.expected = expected
    return algo, texts, case


def ppdac_refusal(train: Any, params: Any, agents: int) -> str | None:
    """The oracle's own statement of the rules by which PPDAC refuses settings valid key by key."""
    if agents < 2:
        return ">= 2 agents"
    copies, m, needed = train.num_envs, params.trajectory_length, 2 * params.pairs_per_update
    if max(params.server_capacity // copies, m) // m * copies < needed:
        return "would never rank"
    updates = math.ceil(train.steps / (copies * train.n_steps))
    if updates * copies * train.n_steps < train.warmup_steps:
        return "would never rank"
    if updates * train.n_steps // m * copies < needed:
        return "would never rank"
    return None


def expected_settings(experiments: Experiments, algo: str, expected: dict) -> tuple[Any, Any, int]:
    """The train and algorithm values and agent count that `expected` overrides make of the base."""
    base = experiments.resolve("iac", "tiny")
    part = {section: {n: v for (s, n), v in expected.items() if s == section} for section in ("train", "algo", "env")}
    train = dataclasses.replace(base.train, **part["train"])
    params = dataclasses.replace(experiments.algos[algo], **part["algo"])
    return train, params, part["env"].get("agents", base.env.agents)


@settings(max_examples=300, **SETTINGS)
@given(drawn=assignment_sets())
def test_random_set_overrides_apply_exactly_or_give_one_line_errors(tmp_dir: Path, drawn: tuple) -> None:
    algo, texts, case = drawn
    path = tmp_dir / "base.toml"
    if not path.exists():
        path.write_text(BASE)
    experiments = load_experiments(path)
    note(f"{algo}: {texts}; oracle's bad keys: {case.problems}")
    overrides = dict(parse_assignment(text) for text in texts)
    refusal = None if case.problems or algo != "ppdac" else ppdac_refusal(*expected_settings(experiments, algo, case.expected))
    try:
        run = experiments.resolve(algo, "tiny", overrides)
    except ConfigError as err:
        if refusal is not None:
            assert refusal in str(err) and len(str(err).splitlines()) == 1, str(err)
            event("refused (ppdac could not run)")
            return
        assert case.problems, f"valid overrides were rejected: {err}"
        assert_one_line_error(err, None, case.problems)
        event(f"rejected (bad input), mode {case.mode}")
        return
    assert not case.problems, f"accepted although the oracle expected an error naming one of {case.problems}"
    assert refusal is None, f"accepted although ppdac {refusal}"
    event(f"applied (valid input), mode {case.mode}")
    targets = {"train": run.train, "algo": run.params, "env": run.env}
    for (section, name), value in case.expected.items():
        assert_same(getattr(targets[section], name), value, f"{section}.{name}")


@settings(max_examples=150, **SETTINGS)
@given(
    key=st.one_of(UNKNOWN_KEY, st.sampled_from(["lr", "train.seed", "env.width", "a.b.c"])),
    literal=st.one_of(
        st.sampled_from(NOT_TOML).map(lambda t: (t, t.strip())),
        st.sampled_from(TOML_LITERALS),
        RAW_FLOAT.map(lambda v: (toml_value(v), v)),
    ),
    pads=st.lists(st.sampled_from(["", " ", "\t"]), min_size=4, max_size=4),
)
def test_parse_assignment_reads_a_toml_literal_or_keeps_the_text(key: str, literal: tuple, pads: list) -> None:
    text, value = literal
    key_out, value_out = parse_assignment(f"{pads[0]}{key}{pads[1]}={pads[2]}{text}{pads[3]}")
    assert key_out == key
    if isinstance(value, float) and math.isnan(value):
        assert isinstance(value_out, float) and math.isnan(value_out)
    else:
        assert value_out == value and type(value_out) is type(value)


@pytest.mark.parametrize("text", ["lr", "", "=3", " = 3", "   "])
def test_parse_assignment_without_a_key_is_a_one_line_error(text: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_assignment(text)
    assert len(str(err.value).splitlines()) == 1 and "--set" in str(err.value)


def test_not_toml_values_really_are_not_toml() -> None:
    for text in NOT_TOML:
        with pytest.raises(tomllib.TOMLDecodeError):
            tomllib.loads(f"v = {text}")
    for text, value in TOML_LITERALS:
        assert tomllib.loads(f"v = {text}")["v"] == value


# =========================================================================== inputs that once broke the loader


@pytest.mark.parametrize(
    ("text", "key"),
    [
        (TINY + "train = 5\n", "envs.tiny.train"),
        (TINY + 'train = "lr"\n', "envs.tiny.train"),
        ("train = 5\n" + TINY, "train"),
        ("algos = 5\n" + TINY, "algos"),
        ("algos = { iac = 5 }\n" + TINY, "algos.iac"),
        ("envs = 5\n", "envs"),
        (TINY + "[envs]\nother = 5\n", "envs.other"),
        (TINY + "[sweeps]\nlambda = 5\n", "sweeps.lambda"),
    ],
)
def test_non_table_values_are_config_errors(tmp_dir: Path, text: str, key: str) -> None:
    assert_file_refused(tmp_dir / "bug1.toml", text, key)


def assert_file_refused(path: Path, text: str, key: str) -> None:
    """`text` as an experiments.toml is a one-line ConfigError naming the file and `key`."""
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_experiments(path)
    assert_one_line_error(err.value, str(path), [key_pattern(key)])


@pytest.mark.parametrize("kind", ["[]", '["coin"]', "{ a = 1 }"])
def test_unhashable_kinds_are_config_errors(tmp_dir: Path, kind: str) -> None:
    assert_file_refused(tmp_dir / "bug2.toml", TINY.replace('kind = "coin"', f"kind = {kind}"), "envs.tiny.kind")


HUGE = "1" + "0" * 400


@pytest.mark.parametrize(
    ("text", "key"),
    [
        (TINY + f"[train]\nlr = {HUGE}\n", "train.lr"),
        (TINY.replace("[1, 0, 0, 0]", f"[{HUGE}, 0, 0, 0]"), "envs.tiny.levers[0].other"),
        (TINY + f"[algos.ppdac]\nzeta = {HUGE}\n", "algos.ppdac.zeta"),
    ],
)
def test_integers_beyond_the_float_range_are_config_errors(tmp_dir: Path, text: str, key: str) -> None:
    assert_file_refused(tmp_dir / "bug3.toml", text, key)


def test_integers_beyond_the_float_range_through_set(tmp_dir: Path) -> None:
    path = tmp_dir / "bug3set.toml"
    path.write_text(TINY)
    key, value = parse_assignment(f"lr={HUGE}")
    with pytest.raises(ConfigError) as err:
        load_experiments(path).resolve("iac", "tiny", {key: value})
    assert_one_line_error(err.value, None, [key_pattern("lr")])


@pytest.mark.parametrize(
    "text",
    [
        TINY + '"col\\nour" = 3\n',  # an unknown quoted key holding a newline
        TINY.replace("[envs.tiny]", '[envs."ti\\nny"]').replace("agents = 2", "agents = 0"),  # in a preset name
    ],
)
def test_a_newline_in_a_key_name_keeps_the_message_one_line(tmp_dir: Path, text: str) -> None:
    path = tmp_dir / "bug5.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_experiments(path)
    assert len(str(err.value).splitlines()) == 1, repr(str(err.value))


BUG4_SEED = 393074
"""A seed whose first lever pull (agent 0, step 0) draws u = 0.99999914 for the own effect."""


def pull_with_draw_above_the_sum(tmp_dir: Path, own: str) -> CoinGatheringVecEnv:
    """Load TINY with lever 0's own distribution `own` (summing to 1 - 9e-7: accepted), and let
    agent 0 pull it once at a draw above that sum, agent 1 moving right."""
    path = tmp_dir / "bug4.toml"
    path.write_text(TINY.replace("[0, 0, 0, 1]", own))
    config = load_experiments(path).envs["tiny"].env  # accepted: |sum - 1| <= 1e-6
    env = CoinGatheringVecEnv(config, num_envs=1)
    env.reset(seed=BUG4_SEED)
    u = rng.uniform(env.keys, env.counters, site=0, shape=(2 + config.agents,))[0, 0]
    assert u >= sum(config.levers[0].own), "precondition: the draw lies above the distribution's sum"
    _, rewards, *_ = env.step(np.array([[4, RIGHT]]))
    assert rewards.shape == (1, 2)
    return env


def test_lever_draw_above_a_distribution_that_sums_just_below_one_does_not_crash(tmp_dir: Path) -> None:
    """Was BUG 4: the draw indexed a fifth effect and the step raised IndexError."""
    env = pull_with_draw_above_the_sum(tmp_dir, "[0.25, 0.25, 0.25, 0.2499991]")
    assert env.state.coin[0, 1]  # the other room's effect (coin) still happened


def test_an_effect_of_probability_zero_is_never_drawn(tmp_dir: Path) -> None:
    env = pull_with_draw_above_the_sum(tmp_dir, "[0.9999991, 0, 0, 0]")
    assert env.state.coin[0, 0], "the only effect with probability > 0 is spawn coin, and a cell is free"


def test_ppdac_with_one_agent_is_refused_with_the_reason(experiments: Experiments) -> None:
    expected = (r"ppdac on coin1_selfish with 1 agent; allowed: an environment with >= 2 agents "
                r"\(each agent ranks the others' trajectories\)$")
    with pytest.raises(ConfigError, match=expected):
        experiments.resolve("ppdac", "coin1_selfish", {})


@pytest.mark.parametrize(("values", "message"), [
    ({"server_capacity": 160, "pairs_per_update": 8}, None),
    ({"server_capacity": 160, "pairs_per_update": 9},
     "with trajectory_length = 10, server_capacity = 160 and num_envs = 4 the server holds 16 trajectories, and "
     "pairs_per_update = 9 needs 18; allowed: server_capacity >= 200, or pairs_per_update <= 8"),
    ({"steps": 1000, "pairs_per_update": 50}, None),
    ({"steps": 1000, "pairs_per_update": 51},
     "steps = 1000 gives each of 4 copies 250 steps, 100 trajectories of 10, and pairs_per_update = 51 needs 102; "
     "allowed: steps >= 1040"),
    ({"zeta": 0.0, "max_epsilon": 1.0}, "max_epsilon = 1 allows no answer; allowed: zeta > 0, or max_epsilon = 0 (no budget)"),
    ({"zeta": 0.4, "max_epsilon": 1.0, "delta": 0.3},
     "max_epsilon = 1 allows no answer; allowed: max_epsilon >= 1.179, the ε of one answer at zeta = 0.4 (pld accountant)"),
])
def test_ppdac_runs_that_could_never_rank_are_refused_at_the_exact_boundary(
    experiments: Experiments, values: dict[str, float], message: str | None
) -> None:
    """A trajectory pair is two distinct trajectories: the server must hold, and the run collect, 2 x pairs_per_update;
    the budget's smallest ε is one answer's at the run's own δ."""
    if message is None:
        assert experiments.resolve("ppdac", "coin2", values).params.pairs_per_update == values["pairs_per_update"]
    else:
        with pytest.raises(ConfigError, match=f"^command line: ppdac would never rank: {re.escape(message)}$"):
            experiments.resolve("ppdac", "coin2", values)
