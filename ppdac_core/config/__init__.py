"""Typed, validated, frozen configuration: what a run is (`schema`), the algorithms and their own settings
(`algorithms`, whose classes live beside each learner in `ppdac_core/algos/`), how a table becomes one
(`build`), how it is stored and read back (`stored`), and experiments.toml and its resolution into runs
(`experiments`).

Every value a run uses is resolved once, so a run's full configuration can be
stored as JSON and re-created exactly. Validation happens at load time and
raises `ConfigError` with one line naming the file, the key and what is allowed.
The names below are the package's interface; the rest of ppdac imports them from here.
"""

from ppdac_core.config.algorithms import ALGO_CONFIGS, AlgoConfig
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
from ppdac_core.algos.iac_settings import IACConfig
from ppdac_core.algos.ppdac_settings import PPDACConfig
from ppdac_core.algos.seac_settings import SEACConfig
from ppdac_core.config.schema import (
    ENV_KINDS,
    INT64,
    MOST_PROCESSES,
    MOST_RUNS,
    MOST_SEEDS,
    MOST_STACK,
    PAPER,
    AlgoSettings,
    CoinEnvConfig,
    ConfigError,
    EnvConfig,
    EnvPreset,
    LBFEnvConfig,
    Lever,
    PettingZooEnvConfig,
    TrainConfig,
    VmasEnvConfig,
    check,
    non_negative,
)
from ppdac_core.config.stored import ADDED_LATER, PER_RUN_PARAMS, RunConfig, group_key

__all__ = [
    "ADDED_LATER", "ALGO_CONFIGS", "ENV_KINDS", "INT64", "MOST_PROCESSES", "MOST_RUNS", "MOST_SEEDS", "MOST_STACK",
    "PAPER", "PER_RUN_PARAMS", "SWEEP_PARAMS", "AlgoConfig", "AlgoSettings", "CoinEnvConfig", "ConfigError", "EnvConfig", "EnvPreset",
    "Experiments", "IACConfig", "LBFEnvConfig", "Lever", "PPDACConfig", "PettingZooEnvConfig", "RunConfig", "SEACConfig", "SettingRule",
    "SweepConfig", "TensorBoardConfig", "TrainConfig", "VmasEnvConfig", "build", "check", "default_experiments_path", "group_key",
    "load_experiments", "non_negative", "parse_assignment",
]
