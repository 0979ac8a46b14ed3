"""The coin env through PettingZoo's parallel API and as a registered gymnasium env."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs.adapters  # noqa: F401  (registers ppdac/CoinGathering-v0)
from envs.adapters import GYM_ID, CoinGatheringEnv, CoinParallelEnv
from envs.coin import CoinGatheringVecEnv
from ppdac_core.config import CoinEnvConfig, ConfigError, Lever, load_experiments

SMALL = CoinEnvConfig(
    agents=3,
    width=3,
    height=5,
    levers=(Lever(own=(0.5, 0.5, 0, 0), other=(0, 0, 0.5, 0.5)),),
    episode_length=12,
)


def coin2() -> CoinEnvConfig:
    return load_experiments().envs["coin2"].env


# ------------------------------------------------------------------------- PettingZoo


@pytest.mark.parametrize("preset", ["coin2", "coin3"])
def test_parallel_api_test_passes(preset: str) -> None:
    pytest.importorskip("pettingzoo")
    from pettingzoo.test import parallel_api_test

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = CoinParallelEnv(preset=preset)
        parallel_api_test(env, num_cycles=250)  # past the 100-step episode end, twice


def test_parallel_spaces_and_agents() -> None:
    env = CoinParallelEnv(config=SMALL)
    assert env.possible_agents == ["agent_0", "agent_1", "agent_2"]
    for agent in env.possible_agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.observation_space(agent).shape == (8 + SMALL.width,)
        assert env.observation_space(agent).dtype == np.float32
        assert env.action_space(agent) == gymnasium.spaces.Discrete(4 + len(SMALL.levers))
    assert env.agents == []
    obs, infos = env.reset(seed=0)
    assert env.agents == env.possible_agents
    assert set(obs) == set(infos) == set(env.agents)


def test_parallel_follows_the_vec_env_and_ends_the_episode() -> None:
    env = CoinParallelEnv(config=SMALL)
    vec = CoinGatheringVecEnv(SMALL, 1)
    obs, _ = env.reset(seed=7)
    expect, _ = vec.reset(seed=7)
    rng = np.random.default_rng(0)
    for t in range(1, SMALL.episode_length + 1):
        for i, agent in enumerate(env.possible_agents):
            np.testing.assert_array_equal(obs[agent], expect[0, i])
        actions = rng.integers(0, 5, size=(1, 3))
        obs, rewards, terms, truncs, infos = env.step({a: int(actions[0, i]) for i, a in enumerate(env.agents)})
        expect, vec_rewards, _, vec_trunc, vec_infos = vec.step(actions)
        assert rewards == {a: float(vec_rewards[0, i]) for i, a in enumerate(env.possible_agents)}
        assert all(isinstance(r, float) for r in rewards.values())
        assert not any(terms.values())
        assert all(truncs.values()) == (t == SMALL.episode_length) == bool(vec_trunc[0])
        if vec_trunc[0]:
            expect = vec_infos["final_obs"]  # the last observation, not the next episode's first
    for i, agent in enumerate(env.possible_agents):
        np.testing.assert_array_equal(obs[agent], expect[0, i])
    assert env.agents == []
    with pytest.raises(RuntimeError):
        env.step({})
    env.reset()
    assert env.agents == env.possible_agents


def test_parallel_missing_action_is_an_error() -> None:
    env = CoinParallelEnv(config=SMALL)
    env.reset(seed=0)
    with pytest.raises(KeyError, match="agent_2"):
        env.step({"agent_0": 0, "agent_1": 0})


# ------------------------------------------------------------------------- gymnasium


def test_gymnasium_make_and_check_env() -> None:
    assert GYM_ID in gymnasium.registry
    for kwargs in ({}, {"preset": "coin3"}, {"config": SMALL}):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            env = gymnasium.make(GYM_ID, **kwargs)
            check_env(env.unwrapped)
    env = gymnasium.make(GYM_ID)
    assert env.unwrapped.config == coin2()
    assert env.observation_space.shape == (2, 8 + 2)
    assert env.action_space == gymnasium.spaces.MultiDiscrete([6, 6])
    # the module:id form imports the registering module itself
    assert isinstance(gymnasium.make("envs.adapters:" + GYM_ID).unwrapped, CoinGatheringEnv)


def test_gymnasium_rewards_are_the_team_sum_and_truncation_shows_the_last_obs() -> None:
    env = CoinGatheringEnv(config=SMALL)
    vec = CoinGatheringVecEnv(SMALL, 1)
    obs, info = env.reset(seed=3)
    vec.reset(seed=3)
    assert obs.shape == (3, 8 + SMALL.width) and obs.dtype == np.float32 and info == {}
    rng = np.random.default_rng(1)
    for t in range(1, SMALL.episode_length + 1):
        action = rng.integers(0, 5, size=3)
        obs, reward, terminated, truncated, info = env.step(action)
        expect, vec_rewards, _, _, vec_infos = vec.step(action[None])
        assert isinstance(reward, float) and isinstance(terminated, bool) and isinstance(truncated, bool)
        np.testing.assert_array_equal(info["agent_rewards"], vec_rewards[0])
        assert reward == pytest.approx(float(vec_rewards[0].sum()))
        assert not terminated and truncated == (t == SMALL.episode_length)
        np.testing.assert_array_equal(obs, vec_infos.get("final_obs", expect)[0])
        assert obs in env.observation_space


def test_gymnasium_seeded_resets_repeat() -> None:
    env = gymnasium.make(GYM_ID, preset="coin3")

    def trace(seed: int) -> list:
        env.reset(seed=seed)
        env.action_space.seed(0)
        return [env.step(env.action_space.sample())[:2] for _ in range(50)]

    a, b, c = trace(1), trace(1), trace(2)
    for (oa, ra), (ob, rb) in zip(a, b, strict=True):
        np.testing.assert_array_equal(oa, ob)
        assert ra == rb
    assert any(not np.array_equal(oa, oc) for (oa, _), (oc, _) in zip(a, c, strict=True))


def test_unknown_or_non_coin_presets_are_config_errors() -> None:
    for preset in ("nope", "lbf2"):
        with pytest.raises(ConfigError, match="allowed"):
            CoinGatheringEnv(preset=preset)
        with pytest.raises(ConfigError):
            CoinParallelEnv(preset=preset)
