"""Coin-gathering (docs/environments.md), vectorised: one `step` advances every copy with array operations.

Each of the N agents lives alone in its own `width x height` room. Moving onto a
coin pays +1, onto a star clears the room's bombs. A bomb cell either cannot be
entered (`bombs = "block"`: the move is a no-op, like one off the grid) or costs
-0.5 and goes away (`"penalty"`). Levers spawn items in the puller's room and,
through one shared draw, in every other room: that is the only way agents
influence each other.

Arrays are `(envs, agents, ...)`. Autoreset follows gymnasium's same-step mode:
a copy that ends returns its first observation of the next episode, and the last
observation of the ended one is in `infos["final_obs"]`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import TYPE_CHECKING
from dataclasses import dataclass, fields

import numpy as np

if TYPE_CHECKING:
    from gymnasium import spaces

from ppdac_core.maths import rng
from ppdac_core.config import CoinEnvConfig

COIN, BOMB, STAR, NOTHING = range(4)
COIN_REWARD = 1.0
BOMB_REWARD = -0.5
RIGHT, LEFT, UP, DOWN = range(4)
MOVES = np.array([[1, 0], [-1, 0], [0, -1], [0, 1]], dtype=np.int64)


@dataclass
class CoinState:
    """The full state of B copies; tests build states by hand through it.

    `env.state` is the state as of now: edit it in place before a step and the
    step starts from it; read it again after the step (through tables, a step
    advances room indices and leaves an older `CoinState` behind).
    """

    pos: np.ndarray
    """(B, N, 2) agent cell as (x, y)."""
    coin: np.ndarray
    """(B, N) whether the room holds a coin."""
    coin_pos: np.ndarray
    """(B, N, 2) the coin's cell (meaningless without a coin)."""
    star: np.ndarray
    """(B, N) whether the room holds a star."""
    star_pos: np.ndarray
    """(B, N, 2) the star's cell (meaningless without a star)."""
    bombs: np.ndarray
    """(B, N, width) bombs in the middle row."""
    t: np.ndarray
    """(B,) steps taken in the current episode."""

    @classmethod
    def empty(cls, num_envs: int, agents: int, width: int) -> CoinState:
        return cls(
            pos=np.zeros((num_envs, agents, 2), np.int64),
            coin=np.zeros((num_envs, agents), bool),
            coin_pos=np.zeros((num_envs, agents, 2), np.int64),
            star=np.zeros((num_envs, agents), bool),
            star_pos=np.zeros((num_envs, agents, 2), np.int64),
            bombs=np.zeros((num_envs, agents, width), bool),
            t=np.zeros(num_envs, np.int64),
        )

    def reset_where(self, done: np.ndarray) -> None:
        """Put the copies flagged in `done` (B,) back to the start state."""
        for f in fields(self):
            getattr(self, f.name)[done] = 0


class CoinGatheringVecEnv:
    """B synchronous copies of a coin-gathering setting.

    Randomness is counter-based (ppdac_core.maths.rng): copy b's draws depend only on
    its key, its own step count and the draw site, so a batch of several runs'
    copies (seeded with one seed per run) behaves exactly like the runs alone.
    """

    def __init__(self, config: CoinEnvConfig, num_envs: int, tables: bool | None = None) -> None:
        """`tables`: step through `RoomTables` (default: where the setting is small enough)."""
        self.config = config
        self.num_envs = num_envs
        self.num_agents = config.agents
        self.width, self.height = config.width, config.height
        self.middle = config.height // 2
        self.obs_dim = config.obs_dim
        self.num_actions = config.num_actions
        self._block = config.bombs == "block"
        own, other = (np.cumsum([getattr(lv, side) for lv in config.levers], axis=1) for side in ("own", "other"))
        self._own_cdf, self._other_cdf = own / own[:, -1:], other / other[:, -1:]
        """Normalised: a distribution summing to 1 within rounding still covers [0, 1) exactly."""
        cells = self.width * self.height
        self._cell_xy = np.stack([np.arange(cells) % self.width, np.arange(cells) // self.width], -1)
        moved = self._cell_xy[:, None, :] + np.concatenate([MOVES, np.zeros((len(config.levers), 2), np.int64)])
        moved = np.clip(moved, 0, [self.width - 1, self.height - 1])
        self._successor = moved[..., 1] * self.width + moved[..., 0]
        """(cells, actions): the cell an action leads to; off the grid and lever pulls stay put."""
        row = self._cell_xy[:, 1]
        below, above, middle = row > self.middle, row < self.middle, row == self.middle
        self._regions = np.zeros((4, 2, cells), bool)
        """(effect, agent's half, cells): where each effect may place its item."""
        self._regions[COIN] = [below, above]
        self._regions[STAR] = [above, below]
        self._regions[BOMB] = [middle, middle]
        self._cells = cells
        self._room_offsets = np.arange(num_envs * self.num_agents) * cells
        """Where each room's cells start in a flattened (copies, agents, cells) array."""
        self._middle_cells = slice(self.middle * self.width, (self.middle + 1) * self.width)
        self._columns = np.arange(self.width)
        self._upper = np.triu(np.ones((cells, cells), np.float32))
        self._agent_ids = np.arange(self.num_agents)
        self._b, self._a = np.indices((num_envs, self.num_agents))
        self.keys = rng.stream_keys(np.random.SeedSequence().generate_state(1), num_envs, purpose=0)
        self.counters = np.zeros(num_envs, np.uint64)
        """Steps each copy has taken since it was seeded: the position of its random stream."""
        if tables is None:
            cells = config.width * config.height
            tables = room_states(config) * 4 * cells <= TABLE_ENTRIES
        self._tables = room_tables(config) if tables else None
        self.state = CoinState.empty(num_envs, self.num_agents, self.width)

    @property
    def state(self) -> CoinState:
        """Every copy's full state. Stepping through tables keeps only room indices; reading the state decodes
        them, and the decoded state is then the truth (change it in place as you like) until the next step."""
        if self._rooms is not None:
            self._state = self._tables.decode(self._rooms, self._t)
            self._rooms = None
        return self._state

    @state.setter
    def state(self, value: CoinState) -> None:
        self._state = value
        self._rooms: np.ndarray | None = None
        """(B, N) every room's state index while the tables step them (with `_t`, each copy's steps into its
        episode, both taken from `_state` at the first such step); None while `_state` holds the truth."""

    @functools.cached_property
    def single_observation_space(self) -> spaces.Box:
        """Gymnasium's space of one copy's (N, 8 + width) observations (gymnasium loads on first use)."""
        from gymnasium import spaces

        bound = float(max(self.width, self.height))
        return spaces.Box(low=-bound, high=bound, shape=(self.num_agents, self.obs_dim), dtype=np.float32)

    @functools.cached_property
    def single_action_space(self) -> spaces.MultiDiscrete:
        from gymnasium import spaces

        return spaces.MultiDiscrete([self.num_actions] * self.num_agents)

    def reset(self, seed: int | Sequence[int] | None = None) -> tuple[np.ndarray, dict]:
        """Start every copy afresh. `seed` fixes all randomness that follows: one int for all
        copies, or one seed per run for copies laid out run by run (num_envs / len(seed) each)."""
        if seed is not None:
            seeds = np.atleast_1d(np.asarray(seed, dtype=np.uint64))
            if self.num_envs % len(seeds):
                raise ValueError(f"{len(seeds)} seeds do not divide {self.num_envs} copies")
            self.keys = rng.stream_keys(seeds, self.num_envs // len(seeds), purpose=0)
            self.counters = np.zeros(self.num_envs, np.uint64)
        self.state = CoinState.empty(self.num_envs, self.num_agents, self.width)
        return self.observe(), {}

    def state_dict(self) -> dict:
        """The copies' full state and random-stream positions, as tensors (for checkpoints)."""
        import torch

        fields_ = {f.name: torch.from_numpy(getattr(self.state, f.name).copy()) for f in fields(self.state)}
        return {
            "state": fields_,
            "keys": torch.from_numpy(self.keys.view(np.int64).copy()),
            "counters": torch.from_numpy(self.counters.view(np.int64).copy()),
        }

    def load_state_dict(self, state: dict) -> None:
        self.state = CoinState(**{name: value.numpy().copy() for name, value in state["state"].items()})
        self.keys = state["keys"].numpy().view(np.uint64).copy()
        self.counters = state["counters"].numpy().view(np.uint64).copy()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Advance every copy one step with `actions` (B, N) of ints.

        Returns observations (B, N, obs_dim), rewards (B, N), terminated (B,),
        truncated (B,) and infos; copies that ended are already reset.
        """
        actions = np.asarray(actions, dtype=np.int64)
        pulled = (actions >= 4).any()
        terminated = np.zeros(self.num_envs, bool)
        infos: dict = {}
        if self._tables is None:
            s = self.state
            rewards = self._move_and_collect(actions)
            if pulled:
                pulls, effects, draws = self._lever_effects(actions)
                for i in range(self.num_agents):
                    rows = np.flatnonzero(pulls[:, i])
                    if rows.size:
                        self._spawn(rows, effects[rows, i], draws[rows, i])
            s.t += 1
            truncated = s.t >= self.config.episode_length
            obs = self.observe()
        else:
            tables = self._tables
            if self._rooms is None:
                self._rooms, self._t = tables.encode(self._state), self._state.t
            rooms = self._rooms
            rewards = tables.move_reward[rooms, actions]
            rooms[...] = tables.move_next[rooms, actions]
            if pulled:
                pulls, effects, draws = self._lever_effects(actions)
                for i in range(self.num_agents):
                    tables.spawn(rooms, np.where(pulls[:, i, None], effects[:, i], NOTHING), draws[:, i])
            self._t += 1
            truncated = self._t >= self.config.episode_length
            obs = tables.obs[rooms]
        self.counters += np.uint64(1)
        if truncated.any():
            infos["final_obs"] = obs.copy()
            infos["_final_obs"] = truncated.copy()
            if self._tables is None:
                self.state.reset_where(truncated)
                obs[truncated] = self.observe()[truncated]
            else:
                self._rooms[truncated] = tables.start
                self._t[truncated] = 0
                obs[truncated] = tables.obs[self._rooms[truncated]]
        return obs, rewards, terminated, truncated, infos

    def observe(self) -> np.ndarray:
        """Each agent's view of its own room only: (B, N, 8 + width) float32."""
        s = self.state
        obs = np.empty((self.num_envs, self.num_agents, self.obs_dim), np.float32)
        obs[..., 0:2] = s.pos
        obs[..., 2] = s.coin
        obs[..., 3:5] = (s.coin_pos - s.pos) * s.coin[..., None]
        obs[..., 5] = s.star
        obs[..., 6:8] = (s.star_pos - s.pos) * s.star[..., None]
        obs[..., 8:] = s.bombs
        return obs

    def _cell_of(self, xy: np.ndarray) -> np.ndarray:
        """Flat cell indices of (..., 2) (x, y) cells."""
        return xy[..., 1] * self.width + xy[..., 0]

    def _move_and_collect(self, actions: np.ndarray) -> np.ndarray:
        """Moves (a table of each cell's successor; off the grid is a no-op), then pick-ups.

        Under `block` a move into a bomb cell stays put, so only coins pay;
        under `penalty` the bomb entered pays -0.5 and is removed.
        Returns rewards (B, N).
        """
        s = self.state
        target = self._cell_xy[self._successor[self._cell_of(s.pos), actions]]
        bomb_there = (target[..., 1] == self.middle) & s.bombs[self._b, self._a, target[..., 0]]
        if self._block:
            s.pos = np.where(bomb_there[..., None], s.pos, target)
        else:
            s.pos = target
            s.bombs[self._b, self._a, target[..., 0]] &= ~bomb_there
        x, y = s.pos[..., 0], s.pos[..., 1]
        got_coin = s.coin & (s.coin_pos[..., 0] == x) & (s.coin_pos[..., 1] == y)
        s.coin &= ~got_coin
        got_star = s.star & (s.star_pos[..., 0] == x) & (s.star_pos[..., 1] == y)
        if got_star.any():
            s.star &= ~got_star
            s.bombs &= ~got_star[..., None]
        rewards = got_coin * np.float32(COIN_REWARD)
        return rewards if self._block else rewards + bomb_there * np.float32(BOMB_REWARD)

    def _lever_effects(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What every copy's levers do this step, applied in agent order by `step`: (pulled (B, N),
        effects (B, N, N), draws (B, N, N)), [b, i, j] being agent i's pull in room j of copy b.

        A pull gives its own effect to the puller's room and one shared effect to
        every other room. Every copy's draws of the step are made in one call,
        each the same as if its copy drew alone (site i for agent i); a copy's
        entries where agent i did not pull are left for `step` to ignore.
        """
        every = rng.uniform_sites(self.keys, self.counters, self.num_agents, (2 + self.num_agents,))
        lever = np.maximum(actions - 4, 0)
        own = (every[..., :1] >= self._own_cdf[lever]).sum(-1)
        other = (every[..., 1:2] >= self._other_cdf[lever]).sum(-1)
        effects = np.where(self._agent_ids == self._agent_ids[:, None], own[..., None], other[..., None])
        return actions >= 4, effects, every[..., 2:]

    def _spawn(self, rows: np.ndarray, effect: np.ndarray, draws: np.ndarray) -> None:
        """Apply effects (len(rows), N) of COIN/BOMB/STAR/NOTHING to every room of copies `rows`.

        Each room's new item goes to a uniformly chosen empty cell of the region
        its effect allows (one of `draws` (len(rows), N) per room); a room with no
        such cell gets nothing.
        """
        effect = np.where((effect == COIN) & self.state.coin[rows], NOTHING, effect)
        if (effect == NOTHING).all():
            return
        running = self._free_running(rows, effect)
        counts = running[..., -1]
        chosen = (running > (draws * counts).astype(np.int16)[..., None]).argmax(-1)
        self._place(rows, effect, chosen, counts > 0)

    def _free_running(self, rows: np.ndarray, effect: np.ndarray) -> np.ndarray:
        """(len(rows), N, cells) float32: how many cells up to each one are free for each room's effect.

        The running count is a BLAS product with a triangle of ones: exact for
        these small counts, and faster than cumsum.
        """
        s = self.state
        pos = s.pos[rows]
        free = self._regions[effect, (pos[..., 1] > self.middle).astype(np.int64)]
        flat = free.reshape(-1)
        room = self._room_offsets[: flat.size // self._cells].reshape(effect.shape)
        flat[room + self._cell_of(pos)] = False
        flat[(room + self._cell_of(s.coin_pos[rows]))[s.coin[rows]]] = False
        flat[(room + self._cell_of(s.star_pos[rows]))[s.star[rows]]] = False
        free[..., self._middle_cells] &= ~s.bombs[rows]
        return (free.reshape(-1, self._cells).astype(np.float32) @ self._upper).reshape(free.shape)

    def _place(self, rows: np.ndarray, effect: np.ndarray, chosen: np.ndarray, found: np.ndarray) -> None:
        """Put each room's item (its effect) on cell `chosen` (len(rows), N) where `found`."""
        s = self.state
        placed = self._cell_xy[chosen]
        new_coin, new_star = found & (effect == COIN), found & (effect == STAR)
        s.coin[rows] |= new_coin
        s.coin_pos[rows] = np.where(new_coin[..., None], placed, s.coin_pos[rows])
        s.star[rows] |= new_star
        s.star_pos[rows] = np.where(new_star[..., None], placed, s.star_pos[rows])
        new_bomb = found & (effect == BOMB)
        s.bombs[rows] |= new_bomb[..., None] & (self._columns == placed[..., None, 0])


TABLE_ENTRIES = 4_000_000
"""Settings whose spawn table (room states x effects x cells) stays within this step through tables."""


def room_states(config: CoinEnvConfig) -> int:
    """How many states one room can be in: agent cell x (coin cell or none) x (star cell or none) x bombs."""
    cells = config.width * config.height
    return cells * (cells + 1) ** 2 * 2**config.width


class RoomTables:
    """Every room state's successor under each action and each spawn, computed once by the array code.

    A room's state is one integer; a small setting (coin2: 25,992 states) then
    steps with a few lookups per call instead of some hundred array operations,
    and gives exactly what the array code gives: the tables are that code's
    output on every state. Tables of one setting are shared within a process.
    """

    def __init__(self, config: CoinEnvConfig) -> None:
        scratch = CoinGatheringVecEnv(dataclasses.replace(config, agents=1), room_states(config), tables=False)
        cells, width = scratch._cells, config.width
        self.shape = (cells, cells + 1, cells + 1, 2**width)
        """(agent cell, coin cell + 1 or 0, star cell + 1 or 0, bomb bits) of a state index."""
        self.powers = 2 ** np.arange(width)
        self.start = int(self.encode(CoinState.empty(1, 1, width))[0, 0])
        """The state every room starts an episode in (agent at (0, 0), nothing in the room)."""
        ids = np.arange(room_states(config))
        agent, coin, star, bombs = np.unravel_index(ids, self.shape)
        self.decoded = CoinState(
            pos=scratch._cell_xy[agent][:, None], coin=(coin > 0)[:, None],
            coin_pos=scratch._cell_xy[np.maximum(coin - 1, 0)][:, None], star=(star > 0)[:, None],
            star_pos=scratch._cell_xy[np.maximum(star - 1, 0)][:, None],
            bombs=((bombs[:, None] & self.powers) > 0)[:, None], t=np.zeros(len(ids), np.int64),
        )
        """Each state as a one-room CoinState (state s is copy s)."""

        def fresh() -> CoinState:
            scratch.state = CoinState(**{f.name: getattr(self.decoded, f.name).copy() for f in fields(CoinState)})
            return scratch.state

        fresh()
        self.obs = scratch.observe()[:, 0]
        self.move_next = np.empty((len(ids), config.num_actions), np.int32)
        self.move_reward = np.empty((len(ids), config.num_actions), np.float32)
        for a in range(config.num_actions):
            fresh()
            self.move_reward[:, a] = scratch._move_and_collect(np.full((len(ids), 1), a))[:, 0]
            self.move_next[:, a] = self.encode(scratch.state)[:, 0]
        self.free_count = np.zeros((len(ids), 4), np.int64)
        self.spawn_next = np.repeat(ids.astype(np.int32)[:, None, None], 4 * cells, 1).reshape(-1, 4, cells)
        for effect in (COIN, BOMB, STAR):
            fresh()
            effects = np.full((len(ids), 1), effect)
            running = scratch._free_running(ids, effects)[:, 0]
            count = running[:, -1].astype(np.int64) * ~(self.decoded.coin[:, 0] & (effect == COIN))
            self.free_count[:, effect] = count
            for k in range(int(count.max(initial=0))):
                fresh()
                found = count > k
                scratch._place(ids, effects, (running > k).argmax(-1)[:, None], found[:, None])
                self.spawn_next[found, effect, k] = self.encode(scratch.state)[found, 0]

    def encode(self, s: CoinState) -> np.ndarray:
        """The state index of every room: (B, N)."""
        width = self.powers.size
        agent = s.pos[..., 1] * width + s.pos[..., 0]
        coin = np.where(s.coin, s.coin_pos[..., 1] * width + s.coin_pos[..., 0] + 1, 0)
        star = np.where(s.star, s.star_pos[..., 1] * width + s.star_pos[..., 0] + 1, 0)
        return np.ravel_multi_index((agent, coin, star, s.bombs @ self.powers), self.shape)

    def decode(self, rooms: np.ndarray, t: np.ndarray) -> CoinState:
        """The full state of copies whose rooms are in states `rooms` (B, N), `t` (B,) steps into their episode."""
        fields_ = {f: getattr(self.decoded, f)[rooms, 0] for f in ("pos", "coin", "coin_pos", "star", "star_pos", "bombs")}
        return CoinState(**fields_, t=t)

    def spawn(self, rooms: np.ndarray, effect: np.ndarray, draws: np.ndarray) -> None:
        """`CoinGatheringVecEnv._spawn` on state indices, in every copy at once: rooms (B, N) updated in place.

        NOTHING leaves every state as it is (no free cell, and its successor is itself), so copies
        without a pull take it rather than being picked out; flat indices are faster than three.
        """
        at = rooms * 4 + effect
        k = (draws * self.free_count.reshape(-1)[at]).astype(np.int64)
        rooms[...] = self.spawn_next.reshape(-1)[at * self.spawn_next.shape[-1] + k]


@functools.lru_cache(maxsize=8)
def room_tables(config: CoinEnvConfig) -> RoomTables:
    """One setting's tables, built once per process (about 0.2 s for coin2) and shared by its envs."""
    return RoomTables(config)
