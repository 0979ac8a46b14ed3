"""Coin-gathering (SPEC 1.1), vectorised: one `step` advances every copy with array operations.

Each of the N agents lives alone in its own `width x height` room. Moving onto a
coin pays +1, onto a bomb -0.5, onto a star clears the room's bombs. Levers spawn
items in the puller's room and, through one shared draw, in every other room:
that is the only way agents influence each other.

Arrays are `(envs, agents, ...)`. Autoreset follows gymnasium's same-step mode:
a copy that ends returns its first observation of the next episode, and the last
observation of the ended one is in `infos["final_obs"]`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
from gymnasium import spaces

from ppdac_core import rng
from ppdac_core.config import CoinEnvConfig

COIN, BOMB, STAR, NOTHING = range(4)
COIN_REWARD = 1.0
BOMB_REWARD = -0.5
RIGHT, LEFT, UP, DOWN = range(4)
MOVES = np.array([[1, 0], [-1, 0], [0, -1], [0, 1]], dtype=np.int64)


@dataclass
class CoinState:
    """The full state of B copies; tests build states by hand through it."""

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

    Randomness is counter-based (ppdac_core.rng): copy b's draws depend only on
    its key, its own step count and the draw site, so a batch of several runs'
    copies (seeded with one seed per run) behaves exactly like the runs alone.
    """

    def __init__(self, config: CoinEnvConfig, num_envs: int) -> None:
        self.config = config
        self.num_envs = num_envs
        self.num_agents = config.agents
        self.width, self.height = config.width, config.height
        self.middle = config.height // 2
        self.obs_dim = config.obs_dim
        self.num_actions = config.num_actions
        self.single_observation_space = spaces.Box(
            low=-float(max(self.width, self.height)),
            high=float(max(self.width, self.height)),
            shape=(self.num_agents, self.obs_dim),
            dtype=np.float32,
        )
        self.single_action_space = spaces.MultiDiscrete([self.num_actions] * self.num_agents)
        self._own_cdf = np.cumsum([lv.own for lv in config.levers], axis=1)
        self._other_cdf = np.cumsum([lv.other for lv in config.levers], axis=1)
        moves = np.zeros((self.num_actions, 2), np.int64)
        moves[:4] = MOVES
        self._moves = moves
        self._upper = np.array([self.width - 1, self.height - 1])
        rows = np.arange(self.height)
        self._rows_below = rows > self.middle
        self._rows_above = rows < self.middle
        self._rows_middle = rows == self.middle
        self._agent_ids = np.arange(self.num_agents)
        self._b, self._a = np.indices((num_envs, self.num_agents))
        self.keys = rng.stream_keys(np.random.SeedSequence().generate_state(1), num_envs, purpose=0)
        self.counters = np.zeros(num_envs, np.uint64)
        """Steps each copy has taken since it was seeded: the position of its random stream."""
        self.state = CoinState.empty(num_envs, self.num_agents, self.width)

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

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Advance every copy one step with `actions` (B, N) of ints.

        Returns observations (B, N, obs_dim), rewards (B, N), terminated (B,),
        truncated (B,) and infos; copies that ended are already reset.
        """
        actions = np.asarray(actions, dtype=np.int64)
        s = self.state
        rewards = self._move_and_collect(actions)
        if (actions >= 4).any():
            self._pull_levers(actions)
        s.t += 1
        self.counters += np.uint64(1)
        truncated = s.t >= self.config.episode_length
        terminated = np.zeros(self.num_envs, bool)
        infos: dict = {}
        obs = self.observe()
        if truncated.any():
            infos["final_obs"] = obs.copy()
            infos["_final_obs"] = truncated.copy()
            s.reset_where(truncated)
            obs[truncated] = self.observe()[truncated]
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

    def _move_and_collect(self, actions: np.ndarray) -> np.ndarray:
        """Moves (a move off the grid is a no-op, i.e. a clip), then pick-ups; returns rewards (B, N)."""
        s = self.state
        s.pos = np.clip(s.pos + self._moves[actions], 0, self._upper)
        got_coin = s.coin & (s.coin_pos == s.pos).all(-1)
        s.coin &= ~got_coin
        x = s.pos[..., 0]
        bomb_here = (s.pos[..., 1] == self.middle) & s.bombs[self._b, self._a, x]
        s.bombs[self._b, self._a, x] &= ~bomb_here
        got_star = s.star & (s.star_pos == s.pos).all(-1)
        if got_star.any():
            s.star &= ~got_star
            s.bombs &= ~got_star[..., None]
        return got_coin * np.float32(COIN_REWARD) + bomb_here * np.float32(BOMB_REWARD)

    def _pull_levers(self, actions: np.ndarray) -> None:
        """Apply pulled levers in agent order: own effect to the puller, one shared effect to the rest."""
        lever = actions - 4
        pulled = lever >= 0
        for i in range(self.num_agents):
            if not pulled[:, i].any():
                continue
            k = np.where(pulled[:, i], lever[:, i], 0)
            draws = rng.uniform(self.keys, self.counters, site=3 * i, shape=(2,))
            own = (draws[:, :1] >= self._own_cdf[k]).sum(1)
            other = (draws[:, 1:] >= self._other_cdf[k]).sum(1)
            effect = np.where(self._agent_ids == i, own[:, None], other[:, None])
            effect[~pulled[:, i]] = NOTHING
            self._spawn(effect, site=3 * i + 1)

    def _spawn(self, effect: np.ndarray, site: int) -> None:
        """Apply one effect (B, N) of COIN/BOMB/STAR/NOTHING to every room at once."""
        s = self.state
        coin = (effect == COIN) & ~s.coin
        bomb = effect == BOMB
        star = effect == STAR
        if not (coin.any() or bomb.any() or star.any()):
            return
        upper_half = (s.pos[..., 1] <= self.middle)[..., None]
        rows = coin[..., None] & np.where(upper_half, self._rows_below, self._rows_above)
        rows |= star[..., None] & np.where(upper_half, self._rows_above, self._rows_below)
        rows |= bomb[..., None] & self._rows_middle
        found, cell = self._random_free_cell(rows, site)
        placed = np.stack([cell % self.width, cell // self.width], -1)
        b_idx, a_idx = np.nonzero(found & bomb)
        s.bombs[b_idx, a_idx, placed[b_idx, a_idx, 0]] = True
        for present, where, mask in ((s.coin, s.coin_pos, coin), (s.star, s.star_pos, star)):
            new = found & mask
            present |= new
            where[new] = placed[new]

    def _random_free_cell(self, rows: np.ndarray, site: int) -> tuple[np.ndarray, np.ndarray]:
        """A uniform random empty cell among the allowed `rows` (B, N, H) of each room.

        Returns whether one exists (B, N) and its flat index y * width + x.
        """
        s = self.state
        b, a = self._b, self._a
        free = np.repeat(rows[..., None], self.width, axis=-1)
        free[b, a, s.pos[..., 1], s.pos[..., 0]] = False
        free[b, a, s.coin_pos[..., 1], s.coin_pos[..., 0]] &= ~s.coin
        free[b, a, s.star_pos[..., 1], s.star_pos[..., 0]] &= ~s.star
        free[:, :, self.middle, :] &= ~s.bombs
        free = free.reshape(self.num_envs, self.num_agents, -1)
        draws = rng.uniform(self.keys, self.counters, site=site, shape=free.shape[1:])
        scores = np.where(free, draws, -1.0)
        return free.any(-1), scores.argmax(-1)
