"""Coin env rules the mutation run found unpinned (issue 13): checkpoint state and what it restores."""

import numpy as np

from envs.coin import CoinGatheringVecEnv
from ppdac_core.config import load_experiments


def test_a_restored_env_continues_exactly() -> None:
    config = load_experiments().envs["coin3"].env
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
        for a, b in zip(env.step(actions), restored.step(actions)):
            if isinstance(a, dict):
                assert a.keys() == b.keys()
                for key in a:
                    np.testing.assert_array_equal(a[key], b[key])
            else:
                np.testing.assert_array_equal(a, b)
