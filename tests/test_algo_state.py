"""An algorithm or coin env restored from its state_dict continues exactly as the original (what resume relies on)."""

import numpy as np
import pytest
import torch

from envs.coin import CoinGatheringVecEnv
from ppdac_core.algos.learners import ALGORITHMS
from ppdac_core.config import Experiments
from ppdac_core.maths.rollout import Rollout
from reference import random_rollout

OBS, ACTIONS, STEPS, ENVS, AGENTS = 4, 3, 4, 2, 2


def rollout(update: int) -> Rollout:
    return random_rollout(STEPS, ENVS, AGENTS, OBS, ACTIONS, seed=update, first_id=update * STEPS * ENVS)


def learn(algo, updates: range) -> list[dict]:  # type: ignore[no-untyped-def]
    out = []
    for update in updates:
        algo.observe(rollout(update))
        out.append({k: v.tolist() for k, v in algo.update(rollout(update)).items()})
    return out


@pytest.mark.parametrize("name", ["iac", "seac", "ppdac"])
def test_restored_algorithm_continues_identically(experiments: Experiments, name: str) -> None:
    values = {"hidden": [6], "num_envs": ENVS, "lr": 0.01, "seed": 3}
    if name == "ppdac":
        values |= {"trajectory_length": 2, "pairs_per_update": 2, "server_capacity": 8, "zeta": 0.5}
    config = experiments.resolve(name, "coin2", values)
    torch.manual_seed(0)
    original = ALGORITHMS[name]([config], OBS, ACTIONS, AGENTS)
    learn(original, range(4))
    state = original.state_dict()
    torch.manual_seed(1)  # other initial weights: everything must come from the state
    restored = ALGORITHMS[name]([config], OBS, ACTIONS, AGENTS)
    restored.load_state_dict(state)

    assert learn(restored, range(4, 7)) == learn(original, range(4, 7))
    for a, b in zip(original.stacked_modules(), restored.stacked_modules(), strict=True):
        for p, q in zip(a.parameters(), b.parameters(), strict=True):
            assert torch.equal(p, q)
    assert restored.accounting() == original.accounting()
    if name == "ppdac":
        assert original.accounting()[0][0]["rankings"] == 7 * 2  # a window of 4 steps: 2 pairs every update


def tensors(state: object) -> list[torch.Tensor]:
    """Every tensor in a nested state of dicts and lists."""
    if isinstance(state, torch.Tensor):
        return [state]
    if isinstance(state, dict):
        return [t for v in state.values() for t in tensors(v)]
    if isinstance(state, (list, tuple)):
        return [t for v in state for t in tensors(v)]
    return []


def test_to_moves_every_tensor_of_ppdacs_learner(experiments: Experiments) -> None:
    values = {"hidden": [6], "num_envs": ENVS, "trajectory_length": 2, "pairs_per_update": 2, "server_capacity": 8}
    algo = ALGORITHMS["ppdac"]([experiments.resolve("ppdac", "coin2", values)], OBS, ACTIONS, AGENTS)

    def learner_tensors(state: dict) -> list[torch.Tensor]:
        return tensors({k: v for k, v in state.items() if k not in ("servers", "answer_generators")})

    before = [t.shape for t in learner_tensors(algo.state_dict())]
    algo.to("meta")
    state = algo.state_dict()
    on_cpu = tensors([state["servers"], state["answer_generators"]])  # numpy ids and CPU generators stay
    learner = learner_tensors(state)
    assert [t.shape for t in learner] == before  # every tensor moved, none lost (the optimisers' moments too)
    assert learner and all(t.device.type == "meta" for t in learner)
    assert on_cpu and all(t.device.type == "cpu" for t in on_cpu)
    assert algo.lam.device.type == algo.rho.device.type == "meta"


def test_a_restored_coin_env_continues_exactly(experiments: Experiments) -> None:
    config = experiments.envs["coin3"].env
    env = CoinGatheringVecEnv(config, num_envs=6, tables=False)
    env.reset(seed=[1, 2, 3])
    rng = np.random.default_rng(0)
    for _ in range(80):
        env.step(rng.integers(0, env.num_actions, (6, env.num_agents)))
    restored = CoinGatheringVecEnv(config, num_envs=6, tables=False)
    restored.reset(seed=9)
    restored.load_state_dict(env.state_dict())
    for _ in range(40):  # past the truncation at step 100, with lever draws from the restored counters
        actions = rng.integers(0, env.num_actions, (6, env.num_agents))
        for a, b in zip(env.step(actions), restored.step(actions), strict=True):
            if isinstance(a, dict):
                assert a.keys() == b.keys()
                for key in a:
                    np.testing.assert_array_equal(a[key], b[key])
            else:
                np.testing.assert_array_equal(a, b)


def test_a_state_with_a_network_missing_is_refused_not_half_loaded(experiments: Experiments) -> None:
    """A PPDAC state has one network more than IAC's; loading a shorter list must fail, not leave one network fresh."""
    config = experiments.resolve("ppdac", "coin2", {"hidden": [6], "num_envs": ENVS, "seed": 3})
    algo = ALGORITHMS["ppdac"]([config], OBS, ACTIONS, AGENTS)
    state = algo.state_dict()
    state["modules"] = state["modules"][:-1]
    with pytest.raises(ValueError, match="zip"):
        algo.load_state_dict(state)
