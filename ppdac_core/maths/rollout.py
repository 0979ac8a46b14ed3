"""Rollout storage and n-step returns, shared by every algorithm.

A rollout holds T steps of B environment copies for G members (agents, or
runs x agents when several runs are stacked), stored `(steps, envs, members, ...)`
as CleanRL does. Networks want member-major `(members, samples, ...)`;
`member_major` and `time_major` convert.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, fields, replace

import numpy as np
import torch


@dataclass
class Rollout:
    """One update's experience. Everything here is private to the agent of its column."""

    obs: torch.Tensor
    """(T, B, G, D) observation each action was taken from."""
    actions: torch.Tensor
    """(T, B, G) int64 actions."""
    rewards: torch.Tensor
    """(T, B, G) local rewards."""
    next_obs: torch.Tensor
    """(T, B, G, D) observation after the step: the episode's last one where it ended."""
    terminated: torch.Tensor
    """(T, B, G) bool, the member's episode truly ended (no bootstrap)."""
    truncated: torch.Tensor
    """(T, B, G) bool, the episode was cut by a time limit (bootstrap from next_obs)."""
    ids: torch.Tensor
    """(T, B) int64 unique timestep ids, the only thing about a step the trajectory server sees."""
    truncated_inside: bool = True
    """Whether an episode may have been cut by its time limit before the rollout's last step, so that targets
    bootstrap there too (`bootstrap_values`). The collector, which knows, says False where none was; a rollout
    made any other way keeps True, which is right for any `truncated`, even one edited after."""

    def to(self, device: torch.device) -> Rollout:
        """The same rollout on `device` (itself where it already is there); its other fields as they are."""
        tensors = {f.name: value for f in fields(self) if isinstance(value := getattr(self, f.name), torch.Tensor)}
        return replace(self, **{name: value.to(device) for name, value in tensors.items()})

    @property
    def steps(self) -> int:
        return self.obs.shape[0]

    @property
    def envs(self) -> int:
        return self.obs.shape[1]


class RolloutBuffer:
    """Preallocated numpy storage filled step by step; `rollout()` wraps it as tensors without copying."""

    def __init__(self, steps: int, envs: int, members: int, obs_dim: int) -> None:
        self.obs = np.zeros((steps, envs, members, obs_dim), np.float32)
        self.next_obs = np.zeros_like(self.obs)
        self.actions = np.zeros((steps, envs, members), np.int64)
        self.rewards = np.zeros((steps, envs, members), np.float32)
        self.terminated = np.zeros((steps, envs, members), bool)
        self.truncated = np.zeros((steps, envs, members), bool)
        self.ids = np.zeros((steps, envs), np.int64)

    def rollout(self) -> Rollout:
        return Rollout(
            obs=torch.from_numpy(self.obs),
            actions=torch.from_numpy(self.actions),
            rewards=torch.from_numpy(self.rewards),
            next_obs=torch.from_numpy(self.next_obs),
            terminated=torch.from_numpy(self.terminated),
            truncated=torch.from_numpy(self.truncated),
            ids=torch.from_numpy(self.ids),
            truncated_inside=bool(self.truncated[:-1].any()),
        )


def bootstrap_values(values_of: Callable[[torch.Tensor], torch.Tensor], rollout: Rollout) -> torch.Tensor:
    """`values_of(rollout.next_obs)` (T, B, ...) where `nstep_returns` bootstraps from it, zeros elsewhere.

    Targets bootstrap only at truncations and at the rollout's last step. Where no
    episode was truncated before that step (coin's 100-step episodes end with a
    25-step rollout), only the last step's observations go through the network:
    4 rows a member instead of 100. The last step goes through on its own either
    way, so that a run's values round alike whether or not a run stacked with it
    was truncated inside its rollout.
    """
    last = values_of(rollout.next_obs[-1:])
    if rollout.truncated_inside:
        inside = values_of(rollout.next_obs[:-1])
    else:
        inside = last.new_zeros((rollout.steps - 1, *last.shape[1:]))
    return torch.cat([inside, last])


def nstep_returns(
    rewards: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """n-step targets Y_t = r_t + γ Y_{t+1}, cut at episode ends and at the rollout's end.

    rewards and next_values (value of next_obs, read only where it bootstraps) are (T, B, ...); terminated and
    truncated are (T, B, ...) with as many or fewer trailing dims. At a truncation
    and at the last step the target bootstraps from next_values; at a
    termination it does not bootstrap at all.

    Computed without a loop over t: with a_k = r_k + γ·V_k where step k bootstraps
    (else r_k), Y_t = Σ_k γ^(k−t) a_k over k from t up to the first step at or after
    t that ends the sum (a cut or a termination).
    """
    steps = rewards.shape[0]
    extra = (1,) * (rewards.dim() - terminated.dim())
    cut = truncated.clone()
    cut[-1] = True
    stop = (cut | terminated).view(*terminated.shape, *extra)
    bootstrap = (cut & ~terminated).view(*terminated.shape, *extra)
    a = rewards + gamma * bootstrap * next_values
    ends_before = torch.cumsum(stop, 0) - stop.long()
    discounts = _discounts(steps, gamma, rewards.dtype, rewards.device).view(steps, steps, *([1] * (rewards.dim() - 1)))
    same_segment = ends_before[None] == ends_before[:, None]
    terms = torch.where(same_segment, discounts, 0.0) * a[None]  # [t, k, ...]
    return terms.movedim(1, -1).contiguous().sum(-1)  # over k in contiguous rows: see `over_samples`


@functools.lru_cache(maxsize=16)
def _discounts(steps: int, gamma: float, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(T, T): γ^(k − t) at [t, k] for k ≥ t, else 0; the same for every update, so made once."""
    t = torch.arange(steps, device=device)
    lag = t[None, :] - t[:, None]
    return torch.where(lag >= 0, gamma ** lag.clamp(min=0).to(dtype), 0.0)


def over_samples(x: torch.Tensor) -> torch.Tensor:
    """(T, B, G, ...) -> (G, ..., T*B): each member's samples as one contiguous row.

    torch reduces over leading dimensions in an order that depends on the
    size of the trailing ones, so a mean over (T, B) of (T, B, G) rounds
    differently for 2 members than for 12, and a run's curve would depend on
    the stack it trained in. A reduction over a contiguous last dimension
    takes every row the same way whatever the number of rows.
    """
    return x.movedim((0, 1), (-2, -1)).reshape(*x.shape[2:], -1).contiguous()


def sample_mean(x: torch.Tensor) -> torch.Tensor:
    """Each member's mean over its (T, B) samples: (T, B, G, ...) -> (G, ...), the same stacked or alone."""
    return over_samples(x).mean(-1)


def normalise(x: torch.Tensor) -> torch.Tensor:
    """Zero mean, unit std over the (T, B) samples, each member over its own, the same stacked or alone."""
    rows = over_samples(x)
    mean, std = rows.mean(-1), rows.std(-1)
    return (x - mean) / (std + 1e-8)


def broadcast_value_loss(
    returns: torch.Tensor, values: torch.Tensor, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean over every pair (i, j) of a member's samples of w_j (Y_j − V_i)²: (T, B, G, ...) -> (G, ...).

    The authors' critic loss: their values are (batch, 1) and their targets
    (batch,), so the difference broadcasts to (batch, batch). Expanded,
    mean_j(w_j Y_j²) − 2 mean_j(w_j Y_j) mean_i(V_i) + mean_j(w_j) mean_i(V_i²),
    without the batch² matrix; each V_i is pulled towards the batch's mean target.
    Equals the (batch, batch) form: tests/test_settings.py `test_broadcast_terms_equal_the_authors_batch_by_batch_forms`.
    """
    w = torch.ones_like(returns) if weights is None else weights
    return (
        sample_mean(w * returns.pow(2))
        - 2 * sample_mean(w * returns) * sample_mean(values)
        + sample_mean(w) * sample_mean(values.pow(2))
    )


def broadcast_advantages(returns: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """The advantage the authors' actor loss amounts to: (Y_j − mean Y) / s for every sample j, (T, B, G, ...).

    Their (batch, batch) differences A_ij = Y_j − V_i are normalised as a whole
    and multiply log π_j along j; the mean over i of the normalised A_ij is
    (Y_j − mean Y) / s, with s² the unbiased variance of all batch² entries:
    n² (var Y + var V) / (n² − 1), population variances over the n samples.
    Equals their batch² form: tests/test_settings.py `test_broadcast_terms_equal_the_authors_batch_by_batch_forms`.
    """
    y, v = over_samples(returns), over_samples(values)
    n2 = y.shape[-1] ** 2
    std = ((y.var(-1, correction=0) + v.var(-1, correction=0)) * n2 / max(n2 - 1, 1)).sqrt()
    return (returns - y.mean(-1)) / (std + 1e-8)


def member_major(x: torch.Tensor) -> torch.Tensor:
    """(T, B, N, ...) -> (N, T*B, ...), the layout stacked networks take."""
    t, b, n = x.shape[:3]
    return x.reshape(t * b, n, *x.shape[3:]).transpose(0, 1)


def time_major(x: torch.Tensor, steps: int, envs: int) -> torch.Tensor:
    """(N, T*B, ...) -> (T, B, N, ...), the layout returns are computed in."""
    return x.transpose(0, 1).reshape(steps, envs, x.shape[0], *x.shape[2:])
