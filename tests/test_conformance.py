"""The one API-conformance test every environment preset passes (coin-gathering, LBF, PettingZoo and VMAS alike)."""

import dataclasses

import numpy as np
import pytest

from envs import make_vec_env
from ppdac_core.config import EnvConfig, load_experiments

CONFIGS: dict[str, EnvConfig] = {name: preset.env for name, preset in load_experiments().envs.items()}
CONFIGS["lbf2, lbforaging backend"] = dataclasses.replace(CONFIGS["lbf2"], backend="lbforaging")
PRESETS = sorted(CONFIGS)


def random_actions(env, steps: int, seed: int) -> list[np.ndarray]:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    return [rng.integers(0, env.num_actions, (env.num_envs, env.num_agents)) for _ in range(steps)]


@pytest.mark.parametrize("name", PRESETS)
def test_environment_conformance(name: str) -> None:
    config = CONFIGS[name]
    env = make_vec_env(config, 3)
    obs, infos = env.reset(seed=5)
    assert obs.shape == (3, env.num_agents, env.obs_dim) and obs.dtype == np.float32 and infos == {}
    assert env.single_observation_space.shape == (env.num_agents, env.obs_dim)
    assert list(env.single_action_space.nvec) == [env.num_actions] * env.num_agents
    twin = make_vec_env(config, 3)
    twin.reset(seed=5)
    actions = random_actions(env, config.episode_length + 5, seed=1)
    lengths = np.zeros(3, int)
    for a in actions:
        obs, rewards, terminated, truncated, infos = env.step(a)
        twin_out = twin.step(a)
        for mine, theirs in zip((obs, rewards, terminated, truncated), twin_out[:4], strict=True):
            np.testing.assert_array_equal(mine, theirs)  # the seed fixes everything
        assert rewards.shape == (3, env.num_agents) and rewards.dtype == np.float32
        assert terminated.shape == truncated.shape == (3,) and not (terminated & truncated).any()
        lengths += 1
        ended = terminated | truncated
        assert (lengths[truncated] == config.episode_length).all()  # the time limit truncates, exactly
        assert (lengths <= config.episode_length).all()
        if ended.any():
            assert infos["_final_obs"].tolist() == ended.tolist()
            assert infos["final_obs"].shape == obs.shape
        lengths[ended] = 0
    assert lengths.max() < config.episode_length


@pytest.mark.parametrize("name", PRESETS)
def test_per_run_seeds_and_checkpoint_state(name: str) -> None:
    config = CONFIGS[name]
    stacked = make_vec_env(config, 4)
    stacked.reset(seed=[7, 8])  # two runs of two copies each
    alone = make_vec_env(config, 2)
    alone.reset(seed=8)
    for a in random_actions(stacked, 30, seed=2):
        out = stacked.step(a)
        solo = alone.step(a[2:])
        np.testing.assert_array_equal(out[0][2:], solo[0])
        np.testing.assert_array_equal(out[1][2:], solo[1])
    copy = make_vec_env(config, 4)
    copy.reset(seed=0)
    copy.load_state_dict(stacked.state_dict())
    if config.kind in ("pettingzoo", "vmas"):  # a game's state is not saved: both take up the copies' next episodes
        stacked.load_state_dict(stacked.state_dict())
        np.testing.assert_array_equal(stacked.restarted, copy.restarted)
    for a in random_actions(stacked, 30, seed=3):
        for mine, theirs in zip(stacked.step(a)[:4], copy.step(a)[:4], strict=True):
            np.testing.assert_array_equal(mine, theirs)
