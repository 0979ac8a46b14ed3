"""The vectorised coin-gathering environment against the rules of docs/environments.md.

States are built by hand through `env.state` (a `CoinState`), then stepped, and
the results are checked exactly. Rows: y grows downward, the middle row is
`height // 2`, half 0 is `y <= height // 2`. Actions: 0 right, 1 left, 2 up
(y - 1), 3 down (y + 1), 4 + k pulls lever k.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable

import numpy as np
import pytest
from gymnasium import spaces

from envs.coin import CoinGatheringVecEnv
from ppdac_core.config import CoinEnvConfig, Lever, load_experiments

RIGHT, LEFT, UP, DOWN = range(4)
LEVER0, LEVER1, LEVER2, LEVER3 = 4, 5, 6, 7

# Deterministic effect distributions over [coin, bomb, star, nothing].
P_COIN = (1.0, 0.0, 0.0, 0.0)
P_BOMB = (0.0, 1.0, 0.0, 0.0)
P_STAR = (0.0, 0.0, 1.0, 0.0)
P_NONE = (0.0, 0.0, 0.0, 1.0)


def make_env(
    agents: int = 1,
    width: int = 3,
    height: int = 5,
    levers: tuple[tuple[tuple[float, ...], tuple[float, ...]], ...] = ((P_NONE, P_NONE),),
    num_envs: int = 1,
    seed: int = 0,
    episode_length: int = 100,
    bombs: str = "penalty",
    tables: bool | None = None,
) -> CoinGatheringVecEnv:
    """An env with `levers` given as (own, other) pairs, already reset with `seed`."""
    config = CoinEnvConfig(
        agents=agents,
        width=width,
        height=height,
        levers=tuple(Lever(own=own, other=other) for own, other in levers),
        episode_length=episode_length,
        bombs=bombs,
    )
    env = CoinGatheringVecEnv(config, num_envs, tables=tables)
    env.reset(seed=seed)
    return env


def preset(name: str) -> CoinEnvConfig:
    return load_experiments().envs[name].env


def act(env: CoinGatheringVecEnv, *per_agent: int) -> tuple:
    """Step every copy with the same per-agent actions."""
    actions = np.tile(np.array(per_agent, np.int64), (env.num_envs, 1))
    return env.step(actions)


def room_items(env: CoinGatheringVecEnv, b: int, i: int) -> tuple:
    """(coin cell or None, star cell or None, bomb xs) of room i in copy b."""
    s = env.state
    coin = tuple(int(v) for v in s.coin_pos[b, i]) if s.coin[b, i] else None
    star = tuple(int(v) for v in s.star_pos[b, i]) if s.star[b, i] else None
    return coin, star, tuple(int(x) for x in np.flatnonzero(s.bombs[b, i]))


def empty_room(env: CoinGatheringVecEnv, b: int, i: int) -> bool:
    return room_items(env, b, i) == (None, None, ())


def state_copy(env: CoinGatheringVecEnv) -> dict[str, np.ndarray]:
    s = env.state
    return {k: getattr(s, k).copy() for k in ("pos", "coin", "coin_pos", "star", "star_pos", "bombs", "t")}


def assert_same_state(a: dict, b: dict) -> None:
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


# --------------------------------------------------------------------------- gymnasium names


@pytest.mark.parametrize("name", ["coin2", "coin3", "coin10"])
def test_gymnasium_names_and_spaces_of_presets(name: str) -> None:
    config = preset(name)
    env = CoinGatheringVecEnv(config, num_envs=3)
    n, w, levers = config.agents, config.width, len(config.levers)
    assert env.num_envs == 3
    assert env.num_agents == n
    assert env.obs_dim == 8 + w
    assert env.num_actions == 4 + levers
    assert isinstance(env.single_observation_space, spaces.Box)
    assert env.single_observation_space.shape == (n, 8 + w)
    assert env.single_observation_space.dtype == np.float32
    assert isinstance(env.single_action_space, spaces.MultiDiscrete)
    assert env.single_action_space.nvec.tolist() == [4 + levers] * n


def test_preset_sizes_match_the_documented_games() -> None:
    coin2, coin3, coin10 = preset("coin2"), preset("coin3"), preset("coin10")
    assert (coin2.agents, coin2.width, coin2.height, len(coin2.levers)) == (2, 2, 9, 2)
    assert (coin3.agents, coin3.width, coin3.height, len(coin3.levers)) == (3, 5, 12, 4)
    assert (coin10.agents, coin10.width, coin10.height) == (10, 2, 9)
    assert coin10.levers == (Lever((0, 0, 0, 1), (0.1, 0, 0, 0.9)), Lever((0, 0, 0, 1), (0, 0.1, 0, 0.9)))
    assert coin2.episode_length == coin3.episode_length == coin10.episode_length == 100


def test_presets_bomb_rules_and_penalty_twins() -> None:
    """coin2, coin3 and coin10 block (the authors' code); the _penalty twins differ only in the rule."""
    assert {name: preset(name).bombs for name in ("coin2", "coin3", "coin10")} == dict.fromkeys(
        ("coin2", "coin3", "coin10"), "block"
    )
    experiments = load_experiments()
    for name in ("coin2", "coin3"):
        twin = experiments.envs[f"{name}_penalty"]
        assert twin.env == dataclasses.replace(preset(name), bombs="penalty")
        assert dict(twin.train) == dict(experiments.envs[name].train)
        assert (twin.budget, twin.eval_every) == (experiments.envs[name].budget, experiments.envs[name].eval_every)


def test_observations_stay_inside_the_observation_space() -> None:
    config = preset("coin3")
    env = CoinGatheringVecEnv(config, num_envs=8)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(3)
    for _ in range(150):
        obs, *_ = env.step(rng.integers(0, env.num_actions, (8, config.agents)))
        assert all(env.single_observation_space.contains(o) for o in obs)


# --------------------------------------------------------------------------- start and observation


def test_reset_puts_every_agent_at_origin_in_an_empty_room() -> None:
    env = make_env(agents=3, width=5, height=12, num_envs=4)
    obs, infos = env.reset(seed=1)
    assert infos == {}
    assert obs.shape == (4, 3, 13) and obs.dtype == np.float32
    np.testing.assert_array_equal(obs, 0.0)
    s = env.state
    np.testing.assert_array_equal(s.pos, 0)
    assert not s.coin.any() and not s.star.any() and not s.bombs.any()
    np.testing.assert_array_equal(s.t, 0)


def test_observation_layout_with_coin_star_and_bombs() -> None:
    env = make_env(agents=2, width=4, height=7, num_envs=1)
    s = env.state
    s.pos[0, 0] = (1, 2)
    s.coin[0, 0], s.coin_pos[0, 0] = True, (3, 5)
    s.star[0, 0], s.star_pos[0, 0] = True, (0, 0)
    s.bombs[0, 0] = [True, False, False, True]
    # room 1: nothing present, but junk in the item cells must not show
    s.pos[0, 1] = (2, 6)
    s.coin_pos[0, 1] = (3, 3)
    s.star_pos[0, 1] = (1, 1)
    obs = env.observe()
    assert obs.shape == (1, 2, 12) and obs.dtype == np.float32
    #                                x  y  coin dx dy star dx  dy  bombs
    np.testing.assert_array_equal(obs[0, 0], [1, 2, 1, 2, 3, 1, -1, -2, 1, 0, 0, 1])
    np.testing.assert_array_equal(obs[0, 1], [2, 6, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0])


def test_step_returns_observation_of_new_state() -> None:
    env = make_env(agents=1, width=3, height=5)
    s = env.state
    s.coin[0, 0], s.coin_pos[0, 0] = True, (2, 4)
    obs, rewards, terminated, truncated, infos = act(env, DOWN)
    s = env.state
    assert obs.shape == (1, 1, 11) and obs.dtype == np.float32
    assert rewards.shape == (1, 1) and rewards.dtype == np.float32
    assert terminated.shape == truncated.shape == (1,)
    assert terminated.dtype == truncated.dtype == bool
    np.testing.assert_array_equal(obs[0, 0], [0, 1, 1, 2, 3, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(obs, env.observe())
    assert infos == {}


# --------------------------------------------------------------------------- moves and walls


@pytest.mark.parametrize(
    ("action", "expected"), [(RIGHT, (2, 2)), (LEFT, (0, 2)), (UP, (1, 1)), (DOWN, (1, 3))]
)
def test_move_directions(action: int, expected: tuple[int, int]) -> None:
    env = make_env(width=3, height=5)
    env.state.pos[0, 0] = (1, 2)
    act(env, action)
    assert tuple(env.state.pos[0, 0]) == expected


@pytest.mark.parametrize(
    ("start", "action"),
    [((2, 1), RIGHT), ((0, 3), LEFT), ((1, 0), UP), ((1, 4), DOWN)],
)
def test_move_off_grid_is_a_no_op(start: tuple[int, int], action: int) -> None:
    env = make_env(width=3, height=5)
    env.state.pos[0, 0] = start
    obs, rewards, *_ = act(env, action)
    assert tuple(env.state.pos[0, 0]) == start
    assert tuple(obs[0, 0, :2]) == start
    assert rewards[0, 0] == 0.0


@pytest.mark.parametrize("corner", [(0, 0), (2, 0), (0, 4), (2, 4)])
def test_corners_block_both_outward_moves(corner: tuple[int, int]) -> None:
    x, y = corner
    outward = [LEFT if x == 0 else RIGHT, UP if y == 0 else DOWN]
    for action in outward:
        env = make_env(width=3, height=5)
        env.state.pos[0, 0] = corner
        act(env, action)
        assert tuple(env.state.pos[0, 0]) == corner


def test_one_cell_wide_room_blocks_sideways_moves() -> None:
    env = make_env(width=1, height=3)
    env.state.pos[0, 0] = (0, 1)
    act(env, RIGHT)
    act(env, LEFT)
    assert tuple(env.state.pos[0, 0]) == (0, 1)


def test_lever_actions_do_not_move_the_agent() -> None:
    env = make_env(agents=2, width=3, height=5, levers=((P_NONE, P_NONE),) * 2)
    env.state.pos[0] = [(1, 2), (2, 4)]
    for _ in range(3):
        act(env, LEVER0, LEVER1)
        act(env, LEVER1, LEVER0)
    np.testing.assert_array_equal(env.state.pos[0], [(1, 2), (2, 4)])


# --------------------------------------------------------------------------- collecting


def test_entering_a_coin_pays_one_and_removes_it() -> None:
    env = make_env(agents=2, width=3, height=5)
    s = env.state
    s.pos[0] = [(1, 2), (0, 0)]
    s.coin[0] = True
    s.coin_pos[0] = [(2, 2), (2, 4)]
    obs, rewards, *_ = act(env, RIGHT, RIGHT)
    s = env.state
    np.testing.assert_array_equal(rewards, [[1.0, 0.0]])
    assert not s.coin[0, 0] and s.coin[0, 1]
    np.testing.assert_array_equal(obs[0, 0, 2:5], 0.0)
    # walking on over the empty cell pays nothing more
    _, rewards, *_ = act(env, LEFT, LEFT)
    s = env.state
    np.testing.assert_array_equal(rewards, [[0.0, 0.0]])


def test_penalty_entering_a_bomb_costs_half_and_removes_only_that_bomb() -> None:
    env = make_env(agents=2, width=4, height=5, bombs="penalty")  # middle row y = 2
    s = env.state
    s.pos[0] = [(1, 1), (1, 1)]
    s.bombs[0] = [True, True, True, False]
    obs, rewards, *_ = act(env, DOWN, RIGHT)
    s = env.state
    np.testing.assert_array_equal(rewards, [[-0.5, 0.0]])
    np.testing.assert_array_equal(s.bombs[0, 0], [True, False, True, False])
    np.testing.assert_array_equal(s.bombs[0, 1], [True, True, True, False])
    np.testing.assert_array_equal(obs[0, 0, 8:], [1, 0, 1, 0])
    # moving along the middle row onto the next bomb costs again
    _, rewards, *_ = act(env, RIGHT, LEFT)
    s = env.state
    np.testing.assert_array_equal(rewards, [[-0.5, 0.0]])
    np.testing.assert_array_equal(s.bombs[0, 0], [True, False, False, False])


def test_entering_a_star_clears_that_rooms_bombs_and_pays_nothing() -> None:
    env = make_env(agents=2, width=3, height=5)
    s = env.state
    s.pos[0] = [(0, 0), (0, 0)]
    s.star[0], s.star_pos[0] = True, [(1, 0), (2, 0)]
    s.bombs[0] = True
    obs, rewards, *_ = act(env, RIGHT, RIGHT)
    s = env.state
    np.testing.assert_array_equal(rewards, [[0.0, 0.0]])
    assert not s.star[0, 0] and not s.bombs[0, 0].any()
    # the other room keeps its star and its bombs
    assert s.star[0, 1] and s.bombs[0, 1].all()
    np.testing.assert_array_equal(obs[0, 0, 5:], 0.0)
    np.testing.assert_array_equal(obs[0, 1, 5:8], [1, 1, 0])
    np.testing.assert_array_equal(obs[0, 1, 8:], 1.0)


def test_items_in_other_rooms_at_the_entered_cell_are_not_collected() -> None:
    env = make_env(agents=2, width=3, height=5)
    s = env.state
    s.pos[0] = [(1, 1), (0, 4)]
    s.coin[0, 1], s.coin_pos[0, 1] = True, (1, 2)  # room 1's coin at the cell agent 0 enters
    s.bombs[0, 1, 1] = True
    _, rewards, *_ = act(env, DOWN, UP)
    s = env.state
    np.testing.assert_array_equal(rewards, [[0.0, 0.0]])
    assert s.coin[0, 1] and s.bombs[0, 1, 1]


# --------------------------------------------------------------------------- bombs: block and penalty

BOMB_ENTRIES = {DOWN: (1, 1), UP: (1, 3), RIGHT: (0, 2), LEFT: (2, 2)}
"""3 x 5 room, middle row 2, a bomb at (1, 2): the cell each move enters it from."""


@pytest.mark.parametrize("tables", [True, False], ids=["tables", "arrays"])
@pytest.mark.parametrize("bombs", ["block", "penalty"])
@pytest.mark.parametrize("action", list(BOMB_ENTRIES))
def test_moving_into_a_bomb_from_every_side(action: int, bombs: str, tables: bool) -> None:
    """block: the move is a no-op with reward 0 and the bomb stays; penalty: -0.5 and the bomb goes."""
    env = make_env(agents=2, width=3, height=5, bombs=bombs, tables=tables)
    s = env.state
    start = BOMB_ENTRIES[action]
    s.pos[0] = [start, start]
    s.bombs[0] = [[True, True, True], [False, False, False]]  # room 1: the same move, no bombs
    s.bombs[0, 0, start[0]] = start[1] != 2  # an agent on the middle row stands on a free cell
    before = env.observe()
    obs, rewards, *_ = act(env, action, action)
    s = env.state
    assert tuple(s.pos[0, 1]) == (1, 2) and rewards[0, 1] == 0.0
    if bombs == "block":
        assert tuple(s.pos[0, 0]) == start and rewards[0, 0] == 0.0
        np.testing.assert_array_equal(obs[0, 0], before[0, 0])
        for _ in range(5):  # bumping again changes nothing either
            _, rewards, *_ = act(env, action, UP)
            s = env.state
            assert tuple(s.pos[0, 0]) == start and rewards[0, 0] == 0.0 and s.bombs[0, 0, 1]
    else:
        assert tuple(s.pos[0, 0]) == (1, 2) and rewards[0, 0] == -0.5
        assert not s.bombs[0, 0, 1] and obs[0, 0, 9] == 0.0


@pytest.mark.parametrize("tables", [True, False], ids=["tables", "arrays"])
def test_block_a_star_clears_the_bombs_and_opens_the_way(tables: bool) -> None:
    env = make_env(width=3, height=5, bombs="block", tables=tables)
    s = env.state
    s.pos[0, 0] = (0, 1)
    s.bombs[0, 0] = True
    s.star[0, 0], s.star_pos[0, 0] = True, (1, 0)
    s.coin[0, 0], s.coin_pos[0, 0] = True, (1, 4)
    walk = [(DOWN, (0, 1), 0.0), (UP, (0, 0), 0.0), (RIGHT, (1, 0), 0.0), (DOWN, (1, 1), 0.0),
            (DOWN, (1, 2), 0.0), (DOWN, (1, 3), 0.0), (DOWN, (1, 4), 1.0)]
    for action, cell, reward in walk:
        _, rewards, *_ = act(env, action)
        s = env.state
        assert (tuple(s.pos[0, 0]), rewards[0, 0]) == (cell, reward), action
        if cell == (1, 0):
            assert not s.star[0, 0] and not s.bombs[0, 0].any()


def test_block_a_sealed_coin2_room_stays_sealed_until_the_episode_ends() -> None:
    """coin2 has no star: two bombs keep agent 1 in its upper half, away from every coin it is given."""
    env = CoinGatheringVecEnv(preset("coin2"), num_envs=512)
    env.reset(seed=4)
    s = env.state
    s.bombs[:, 1] = True
    s.pos[:, 1] = np.stack([np.arange(512) % 2, np.arange(512) % 4], -1)
    gen = np.random.default_rng(4)
    for _ in range(99):
        actions = np.stack([gen.integers(4, 6, 512), gen.integers(0, 6, 512)], -1)
        _, rewards, _, truncated, _ = env.step(actions)
        s = env.state
        assert not truncated.any() and (rewards[:, 1] == 0).all()
        assert (s.pos[:, 1, 1] < 4).all() and s.bombs[:, 1].all()
    assert s.coin[:, 1].mean() > 0.9  # agent 0 did hand it coins, out of reach
    _, _, _, truncated, _ = env.step(actions)
    s = env.state
    assert truncated.all() and not s.bombs.any() and not s.pos.any()


# --------------------------------------------------------------------------- levers: effects and rooms


def test_lever_own_effect_to_puller_and_other_effect_to_every_other_room() -> None:
    env = make_env(agents=3, width=3, height=7, levers=((P_COIN, P_BOMB),), num_envs=5)
    obs, rewards, *_ = act(env, UP, LEVER0, LEFT)  # agent 1 pulls; others stay put at (0, 0)
    s = env.state
    s = env.state
    np.testing.assert_array_equal(rewards, 0.0)
    assert s.coin[:, 1].all() and not s.coin[:, [0, 2]].any()
    assert not s.bombs[:, 1].any()
    np.testing.assert_array_equal(s.bombs[:, [0, 2]].sum(-1), 1)
    assert not s.star.any()
    np.testing.assert_array_equal(obs[:, 1, 2], 1.0)
    np.testing.assert_array_equal(obs[:, [0, 2], 8:].sum(-1), 1.0)


def test_lever_with_star_effects() -> None:
    env = make_env(agents=3, width=3, height=7, levers=((P_STAR, P_NONE), (P_NONE, P_STAR)), num_envs=5)
    act(env, LEVER0, UP, UP)
    s = env.state
    s = env.state
    assert s.star[:, 0].all() and not s.star[:, 1:].any()
    act(env, UP, UP, LEVER1)
    s = env.state
    assert s.star[:, :2].all() and not s.star[:, 2].any()
    assert not s.coin.any() and not s.bombs.any()


def test_lever_with_nothing_effects_changes_nothing() -> None:
    env = make_env(agents=3, width=3, height=7, levers=((P_NONE, P_NONE),), num_envs=3)
    before = state_copy(env)
    act(env, LEVER0, LEVER0, LEVER0)
    after = state_copy(env)
    before["t"] += 1
    assert_same_state(before, after)


def test_other_effect_is_one_shared_draw_for_all_other_rooms() -> None:
    # mixed `other` distribution: every other room of a copy gets the same effect type
    mixed = (1 / 3, 1 / 3, 1 / 3, 0.0)
    env = make_env(agents=4, width=3, height=7, levers=((P_NONE, mixed),), num_envs=300, seed=5)
    act(env, LEVER0, UP, UP, UP)
    s = env.state
    s = env.state
    kind = np.stack([s.coin[:, 1:], s.bombs[:, 1:].any(-1), s.star[:, 1:]], -1)  # (B, 3 rooms, 3 kinds)
    np.testing.assert_array_equal(kind.sum(-1), 1)  # exactly one effect per room
    assert (kind == kind[:, :1]).all()  # the same effect in every other room
    assert all(kind[:, 0, j].any() for j in range(3))  # and the draw does vary across copies


def test_coin2_preset_levers() -> None:
    env = CoinGatheringVecEnv(preset("coin2"), num_envs=2)
    env.reset(seed=0)
    act(env, LEVER0, UP)  # lever 1: nothing here, a coin for the other
    s = env.state
    s = env.state
    assert s.coin[:, 1].all() and not s.coin[:, 0].any() and not s.bombs.any()
    act(env, UP, LEVER1)  # lever 2: nothing here, a bomb for the other
    s = env.state
    np.testing.assert_array_equal(s.bombs[:, 0].sum(-1), 1)
    assert not s.bombs[:, 1].any() and not s.coin[:, 0].any() and not s.star.any()


# --------------------------------------------------------------------------- levers: where items spawn


def spawned_cells(env: CoinGatheringVecEnv, kind: str, room: int) -> set[tuple[int, int]]:
    s = env.state
    present = getattr(s, kind)[:, room]
    assert present.all(), f"a {kind} should have spawned in room {room} of every copy"
    return {tuple(int(v) for v in c) for c in getattr(s, kind + "_pos")[:, room]}


def test_coin_spawns_in_lower_half_when_agent_in_upper_half() -> None:
    # height 7: middle 3, agent in half 0 -> coin in rows 4..6
    env = make_env(width=3, height=7, levers=((P_COIN, P_NONE),), num_envs=400)
    env.state.pos[:, 0] = (1, 1)
    act(env, LEVER0)
    cells = spawned_cells(env, "coin", 0)
    assert cells == {(x, y) for x in range(3) for y in (4, 5, 6)}


def test_coin_spawns_in_lower_half_when_agent_on_middle_row() -> None:
    env = make_env(width=3, height=7, levers=((P_COIN, P_NONE),), num_envs=400)
    env.state.pos[:, 0] = (2, 3)  # the middle row counts as half 0
    act(env, LEVER0)
    assert spawned_cells(env, "coin", 0) == {(x, y) for x in range(3) for y in (4, 5, 6)}


def test_coin_spawns_in_upper_half_when_agent_in_lower_half() -> None:
    env = make_env(width=3, height=7, levers=((P_COIN, P_NONE),), num_envs=400)
    env.state.pos[:, 0] = (0, 4)
    act(env, LEVER0)
    assert spawned_cells(env, "coin", 0) == {(x, y) for x in range(3) for y in (0, 1, 2)}


def test_coin_rows_with_even_height() -> None:
    # height 6: middle 3; half 0 is rows 0..3, coin rows for half 0 are 4..5, for half 1 rows 0..2
    env = make_env(width=2, height=6, levers=((P_COIN, P_NONE),), num_envs=300)
    env.state.pos[:, 0] = (0, 3)
    act(env, LEVER0)
    assert spawned_cells(env, "coin", 0) == {(x, y) for x in range(2) for y in (4, 5)}
    env = make_env(width=2, height=6, levers=((P_COIN, P_NONE),), num_envs=300)
    env.state.pos[:, 0] = (1, 4)
    act(env, LEVER0)
    assert spawned_cells(env, "coin", 0) == {(x, y) for x in range(2) for y in (0, 1, 2)}


def test_star_spawns_in_agents_own_half_excluding_middle_row() -> None:
    env = make_env(width=3, height=7, levers=((P_STAR, P_NONE),), num_envs=400)
    env.state.pos[:, 0] = (1, 3)  # middle row: half 0 -> star rows 0..2
    act(env, LEVER0)
    assert spawned_cells(env, "star", 0) == {(x, y) for x in range(3) for y in (0, 1, 2)}
    env = make_env(width=3, height=7, levers=((P_STAR, P_NONE),), num_envs=400)
    env.state.pos[:, 0] = (1, 5)  # half 1 -> star rows 4..6, not the agent's cell
    act(env, LEVER0)
    assert spawned_cells(env, "star", 0) == {(x, y) for x in range(3) for y in (4, 5, 6)} - {(1, 5)}


def test_bomb_spawns_only_in_middle_row() -> None:
    env = make_env(width=4, height=7, levers=((P_BOMB, P_NONE),), num_envs=400)
    env.state.pos[:, 0] = (0, 0)
    obs, *_ = act(env, LEVER0)
    s = env.state
    s = env.state
    np.testing.assert_array_equal(s.bombs[:, 0].sum(-1), 1)
    counts = s.bombs[:, 0].sum(0)
    assert (counts > 0).all()  # every middle-row cell is used by some copy
    np.testing.assert_array_equal(obs[:, 0, 8:], s.bombs[:, 0])
    assert not s.coin.any() and not s.star.any()


def test_bomb_never_spawns_on_agents_cell() -> None:
    env = make_env(width=2, height=5, levers=((P_BOMB, P_NONE),), num_envs=100)
    env.state.pos[:, 0] = (0, 2)  # on the middle row
    act(env, LEVER0)
    np.testing.assert_array_equal(env.state.bombs[:, 0], [[False, True]] * 100)


def test_coin_never_spawns_on_star_or_agent_cell() -> None:
    # half 1 agent: coin rows 0..1 of a 2-wide, 5-high room; the star and the agent block 2 of 4 cells
    env = make_env(width=2, height=5, levers=((P_COIN, P_NONE),), num_envs=200)
    s = env.state
    s.pos[:, 0] = (0, 3)
    s.star[:, 0], s.star_pos[:, 0] = True, (1, 0)
    act(env, LEVER0)
    s = env.state
    assert spawned_cells(env, "coin", 0) == {(0, 0), (0, 1), (1, 1)}


def test_star_never_spawns_on_coin_or_agent_cell() -> None:
    # the agent walked into the coin's half: the star (same half) must avoid the coin
    env = make_env(width=2, height=5, levers=((P_STAR, P_NONE),), num_envs=200)
    s = env.state
    s.pos[:, 0] = (0, 4)
    s.coin[:, 0], s.coin_pos[:, 0] = True, (0, 3)
    act(env, LEVER0)
    s = env.state
    assert spawned_cells(env, "star", 0) == {(1, 3), (1, 4)}
    np.testing.assert_array_equal(s.coin_pos[:, 0], [(0, 3)] * 200)


def test_bomb_never_spawns_on_an_existing_bomb() -> None:
    env = make_env(width=3, height=5, levers=((P_BOMB, P_NONE),), num_envs=50)
    s = env.state
    s.bombs[:, 0] = [True, False, True]
    act(env, LEVER0)
    s = env.state
    np.testing.assert_array_equal(s.bombs[:, 0], True)


def test_nothing_spawns_when_no_empty_cell_is_left() -> None:
    # 1 x 3 room (middle row 1): the coin and star halves and the middle row are single cells
    env = make_env(width=1, height=3, levers=((P_BOMB, P_NONE),))
    s = env.state
    s.pos[0, 0] = (0, 1)  # on the only middle-row cell
    act(env, LEVER0)
    s = env.state
    assert not s.bombs.any()

    env = make_env(width=1, height=3, levers=((P_STAR, P_NONE),))
    s = env.state
    s.pos[0, 0] = (0, 2)  # half 1: the only star cell is the agent's own
    act(env, LEVER0)
    s = env.state
    assert not s.star.any()

    env = make_env(width=1, height=3, levers=((P_COIN, P_NONE),))
    s = env.state
    s.pos[0, 0] = (0, 1)  # half 0: the only coin cell is (0, 2), here held by a star
    s.star[0, 0], s.star_pos[0, 0] = True, (0, 2)
    act(env, LEVER0)
    s = env.state
    assert not s.coin.any()
    assert s.star[0, 0] and tuple(s.star_pos[0, 0]) == (0, 2)
    s.star[0, 0] = False  # once the cell is empty the coin spawns there
    act(env, LEVER0)
    s = env.state
    assert s.coin[0, 0] and tuple(s.coin_pos[0, 0]) == (0, 2)


def test_full_middle_row_stops_bomb_spawns_but_not_other_rooms() -> None:
    env = make_env(agents=3, width=2, height=5, levers=((P_BOMB, P_BOMB),), num_envs=4)
    s = env.state
    s.bombs[:, 0] = True
    s.bombs[:, 1] = [True, False]
    act(env, LEVER0, UP, UP)
    s = env.state
    np.testing.assert_array_equal(s.bombs[:, 0], True)
    np.testing.assert_array_equal(s.bombs[:, 1], True)
    np.testing.assert_array_equal(s.bombs[:, 2].sum(-1), 1)


# --------------------------------------------------------------------------- levers: coins and stars already present


def test_own_coin_spawn_does_nothing_when_room_already_has_a_coin() -> None:
    env = make_env(width=3, height=7, levers=((P_COIN, P_NONE),), num_envs=20)
    s = env.state
    s.coin[:, 0], s.coin_pos[:, 0] = True, (2, 6)
    for _ in range(3):
        act(env, LEVER0)
        s = env.state
    assert s.coin[:, 0].all()
    np.testing.assert_array_equal(s.coin_pos[:, 0], [(2, 6)] * 20)


@pytest.mark.parametrize("holder", [1, 2])
def test_coin_spawn_skips_only_rooms_that_hold_a_coin(holder: int) -> None:
    # The reference code stopped at the first room holding a coin; here only that room is skipped.
    env = make_env(agents=4, width=3, height=7, levers=((P_COIN, P_COIN),), num_envs=10)
    s = env.state
    s.coin[:, holder], s.coin_pos[:, holder] = True, (1, 5)
    act(env, LEVER0, UP, UP, UP)
    s = env.state
    assert s.coin.all()
    np.testing.assert_array_equal(s.coin_pos[:, holder], [(1, 5)] * 10)


def test_coin_spawn_reaches_later_rooms_when_puller_room_holds_a_coin() -> None:
    env = make_env(agents=3, width=3, height=7, levers=((P_COIN, P_COIN),), num_envs=10)
    s = env.state
    s.coin[:, 0], s.coin_pos[:, 0] = True, (0, 6)
    act(env, LEVER0, UP, UP)
    s = env.state
    assert s.coin.all()
    np.testing.assert_array_equal(s.coin_pos[:, 0], [(0, 6)] * 10)


def test_new_star_replaces_the_old_one() -> None:
    env = make_env(agents=2, width=3, height=7, levers=((P_STAR, P_STAR),), num_envs=200)
    s = env.state
    s.pos[:, :] = (0, 0)
    s.star[:, :], s.star_pos[:, :] = True, (1, 1)
    act(env, LEVER0, UP)
    s = env.state
    assert s.star.all()  # still one star per room (a flag and one cell)
    allowed = {(x, y) for x in range(3) for y in range(3)} - {(0, 0)}
    for room in range(2):
        cells = [tuple(int(v) for v in c) for c in s.star_pos[:, room]]
        assert set(cells) <= allowed
        assert any(c != (1, 1) for c in cells)  # the star moved in some copies: a new one was drawn


# --------------------------------------------------------------------------- levers: timing and order


def test_levers_act_after_all_agents_moved() -> None:
    # agent 1 steps from the middle row (half 0) into half 1 while agent 0 pulls a coin-for-others
    # lever: the coin must land in the half agent 1 is in AFTER the move (rows 0..2)
    env = make_env(agents=2, width=3, height=7, levers=((P_NONE, P_COIN),), num_envs=300)
    s = env.state
    s.pos[:, 1] = (1, 3)
    act(env, LEVER0, DOWN)
    s = env.state
    assert spawned_cells(env, "coin", 1) == {(x, y) for x in range(3) for y in (0, 1, 2)}


def test_spawn_avoids_the_cell_an_agent_moved_into_this_step() -> None:
    # 1 x 3 room: the only middle-row cell is the one agent 1 steps onto
    env = make_env(agents=3, width=1, height=3, levers=((P_NONE, P_BOMB),), num_envs=3)
    s = env.state
    _, rewards, *_ = act(env, LEVER0, DOWN, UP)
    s = env.state
    np.testing.assert_array_equal(s.pos[:, 1], [(0, 1)] * 3)
    assert not s.bombs[:, 1].any()  # agent 1 now occupies the cell
    assert s.bombs[:, 2, 0].all()  # agent 2 stayed at (0, 0): its room got the bomb
    np.testing.assert_array_equal(rewards, 0.0)  # nothing was collected: spawns come after moves


def test_item_spawned_next_to_agent_is_not_collected_in_the_same_step() -> None:
    env = make_env(agents=2, width=2, height=3, levers=((P_NONE, P_BOMB),), num_envs=50, bombs="penalty")
    s = env.state
    s.pos[:, 1] = (0, 0)
    _, rewards, *_ = act(env, LEVER0, DOWN)  # agent 1 moves to (0, 1); the bomb can only go to (1, 1)
    s = env.state
    np.testing.assert_array_equal(s.bombs[:, 1], [[False, True]] * 50)
    np.testing.assert_array_equal(rewards, 0.0)
    _, rewards, *_ = act(env, UP, RIGHT)
    s = env.state
    np.testing.assert_array_equal(rewards[:, 1], -0.5)


def test_levers_pulled_together_act_in_agent_order() -> None:
    # Agents 0 and 1 both spawn a coin into room 2, which can hold only one: the
    # coin agent 0's pull places (first in agent order) must be the one that stays.
    levers = ((P_NONE, P_COIN),)

    def coin_of_room_2(*actions: int) -> np.ndarray:
        env = make_env(agents=3, width=3, height=7, levers=levers, num_envs=64, seed=11)
        act(env, *actions)
        assert env.state.coin[:, 2].all()
        return env.state.coin_pos[:, 2].copy()

    first_only = coin_of_room_2(LEVER0, UP, UP)
    second_only = coin_of_room_2(UP, LEVER0, UP)
    together = coin_of_room_2(LEVER0, LEVER0, UP)
    assert (first_only != second_only).any(), "the two pulls must draw different cells somewhere"
    np.testing.assert_array_equal(together, first_only)


# --------------------------------------------------------------------------- levers: frequencies and uniformity


def test_coin3_lever_effect_frequencies() -> None:
    config = preset("coin3")
    env = CoinGatheringVecEnv(config, num_envs=6000)
    env.reset(seed=2024)
    n_levers = len(config.levers)
    lever_of_copy = np.arange(env.num_envs) % n_levers
    own_counts = np.zeros((n_levers, 4))
    other_counts = np.zeros((n_levers, 4))
    joint_coin_bomb = 0  # lever 3 (index 2): own coin AND other bomb, P = 0.5 * 0.5
    for step in range(3):
        env.state.reset_where(np.ones(env.num_envs, bool))
        puller = step % 3
        actions = np.full((env.num_envs, 3), UP)  # at (0, 0): a no-op
        actions[:, puller] = 4 + lever_of_copy
        env.step(actions)
        s = env.state
        s = env.state
        kinds = np.stack([s.coin, s.bombs.any(-1), s.star], -1)  # (B, N, 3)
        assert (kinds.sum(-1) <= 1).all()
        effect = np.where(kinds.any(-1), kinds.argmax(-1), 3)  # (B, N) in 0..3
        others = [j for j in range(3) if j != puller]
        assert (effect[:, others[0]] == effect[:, others[1]]).all()
        for k in range(n_levers):
            rows = lever_of_copy == k
            own_counts[k] += np.bincount(effect[rows, puller], minlength=4)
            other_counts[k] += np.bincount(effect[rows, others[0]], minlength=4)
        rows = lever_of_copy == 2
        joint_coin_bomb += int(((effect[rows, puller] == 0) & (effect[rows, others[0]] == 1)).sum())
    n = own_counts.sum(1)[0]
    assert n == 3 * 6000 / n_levers
    for counts, dists in ((own_counts, [lv.own for lv in config.levers]), (other_counts, [lv.other for lv in config.levers])):
        for k, p in enumerate(dists):
            p = np.array(p)
            freq = counts[k] / n
            se = np.sqrt(p * (1 - p) / n)
            np.testing.assert_array_equal(freq[p == 0], 0.0)  # impossible effects never happen
            np.testing.assert_array_equal(freq[p == 1], 1.0)
            assert (np.abs(freq - p) <= 4 * se + 1e-12).all(), (k, freq, p)
    p = 0.25
    assert abs(joint_coin_bomb / n - p) <= 4 * np.sqrt(p * (1 - p) / n)


def test_spawn_cells_are_uniform_over_empty_cells() -> None:
    # coin3 room (5 x 12, middle 6): agent at (0, 0) -> coin in rows 7..11 (25 cells),
    # star in rows 0..5 minus the agent's cell (29 cells)
    levers = ((P_COIN, P_NONE), (P_STAR, P_NONE))
    env = make_env(agents=1, width=5, height=12, levers=levers, num_envs=6000, seed=7)
    act(env, LEVER0)
    s = env.state
    act(env, LEVER1)
    s = env.state
    s = env.state
    for present, where, cells in (
        (s.coin[:, 0], s.coin_pos[:, 0], [(x, y) for y in range(7, 12) for x in range(5)]),
        (s.star[:, 0], s.star_pos[:, 0], [(x, y) for y in range(0, 6) for x in range(5) if (x, y) != (0, 0)]),
    ):
        assert present.all()
        flat = where[:, 1] * 5 + where[:, 0]
        counts = np.bincount(flat, minlength=60)
        allowed = np.zeros(60, bool)
        allowed[[y * 5 + x for x, y in cells]] = True
        np.testing.assert_array_equal(counts[~allowed], 0)
        p = 1 / len(cells)
        expected, sd = 6000 * p, np.sqrt(6000 * p * (1 - p))
        assert (np.abs(counts[allowed] - expected) <= 4 * sd).all(), counts[allowed]


# --------------------------------------------------------------------------- episode end


def test_truncation_after_100_steps_with_autoreset() -> None:
    env = make_env(agents=2, width=3, height=5, num_envs=2)
    for step in range(99):
        _, _, terminated, truncated, infos = act(env, DOWN, RIGHT)
        s = env.state
        assert not terminated.any() and not truncated.any() and "final_obs" not in infos
        assert (env.state.t == step + 1).all()
    s = env.state
    np.testing.assert_array_equal(s.pos, [[(0, 4), (2, 0)]] * 2)
    s.coin[:, 1], s.coin_pos[:, 1] = True, (2, 1)
    s.bombs[:, 0, 1] = True
    obs, rewards, terminated, truncated, infos = act(env, RIGHT, DOWN)  # step 100: agent 1 collects
    s = env.state
    np.testing.assert_array_equal(terminated, [False, False])
    np.testing.assert_array_equal(truncated, [True, True])
    np.testing.assert_array_equal(rewards, [[0.0, 1.0]] * 2)  # the last step's rewards still count
    np.testing.assert_array_equal(infos["_final_obs"], [True, True])
    final = infos["final_obs"]
    assert final.shape == (2, 2, 11)
    last = np.zeros((2, 11), np.float32)
    last[0, :2] = (1, 4)
    last[0, 8:] = (0, 1, 0)
    last[1, :2] = (2, 1)
    np.testing.assert_array_equal(final, [last, last])
    np.testing.assert_array_equal(obs, 0.0)  # the first observation of the new episode
    np.testing.assert_array_equal(s.pos, 0)
    assert not s.coin.any() and not s.star.any() and not s.bombs.any()
    np.testing.assert_array_equal(s.t, 0)
    # the new episode runs its own 100 steps
    _, _, _, truncated, infos = act(env, DOWN, DOWN)
    s = env.state
    assert not truncated.any() and "final_obs" not in infos


def test_truncation_resets_only_the_copies_that_ended() -> None:
    env = make_env(agents=1, width=3, height=5, num_envs=3)
    s = env.state
    s.t[:] = [99, 50, 99]
    s.pos[:, 0] = [(1, 1), (1, 1), (2, 2)]
    s.coin[:, 0], s.coin_pos[:, 0] = True, (0, 4)
    obs, _, terminated, truncated, infos = act(env, RIGHT)
    s = env.state
    np.testing.assert_array_equal(truncated, [True, False, True])
    assert not terminated.any()
    np.testing.assert_array_equal(infos["_final_obs"], [True, False, True])
    np.testing.assert_array_equal(infos["final_obs"][0, 0, :5], [2, 1, 1, -2, 3])
    np.testing.assert_array_equal(infos["final_obs"][2, 0, :5], [2, 2, 1, -2, 2])  # wall bump at x = 2
    np.testing.assert_array_equal(obs[[0, 2]], 0.0)
    np.testing.assert_array_equal(obs[1, 0, :5], [2, 1, 1, -2, 3])
    np.testing.assert_array_equal(s.t, [0, 51, 0])
    assert s.coin.tolist() == [[False], [True], [False]]


def test_episode_length_comes_from_config() -> None:
    env = make_env(episode_length=3)
    truncs = [bool(act(env, DOWN)[3][0]) for _ in range(7)]
    assert truncs == [False, False, True, False, False, True, False]


# --------------------------------------------------------------------------- isolation, seeding, vectorisation


def random_state(env: CoinGatheringVecEnv, rng: np.random.Generator) -> None:
    """Fill every room with random positions and items (hand-built, not necessarily reachable)."""
    s = env.state
    b, n, w, h = env.num_envs, env.num_agents, env.width, env.height
    s.pos = np.stack([rng.integers(0, w, (b, n)), rng.integers(0, h, (b, n))], -1)
    s.coin = rng.random((b, n)) < 0.7
    s.coin_pos = np.stack([rng.integers(0, w, (b, n)), rng.integers(0, h, (b, n))], -1)
    s.star = rng.random((b, n)) < 0.7
    s.star_pos = np.stack([rng.integers(0, w, (b, n)), rng.integers(0, h, (b, n))], -1)
    s.bombs = rng.random((b, n, w)) < 0.4
    s.t = rng.integers(0, 100, b)


def test_rooms_are_isolated() -> None:
    # changing agent 1's room and actions never changes what agent 0 or agent 2 sees or earns
    rng = np.random.default_rng(0)
    a = make_env(agents=3, width=4, height=7, levers=((P_COIN, P_BOMB),), num_envs=16)
    b = make_env(agents=3, width=4, height=7, levers=((P_COIN, P_BOMB),), num_envs=16)
    random_state(a, rng)
    random_state(b, rng)
    for field in ("pos", "coin", "coin_pos", "star", "star_pos", "bombs"):
        getattr(b.state, field)[:, [0, 2]] = getattr(a.state, field)[:, [0, 2]]
    b.state.t[:] = a.state.t
    for _ in range(60):
        moves = rng.integers(0, 4, (16, 3))
        other = moves.copy()
        other[:, 1] = rng.integers(0, 4, 16)
        obs_a, rew_a, *_ = a.step(moves)
        obs_b, rew_b, *_ = b.step(other)
        np.testing.assert_array_equal(obs_a[:, [0, 2]], obs_b[:, [0, 2]])
        np.testing.assert_array_equal(rew_a[:, [0, 2]], rew_b[:, [0, 2]])


def run_episode(env: CoinGatheringVecEnv, seed: int, steps: int = 150) -> list[np.ndarray]:
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(99)  # same actions for every run
    out = [obs]
    for _ in range(steps):
        obs, rew, term, trunc, infos = env.step(rng.integers(0, env.num_actions, (env.num_envs, env.num_agents)))
        out += [obs, rew, term, trunc]
        if "final_obs" in infos:
            out += [infos["final_obs"], infos["_final_obs"]]
    return out


def test_same_seed_gives_identical_trajectories() -> None:
    config = preset("coin3")
    first = run_episode(CoinGatheringVecEnv(config, 4), seed=123)
    env = CoinGatheringVecEnv(config, 4)
    second = run_episode(env, seed=123)
    again = run_episode(env, seed=123)  # re-seeding the same env reproduces it too
    assert len(first) == len(second) == len(again)
    for x, y, z in zip(first, second, again, strict=True):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)


def test_different_seeds_give_different_trajectories() -> None:
    config = preset("coin3")
    first = run_episode(CoinGatheringVecEnv(config, 4), seed=1)
    second = run_episode(CoinGatheringVecEnv(config, 4), seed=2)
    assert any(not np.array_equal(x, y) for x, y in zip(first, second, strict=True))


def test_copies_with_moves_only_evolve_like_single_copies() -> None:
    rng = np.random.default_rng(4)
    config = preset("coin3")
    together = CoinGatheringVecEnv(config, 5)
    together.reset(seed=0)
    random_state(together, rng)
    alone = []
    for b in range(5):
        env = CoinGatheringVecEnv(config, 1)
        env.reset(seed=0)
        for field in ("pos", "coin", "coin_pos", "star", "star_pos", "bombs", "t"):
            setattr(env.state, field, getattr(together.state, field)[b : b + 1].copy())
        alone.append(env)
    for _ in range(120):  # crosses truncation for every copy
        actions = rng.integers(0, 4, (5, 3))
        obs, rew, term, trunc, infos = together.step(actions)
        for b, env in enumerate(alone):
            o, r, te, tr, inf = env.step(actions[b : b + 1])
            np.testing.assert_array_equal(obs[b], o[0])
            np.testing.assert_array_equal(rew[b], r[0])
            assert te[0] == term[b] and tr[0] == trunc[b]
            if tr[0]:
                np.testing.assert_array_equal(infos["final_obs"][b], inf["final_obs"][0])


def test_lever_pulls_in_one_copy_leave_other_copies_alone() -> None:
    env = make_env(agents=2, width=3, height=7, levers=((P_COIN, P_BOMB),), num_envs=3)
    before = state_copy(env)
    actions = np.array([[LEVER0, UP], [UP, UP], [UP, LEVER0]])
    env.step(actions)
    s = env.state
    s = env.state
    assert s.coin[0, 0] and s.bombs[0, 1].sum() == 1
    assert s.coin[2, 1] and s.bombs[2, 0].sum() == 1
    assert empty_room(env, 1, 0) and empty_room(env, 1, 1)
    np.testing.assert_array_equal(s.pos, before["pos"])


# --------------------------------------------------------------------------- scripted policies, many episodes
#
# Policies written here from the observation alone (x, y, coin flag, coin dx, dy, ..., bombs),
# played through reset/step for whole episodes in thousands of copies. Every step's rewards
# and moves are checked against what the rules imply from the observation before it.

DELTAS = np.array([(1, 0), (-1, 0), (0, -1), (0, 1)])
"""(dx, dy) of RIGHT, LEFT, UP, DOWN."""
Policy = Callable[[int, np.ndarray], np.ndarray]
"""(step of the episode, observations (B, N, D)) -> actions (B, N)."""


def walk_to_coin(obs: np.ndarray, otherwise: int) -> np.ndarray:
    """Vertical first towards the room's coin, heedless of bombs; `otherwise` where there is none."""
    dx, dy = obs[..., 3], obs[..., 4]
    toward = np.select([dy > 0, dy < 0, dx > 0], [DOWN, UP, RIGHT], LEFT)
    return np.where(obs[..., 2] > 0, toward, otherwise)


def feeder_and_walker(t: int, obs: np.ndarray) -> np.ndarray:
    """coin2: agent 0 gives agent 1 a coin (lever 1), every 8th step a bomb (lever 2); agent 1 fetches."""
    feed = np.full(len(obs), LEVER1 if t % 8 == 7 else LEVER0)
    return np.stack([feed, walk_to_coin(obs[:, 1], LEVER0)], -1)


def coins_only(t: int, obs: np.ndarray) -> np.ndarray:
    """coin2: as `feeder_and_walker`, but agent 0 never spawns a bomb."""
    return np.stack([np.full(len(obs), LEVER0), walk_to_coin(obs[:, 1], LEVER0)], -1)


def sealer(t: int, obs: np.ndarray) -> np.ndarray:
    """coin2: agent 0 bombs both of agent 1's middle cells first (agent 1 waits at the origin), then feeds it."""
    if t < 2:
        return np.tile([LEVER1, UP], (len(obs), 1))
    return np.stack([np.full(len(obs), LEVER0), walk_to_coin(obs[:, 1], UP)], -1)


def uniform(config: CoinEnvConfig, seed: int = 0) -> Policy:
    """Every action of every agent equally likely."""
    gen = np.random.default_rng(seed)
    return lambda t, obs: gen.integers(0, config.num_actions, obs.shape[:2])


@dataclasses.dataclass
class Played:
    totals: np.ndarray
    """(episodes, agents) episode returns."""
    coins: np.ndarray
    """(episodes, agents) coins collected."""
    bombs_entered: np.ndarray
    """(episodes, agents) moves into a bomb cell (blocked or paid for)."""


def play(config: CoinEnvConfig, policy: Policy, episodes: int = 2000, seed: int = 0) -> Played:
    """One episode in each of `episodes` copies, each step checked against the rules."""
    env = CoinGatheringVecEnv(config, episodes)
    obs, _ = env.reset(seed=seed)
    shape = (episodes, config.agents)
    played = Played(np.zeros(shape), np.zeros(shape, np.int64), np.zeros(shape, np.int64))
    middle, block = config.height // 2, config.bombs == "block"
    for t in range(config.episode_length):
        actions = policy(t, obs)
        pos = obs[..., :2].astype(np.int64)
        move = np.where((actions < 4)[..., None], DELTAS[np.minimum(actions, 3)], 0)
        target = np.clip(pos + move, 0, [config.width - 1, config.height - 1])
        into_bomb = (target[..., 1] == middle) & (np.take_along_axis(obs[..., 8:], target[..., :1], -1)[..., 0] > 0)
        coin_there = (obs[..., 2] > 0) & (pos + obs[..., 3:5] == target).all(-1)
        obs, rewards, _, truncated, infos = env.step(actions)
        seen = infos["final_obs"] if truncated.any() else obs
        expected_pos = np.where((block & into_bomb)[..., None], pos, target)
        np.testing.assert_array_equal(seen[..., :2], expected_pos, err_msg=f"step {t}: moves")
        expected = coin_there * 1.0 - (~block & into_bomb) * 0.5
        np.testing.assert_array_equal(rewards, expected, err_msg=f"step {t}: rewards")
        played.totals += rewards
        played.coins += coin_there
        played.bombs_entered += into_bomb
    assert truncated.all()
    return played


@pytest.mark.parametrize(("name", "episodes"), [("coin2", 2000), ("coin3", 400), ("coin10", 500)])
def test_block_uniform_actions_never_end_an_episode_below_zero(name: str, episodes: int) -> None:
    config = preset(name)
    played = play(config, uniform(config, 1), episodes, seed=1)
    assert config.bombs == "block" and played.bombs_entered.sum() > 0  # they do run into bombs, in vain
    np.testing.assert_array_equal(played.totals, played.coins)
    assert played.totals.sum(1).min() >= 0


def test_penalty_uniform_actions_pay_for_every_bomb_they_enter() -> None:
    played = play(preset("coin2_penalty"), uniform(preset("coin2_penalty"), 1), seed=1)
    np.testing.assert_array_equal(played.totals, played.coins - 0.5 * played.bombs_entered)
    assert played.totals.sum(1).mean() < -1  # the issue measured about -2.0 a episode


def test_a_walker_through_the_middle_row_is_stopped_by_block_and_pays_under_penalty() -> None:
    block, penalty = (play(preset(name), feeder_and_walker, seed=1) for name in ("coin2", "coin2_penalty"))
    np.testing.assert_array_equal(block.totals, block.coins)
    assert block.totals.min() >= 0 and (block.bombs_entered[:, 1] > 0).all()
    np.testing.assert_array_equal(penalty.totals, penalty.coins - 0.5 * penalty.bombs_entered)
    assert (penalty.bombs_entered[:, 1] > 0).all()  # a bomb every 8 steps: every episode pays
    assert penalty.coins[:, 1].mean() > 4 * block.coins[:, 1].mean()  # walking through pays off


def test_without_bombs_the_two_rules_are_the_same_game() -> None:
    block, penalty = (play(preset(name), coins_only, seed=1) for name in ("coin2", "coin2_penalty"))
    assert not block.bombs_entered.any() and not penalty.bombs_entered.any()
    np.testing.assert_array_equal(block.totals, penalty.totals)
    assert block.totals[:, 1].min() > 0


def test_a_sealed_walker_earns_nothing_under_block_and_pays_its_way_out_under_penalty() -> None:
    block, penalty = (play(preset(name), sealer, seed=1) for name in ("coin2", "coin2_penalty"))
    assert not block.totals.any() and (block.bombs_entered[:, 1] > 0).all()
    # penalty: the way down column 0 crosses the first bomb; only the two placed ever exist
    assert ((penalty.bombs_entered[:, 1] >= 1) & (penalty.bombs_entered[:, 1] <= 2)).all()
    np.testing.assert_array_equal(penalty.totals, penalty.coins - 0.5 * penalty.bombs_entered)
    assert (penalty.coins[:, 1] >= 1).all()


@pytest.mark.parametrize("tables", [True, False])
def test_state_read_after_a_step_is_the_new_state_and_edits_before_a_step_count(tables: bool) -> None:
    env = make_env(num_envs=2, tables=tables)
    env.state.pos[1, 0] = (2, 1)
    act2 = np.array([[RIGHT], [DOWN]])
    env.step(act2)
    np.testing.assert_array_equal(env.state.pos[:, 0], [(1, 0), (2, 2)])
    env.state.coin[0, 0], env.state.coin_pos[0, 0] = True, (2, 0)
    _, rewards, *_ = env.step(act2)
    np.testing.assert_array_equal(rewards[:, 0], [1.0, 0.0])
    np.testing.assert_array_equal(env.state.t, [2, 2])
    assert not env.state.coin[0, 0]


GOLDEN_PLAY = {"coin2": "b7eb628831c8ddf8", "coin2_penalty": "a0f21316f5c817d3", "coin3": "646f8b36bc54d5c1"}
"""sha256 prefixes of 300 steps' observations of 4 copies (runs seeded 11 and 12) under a seeded lever-heavy play."""


@pytest.mark.parametrize(
    ("name", "tables"), [("coin2", True), ("coin2", False), ("coin2_penalty", True), ("coin3", False)]
)
def test_seeded_play_gives_the_recorded_observations(name: str, tables: bool) -> None:
    """Pins the random streams themselves: which draw each copy makes at each step (its counter), hence
    where every lever's items land; a change there changes every seeded result while all rules still hold."""
    env = CoinGatheringVecEnv(preset(name), 4, tables=tables)
    env.reset(seed=[11, 12])
    rng = np.random.default_rng(5)
    digest = hashlib.sha256()
    for _ in range(300):
        actions = rng.integers(0, 4, (4, env.num_agents))
        lever = rng.random(actions.shape) < 0.5
        actions[lever] = 4 + rng.integers(0, env.num_actions - 4, lever.sum())
        obs, *_ = env.step(actions)
        digest.update(obs.tobytes())
    assert digest.hexdigest()[:16] == GOLDEN_PLAY[name]
    assert env.counters.tolist() == [300] * 4
