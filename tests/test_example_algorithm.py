"""The example algorithm of docs/development.md: registered in one call, it trains and records like the others."""

import importlib.util
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from ppdac_core.algos.learners import ALGORITHMS
from ppdac_core.config import ALGO_CONFIGS, ConfigError, load_experiments
from ppdac_core.records.storage import Database
from ppdac_core.running.trainer import Trainer
from ppdac_core.running.group import train

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "example_algorithm.py"


@pytest.fixture
def team_iac() -> Iterator[None]:
    spec = importlib.util.spec_from_file_location("example_algorithm", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules["example_algorithm"] = module  # dataclasses read their module's namespace
    spec.loader.exec_module(module)
    module.install()
    yield
    del ALGO_CONFIGS["team_iac"], ALGORITHMS["team_iac"], sys.modules["example_algorithm"]


def test_a_registered_algorithm_trains_and_is_recorded(team_iac: None, db_url: str) -> None:
    experiments = load_experiments()
    config = experiments.resolve("team_iac", "coin2", {"steps": 2000, "eval_every": 1000, "team_weight": 0.5})
    result = train(config, Database(db_url))
    assert [step for step, _ in result.evaluations] == [1000, 2000]
    [run] = Database(db_url).runs()
    assert run.algo == "team_iac" and run.status == "finished"
    with pytest.raises(ConfigError, match="team_weight = -1"):
        experiments.resolve("team_iac", "coin2", {"team_weight": -1})


def test_a_team_weight_of_zero_is_iac(team_iac: None) -> None:
    experiments = load_experiments()
    trainers = [Trainer([experiments.resolve(algo, "coin2", {"seed": 3, **values})]) for algo, values in (
        ("team_iac", {"team_weight": 0.0}), ("iac", {}), ("team_iac", {"team_weight": 1.0}))]
    while not trainers[1].rollout().rewards.any():  # a rollout in which someone was rewarded
        for trainer in trainers:
            trainer.collect()
    none, iac, shared = (trainer.algo.loss(trainer.rollout())[0] for trainer in trainers)
    assert torch.equal(none, iac) and not torch.equal(shared, iac)
