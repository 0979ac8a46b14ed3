"""The native LBF env (envs/lbf_native.py) against lbforaging 2.0.0 itself, state by state.

Differential tests set the same state into both and compare what one step
gives (next state, rewards, done, observations). The states come from resets
and random or food-seeking play (reachable states) and from hypothesis-made
layouts that break the spawn's spacing rule, so that players stand next to two
foods and share cells. Where the package's outcome depends on the order it pops
loading players from a set, the state is run under every pop order: if they all
agree the native env must agree too, otherwise the state is skipped and counted.
"""

from __future__ import annotations

import collections
import hashlib
import itertools
import tracemalloc
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

pytest.importorskip("lbforaging")

from lbforaging.foraging.environment import ForagingEnv, Player  # noqa: E402

from envs.lbf import LBFVecEnv, foraging_kwargs  # noqa: E402
from envs.lbf_native import LOAD, LBFState, NativeLBFVecEnv, _tries_until_fit, memory_bytes  # noqa: E402
from ppdac_core.config import LBFEnvConfig, load_experiments  # noqa: E402

PRESETS = ("lbf2", "lbf3", "lbf3_4", "lbf2_coop")
SETTINGS: dict[str, LBFEnvConfig] = {name: load_experiments().envs[name].env for name in PRESETS} | {
    "sight2_penalty": LBFEnvConfig(size=10, players=3, foods=3, sight=2, penalty=0.1),
    "six_players": LBFEnvConfig(size=12, players=6, foods=4),
}
"""The four presets, a partially observed setting with a failed-load penalty, and more players."""
BATCH = 32
HYPOTHESIS = dict(deadline=None, database=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
COUNTS: collections.Counter[tuple[str, str]] = collections.Counter()
"""(setting, 'compared' / 'skipped') states, printed at the end of the module (pytest -s)."""


@pytest.fixture(scope="module", autouse=True)
def report_counts() -> Iterator[None]:
    yield
    for (name, what), count in sorted(COUNTS.items()):
        print(f"lbf differential: {name}: {count} states {what}")


class RankedPlayer(Player):
    """A package player whose hash is its `rank`: a set of them pops in ascending rank (CPython's small sets)."""

    rank = 0

    def __hash__(self) -> int:
        return self.rank


def package_env(config: LBFEnvConfig) -> ForagingEnv:
    env = ForagingEnv(**foraging_kwargs(config))
    for p in env.players:
        p.__class__ = RankedPlayer
    return env


def into_package(env: ForagingEnv, s: LBFState, b: int, ranks: tuple[int, ...]) -> None:
    """Set copy `b` of `s` into the package's env, its players hashed by `ranks`."""
    size = env.field.shape[0]
    env.field = np.zeros((size, size), np.int32)
    for cell, level in zip(s.food[b], s.food_level[b], strict=True):
        if level:
            env.field[divmod(int(cell), size)] = level
    for player, cell, level, rank in zip(env.players, s.pos[b], s.level[b], ranks, strict=True):
        player.setup(divmod(int(cell), size), int(level), env.field_size)
        player.rank = rank
    env._food_spawned = int(s.spawned[b])
    env.current_step, env._game_over = int(s.t[b]), False
    env._gen_valid_moves()


def package_outcome(env: ForagingEnv, actions: np.ndarray) -> tuple:
    """One package step: (positions, levels, field, rewards float32, done, observations)."""
    nobs, rewards, done, _, _ = env.step(actions.tolist())
    positions = tuple(tuple(int(x) for x in p.position) for p in env.players)
    levels = tuple(int(p.level) for p in env.players)
    return positions, levels, env.field.tobytes(), np.asarray(rewards, np.float32).tobytes(), bool(done), np.stack(nobs).tobytes()


def native_outcome(env: NativeLBFVecEnv, b: int, out: tuple) -> tuple:
    obs, rewards, terminated = out[:3]
    s, size = env.state, env.size
    field = np.zeros((size, size), np.int32)
    for cell, level in zip(s.food[b], s.food_level[b], strict=True):
        if level:
            field[divmod(int(cell), size)] = level
    positions = tuple(divmod(int(c), size) for c in s.pos[b])
    return positions, tuple(int(x) for x in s.level[b]), field.tobytes(), rewards[b].tobytes(), bool(terminated[b]), obs[b].tobytes()


def undetermined_risk(s: LBFState, b: int, actions: np.ndarray, size: int) -> list[int]:
    """The players that load and stand next to two or more foods: only then can the pop order matter."""
    foods = [divmod(int(c), size) for c, lv in zip(s.food[b], s.food_level[b], strict=True) if lv]
    loaders = []
    for i, (cell, a) in enumerate(zip(s.pos[b], actions, strict=True)):
        r, c = divmod(int(cell), size)
        near = sum(abs(r - fr) + abs(c - fc) == 1 for fr, fc in foods)
        if a == LOAD and near:
            loaders.append((i, near))
    return [i for i, _ in loaders] if any(near > 1 for _, near in loaders) else []


def compare(name: str, config: LBFEnvConfig, s: LBFState, actions: np.ndarray, package: ForagingEnv) -> None:
    """Step every copy of `s` natively (without its autoreset) and in the package; they must agree."""
    env = NativeLBFVecEnv(config, len(s.t))
    env.state = LBFState(**{k: v.copy() for k, v in vars(s).items()})
    env._spawn = lambda rows: None  # compare the state the step left, not the next episode
    out = env.step(actions)
    truncated = out[3]
    n = config.players
    for b in range(len(s.t)):
        mine = native_outcome(env, b, out)
        assert truncated[b] == (not mine[4] and s.t[b] + 1 >= config.episode_length)
        risky = undetermined_risk(s, b, actions[b], config.size)
        outcomes = set()
        for order in itertools.permutations(risky):  # the loaders' pop orders (one order if no risk)
            ranks = list(range(n))
            for slot, who in zip(risky, order, strict=True):
                ranks[who] = slot
            into_package(package, s, b, tuple(ranks))
            outcomes.add(package_outcome(package, actions[b]))
        if len(outcomes) > 1:
            COUNTS[name, "skipped (the package's outcome depends on its set order)"] += 1
            continue
        (theirs,) = outcomes
        assert mine == theirs, f"{name} copy {b}: state {[v[b] for v in vars(s).values()]}, actions {actions[b]}"
        COUNTS[name, "compared"] += 1
        COUNTS[name, "compared with a reward or penalty paid"] += bool(out[1][b].any())
        COUNTS[name, "compared under every pop order (a loader next to two foods)"] += bool(risky)


def policy_actions(rng: np.random.Generator, obs: np.ndarray, config: LBFEnvConfig, greed: float, load: float) -> np.ndarray:
    """Seek the nearest food with probability `greed`, else act at random with LOAD weighted `load`."""
    weights = np.full(6, (1 - load) / 5)
    weights[LOAD] = load
    noise = rng.choice(6, size=obs.shape[:2], p=weights)
    return np.where(rng.random(obs.shape[:2]) < greed, seek_food(obs, config), noise)


def seek_food(obs: np.ndarray, config: LBFEnvConfig) -> np.ndarray:
    """A scripted policy on observations alone: load when next to a food, else step toward the nearest seen one."""
    foods = obs[..., : 3 * config.foods].reshape(*obs.shape[:2], config.foods, 3)
    me = obs[..., 3 * config.foods : 3 * config.foods + 2]
    dr = foods[..., 0] - me[..., None, 0]
    dc = foods[..., 1] - me[..., None, 1]
    dist = np.where(foods[..., 2] > 0, np.abs(dr) + np.abs(dc), np.inf)
    k = dist.argmin(-1)[..., None]
    dr, dc, dist = (np.take_along_axis(x, k, -1)[..., 0] for x in (dr, dc, dist))
    vertical = np.where(dr < 0, 1, 2)
    horizontal = np.where(dc < 0, 3, 4)
    move = np.where(np.abs(dr) > np.abs(dc), vertical, horizontal)
    return np.where(np.isinf(dist), 0, np.where(dist == 1, LOAD, move))


def made_states(config: LBFEnvConfig, rng: np.random.Generator, crowd: float, overlap: float, cluster: float) -> LBFState:
    """BATCH layouts of any food spacing: foods on inner cells, often 2 apart (`cluster`) so that one cell
    touches two; players often next to them (`crowd`) or sharing a cell (`overlap`)."""
    size, cells = config.size, config.size * config.size
    s = LBFState.empty(BATCH, config.players, config.foods, cells)
    inner = [r * size + c for r in range(1, size - 1) for c in range(1, size - 1)]
    top = 2 * min(3, config.players)
    for b in range(BATCH):
        count = int(rng.integers(1, config.foods + 1))
        chosen = [int(rng.choice(inner))]
        while len(chosen) < count:
            r, c = divmod(chosen[int(rng.integers(len(chosen)))], size)
            dr, dc = [(1, 1), (1, -1), (-1, 1), (-1, -1), (0, 2), (0, -2), (2, 0), (-2, 0)][rng.integers(8)]
            cell = (r + dr) * size + c + dc if rng.random() < cluster else int(rng.choice(inner))
            if cell in inner and cell not in chosen:
                chosen.append(cell)
        food = np.sort(chosen)
        s.food[b, :count], s.food_level[b, :count] = food, rng.integers(1, top + 1, count)
        free = sorted(set(range(cells)) - set(food.tolist()))
        for i in range(config.players):
            if rng.random() < crowd:
                r, c = divmod(int(rng.choice(food)), size)
                dr, dc = [(-1, 0), (1, 0), (0, -1), (0, 1)][rng.integers(4)]
                cell = (r + dr) * size + c + dc
                if cell in free:
                    s.pos[b, i] = cell
                    continue
            taken = set() if rng.random() < overlap else set(s.pos[b, :i].tolist())
            s.pos[b, i] = rng.choice([x for x in free if x not in taken])
        s.level[b] = rng.integers(1, 3, config.players)
        s.spawned[b] = s.food_level[b].sum() + rng.integers(0, 4)
        s.t[b] = rng.integers(0, config.episode_length)
    return s


@pytest.mark.parametrize("name", sorted(SETTINGS))
@given(
    seed=st.integers(0, 2**32 - 1),
    steps=st.integers(1, 30),
    greed=st.sampled_from([0.0, 0.5, 0.9]),
    load=st.floats(1 / 6, 0.8),
)
@settings(max_examples=5, **HYPOTHESIS)
def test_reached_states_step_as_in_lbforaging(name: str, seed: int, steps: int, greed: float, load: float) -> None:
    config = SETTINGS[name]
    package = package_env(config)
    env = NativeLBFVecEnv(config, BATCH)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        actions = policy_actions(rng, obs, config, greed, load)
        compare(name, config, env.state, actions, package)
        obs = env.step(actions)[0]


@pytest.mark.parametrize("name", sorted(SETTINGS))
@given(
    seed=st.integers(0, 2**32 - 1),
    crowd=st.floats(0, 1),
    overlap=st.floats(0, 0.5),
    cluster=st.floats(0, 1),
    load=st.floats(0, 1),
)
@settings(max_examples=10, **HYPOTHESIS)
def test_made_states_step_as_in_lbforaging(name: str, seed: int, crowd: float, overlap: float, cluster: float, load: float) -> None:
    config = SETTINGS[name]
    rng = np.random.default_rng(seed)
    s = made_states(config, rng, crowd, overlap, cluster)
    weights = np.full(6, (1 - load) / 5)
    weights[LOAD] = load
    compare(name, config, s, rng.choice(6, size=(BATCH, config.players), p=weights), package_env(config))


RESETS = 800
Z = 4.5
"""Each statistic's tolerance is Z standard errors of the difference of two means of RESETS samples
(a false alarm about once in 150,000 per statistic; the seeds are fixed, so the test is deterministic)."""


def layout_features(pos: np.ndarray, level: np.ndarray, field: np.ndarray) -> dict[str, float]:
    """Statistics of one episode start: levels, food count and levels, where players and foods are, what is next to what."""
    size = field.shape[0]
    foods = np.argwhere(field > 0)
    out: dict[str, float] = {f"foods={k}": float(len(foods) == k) for k in range(1, 5)}
    for v in range(1, 7):
        out[f"food level {v}"] = float((field == v).sum())
    for i, ((r, c), lv) in enumerate(zip(pos, level, strict=True)):
        out[f"player {i} level 2"] = float(lv == 2)
        out[f"player {i} border"] = float(min(r, c) == 0 or max(r, c) == size - 1)
        for k in range(size):
            out[f"player {i} row {k}"] = float(r == k)
            out[f"player {i} col {k}"] = float(c == k)
    for k in range(size):
        out[f"food row {k}"] = float((foods[:, 0] == k).sum())
        out[f"food col {k}"] = float((foods[:, 1] == k).sum())
    gaps = [max(abs(a - b)) for a, b in itertools.combinations(foods, 2)]
    out["foods 2 apart"] = float(sum(g == 2 for g in gaps))
    out["player next to food"] = float(any(abs(r - fr) + abs(c - fc) == 1 for r, c in pos for fr, fc in foods))
    out["players share a cell"] = float(len({tuple(p) for p in pos}) < len(pos))
    return out


def native_starts(config: LBFEnvConfig, seed: int, again: bool) -> list[tuple]:
    """(positions, levels, field, old positions) of RESETS native episode starts; `again`: the second start of each copy."""
    env = NativeLBFVecEnv(config, RESETS)
    env.reset(seed=seed)
    old = env.state.pos.copy()
    if again:
        env.reset()
    s, size = env.state, config.size
    starts = []
    for b in range(RESETS):
        field = np.zeros((size, size), np.int64)
        for cell, lv in zip(s.food[b], s.food_level[b], strict=True):
            if lv:
                field[divmod(int(cell), size)] = lv
        starts.append((np.array(np.divmod(s.pos[b], size)).T, s.level[b].copy(), field, np.array(np.divmod(old[b], size)).T))
    return starts


def package_starts(config: LBFEnvConfig, seed: int, again: bool) -> list[tuple]:
    env = ForagingEnv(**foraging_kwargs(config))
    starts = []
    for b in range(RESETS):
        env.players = [Player() for _ in env.players]  # a fresh env's players stand nowhere
        env.reset(seed=seed + b)
        old = np.array([p.position for p in env.players])
        if again:
            env.reset()
        pos = np.array([p.position for p in env.players])
        starts.append((pos, np.array([p.level for p in env.players]), env.field.astype(np.int64), old))
    return starts


def assert_same_means(name: str, native: list[dict[str, float]], package: list[dict[str, float]]) -> None:
    for key in native[0]:
        a = np.array([x[key] for x in native])
        b = np.array([x[key] for x in package])
        tolerance = Z * np.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
        assert abs(a.mean() - b.mean()) <= tolerance, (
            f"{name}: {key}: native {a.mean():.4f}, package {b.mean():.4f}, tolerance {tolerance:.4f}")


@pytest.mark.parametrize("name", PRESETS)
def test_resets_follow_the_package_distribution(name: str) -> None:
    config = SETTINGS[name]
    native = native_starts(config, seed=1, again=False)
    package = package_starts(config, seed=10_000, again=False)
    assert_same_means(name, [layout_features(*x[:3]) for x in native], [layout_features(*x[:3]) for x in package])
    for pos, level, field, _ in native:  # the rules hold in every native start
        foods = np.argwhere(field > 0)
        assert len({tuple(p) for p in pos}) == len(pos) and not field[tuple(pos.T)].any()
        assert ((foods >= 1) & (foods <= config.size - 2)).all()
        assert all(max(abs(a - b)) >= 2 and not (min(abs(a - b)) == 0 and max(abs(a - b)) == 2)
                   for a, b in itertools.combinations(foods, 2))
        assert set(level) <= {1, 2}
        lowest = np.sort(level)[:3].sum()
        assert (field[field > 0] == lowest).all() if config.coop else (field <= lowest).all()


def test_later_starts_avoid_where_later_players_stood() -> None:
    """The package checks every player's current cell when placing one, so player i never starts where
    a later player ended the last episode, but may start where an earlier one did."""
    config = SETTINGS["lbf2_coop"]

    def rates(starts: list[tuple]) -> list[dict[str, float]]:
        return [{"0 on 1's old": float((p[0] == o[1]).all()), "1 on 0's old": float((p[1] == o[0]).all())} for p, _, _, o in starts]

    native = rates(native_starts(config, seed=2, again=True))
    package = rates(package_starts(config, seed=20_000, again=True))
    assert sum(x["0 on 1's old"] for x in native) == sum(x["0 on 1's old"] for x in package) == 0
    assert sum(x["1 on 0's old"] for x in native) > 0
    assert_same_means("lbf2_coop second starts", native, package)


def first_returns(env: NativeLBFVecEnv | LBFVecEnv, policy: Callable[[np.ndarray], np.ndarray], seed: int) -> np.ndarray:
    """Each copy's team return over its first episode."""
    obs, _ = env.reset(seed=seed)
    totals = np.zeros(env.num_envs)
    running = np.ones(env.num_envs, bool)
    while running.any():
        obs, rewards, terminated, truncated, _ = env.step(policy(obs))
        totals += rewards.sum(1) * running
        running &= ~(terminated | truncated)
    return totals


@pytest.mark.parametrize("name", PRESETS)
def test_policies_earn_the_same_returns_on_both_backends(name: str) -> None:
    """Returns of a random and a food-seeking policy agree within Z standard errors of their difference."""
    config = SETTINGS[name]
    rng = np.random.default_rng(0)
    policies = {
        "random": lambda obs: rng.integers(0, 6, obs.shape[:2]),
        "seek food": lambda obs: seek_food(obs, config),
    }
    for label, policy in policies.items():
        native = first_returns(NativeLBFVecEnv(config, 2000), policy, seed=3)
        package = first_returns(LBFVecEnv(config, 120), policy, seed=4)
        tolerance = Z * np.sqrt(native.var(ddof=1) / len(native) + package.var(ddof=1) / len(package))
        assert abs(native.mean() - package.mean()) <= tolerance, f"{name}, {label}: {native.mean():.4f} vs {package.mean():.4f}"
        if label == "seek food":
            assert native.mean() > 0.1  # the scripted policy does eat


def test_draws_until_a_food_fits_are_geometric_by_inversion() -> None:
    """P(T = k) = (1 - p)^(k-1) p for p = 1/2: u in [0, .5) takes one draw, [.5, .75) two, and so on."""
    u = np.array([0.0, 0.49, 0.5, 0.75, 0.9])
    assert _tries_until_fit(np.full(5, np.log(0.5)), u).tolist() == [1, 1, 2, 3, 4]
    assert _tries_until_fit(np.full(5, -np.inf), u).tolist() == [1] * 5  # every draw fits
    assert _tries_until_fit(np.full(5, -0.0), u).tolist() == [np.inf] * 5  # none does


def test_a_food_with_no_room_left_is_not_placed() -> None:
    """On a 5x5 grid a first food in the middle rules out the whole 3x3 inner area: the second is not
    placed (the package spends its 1,000 draws); from a corner of that area a second one can fit."""
    with pytest.warns(UserWarning, match="fewer foods"):
        config = LBFEnvConfig(size=5, players=2, foods=2)
    env = NativeLBFVecEnv(config, 2000)
    env.reset(seed=5)
    placed = (env.state.food_level > 0).sum(1)
    middle = (env.state.food == 12).any(1)
    assert (placed >= 1).all() and (placed[middle] == 1).all() and middle.any()
    assert (placed == 2).any()
    assert (env.state.spawned == env.state.food_level.sum(1)).all()


GOLDEN_PLAY = {
    "lbf2": "ce9b4606e3e767e1", "lbf2_coop": "8b7d0ea842da601b", "lbf3_4": "6ba483601dfcea45",
    "six_players": "8d0c0b107d7c953a", "sight2_penalty": "8c89bc724d09c3fc",
}
"""sha256 prefixes of a reset's and 300 steps' observations and rewards of 8 copies (runs seeded 21 and 22)."""


@pytest.mark.parametrize("name", list(GOLDEN_PLAY))
def test_seeded_play_gives_the_recorded_observations(name: str) -> None:
    """Pins the reset streams (which draw each episode start uses): a change there keeps every rule and
    the reset distribution intact, so only a recorded play shows that every seeded result changed."""
    env = NativeLBFVecEnv(SETTINGS[name], 8)
    obs, _ = env.reset(seed=[21, 22])
    rng = np.random.default_rng(3)
    digest = hashlib.sha256(obs.tobytes())
    for _ in range(300):
        actions = rng.integers(0, 6, (8, env.num_agents))
        actions[rng.random(actions.shape) < 0.4] = LOAD
        obs, rewards, *_ = env.step(actions)
        digest.update(obs.tobytes())
        digest.update(rewards.tobytes())
    assert digest.hexdigest()[:16] == GOLDEN_PLAY[name]
    assert env.counters.tolist() == [13] * 8  # the first reset and twelve 25-step episodes


def test_a_restored_env_goes_on_exactly_as_the_original() -> None:
    """state_dict is a copy (the original moving on leaves it alone) that a fresh env continues from exactly."""
    config = SETTINGS["lbf2_coop"]
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 6, (100, 4, config.players))
    env = NativeLBFVecEnv(config, 4)
    env.reset(seed=[7, 8])
    for a in actions[:40]:
        env.step(a)
    saved = env.state_dict()
    original = [env.step(a)[:4] for a in actions[40:]]
    restored = NativeLBFVecEnv(config, 4)
    restored.load_state_dict(saved)
    for mine, theirs in zip((restored.step(a)[:4] for a in actions[40:]), original, strict=True):
        for x, y in zip(mine, theirs, strict=True):
            np.testing.assert_array_equal(x, y)
    assert restored.counters.tolist() == env.counters.tolist() and restored.counters.dtype == np.uint64


def test_a_seed_list_must_divide_the_copies() -> None:
    with pytest.raises(ValueError, match="3 seeds do not divide 4 copies"):
        NativeLBFVecEnv(SETTINGS["lbf2"], 4).reset(seed=[1, 2, 3])


def test_a_cell_two_later_players_ended_on_stays_taken_until_both_are_placed() -> None:
    """Players may end an episode sharing a cell; a new start places player i off every later player's
    old cell, so with players 1 and 2 on one cell, player 1 never starts there and player 2 may."""
    config = LBFEnvConfig(size=5, players=3, foods=1)
    env = NativeLBFVecEnv(config, 400)
    env.reset(seed=1)
    env.state.pos[:] = [0, 12, 12]
    env._spawn(np.arange(400))
    assert not (env.state.pos[:, :2] == 12).any()
    assert (env.state.pos[:, 2] == 12).sum() > 5


@pytest.mark.parametrize(("size", "players", "foods", "copies"), [(30, 4, 6, 512), (12, 2, 2, 1024), (20, 6, 4, 64)])
def test_the_memory_estimate_is_within_a_factor_of_three_of_the_real_peak(size: int, players: int, foods: int, copies: int) -> None:
    """ppdac refuses a setting before training by this estimate (ppdac_core/running/resources.py), so it must
    follow the tables that grow with the grid and the state that grows with the copies."""
    config = LBFEnvConfig(size=size, players=players, foods=foods)
    rng = np.random.default_rng(0)
    tracemalloc.start()
    try:
        env = NativeLBFVecEnv(config, copies)
        env.reset(seed=1)
        for _ in range(60):
            env.step(rng.integers(0, 6, (copies, players)))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak / 3 <= memory_bytes(config, copies) <= 3 * peak


def test_the_draw_limit_counts_every_food_s_draws_together(monkeypatch: pytest.MonkeyPatch) -> None:
    """The package draws at most MAX_ATTEMPTS candidate cells for all foods of a reset together. On a
    30x30 grid nearly every first draw fits, so with a limit of 2 the first two foods are placed and
    the third, which needs a third draw, is not."""
    import envs.lbf_native as native

    monkeypatch.setattr(native, "MAX_ATTEMPTS", 2)
    env = NativeLBFVecEnv(LBFEnvConfig(size=30, players=2, foods=3), 1000)
    env.reset(seed=4)
    placed = (env.state.food_level > 0).sum(1)
    assert (placed <= 2).all() and (placed == 2).mean() > 0.9


@pytest.mark.parametrize("name", list(SETTINGS))
def test_observation_bounds_are_the_package_s(name: str) -> None:
    """The highest food level is the sum of the three highest player levels, also with six players."""
    native = NativeLBFVecEnv(SETTINGS[name], 2).single_observation_space
    package = LBFVecEnv(SETTINGS[name], 2).single_observation_space
    np.testing.assert_array_equal(native.low, package.low)
    np.testing.assert_array_equal(native.high, package.high)


def test_a_sight_one_short_of_the_grid_sees_relative_to_its_corner() -> None:
    """With sight = size - 2 a player in the far corner does not see the whole grid: its view starts at
    (1, 1), so coordinates are relative to that and the player at (0, 0) is out of view."""
    config = LBFEnvConfig(size=6, players=2, foods=1, sight=4)
    s = LBFState(
        pos=np.array([[35, 0]]), level=np.array([[2, 1]]), food=np.array([[14]]), food_level=np.array([[1]]),
        spawned=np.array([1]), t=np.array([0]), started=np.array([True]),
    )
    compare("sight4_size6", config, s, np.zeros((1, 2), np.int64), package_env(config))


def test_an_unseeded_env_plays_from_fresh_entropy() -> None:
    """Without a seed each env draws its own keys (ppdac always seeds; a user of the env alone need not)."""
    a, b = NativeLBFVecEnv(SETTINGS["lbf2"], 64), NativeLBFVecEnv(SETTINGS["lbf2"], 64)
    a.reset()
    b.reset()
    a.step(np.zeros((64, 2), np.int64))
    assert not np.array_equal(a.state.pos, b.state.pos) and a.counters.tolist() == [1] * 64
