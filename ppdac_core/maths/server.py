"""The trajectory server of PPDAC (docs/algorithms.md): it sees timestep ids and rankings, nothing else.

The server never receives an observation, action or reward. It is told the ids
of each collected step, laid out (steps, envs) so that a column is one env copy's
consecutive steps; it cuts the recent window into trajectories of m consecutive
steps of one copy, draws disjoint pairs of them, and collects every agent's
(perturbed) answer. It also counts how often each trajectory was ranked, for the
privacy account: a histogram over every trajectory it ever cut, those that left
the window included (counts it holds anyway, so it learns nothing new).

With `rows` it draws as the authors' server did (docs/settings.md): the window
is a ring of rows of m positions shared by every copy; a pair is two rows, and
it is asked of every copy, so one copy in two time windows. The row being
written holds new ids up to the current step and the previous round's after
it, and can be drawn; such a row is counted as a ranking of both chunks.
"""

from __future__ import annotations

import math

import numpy as np


def window_steps(num_envs: int, capacity: int, trajectory_length: int, rows: bool = False) -> int:
    """Steps of each copy the server keeps: its share of `capacity`, at least one trajectory, and under `rows` a
    whole number of rows. The configuration's feasibility check asks this too, so the two never disagree."""
    window = max(capacity // num_envs, trajectory_length)
    return window - window % trajectory_length if rows else window


class TrajectoryServer:
    """Holds the ids of the last `capacity` steps and the rankings collected for them."""

    def __init__(
        self, num_envs: int, capacity: int, trajectory_length: int, pairs: int, seed: int, cap: float = math.inf,
        rows: bool = False,
    ) -> None:
        self.num_envs = num_envs
        self.cap = cap
        """Most rankings one trajectory may receive (a privacy budget); a trajectory that reached it is never drawn."""
        self.length = trajectory_length
        self.pairs = pairs
        self.rows = rows
        self.window = window_steps(num_envs, capacity, trajectory_length, rows)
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
        """Record the ids (T, B) of a new rollout; column b continues env copy b.

        Every chunk first counted in these steps takes its slot over from the
        chunk `slots` before it, whose counts are retired into the histogram.
        """
        first = self.steps
        self.steps += len(ids)
        kept = ids[-self.window:]  # steps a window further back would be overwritten within this rollout
        self.ids[:, np.arange(self.steps - len(kept), self.steps) % self.window] = kept.T
        for chunk in range(max(self.counted(first), self.slots), self.counted(self.steps)):
            slot = chunk % self.slots
            self.retired = _merged(self.retired, np.bincount(self.times_ranked[:, slot]))
            self.times_ranked[:, slot] = 0

    def counted(self, steps: int) -> int:
        """Chunks that can have been ranked after `steps` steps: the complete ones, and under `rows` the one begun."""
        return -(-steps // self.length) if self.rows else steps // self.length

    def _available(self) -> np.ndarray:
        """Chunk indices k of complete trajectories fully inside the window."""
        first = -(-max(self.steps - self.window, 0) // self.length)
        return np.arange(first, self.steps // self.length)

    def draw_pairs(self) -> np.ndarray | None:
        """Disjoint random pairs of trajectories as ids, shape (pairs, 2, m); None until enough exist.

        Only trajectories ranked fewer than `cap` times are drawn: one that
        reached its budget is retired, however recent.
        """
        if self.rows:
            return self._draw_rows()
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

    def _draw_rows(self) -> np.ndarray | None:
        """`pairs // num_envs` rows against as many, each pair asked of every copy: (pairs, 2, m), copy-major."""
        per_side = self.pairs // self.num_envs
        rows = self.window // self.length if self.steps >= self.window else self.steps // self.length
        if rows < 2 * per_side:
            return None
        drawn = self.rng.permutation(rows)[: 2 * per_side]
        positions = drawn[:, None] * self.length + np.arange(self.length)  # (2 * per_side, m)
        written = self.steps - 1 - (self.steps - 1 - positions) % self.window  # the step last written there
        for chunks in written // self.length:
            self.times_ranked[:, np.unique(chunks) % self.slots] += 1
        ids = self.ids[:, positions]  # (B, 2 * per_side, m)
        return np.stack([ids[:, :per_side], ids[:, per_side:]], 2).reshape(self.pairs, 2, self.length)

    def collect(self, answers: np.ndarray) -> np.ndarray:
        """Take every agent's answers (N, pairs); return each agent's target: the others' mean (N, pairs)."""
        self.rankings += answers.shape[1]
        return (answers.sum(0) - answers) / (answers.shape[0] - 1)

    def state_dict(self) -> dict:
        """Everything the server holds, for checkpoints: ids, counts and its generator's state.

        torch is imported here: configuration checks read `window_steps` from this module, and the commands
        that only list or plot must start without torch.
        """
        import torch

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
        counted = self.counted(self.steps)
        live = min(counted, self.slots)
        slots = (counted - 1 - np.arange(live)) % self.slots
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
