"""One name per quantity: the local critic's weight is `value_coef` in every algorithm."""

import json

import pytest

from ppdac_core.config import ConfigError, Experiments, RunConfig


@pytest.mark.parametrize("algo", ["iac", "seac", "ppdac"])
def test_value_coef_override_reaches_every_algorithm(experiments: Experiments, algo: str) -> None:
    assert experiments.resolve(algo, "coin2", {"value_coef": 0.125}).train.value_coef == 0.125


def test_the_old_ppdac_name_is_an_error_naming_the_key(experiments: Experiments) -> None:
    with pytest.raises(ConfigError, match="--set local_critic_coef: unknown key for ppdac"):
        experiments.resolve("ppdac", "coin2", {"local_critic_coef": 0.3})


def test_a_stored_ppdac_config_with_the_old_name_keeps_its_weight(experiments: Experiments) -> None:
    data = json.loads(experiments.resolve("ppdac", "coin2").to_json())
    data["params"]["local_critic_coef"] = 0.375
    restored = RunConfig.from_json(json.dumps(data))
    assert restored.train.value_coef == 0.375
    assert restored == experiments.resolve("ppdac", "coin2", {"value_coef": 0.375})
