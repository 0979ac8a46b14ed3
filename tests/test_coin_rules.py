"""Coin spawn rules at their edges, on both step paths (room tables and array code): the last free
cell of a region is used, and a region without one gets nothing (docs/environments.md). Large settings such as
coin3 step through the array code, so it must hold there too."""

import numpy as np
import pytest

from envs.coin import CoinGatheringVecEnv
from ppdac_core.config import CoinEnvConfig, Lever

UP, PULL = 2, 4
COIN, BOMB = (1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0)


def env_with(effect: tuple[float, ...], width: int, tables: bool) -> CoinGatheringVecEnv:
    """Two agents, a 3-high room (middle row 1), one lever whose own and other effect is `effect`."""
    config = CoinEnvConfig(agents=2, width=width, height=3, levers=(Lever(own=effect, other=effect),))
    env = CoinGatheringVecEnv(config, 1, tables=tables)
    env.reset(seed=0)
    return env


@pytest.mark.parametrize("tables", [True, False], ids=["tables", "arrays"])
def test_a_bomb_takes_the_last_free_middle_cell_and_none_spawns_without_one(tables: bool) -> None:
    env = env_with(BOMB, width=2, tables=tables)
    s = env.state
    s.pos[0] = [(0, 1), (0, 0)]  # agent 0 stands on the middle row, agent 1 above it
    s.bombs[0] = [[False, True], [False, True]]  # room 0: no free middle cell; room 1: only (0, 1)
    env.step(np.array([[PULL, UP]]))  # agent 0 pulls; agent 1's move off the grid is a no-op
    s = env.state
    assert s.bombs[0].tolist() == [[False, True], [True, True]]


@pytest.mark.parametrize("tables", [True, False], ids=["tables", "arrays"])
def test_a_coin_takes_the_only_free_cell_and_none_spawns_on_a_star(tables: bool) -> None:
    env = env_with(COIN, width=1, tables=tables)
    s = env.state
    s.pos[0] = [(0, 0), (0, 0)]  # both in half 0: a coin may go to row 2 only, the single cell (0, 2)
    s.star[0], s.star_pos[0] = [True, False], [(0, 2), (0, 0)]  # room 0's (0, 2) holds a star
    env.step(np.array([[PULL, UP]]))
    s = env.state
    assert s.coin[0].tolist() == [False, True]
    assert tuple(s.coin_pos[0, 1]) == (0, 2)


STAR = (0.0, 0.0, 1.0, 0.0)
RIGHT = 0


@pytest.mark.parametrize("tables", [True, False], ids=["tables", "arrays"])
def test_a_star_is_collected_only_on_its_own_cell(tables: bool) -> None:
    env = env_with(STAR, width=3, tables=tables)
    s = env.state
    s.pos[0] = [(0, 0), (1, 0)]
    s.star[0], s.star_pos[0] = [True, True], [(2, 0), (2, 0)]  # x != y: a swapped coordinate would show
    s.bombs[0] = [[True, False, False], [True, False, False]]
    env.step(np.array([[RIGHT, RIGHT]]))  # agent 0 to (1, 0), beside the star; agent 1 onto it
    s = env.state
    assert s.star[0].tolist() == [True, False]
    assert s.bombs[0].tolist() == [[True, False, False], [False, False, False]]  # the star cleared room 1


@pytest.mark.parametrize("tables", [True, False], ids=["tables", "arrays"])
def test_spawning_a_coin_keeps_the_rooms_star(tables: bool) -> None:
    env = env_with(COIN, width=3, tables=tables)
    s = env.state
    s.star[0], s.star_pos[0] = [True, True], [(1, 0), (2, 0)]
    env.step(np.array([[PULL, UP]]))
    s = env.state
    assert s.coin[0].tolist() == [True, True] and s.star[0].tolist() == [True, True]
    assert s.star_pos[0].tolist() == [[1, 0], [2, 0]]


def test_tables_step_exactly_like_the_array_code_under_random_play() -> None:
    levers = (Lever(own=(0.4, 0.2, 0.3, 0.1), other=(0.3, 0.3, 0.3, 0.1)),)
    config = CoinEnvConfig(agents=2, width=2, height=3, levers=levers, episode_length=50)
    envs = [CoinGatheringVecEnv(config, 16, tables=t) for t in (True, False)]
    for env in envs:
        env.reset(seed=3)
    rng = np.random.default_rng(1)
    for _ in range(120):
        actions = rng.integers(0, config.num_actions, (16, 2))
        (obs_t, rew_t, _, trunc_t, _), (obs_a, rew_a, _, trunc_a, _) = (env.step(actions) for env in envs)
        np.testing.assert_array_equal(obs_t, obs_a)
        np.testing.assert_array_equal(rew_t, rew_a)
        np.testing.assert_array_equal(trunc_t, trunc_a)
    assert envs[0].state.star.any() and envs[0].state.coin.any()  # the play reached stars and coins
