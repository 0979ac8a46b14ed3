"""Property-based tests (hypothesis) of the coin env (docs/environments.md).

Random settings and action sequences keep the rules' invariants after every step,
agree step for step with a small pure-Python reference model fed with the env's
own counter-based draws, are reproducible from the seed, and stacking runs into
one batch changes nothing.
"""


from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, note, settings
from hypothesis import strategies as st

from envs.coin import TABLE_ENTRIES, CoinGatheringVecEnv, room_states
from ppdac_core.maths import rng
from ppdac_core.config import (
    CoinEnvConfig,
    Lever,
)

SETTINGS = dict(deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])


# =========================================================================== coin env: the rules

RIGHT, LEFT, UP, DOWN = range(4)
COIN, BOMB, STAR, NOTHING = range(4)
MOVES = {RIGHT: (1, 0), LEFT: (-1, 0), UP: (0, -1), DOWN: (0, 1)}
ONE_HOTS = [(1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0)]


@st.composite
def effect_distributions(draw: Callable) -> tuple[float, ...]:
    if draw(st.booleans()):
        return draw(st.sampled_from(ONE_HOTS))
    weights = draw(st.lists(st.integers(0, 3), min_size=4, max_size=4))
    weights[draw(st.integers(0, 3))] += 1
    return tuple(w / sum(weights) for w in weights)


@st.composite
def coin_configs(draw: Callable) -> CoinEnvConfig:
    height = draw(st.integers(3, 10))
    lever = st.builds(Lever, effect_distributions(), effect_distributions())
    levers = draw(st.lists(lever, min_size=1, max_size=height // 2))
    return CoinEnvConfig(
        agents=draw(st.integers(1, 4)),
        width=draw(st.integers(1, 5)),
        height=height,
        levers=tuple(levers),
        episode_length=draw(st.one_of(st.integers(1, 20), st.just(100))),
        bombs=draw(st.sampled_from(["block", "penalty"])),
    )


@dataclass
class Rollout:
    config: CoinEnvConfig
    num_envs: int
    seed: int
    actions: np.ndarray
    """(steps, num_envs, agents)"""


@st.composite
def rollouts(draw: Callable, max_envs: int = 6, max_steps: int = 150) -> Rollout:
    config = draw(coin_configs())
    num_envs = draw(st.integers(1, max_envs))
    steps = draw(st.integers(1, max_steps))
    lever_share = draw(st.sampled_from([0.0, 0.2, 0.5, 0.9]))
    gen = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    shape = (steps, num_envs, config.agents)
    moves = gen.integers(0, 4, shape)
    pulls = 4 + gen.integers(0, len(config.levers), shape)
    actions = np.where(gen.random(shape) < lever_share, pulls, moves)
    return Rollout(config, num_envs, draw(st.integers(0, 2**63 - 1)), actions)


def layout(pos, coin, coin_pos, star, star_pos, bombs) -> np.ndarray:
    """docs/environments.md's observation: x, y, coin, coin dx, dy, star, star dx, dy, bomb per middle-row cell."""
    coin_d = np.where(coin[..., None], coin_pos - pos, 0)
    star_d = np.where(star[..., None], star_pos - pos, 0)
    parts = [pos, coin[..., None], coin_d, star[..., None], star_d, bombs]
    return np.concatenate([np.asarray(p, np.float64) for p in parts], -1).astype(np.float32)


def decode(obs: np.ndarray, width: int) -> tuple:
    o = obs.astype(np.int64)
    assert np.array_equal(o, obs), "observations hold whole numbers"
    pos = o[..., 0:2]
    coin, star = o[..., 2].astype(bool), o[..., 5].astype(bool)
    assert set(np.unique(o[..., [2, 5]])) <= {0, 1} and set(np.unique(o[..., 8:])) <= {0, 1}
    return pos, coin, pos + o[..., 3:5], star, pos + o[..., 6:8], o[..., 8:8 + width].astype(bool)


def state_layout(env: CoinGatheringVecEnv) -> np.ndarray:
    s = env.state
    return layout(s.pos, s.coin, s.coin_pos, s.star, s.star_pos, s.bombs)


def in_grid(xy: np.ndarray, width: int, height: int) -> np.ndarray:
    return (xy[..., 0] >= 0) & (xy[..., 0] < width) & (xy[..., 1] >= 0) & (xy[..., 1] < height)


def _meaningful(env: CoinGatheringVecEnv) -> tuple[np.ndarray, ...]:
    """The state without the item cells of absent items (which carry no meaning)."""
    s = env.state
    return s.pos, s.coin, s.coin_pos * s.coin[..., None], s.star, s.star_pos * s.star[..., None], s.bombs, s.t


@settings(max_examples=40, **SETTINGS)
@given(roll=rollouts())
def test_room_tables_step_exactly_like_the_array_code(roll: Rollout) -> None:
    cfg = roll.config
    cells = cfg.width * cfg.height
    small = room_states(cfg) * 4 * cells <= TABLE_ENTRIES
    event(f"tables: {small}")
    if not small:
        return
    tabled, plain = CoinGatheringVecEnv(cfg, roll.num_envs, tables=True), CoinGatheringVecEnv(cfg, roll.num_envs, tables=False)
    assert tabled._tables is not None and plain._tables is None
    for env in (tabled, plain):
        env.reset(seed=roll.seed)
    for step, actions in enumerate(roll.actions):
        mine, theirs = tabled.step(actions), plain.step(actions)
        for a, b in zip(mine[:4], theirs[:4], strict=True):
            np.testing.assert_array_equal(a, b, err_msg=f"step {step}")
        assert mine[4].keys() == theirs[4].keys()
        for key in mine[4]:
            np.testing.assert_array_equal(mine[4][key], theirs[4][key])
        for a, b in zip(_meaningful(tabled), _meaningful(plain), strict=True):
            np.testing.assert_array_equal(a, b, err_msg=f"state after step {step}")


def same(actual: object, expected: object, what: str = "") -> None:
    """Exact equality, broadcasting as np.testing.assert_array_equal does, at a tenth of its cost: the invariants
    test checks some 30 arrays a step."""
    got, want = np.asarray(actual), np.asarray(expected)
    assert got.shape == np.broadcast_shapes(got.shape, want.shape) and (got == want).all(), f"{what}: {got} != {want}"


@settings(max_examples=50, **SETTINGS)
@given(roll=rollouts())
@pytest.mark.slow
def test_coin_env_invariants_hold_after_every_step(roll: Rollout) -> None:
    cfg, B = roll.config, roll.num_envs
    N, W, H, mid = cfg.agents, cfg.width, cfg.height, cfg.height // 2
    note(f"{cfg}, B={B}, seed={roll.seed}, steps={len(roll.actions)}")
    env, twin = CoinGatheringVecEnv(cfg, B), CoinGatheringVecEnv(cfg, B)
    obs, _ = env.reset(seed=roll.seed)
    twin_obs, _ = twin.reset(seed=roll.seed)
    same(obs, 0.0)
    space = env.single_observation_space
    prev = decode(obs, W)
    t = 0
    b_idx, a_idx = np.indices((B, N))
    for step, actions in enumerate(roll.actions):
        obs, rewards, terminated, truncated, infos = env.step(actions)
        twin_out = twin.step(actions.copy())
        # same seed, same actions: the same trajectory
        for mine, theirs in zip((obs, rewards, terminated, truncated), twin_out[:4], strict=True):
            same(mine, theirs, f"step {step}: not reproducible")
        t += 1
        ends = t == cfg.episode_length
        assert obs.shape == (B, N, 8 + W) and obs.dtype == np.float32
        assert rewards.shape == (B, N) and terminated.shape == truncated.shape == (B,)
        assert terminated.dtype == truncated.dtype == bool
        assert not terminated.any(), "coin-gathering never terminates"
        same(truncated, np.full(B, ends), f"step {t} of {cfg.episode_length}")
        view = obs.copy()
        if ends:
            final = infos["final_obs"]
            same(final, twin_out[4]["final_obs"])
            view = final.copy()
            same(obs, 0.0, "an ended copy returns its first observation")
            s = env.state
            assert not (s.t.any() or s.pos.any() or s.coin.any() or s.star.any() or s.bombs.any())
            t = 0
        else:
            same(obs, state_layout(env), "observation = layout of the state")
            same(env.state.t, t)
        for b in range(B):
            assert space.contains(obs[b]) and space.contains(view[b])
        pos, coin, coin_pos, star, star_pos, bombs = decode(view, W)
        p_pos, p_coin, p_coin_pos, p_star, p_star_pos, p_bombs = prev
        # agents and items stay inside the room; coins and stars off the middle row, bombs on it
        assert in_grid(pos, W, H).all()
        assert in_grid(coin_pos[coin], W, H).all() and (coin_pos[coin][:, 1] != mid).all()
        assert in_grid(star_pos[star], W, H).all() and (star_pos[star][:, 1] != mid).all()
        # no two items share a cell, and no item lies on the agent's own cell
        assert not (coin & star & (coin_pos == star_pos).all(-1)).any()
        assert not (coin & (coin_pos == pos).all(-1)).any()
        assert not (star & (star_pos == pos).all(-1)).any()
        assert not ((pos[..., 1] == mid) & bombs[b_idx, a_idx, pos[..., 0]]).any()
        # moves: clipped at the walls; lever pulls do not move; under block a bomb cell stops the move
        delta = np.array([MOVES.get(int(a), (0, 0)) for a in actions.reshape(-1)]).reshape(B, N, 2)
        target = np.clip(p_pos + delta, 0, [W - 1, H - 1])
        into_bomb = (target[..., 1] == mid) & p_bombs[b_idx, a_idx, target[..., 0]]
        block = cfg.bombs == "block"
        same(pos, np.where(into_bomb[..., None] & block, p_pos, target), "moves")
        # rewards: +1 for entering the coin's cell, -0.5 for a bomb's under penalty, else 0; never both
        got_coin = p_coin & (p_coin_pos == pos).all(-1)
        hit_bomb = into_bomb & (not block)
        got_star = p_star & (p_star_pos == pos).all(-1)
        assert not (got_coin & hit_bomb).any()
        assert set(np.unique(rewards).tolist()) <= ({0.0, 1.0} if block else {0.0, 1.0, -0.5})
        same(rewards, got_coin * 1.0 - hit_bomb * 0.5, "rewards")
        # items vanish only when collected (a star takes the room's bombs with it)
        assert not (p_coin & ~coin & ~got_coin).any()
        assert not (p_star & ~star & ~got_star).any()
        bomb_gone = p_bombs & ~bombs
        hit_cell = np.zeros_like(p_bombs)
        hit_cell[b_idx[hit_bomb], a_idx[hit_bomb], pos[hit_bomb][:, 0]] = True
        assert not (bomb_gone & ~hit_cell & ~got_star[..., None]).any()
        # items appear only from a pulled lever, in the region docs/environments.md gives them
        new_coin = coin & (~p_coin | (coin_pos != p_coin_pos).any(-1))
        new_star = star & (~p_star | (star_pos != p_star_pos).any(-1))
        new_bomb = (bombs & ~p_bombs).any(-1)
        pulled = (actions >= 4).any(-1)
        assert not ((new_coin | new_star | new_bomb).any(-1) & ~pulled).any()
        lower_half = pos[..., 1] > mid
        assert (np.where(lower_half, coin_pos[..., 1] < mid, coin_pos[..., 1] > mid) | ~new_coin).all()
        assert (np.where(lower_half, star_pos[..., 1] > mid, star_pos[..., 1] < mid) | ~new_star).all()
        prev = decode(obs, W)


# ------------------------------------------------------------------ reference model


def effect_of(u: float, probs: tuple[float, ...]) -> int:
    """Inverse CDF: the first effect whose cumulative probability exceeds u."""
    total = 0.0
    for effect, p in enumerate(probs):
        total += p
        if u < total:
            return effect
    raise AssertionError(f"draw {u} beyond the distribution {probs}")


@dataclass
class Room:
    pos: tuple[int, int] = (0, 0)
    coin: tuple[int, int] | None = None
    star: tuple[int, int] | None = None
    bombs: set[int] = field(default_factory=set)


def model_spawn(room: Room, effect: int, u: float, width: int, height: int) -> None:
    """docs/environments.md spawn rules; the cell is the floor(u * count)-th free one in row-major order."""
    mid = height // 2
    if effect == NOTHING or (effect == COIN and room.coin is not None):
        return
    in_lower = room.pos[1] > mid
    if effect == COIN:
        rows = range(0, mid) if in_lower else range(mid + 1, height)
    elif effect == STAR:
        rows = range(mid + 1, height) if in_lower else range(0, mid)
    else:
        rows = [mid]
    free = [
        (x, y)
        for y in rows
        for x in range(width)
        if (x, y) not in (room.pos, room.coin, room.star) and not (y == mid and x in room.bombs)
    ]
    if not free:
        return
    cell = free[int(u * len(free))]
    if effect == COIN:
        room.coin = cell
    elif effect == STAR:
        room.star = cell
    else:
        room.bombs.add(cell[0])


def model_step(rooms: list[Room], actions: np.ndarray, draws: np.ndarray, cfg: CoinEnvConfig) -> list[float]:
    """One step of one copy: all agents move and collect, then levers act in agent order."""
    W, H, mid = cfg.width, cfg.height, cfg.height // 2
    rewards = []
    for room, action in zip(rooms, actions, strict=True):
        reward = 0.0
        if action < 4:
            dx, dy = MOVES[int(action)]
            target = (min(max(room.pos[0] + dx, 0), W - 1), min(max(room.pos[1] + dy, 0), H - 1))
            if not (cfg.bombs == "block" and target[1] == mid and target[0] in room.bombs):
                room.pos = target
        if room.coin == room.pos:
            room.coin, reward = None, 1.0
        if cfg.bombs == "penalty" and room.pos[1] == mid and room.pos[0] in room.bombs:
            room.bombs.discard(room.pos[0])
            reward = -0.5
        if room.star == room.pos:
            room.star, room.bombs = None, set()
        rewards.append(reward)
    for i, action in enumerate(actions):
        if action >= 4:
            lever = cfg.levers[action - 4]
            u = draws[i]
            own, other = effect_of(u[0], lever.own), effect_of(u[1], lever.other)
            for j, room in enumerate(rooms):
                model_spawn(room, own if j == i else other, u[2 + j], W, H)
    return rewards


def assert_matches_model(env: CoinGatheringVecEnv, rooms: list[list[Room]], where: str) -> None:
    s = env.state
    for b, copy in enumerate(rooms):
        for j, room in enumerate(copy):
            got = Room(
                pos=tuple(int(v) for v in s.pos[b, j]),
                coin=tuple(int(v) for v in s.coin_pos[b, j]) if s.coin[b, j] else None,
                star=tuple(int(v) for v in s.star_pos[b, j]) if s.star[b, j] else None,
                bombs={int(x) for x in np.flatnonzero(s.bombs[b, j])},
            )
            assert got == room, f"{where}, copy {b}, room {j}"


@settings(max_examples=50, **SETTINGS)
@given(roll=rollouts(max_envs=3, max_steps=80))
def test_coin_env_matches_a_reference_model_of_the_documented_rules(roll: Rollout) -> None:
    """The env's own uniform draws (ppdac_core.maths.rng, site = puller, 2 + N numbers: own effect,
    shared other effect, one cell draw per room) fed to a plain re-implementation of the rules."""
    cfg, B, N = roll.config, roll.num_envs, roll.config.agents
    note(f"{cfg}, B={B}, seed={roll.seed}")
    env = CoinGatheringVecEnv(cfg, B)
    env.reset(seed=roll.seed)
    rooms = [[Room() for _ in range(N)] for _ in range(B)]
    t = 0
    for step, actions in enumerate(roll.actions):
        counters = env.counters.copy()
        _, rewards, _, truncated, _ = env.step(actions)
        t += 1
        for b in range(B):
            draws = np.stack(
                [rng.uniform(env.keys[b:b + 1], counters[b:b + 1], site=i, shape=(2 + N,))[0] for i in range(N)]
            )
            expected = model_step(rooms[b], actions[b], draws, cfg)
            np.testing.assert_array_equal(rewards[b], expected, err_msg=f"step {step}, copy {b}: rewards")
        if t == cfg.episode_length:
            rooms = [[Room() for _ in range(N)] for _ in range(B)]
            t = 0
        assert truncated.all() == (t == 0) and truncated.any() == (t == 0)
        assert_matches_model(env, rooms, f"after step {step}")


@settings(max_examples=25, **SETTINGS)
@given(
    config=coin_configs(),
    runs=st.integers(1, 3),
    per_run=st.integers(1, 3),
    seeds=st.lists(st.integers(0, 2**40), min_size=3, max_size=3, unique=True),
    steps=st.integers(1, 60),
    action_seed=st.integers(0, 2**32 - 1),
)
def test_stacking_runs_into_one_batch_changes_nothing(config, runs, per_run, seeds, steps, action_seed) -> None:
    """Copies of several runs in one env (one seed per run) behave exactly like the runs alone."""
    seeds = seeds[:runs]
    stacked = CoinGatheringVecEnv(config, runs * per_run)
    alone = [CoinGatheringVecEnv(config, per_run) for _ in seeds]
    first = stacked.reset(seed=seeds)[0]
    for r, (env, s) in enumerate(zip(alone, seeds, strict=True)):
        np.testing.assert_array_equal(first[r * per_run:(r + 1) * per_run], env.reset(seed=s)[0])
    gen = np.random.default_rng(action_seed)
    for _ in range(steps):
        actions = gen.integers(0, config.num_actions, (runs * per_run, config.agents))
        out = stacked.step(actions)
        for r, env in enumerate(alone):
            part = slice(r * per_run, (r + 1) * per_run)
            mine = env.step(actions[part])
            for got, want in zip(out[:4], mine[:4], strict=True):
                np.testing.assert_array_equal(got[part], want)
