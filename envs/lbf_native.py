"""Level-based foraging (docs/environments.md) in numpy (`backend = "native"`): lbforaging 2.0.0's rules, one `step` for all copies.

Every rule is an array operation over (copies, players, foods), read from
`lbforaging/foraging/environment.py` and checked against the package state by
state (tests/test_lbf_native.py):

- An action the package would not list as valid becomes NONE: a move off the
  grid or onto a food, a load with no food north, south, west or east.
- Every player claims a cell (its target, or its own cell when it stays or
  loads); a cell claimed by exactly one player is where that player goes, and
  everyone else stays where they are, even when that is where another player
  went (the package lets that happen, and so players can share a cell).
- Each loading player loads the first food next to it in the package's order
  north, south, west, east, together with every other player loading that
  food. The food goes if their levels add up to at least its level, and each
  of them gets level * food level / (their level sum * food spawned); if not,
  each loses `penalty`. Where one loader is next to two foods the package's
  own outcome depends on the order it pops loaders from a set (object
  hashes); this rule is what every pop order gives whenever they all agree.
- The episode terminates when no food is left; ppdac truncates at
  `episode_length` steps, as for the package backend.
- Observation of agent i: (y, x, level) per food slot, foods in row-major
  order, then per player, agent i first and the others in index order; empty
  slots (-1, -1, 0). With a `sight`, only foods within `sight` cells (in both
  directions) and players whose position relative to the view's corner lies in
  [0, 2 sight] are listed, with coordinates relative to that corner.

Episodes start from the package's reset distribution: players one by one on a
uniformly random cell not holding a player placed before them or, after the
first episode, a later player's position at the end of the last episode (the
package checks every player's current position); levels uniform in {1, 2};
then each food on a uniformly random inner cell with no player and no food
within its 3x3 block or 2 cells in a line, its level uniform from 1 (or, with
`coop`, exactly) up to the sum of the three lowest player levels. The package
draws candidate cells until one fits, 1,000 draws for all foods together:
here the number of draws a food takes is drawn from its geometric law, and
foods past the 1,000th draw are not placed, as there. (A player that finds no
cell in its 1,000 draws keeps its old cell in the package; that needs a grid
filled to the last few cells and is not reproduced.) A seeded `reset` forgets
where the last episode left the players, so it depends on its seed alone.
Placement is sequential by its definition, so `_spawn` loops over the players
and the foods, each pass for every copy being reset at once; `step` has no
loop.

Randomness is counter-based (ppdac_core.maths.rng): a copy's reset draws depend only
on its key and how many episodes it has started, so stacked runs see exactly
what they would alone.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np

from ppdac_core.maths import rng
from ppdac_core.config import LBFEnvConfig

if TYPE_CHECKING:
    from gymnasium import spaces

NONE, NORTH, SOUTH, WEST, EAST, LOAD = range(6)
DELTAS = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1], [0, 0]], np.int64)
"""(row, col) step of each action."""
FOOD_ORDER = (NORTH, SOUTH, WEST, EAST)
"""The order in which the package looks for the food a loading player loads."""
PLAYER_LEVELS = (1, 2)
"""Lowest and highest player level, as the package's registered ids have them."""
MAX_ATTEMPTS = 1000
"""Candidate cells the package draws for all foods of one reset."""
RNG_PURPOSE = 2
"""Stream purpose of LBF resets (the coin env uses 0, action noise 1)."""


@dataclass
class LBFState:
    """The full state of B copies; tests build states through it."""

    pos: np.ndarray
    """(B, N) each player's cell, row * size + col."""
    level: np.ndarray
    """(B, N) player levels."""
    food: np.ndarray
    """(B, F) food cells in row-major order, the foods left first; size * size in empty slots."""
    food_level: np.ndarray
    """(B, F) food levels, 0 in empty slots."""
    spawned: np.ndarray
    """(B,) total level of the foods the episode started with (rewards are normalised by it)."""
    t: np.ndarray
    """(B,) steps taken in the current episode."""
    started: np.ndarray
    """(B,) whether the players stand where an episode left them (the next reset avoids those cells)."""

    @classmethod
    def empty(cls, num_envs: int, players: int, foods: int, cells: int) -> LBFState:
        return cls(
            pos=np.zeros((num_envs, players), np.int64),
            level=np.zeros((num_envs, players), np.int64),
            food=np.full((num_envs, foods), cells, np.int64),
            food_level=np.zeros((num_envs, foods), np.int64),
            spawned=np.zeros(num_envs, np.int64),
            t=np.zeros(num_envs, np.int64),
            started=np.zeros(num_envs, bool),
        )


class NativeLBFVecEnv:
    """B synchronous copies of one LBF setting, stepped together with array operations."""

    def __init__(self, config: LBFEnvConfig, num_envs: int) -> None:
        self.config = config
        self.num_envs = num_envs
        self.num_agents = config.players
        self.num_foods = config.foods
        self.obs_dim = config.obs_dim
        self.num_actions = config.num_actions
        self.size = config.size
        size, cells = config.size, config.size * config.size
        self.cells = cells
        self.max_food_level = sum(sorted([PLAYER_LEVELS[1]] * config.players)[:3])
        row, col = np.divmod(np.arange(cells), size)
        self._row = np.append(row, -1)
        self._col = np.append(col, -1)
        """(cells + 1,) row and column of a cell; -1 for the empty-slot cell."""
        moved = np.stack([row, col], -1)[:, None, :] + DELTAS
        inside = ((moved >= 0) & (moved < size)).all(-1)
        self._move = np.where(inside, moved[..., 0] * size + moved[..., 1], np.arange(cells)[:, None])
        """(cells, actions) the cell an action aims at; off the grid (an invalid move) the player's own."""
        dr, dc = row[None, :] - row[:, None], col[None, :] - col[:, None]
        self._food_dir = np.zeros((cells, cells + 1), np.uint8)
        """(player cell, food cell) 2**k if the food lies next to the player in direction FOOD_ORDER[k], else 0."""
        for rank, action in enumerate(FOOD_ORDER):
            self._food_dir[:, :cells][(dr == DELTAS[action, 0]) & (dc == DELTAS[action, 1])] = 1 << rank
        self._move_bit = np.zeros(len(DELTAS), np.uint8)
        """The food-direction bit that blocks each action (0: nothing blocks it)."""
        self._move_bit[list(FOOD_ORDER)] = 1 << np.arange(len(FOOD_ORDER))
        self._near = ((np.abs(dr) <= 1) & (np.abs(dc) <= 1)) | ((dr == 0) & (np.abs(dc) <= 2)) | (
            (dc == 0) & (np.abs(dr) <= 2)
        )
        """(cells, cells) the cells a food rules out for the next one (itself included)."""
        inner = (row >= 1) & (row <= size - 2) & (col >= 1) & (col <= size - 2)
        self._outer = ~inner
        """(cells,) the border cells, where no food is placed."""
        self._inner_cells = int(inner.sum())
        with np.errstate(divide="ignore"):
            self._log_miss = np.log1p(-(np.arange(self._inner_cells + 1) / self._inner_cells))
        """(inner cells + 1,) log(1 - p) of a food's candidate draw, p = free inner cells / inner cells."""
        self._food_ids = np.arange(config.foods)
        sight = config.sight
        self._full_sight = sight == 0 or sight >= size - 1
        order = np.array([[i, *(j for j in range(config.players) if j != i)] for i in range(config.players)])
        self._order = order
        """(N, N) the players in agent i's observation: itself, then the others in index order."""
        food_slots = np.broadcast_to(np.arange(config.foods), (config.players, config.foods))
        self._slots = np.concatenate([food_slots, config.foods + order], 1)
        """(N, F + N) the (foods, players) slots of one copy that agent i's observation lists, in order."""
        self._levels = max(self.max_food_level, PLAYER_LEVELS[1]) + 1
        levels = np.arange(self._levels)
        self._triple = np.stack(np.broadcast_arrays(self._row[:, None], self._col[:, None], levels), -1)
        self._triple = self._triple.reshape(-1, 3).astype(np.float32)
        """((cells + 1) * levels, 3) the (y, x, level) triple of cell * levels + level, (-1, -1, 0) for no food."""
        self.keys = rng.stream_keys(np.random.SeedSequence().generate_state(1), num_envs, RNG_PURPOSE)
        self.counters = np.zeros(num_envs, np.uint64)
        """Episodes each copy has started since it was seeded: the position of its random stream."""
        self.state = LBFState.empty(num_envs, config.players, config.foods, cells)
        self._action_shape = (num_envs, config.players)

    @functools.cached_property
    def single_observation_space(self) -> spaces.Box:
        """The package's per-agent bounds, one row per agent (gymnasium loads on first use)."""
        from gymnasium import spaces

        edge = self.size - 1
        low = [-1, -1, 0] * (self.num_foods + self.num_agents)
        high = [edge, edge, self.max_food_level] * self.num_foods + [edge, edge, PLAYER_LEVELS[1]] * self.num_agents
        return spaces.Box(
            low=np.tile(np.array(low, np.float32), (self.num_agents, 1)),
            high=np.tile(np.array(high, np.float32), (self.num_agents, 1)),
            dtype=np.float32,
        )

    @functools.cached_property
    def single_action_space(self) -> spaces.MultiDiscrete:
        from gymnasium import spaces

        return spaces.MultiDiscrete([self.num_actions] * self.num_agents)

    @property
    def t(self) -> np.ndarray:
        """(B,) steps taken in each copy's current episode."""
        return self.state.t.copy()

    def reset(self, seed: int | Sequence[int] | None = None) -> tuple[np.ndarray, dict]:
        """Start every copy afresh. `seed` fixes all randomness that follows: one int for all copies,
        or one seed per run for copies laid out run by run (num_envs / len(seed) each)."""
        if seed is not None:
            seeds = np.atleast_1d(np.asarray(seed, dtype=np.uint64))
            if self.num_envs % len(seeds):
                raise ValueError(f"{len(seeds)} seeds do not divide {self.num_envs} copies")
            self.keys = rng.stream_keys(seeds, self.num_envs // len(seeds), RNG_PURPOSE)
            self.counters = np.zeros(self.num_envs, np.uint64)
            self.state.started[:] = False
        self._spawn(np.arange(self.num_envs))
        return self.observe(), {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Advance every copy one step with `actions` (B, N) of ints.

        Returns observations (B, N, obs_dim), rewards (B, N), terminated (B,),
        truncated (B,) and infos; copies that ended are already reset, their last
        observations in infos["final_obs"] where infos["_final_obs"] is set.
        """
        actions = np.asarray(actions, dtype=np.int64)
        if actions.shape != self._action_shape:
            raise ValueError(f"actions of shape {actions.shape}; expected {self._action_shape}")
        s = self.state
        food_dir = self._food_dir[s.pos[:, :, None], s.food[:, None, :]]
        near = np.bitwise_or.reduce(food_dir, axis=-1)
        """(B, N) the directions in which each player has a food next to it, as bits."""
        target = np.where(near & self._move_bit[actions], s.pos, self._move[s.pos, actions])
        alone = (target[:, :, None] == target[:, None, :]).sum(-1) == 1
        rewards = np.zeros(self._action_shape, np.float32)
        loading = (actions == LOAD) & (near > 0)
        if loading.any():
            rows = np.flatnonzero(loading.any(1))
            first = near[rows] & -near[rows].astype(np.int16)
            chosen = (food_dir[rows] == first[:, :, None]).argmax(-1)
            rewards[rows] = self._load(rows, loading[rows], chosen)
        s.pos = np.where(alone, target, s.pos)
        s.t += 1
        terminated = s.food_level[:, 0] == 0
        truncated = ~terminated & (s.t >= self.config.episode_length)
        obs = self.observe()
        infos: dict = {}
        ended = terminated | truncated
        if ended.any():
            infos["final_obs"] = obs.copy()
            infos["_final_obs"] = ended
            rows = np.flatnonzero(ended)
            self._spawn(rows)
            obs[rows] = self.observe(rows)
        return obs, rewards, terminated, truncated, infos

    def _load(self, rows: np.ndarray, loading: np.ndarray, chosen: np.ndarray) -> np.ndarray:
        """Load the foods of copies `rows` at once: `loading` (R, N) players load food slot `chosen` (R, N).

        Removes the foods loaded and returns the rows' rewards (R, N) float32.
        """
        s = self.state
        level, food_level = s.level[rows], s.food_level[rows]
        loads = loading[:, :, None] & (chosen[:, :, None] == self._food_ids)
        team = (loads * level[:, :, None]).sum(1)
        eaten = (team >= food_level) & (team > 0)
        at = np.arange(len(rows))[:, None]
        normaliser = np.maximum(team[at, chosen] * s.spawned[rows, None], 1).astype(np.float64)
        share = (level * food_level[at, chosen]) / normaliser
        won = eaten[at, chosen]
        rewards = np.where(loading, np.where(won, share, 0.0 - self.config.penalty), 0.0).astype(np.float32)
        if eaten.any():
            food = np.where(eaten, self.cells, s.food[rows])
            order = np.argsort(food, axis=1, kind="stable")
            s.food[rows] = food[at, order]
            s.food_level[rows] = np.where(eaten, 0, food_level)[at, order]
        return rewards

    def observe(self, rows: np.ndarray | None = None) -> np.ndarray:
        """Each agent's observation (B, N, obs_dim) float32, of copies `rows` only if given."""
        s = self.state
        pos, level, food, food_level = s.pos, s.level, s.food, s.food_level
        if rows is not None:
            pos, level, food, food_level = pos[rows], level[rows], food[rows], food_level[rows]
        if not self._full_sight:
            return self._observe_near(pos, level, food, food_level)
        codes = np.concatenate([food * self._levels + food_level, pos * self._levels + level], 1)
        return self._triple[codes[:, self._slots]].reshape(len(pos), self.num_agents, -1)

    def _observe_near(self, pos: np.ndarray, level: np.ndarray, food: np.ndarray, food_level: np.ndarray) -> np.ndarray:
        """Observations under a limited sight: what lies in each agent's view, relative to its corner."""
        sight = self.config.sight
        prow, pcol = self._row[pos], self._col[pos]
        corner_r, corner_c = np.maximum(prow - sight, 0), np.maximum(pcol - sight, 0)
        frow, fcol = self._row[food][:, None, :], self._col[food][:, None, :]
        seen_food = (
            (food_level[:, None, :] > 0)
            & (np.abs(frow - prow[:, :, None]) <= sight)
            & (np.abs(fcol - pcol[:, :, None]) <= sight)
        )
        foods = np.stack(
            np.broadcast_arrays(frow - corner_r[:, :, None], fcol - corner_c[:, :, None], food_level[:, None, :]), -1
        )
        orow = prow[:, self._order] - corner_r[:, :, None]
        ocol = pcol[:, self._order] - corner_c[:, :, None]
        seen_players = (orow >= 0) & (orow <= 2 * sight) & (ocol >= 0) & (ocol <= 2 * sight)
        players = np.stack([orow, ocol, level[:, self._order]], -1)
        parts = [_listed(foods, seen_food), _listed(players, seen_players)]
        return np.concatenate([p.reshape(len(pos), self.num_agents, -1) for p in parts], -1).astype(np.float32)

    def _spawn(self, rows: np.ndarray) -> None:
        """Start a new episode in copies `rows`, drawing from the package's reset distribution."""
        s, n, f = self.state, self.num_agents, self.num_foods
        draws = rng.uniform(self.keys[rows], self.counters[rows], site=0, shape=(2 * n + 3 * f,))
        self.counters[rows] += np.uint64(1)
        count, cells = len(rows), self.cells
        at = np.arange(count)
        old, started = s.pos[rows], s.started[rows]
        taken = np.zeros((count, cells), np.int64)
        """How many placed players, or (after the first episode) later players' old cells, hold each cell."""
        for j in range(1, n):
            taken[at, old[:, j]] += started
        pos = np.empty((count, n), np.int64)
        for i in range(n):
            pos[:, i], _ = _pick(taken == 0, draws[:, i])
            taken[at, pos[:, i]] += 1
            if i + 1 < n:
                taken[at, old[:, i + 1]] -= started
        low, high = PLAYER_LEVELS
        level = low + (draws[:, n : 2 * n] * (high - low + 1)).astype(np.int64)
        top = np.sort(level)[:, :3].sum(1)
        if self.config.rules == "1.1.1" and not self.config.coop:
            top = np.maximum(top - 1, 1)  # 1.1.1 drew randint(1, S): S itself only when S is 1
        bottom = top if self.config.coop else 1
        span = top - bottom + 1
        blocked = (taken > 0) | self._outer
        food = np.empty((count, f), np.int64)
        food_level = np.empty((count, f), np.int64)
        attempts = np.zeros(count)
        for k in range(f):
            u_cell, u_level, u_tries = draws[:, 2 * n + 3 * k : 2 * n + 3 * k + 3].T
            cell, free = _pick(~blocked, u_cell)
            attempts += _tries_until_fit(self._log_miss[free], u_tries)
            placed = attempts <= MAX_ATTEMPTS
            food[:, k] = np.where(placed, cell, cells)
            food_level[:, k] = np.where(placed, bottom + (u_level * span).astype(np.int64), 0)
            blocked |= self._near[cell] & placed[:, None]
        order = np.argsort(food, axis=1, kind="stable")
        s.pos[rows], s.level[rows] = pos, level
        s.food[rows] = food[at[:, None], order]
        s.food_level[rows] = food_level[at[:, None], order]
        s.spawned[rows] = food_level.sum(1)
        s.t[rows] = 0
        s.started[rows] = True

    def state_dict(self) -> dict:
        """The copies' full state and random-stream positions, as tensors (for checkpoints)."""
        import torch

        return {
            "state": {f.name: torch.from_numpy(getattr(self.state, f.name).copy()) for f in fields(self.state)},
            "keys": torch.from_numpy(self.keys.view(np.int64).copy()),
            "counters": torch.from_numpy(self.counters.view(np.int64).copy()),
        }

    def load_state_dict(self, state: dict) -> None:
        self.state = LBFState(**{name: value.numpy().copy() for name, value in state["state"].items()})
        self.keys = state["keys"].numpy().view(np.uint64).copy()
        self.counters = state["counters"].numpy().view(np.uint64).copy()

    def close(self) -> None:
        """Nothing to release; the package backend closes its viewers."""


def memory_bytes(config: LBFEnvConfig, copies: int) -> int:
    """Peak bytes of `copies` copies: the cell tables with the two (cells, cells) int64 offsets that build
    them, and per copy its state and a reset's (cells,) scratch rows."""
    cells = config.size * config.size
    tables = cells * (cells + 1) + cells * cells * (1 + 2 * 8) + cells * (len(DELTAS) + 4) * 8
    per_copy = 8 * (6 * cells + 4 * (config.players + config.foods) * (config.players + 2) + 8)
    return tables + copies * per_copy


def _pick(free: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A uniformly chosen free cell per row of `free` (R, cells), from draws `u` (R,); and how many were free."""
    running = np.add.accumulate(free.view(np.int8), axis=1, dtype=np.int32)
    count = running[:, -1]
    chosen = (running > (u * count).astype(np.int64)[:, None]).argmax(1)
    return chosen, count


def _tries_until_fit(log_miss: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Draws until the first that fits, each missing with log-probability `log_miss`: geometric, by inversion of `u` in [0, 1).

    One where every draw fits (log_miss = -inf); infinite where none does
    (log_miss = 0), as the package then spends all its attempts.
    """
    tries = np.full(len(u), np.inf)
    np.divide(np.log1p(-u), log_miss, out=tries, where=log_miss < 0)
    return np.floor(tries, out=tries) + 1


def _listed(items: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """`items` (B, N, K, 3) with the unseen dropped and the rest moved up in order; (-1, -1, 0) after them."""
    order = np.argsort(~seen, axis=-1, kind="stable")
    moved = np.take_along_axis(items, order[..., None], 2)
    kept = np.take_along_axis(seen, order, 2)
    return np.where(kept[..., None], moved, np.array([-1, -1, 0]))
