"""Coin spawn rules at their edges, on both step paths (room tables and array code): the last free
cell of a region is used, and a region without one gets nothing (SPEC 1.1). Large settings such as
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
    assert s.bombs[0].tolist() == [[False, True], [True, True]]


@pytest.mark.parametrize("tables", [True, False], ids=["tables", "arrays"])
def test_a_coin_takes_the_only_free_cell_and_none_spawns_on_a_star(tables: bool) -> None:
    env = env_with(COIN, width=1, tables=tables)
    s = env.state
    s.pos[0] = [(0, 0), (0, 0)]  # both in half 0: a coin may go to row 2 only, the single cell (0, 2)
    s.star[0], s.star_pos[0] = [True, False], [(0, 2), (0, 0)]  # room 0's (0, 2) holds a star
    env.step(np.array([[PULL, UP]]))
    assert s.coin[0].tolist() == [False, True]
    assert tuple(s.coin_pos[0, 1]) == (0, 2)
