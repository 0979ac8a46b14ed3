"""Typed, validated, frozen configuration: what a run is (`schema`), how a table becomes one (`build`), how
it is stored and read back (`stored`), experiments.toml and its resolution into runs (`experiments`), and
the PPDAC runs refused because they could never rank (`protocol`).

Every value a run uses is resolved once, so a run's full configuration can be
stored as JSON and re-created exactly. Validation happens at load time and
raises `ConfigError` with one line naming the file, the key and what is allowed.
The names below are the package's interface; the rest of ppdac imports them from here.
"""

from ppdac_core.config.build import build
from ppdac_core.config.experiments import (
    SWEEP_PARAMS,
    Experiments,
    SettingRule,
    SweepConfig,
    TensorBoardConfig,
    default_experiments_path,
    load_experiments,
    parse_assignment,
)
from ppdac_core.config.schema import (
    ALGO_CONFIGS,
    ENV_KINDS,
    INT64,
    MOST_PROCESSES,
    MOST_RUNS,
    MOST_SEEDS,
    MOST_STACK,
    PAPER,
    AlgoConfig,
    CoinEnvConfig,
    ConfigError,
    EnvConfig,
    EnvPreset,
    IACConfig,
    LBFEnvConfig,
    Lever,
    PPDACConfig,
    SEACConfig,
    TrainConfig,
    check,
    non_negative,
)
from ppdac_core.config.stored import ADDED_LATER, PER_RUN_PARAMS, RunConfig, group_key

__all__ = [
    "ADDED_LATER", "ALGO_CONFIGS", "ENV_KINDS", "INT64", "MOST_PROCESSES", "MOST_RUNS", "MOST_SEEDS", "MOST_STACK",
    "PAPER", "PER_RUN_PARAMS", "SWEEP_PARAMS", "AlgoConfig", "CoinEnvConfig", "ConfigError", "EnvConfig", "EnvPreset",
    "Experiments", "IACConfig", "LBFEnvConfig", "Lever", "PPDACConfig", "RunConfig", "SEACConfig", "SettingRule",
    "SweepConfig", "TensorBoardConfig", "TrainConfig", "build", "check", "default_experiments_path", "group_key",
    "load_experiments", "non_negative", "parse_assignment",
]
