"""The LBF settings, and LBFVecEnv (`backend = "lbforaging"`) against the real lbforaging package (docs/environments.md).

The native backend is checked against the package in tests/test_lbf_native.py.
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest

pytest.importorskip("lbforaging")

import lbforaging  # noqa: E402,F401  (registers the Foraging-* ids)

from envs import make_vec_env  # noqa: E402
from envs.lbf import LBFVecEnv, copy_seeds, foraging_kwargs  # noqa: E402
from envs.lbf_native import NativeLBFVecEnv  # noqa: E402
from ppdac_cli.main import app  # noqa: E402
from tests.conftest import runner  # noqa: E402
from ppdac_core.config import ConfigError, LBFEnvConfig, RunConfig, load_experiments  # noqa: E402

PRESETS = {
    "lbf2": (12, 2, 2, False, 10_000_000, 10_000),
    "lbf3": (10, 3, 3, False, 50_000_000, 50_000),
    "lbf3_4": (15, 3, 4, False, 50_000_000, 50_000),
    "lbf2_coop": (8, 2, 2, True, 150_000_000, 50_000),
}
LBF2 = LBFEnvConfig(size=12, players=2, foods=2)
SOLO = LBFEnvConfig(size=5, players=1, foods=1)
"""One player on a 3x3 food area: random actions clear it within 25 steps often."""


def bare_env(config: LBFEnvConfig):
    """lbforaging's own registered env for `config`, without gymnasium's wrappers."""
    return gymnasium.make(config.gym_id).unwrapped


def run_random(env: LBFVecEnv, steps: int, seed: int):
    """Step `env` with seeded random actions; yield (actions, step result) per step."""
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        actions = rng.integers(0, 6, size=(env.num_envs, env.num_agents))
        yield actions, env.step(actions)


def test_presets_load_from_experiments() -> None:
    exps = load_experiments()
    for name, (size, players, foods, coop, budget, eval_every) in PRESETS.items():
        preset = exps.envs[name]
        assert preset.env == LBFEnvConfig(size=size, players=players, foods=foods, coop=coop)
        assert (preset.budget, preset.eval_every) == (budget, eval_every)
        assert preset.env.episode_length == 25
        run = exps.resolve("iac", name)
        assert run.train.lr == 3e-4 and run.train.steps == budget


@pytest.mark.parametrize("backend", ["native", "lbforaging"])
@pytest.mark.parametrize("name", sorted(PRESETS))
def test_spaces_shapes_and_dtypes(name: str, backend: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the paper's settings lay out without a warning
        config = dataclasses.replace(load_experiments().envs[name].env, backend=backend)
        env = make_vec_env(config, 3)
    n, f = config.players, config.foods
    assert isinstance(env, {"native": NativeLBFVecEnv, "lbforaging": LBFVecEnv}[backend])
    assert (env.num_envs, env.num_agents, env.obs_dim, env.num_actions) == (3, n, 3 * (f + n), 6)
    assert env.single_observation_space.shape == (n, env.obs_dim)
    assert env.single_observation_space.dtype == np.float32
    assert env.single_action_space == gymnasium.spaces.MultiDiscrete([6] * n)
    obs, info = env.reset(seed=1)
    assert obs.shape == (3, n, env.obs_dim) and obs.dtype == np.float32 and info == {}
    for _, (obs, rewards, terminated, truncated, infos) in run_random(env, 30, seed=2):
        assert obs.shape == (3, n, env.obs_dim) and obs.dtype == np.float32
        assert all(o in env.single_observation_space for o in obs)
        assert rewards.shape == (3, n) and rewards.dtype == np.float32
        assert terminated.shape == truncated.shape == (3,)
        assert terminated.dtype == truncated.dtype == bool
        if "final_obs" in infos:
            assert infos["final_obs"].shape == obs.shape and infos["final_obs"].dtype == np.float32
            np.testing.assert_array_equal(infos["_final_obs"], terminated | truncated)
        else:
            assert not (terminated | truncated).any()


def test_observation_layout_foods_then_players_self_first() -> None:
    env = LBFVecEnv(LBF2, 1)
    obs, _ = env.reset(seed=4)
    inner = env.envs[0]
    foods = sorted((int(r), int(c), int(inner.field[r, c])) for r, c in zip(*np.nonzero(inner.field), strict=True))
    players = [(*p.position, p.level) for p in inner.players]
    for i in range(2):
        row = obs[0, i].reshape(-1, 3).astype(int).tolist()
        assert [tuple(x) for x in row[:2]] == foods
        others = [players[j] for j in range(2) if j != i]
        assert [tuple(x) for x in row[2:]] == [players[i], *others]


def test_kwargs_match_the_registered_ids_but_for_the_step_limit() -> None:
    for size, players, foods, coop, *_ in PRESETS.values():
        config = LBFEnvConfig(size=size, players=players, foods=foods, coop=coop)
        registered = dict(gymnasium.spec(config.gym_id).kwargs)
        ours = foraging_kwargs(config)
        assert registered.pop("max_episode_steps") == 50
        assert ours.pop("max_episode_steps") > 10**6
        assert ours == registered
    near = LBFEnvConfig(size=10, players=3, foods=3, sight=2)
    assert foraging_kwargs(near) | {"max_episode_steps": 50} == gymnasium.spec("Foraging-2s-10x10-3p-3f-v3").kwargs
    assert foraging_kwargs(dataclasses.replace(near, penalty=0.1))["penalty"] == 0.1
    env = LBFVecEnv(LBF2, 2)
    assert all(e._max_episode_steps > 10 * LBF2.episode_length for e in env.envs)


def test_unregistered_settings_work_without_code() -> None:
    # lbforaging registers 2-9 players and 1-4 foods only.
    for config in (LBFEnvConfig(size=25, players=1, foods=6), LBFEnvConfig(size=6, players=10, foods=1)):
        assert config.gym_id not in gymnasium.registry
        env = LBFVecEnv(config, 2)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (2, config.players, 3 * (config.foods + config.players))
        for _ in run_random(env, 3, seed=0):
            pass


def test_same_seed_same_episodes_and_different_seeds_differ() -> None:
    def trace(seed: int) -> list[np.ndarray]:
        env = LBFVecEnv(LBF2, 3)
        out = [env.reset(seed=seed)[0]]
        for _, (obs, rewards, terminated, truncated, infos) in run_random(env, 60, seed=9):
            out += [obs, rewards, terminated, truncated, infos.get("final_obs", np.zeros(0))]
        return out

    a, b, c = trace(5), trace(5), trace(6)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])
    # the copies of one env start differently
    assert not np.array_equal(a[0][0], a[0][1])


def test_stacked_runs_see_what_they_see_alone() -> None:
    alone = [LBFVecEnv(LBF2, 2) for _ in range(2)]
    stacked = LBFVecEnv(LBF2, 4)
    expect = np.concatenate([env.reset(seed=s)[0] for env, s in zip(alone, (3, 11), strict=True)])
    np.testing.assert_array_equal(stacked.reset(seed=[3, 11])[0], expect)
    assert copy_seeds([3, 11], 4) == copy_seeds(3, 2) + copy_seeds(11, 2)
    assert copy_seeds(3, 2) == copy_seeds(3, 5)[:2]
    rng = np.random.default_rng(0)
    for _ in range(40):
        actions = rng.integers(0, 6, size=(4, 2))
        got = stacked.step(actions)
        parts = [env.step(actions[2 * r : 2 * r + 2]) for r, env in enumerate(alone)]
        for k in range(4):
            np.testing.assert_array_equal(got[k], np.concatenate([p[k] for p in parts]))
    with pytest.raises(ValueError):
        stacked.reset(seed=[1, 2, 3])


def test_matches_bare_lbforaging_step_for_step() -> None:
    """Seeded like copy b, lbforaging's own env gives the same observations and rewards
    up to the first episode end, whose final observation is reported, and the copy's
    next episode starts where the bare env's reset() does."""
    seed, num_envs = 21, 3
    env = LBFVecEnv(LBF2, num_envs)
    obs, _ = env.reset(seed=seed)
    bares = [bare_env(LBF2) for _ in range(num_envs)]
    bare_obs = [np.stack(b.reset(seed=s)[0]) for b, s in zip(bares, copy_seeds(seed, num_envs), strict=True)]
    for b in range(num_envs):
        np.testing.assert_array_equal(obs[b], bare_obs[b])
    live = [True] * num_envs
    for t, (actions, (obs, rewards, terminated, truncated, infos)) in enumerate(run_random(env, 25, seed=8), 1):
        for b, bare in enumerate(bares):
            if not live[b]:
                continue
            nobs, rew, done, trunc, _ = bare.step(actions[b].tolist())
            assert trunc is False  # lbforaging never truncates: its limit is folded into done
            np.testing.assert_array_equal(rewards[b], np.asarray(rew, np.float32))
            assert terminated[b] == done
            assert truncated[b] == (t == 25 and not done)
            if terminated[b] or truncated[b]:
                np.testing.assert_array_equal(infos["final_obs"][b], np.stack(nobs))
                np.testing.assert_array_equal(obs[b], np.stack(bare.reset()[0]))
                live[b] = False
            else:
                np.testing.assert_array_equal(obs[b], np.stack(nobs))
    assert not any(live)


def test_truncates_at_exactly_25_steps_while_food_remains() -> None:
    env = LBFVecEnv(LBF2, 4)
    env.reset(seed=0)
    actions = np.zeros((4, 2), np.int64)  # nobody moves: no food is ever eaten
    for t in range(1, 26):
        obs, rewards, terminated, truncated, infos = env.step(actions)
        assert not terminated.any() and not rewards.any()
        if t < 25:
            assert not truncated.any() and "final_obs" not in infos
            np.testing.assert_array_equal(env.t, t)
    assert truncated.all() and not terminated.any()
    assert infos["_final_obs"].all()
    food_levels = infos["final_obs"][:, 0, 2 : 3 * LBF2.foods : 3]
    assert (food_levels > 0).all()  # every food is still there
    np.testing.assert_array_equal(env.t, 0)
    _, _, terminated, truncated, _ = env.step(actions)
    assert not (terminated | truncated).any()  # a fresh 25-step episode


def test_all_food_eaten_is_a_termination_even_on_the_last_step() -> None:
    env = LBFVecEnv(LBF2, 2)
    env.reset(seed=3)
    still = np.zeros((2, 2), np.int64)
    for _ in range(24):
        env.step(still)
    # copy 0: one food of level 1 left, right next to player 0 (level >= 1)
    inner = env.envs[0]
    inner.field[:] = 0
    inner.field[5, 5] = 1
    inner._food_spawned = 1
    inner.players[0].position = (5, 4)
    inner.players[1].position = (0, 0)
    inner._gen_valid_moves()
    load = np.array([[5, 0], [0, 0]])
    obs, rewards, terminated, truncated, infos = env.step(load)
    assert terminated.tolist() == [True, False]
    assert truncated.tolist() == [False, True]  # step 25: copy 1 still has its food
    np.testing.assert_allclose(rewards[0], [1.0, 0.0])
    assert infos["_final_obs"].all()
    np.testing.assert_array_equal(infos["final_obs"][0, 0, :6], [-1, -1, 0, -1, -1, 0])  # no food left
    assert (obs[0, 0, 2 : 3 * LBF2.foods : 3] > 0).any()  # the new episode has food again


def test_random_play_terminates_and_team_reward_is_at_most_one() -> None:
    for config, steps in ((SOLO, 400), (LBFEnvConfig(size=8, players=2, foods=2, coop=True), 200)):
        env = LBFVecEnv(config, 8)
        env.reset(seed=1)
        team = np.zeros(8)
        finished: list[tuple[float, bool]] = []
        for _, (_obs, rewards, terminated, truncated, _infos) in run_random(env, steps, seed=3):
            assert not (terminated & truncated).any()
            assert (rewards >= 0).all()
            team += rewards.sum(1)
            for b in np.flatnonzero(terminated | truncated):
                finished.append((team[b], bool(terminated[b])))
                team[b] = 0.0
            assert (team <= 1 + 1e-5).all()
        assert all(r <= 1 + 1e-5 for r, _ in finished)
        if config is SOLO:
            cleared = [r for r, term in finished if term]
            assert cleared, "random play on 5x5 with one food must clear it sometimes"
            np.testing.assert_allclose(cleared, 1.0, rtol=1e-5)


@pytest.mark.parametrize("backend", ["lbforaging", "native"])
def test_actions_of_the_wrong_shape_are_refused(backend: str) -> None:
    env = make_vec_env(dataclasses.replace(LBF2, backend=backend), 2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions of shape \(2, 3\); expected \(2, 2\)"):
        env.step(np.zeros((2, 3), np.int64))


@pytest.mark.parametrize(
    ("size", "players", "foods"),
    [
        (5, 20, 6),  # 26 things, 25 cells
        (5, 2, 3),  # 3x3 inner area holds at most 2 foods
        (6, 2, 5),
    ],
)
def test_impossible_settings_are_config_errors(size: int, players: int, foods: int) -> None:
    with pytest.raises(ConfigError) as err:
        LBFEnvConfig(size=size, players=players, foods=foods)
    assert "\n" not in str(err.value)
    assert str(size) in str(err.value)


def test_an_impossible_preset_fails_when_experiments_load(tmp_path: Path) -> None:
    path = tmp_path / "experiments.toml"
    path.write_text('[envs.bad]\nkind = "lbf"\nsize = 5\nplayers = 2\nfoods = 3\n')
    with pytest.raises(ConfigError, match=f"{path}.*at most 2 foods"):
        load_experiments(path)


def test_layouts_that_can_get_stuck_warn() -> None:
    with pytest.warns(UserWarning, match="fewer foods"):
        LBFEnvConfig(size=5, players=2, foods=2)  # a first food in the middle blocks all
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        LBFEnvConfig(size=12, players=9, foods=4)


def test_backend_is_a_setting_and_stored_runs_keep_the_package() -> None:
    exps = load_experiments()
    run = exps.resolve("iac", "lbf2")
    assert run.env.backend == "native"
    assert RunConfig.from_json(run.to_json()) == run
    package = exps.resolve("iac", "lbf2", {"env.backend": "lbforaging"})
    assert isinstance(make_vec_env(package.env, 1), LBFVecEnv)
    stored = json.loads(run.to_json())
    del stored["env"]["backend"]  # a run stored before the key existed ran on the package
    assert RunConfig.from_json(json.dumps(stored)).env.backend == "lbforaging"
    with pytest.raises(ConfigError, match="backend.*native.*lbforaging"):
        exps.resolve("iac", "lbf2", {"env.backend": "jax"})
    listed = runner.invoke(app, ["envs"])
    assert listed.exit_code == 0 and listed.output.count("native") == len(PRESETS)
