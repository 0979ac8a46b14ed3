"""The trajectory server of PPDAC (SPEC 2.3): it sees timestep ids and rankings, nothing else.

The server never receives an observation, action or reward. It is told the ids
of each collected step, laid out (steps, envs) so that a column is one env copy's
consecutive steps; it cuts the recent window into trajectories of m consecutive
steps of one copy, draws disjoint pairs of them, and collects every agent's
(perturbed) answer. It also counts how often each trajectory was ranked, for the
privacy account: a histogram over every trajectory it ever cut, those that left
the window included (counts it holds anyway, so it learns nothing new).
"""

from __future__ import annotations

import math

import numpy as np
import torch


class TrajectoryServer:
    """Holds the ids of the last `capacity` steps and the rankings collected for them."""

    def __init__(
        self, num_envs: int, capacity: int, trajectory_length: int, pairs: int, seed: int, cap: float = math.inf
    ) -> None:
        self.num_envs = num_envs
        self.cap = cap
        """Most rankings one trajectory may receive (a privacy budget); a trajectory that reached it is never drawn."""
        self.length = trajectory_length
        self.pairs = pairs
        self.window = max(capacity // num_envs, trajectory_length)
        self.ids = np.zeros((num_envs, self.window), np.int64)
        self.steps = 0
        """Steps registered per env copy."""
        self.slots = self.window // trajectory_length + 2
        self.times_ranked = np.zeros((num_envs, self.slots), np.int64)
        """Rankings of the trajectories of the last `slots` chunks of each copy, chunk k in slot k % slots."""
        self.retired = np.zeros(1, np.int64)
        """Histogram of the trajectories whose slot was reused: retired[k] of them were ranked k times."""
        self.rankings = 0
        """Queries each agent has answered."""
        self.rng = np.random.default_rng(seed)

    def register(self, ids: np.ndarray) -> None:
        """Record the ids (T, B) of a new rollout; column b continues env copy b."""
        for t in range(ids.shape[0]):
            self.ids[:, self.steps % self.window] = ids[t]
            self.steps += 1
            chunk = self.steps // self.length - 1
            if self.steps % self.length == 0 and chunk >= self.slots:
                slot = chunk % self.slots
                self.retired = _merged(self.retired, np.bincount(self.times_ranked[:, slot]))
                self.times_ranked[:, slot] = 0

    def _available(self) -> np.ndarray:
        """Chunk indices k of complete trajectories fully inside the window."""
        first = -(-max(self.steps - self.window, 0) // self.length)
        return np.arange(first, self.steps // self.length)

    def draw_pairs(self) -> np.ndarray | None:
        """Disjoint random pairs of trajectories as ids, shape (pairs, 2, m); None until enough exist.

        Only trajectories ranked fewer than `cap` times are drawn: one that
        reached its budget is retired, however recent.
        """
        chunks = self._available()
        candidates = np.arange(len(chunks) * self.num_envs)
        if self.cap != math.inf:
            counts = self.times_ranked[candidates % self.num_envs, chunks[candidates // self.num_envs] % self.slots]
            candidates = candidates[counts < self.cap]
        if len(candidates) < 2 * self.pairs:
            return None
        picks = candidates[self.rng.choice(len(candidates), size=2 * self.pairs, replace=False)]
        env, chunk = picks % self.num_envs, chunks[picks // self.num_envs]
        np.add.at(self.times_ranked, (env, chunk % self.slots), 1)
        positions = (chunk[:, None] * self.length + np.arange(self.length)) % self.window
        return self.ids[env[:, None], positions].reshape(self.pairs, 2, self.length)

    def collect(self, answers: np.ndarray) -> np.ndarray:
        """Take every agent's answers (N, pairs); return each agent's target: the others' mean (N, pairs)."""
        self.rankings += answers.shape[1]
        return (answers.sum(0) - answers) / (answers.shape[0] - 1)

    def state_dict(self) -> dict:
        """Everything the server holds, for checkpoints: ids, counts and its generator's state."""
        return {
            "ids": torch.from_numpy(self.ids.copy()),
            "times_ranked": torch.from_numpy(self.times_ranked.copy()),
            "steps": self.steps,
            "retired": torch.from_numpy(self.retired.copy()),
            "rankings": self.rankings,
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict) -> None:
        self.ids[:] = state["ids"].numpy()
        self.times_ranked[:] = state["times_ranked"].numpy()
        self.steps, self.rankings = state["steps"], state["rankings"]
        self.retired = state["retired"].numpy().copy()
        self.rng.bit_generator.state = state["rng"]

    def histogram(self) -> np.ndarray:
        """h[k]: how many of the complete trajectories cut so far were ranked k times."""
        live = min(self.steps // self.length, self.slots)
        slots = (self.steps // self.length - 1 - np.arange(live)) % self.slots
        return _merged(self.retired, np.bincount(self.times_ranked[:, slots].ravel()))

    @property
    def retired_by_budget(self) -> int:
        """Trajectories that reached the budget's most rankings and were never drawn again."""
        if self.cap == math.inf:
            return 0
        return int(self.histogram()[int(self.cap):].sum())

    @property
    def most_ranked(self) -> int:
        """How many times the most-ranked trajectory so far was ranked."""
        return int(np.flatnonzero(self.histogram()).max(initial=0))


def _merged(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The sum of two histograms of different lengths."""
    out = np.zeros(max(a.size, b.size), np.int64)
    out[: a.size] = a
    out[: b.size] += b
    return out
