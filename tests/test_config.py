"""experiments.toml loads into validated, frozen configs; bad values are one-line errors."""

import dataclasses
from pathlib import Path

import pytest

from ppdac_core.config import (
    CoinEnvConfig,
    ConfigError,
    RunConfig,
    default_experiments_path,
    load_experiments,
    parse_assignment,
)
from tests.conftest import MINIMAL_TOML

REPO = Path(__file__).resolve().parents[1]


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "experiments.toml"
    path.write_text(text)
    return path


MINIMAL = MINIMAL_TOML


def test_presets_resolve_with_table1_values() -> None:
    experiments = load_experiments(REPO / "experiments.toml")
    coin2 = experiments.resolve("iac", "coin2")
    assert coin2.train.lr == 1e-4
    assert coin2.train.steps == 10_000_000 and coin2.train.eval_every == 10_000
    assert (coin2.train.num_envs, coin2.train.n_steps, coin2.train.gamma) == (4, 25, 0.99)
    assert coin2.train.hidden == (64, 64) and coin2.train.adam_eps == 1e-4
    assert coin2.env.obs_dim == 10 and coin2.env.num_actions == 6
    coin3 = experiments.resolve("ppdac", "coin3")
    assert coin3.train.lr == 3e-4
    assert coin3.params.lam == 0.5 and coin3.params.rho == 0.25 and coin3.params.trajectory_length == 10


def test_configs_are_frozen() -> None:
    run = load_experiments(REPO / "experiments.toml").resolve("iac", "coin2")
    with pytest.raises(dataclasses.FrozenInstanceError):
        run.train.lr = 1.0  # type: ignore[misc]


def test_overrides_reach_train_algo_and_env() -> None:
    experiments = load_experiments(REPO / "experiments.toml")
    run = experiments.resolve("ppdac", "coin2", {"steps": 1200, "zeta": 0.4, "env.width": 3, "train.lr": 0.01})
    assert (run.train.steps, run.params.zeta, run.env.width, run.train.lr) == (1200, 0.4, 3, 0.01)


def test_json_round_trip_recreates_the_config() -> None:
    run = load_experiments(REPO / "experiments.toml").resolve("ppdac", "coin3", {"seed": 7})
    assert RunConfig.from_json(run.to_json()) == run


def test_user_defined_coin_setting_needs_no_code(tmp_path: Path) -> None:
    run = load_experiments(write(tmp_path, MINIMAL)).resolve("iac", "tiny")
    assert isinstance(run.env, CoinEnvConfig) and run.env.agents == 2 and run.env.height == 5


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (MINIMAL + "colour = 3\n", "unknown key envs.tiny.colour"),
        (MINIMAL.replace("[0, 0, 0, 1]", "[0, 0, 0.5, 0.4]"), "summing to 1"),
        (MINIMAL.replace("height = 5", "height = 3").replace(
            "levers = [", "levers = [{ self = [0, 0, 0, 1], other = [1, 0, 0, 0] },"),
         "levers: 2 given; allowed: 1 to height // 2 = 1"),
        (MINIMAL.replace("agents = 2", "agents = 0"), "envs.tiny.agents = 0; allowed: an integer >= 1"),
        (MINIMAL.replace("agents = 2", 'agents = "two"'), "envs.tiny.agents = 'two'; allowed: an integer"),
        (MINIMAL.replace('kind = "coin"', 'kind = "maze"'), "envs.tiny.kind = 'maze'; allowed: coin, lbf"),
        (MINIMAL + "[train]\nlr = -1\n", "train.lr = -1; allowed: a number > 0"),
        (MINIMAL + "[algos.dqn]\n", "unknown algorithm [algos.dqn]"),
        (MINIMAL + "[algos.ppdac]\nzeta = 1.5\n", "algos.ppdac.zeta = 1.5; allowed: 0, or a number from 1e-300 to 1"),
        ("[envs\n", "not valid TOML"),
    ],
)
def test_bad_files_give_one_line_errors_naming_file_and_key(tmp_path: Path, text: str, expected: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_experiments(path)
    message = str(err.value)
    assert expected in message
    assert str(path) in message
    assert "\n" not in message


@pytest.mark.parametrize(
    ("algo", "env", "overrides", "expected"),
    [
        ("dqn", "tiny", {}, "unknown algorithm 'dqn'; allowed: iac, seac, ppdac"),
        ("iac", "maze", {}, "unknown environment 'maze'; allowed: tiny"),
        ("iac", "tiny", {"steps": 0}, "steps = 0; allowed: an integer >= 1"),
        ("iac", "tiny", {"nope": 1}, "--set nope: unknown key"),
        ("iac", "tiny", {"env.nope": 1}, "--set env.nope: unknown key 'nope'"),
        ("ppdac", "tiny", {"zeta": -0.1}, "zeta = -0.1; allowed: 0, or a number from 1e-300 to 1"),
    ],
)
def test_bad_overrides(tmp_path: Path, algo: str, env: str, overrides: dict, expected: str) -> None:
    experiments = load_experiments(write(tmp_path, MINIMAL))
    with pytest.raises(ConfigError, match=None) as err:
        experiments.resolve(algo, env, overrides)
    assert expected in str(err.value)


def test_parse_assignment_reads_toml_literals() -> None:
    assert parse_assignment("lr=3e-4") == ("lr", 3e-4)
    assert parse_assignment("hidden=[32, 32]") == ("hidden", [32, 32])
    with pytest.raises(ConfigError):
        parse_assignment("lr")


def test_without_a_local_file_the_experiments_beside_the_package_are_read(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Where the module file lies moved once (the config package), and the bundled file was looked for inside it."""
    monkeypatch.delenv("PPDAC_EXPERIMENTS")
    monkeypatch.chdir(tmp_path)
    assert default_experiments_path() == REPO / "experiments.toml"
    (tmp_path / "experiments.toml").write_text(MINIMAL_TOML)
    assert default_experiments_path() == Path("experiments.toml")
    monkeypatch.setenv("PPDAC_EXPERIMENTS", str(tmp_path / "other.toml"))
    assert default_experiments_path() == tmp_path / "other.toml"
