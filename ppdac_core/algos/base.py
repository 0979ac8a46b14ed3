"""The advantage actor-critic machinery every algorithm shares (docs/algorithms.md, common part).

An algorithm subclasses `ActorCritic` and states only its loss (and, for PPDAC,
what it does before the update). Networks are stacked over G = R x N members:
R runs (seeds or sweep values trained together) of N agents each, member
g = r * N + i being agent i of run r. No loss term mixes members unless the
algorithm asks for it (SEAC does, within a run, on purpose).

Data are member-major inside a rollout: (T, B, G, ...), B copies per run.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import ClassVar

import numpy as np
import torch
from torch import nn

from ppdac_core.config import RunConfig
from ppdac_core.maths.compiled import compiled_gradient
from ppdac_core.maths.nets import StackedMLP
from ppdac_core.maths.optim import Adam
from ppdac_core.maths.rollout import (
    Rollout,
    bootstrap_values,
    broadcast_advantages,
    broadcast_value_loss,
    member_major,
    normalise,
    nstep_returns,
    sample_mean,
    time_major,
)

Metrics = dict[str, torch.Tensor]
"""Diagnostics of one update, each a (G,) tensor of per-member values."""


def gumbel(uniform: np.ndarray) -> np.ndarray:
    """Standard Gumbel draws from uniform ones: argmax(logits + gumbel) samples softmax(logits)."""
    return -np.log(-np.log(np.maximum(uniform, 1e-20)))


class ActorCritic:
    """Per-agent actor and critic with one Adam optimiser and per-network, per-agent clipping."""

    name: ClassVar[str]

    def __init__(self, configs: Sequence[RunConfig], obs_dim: int, num_actions: int, num_agents: int) -> None:
        train = configs[0].train
        self.configs = list(configs)
        self.train = train
        self.runs = len(configs)
        self.num_agents = num_agents
        self.members = self.runs * num_agents
        self.num_actions = num_actions
        self.actor = StackedMLP(self.members, obs_dim, train.hidden, num_actions)
        self.critic = StackedMLP(self.members, obs_dim, train.hidden, 1)
        self.networks: list[nn.Module] = [self.actor, self.critic, *self.extra_networks(obs_dim)]
        self.optimizer = Adam(self.networks, lr=train.lr, eps=train.adam_eps)
        self.device = torch.device("cpu")
        self.acting_actor = self.actor
        """The actor acting runs through: the actor itself on the CPU, a CPU copy synced after every update otherwise."""

    def compile(self) -> None:
        """Take the gradients through torch.compile from now on (ppdac_core/maths/compiled.py): `gradient`
        becomes, on this instance, one compiled frame that computes the same."""
        self.gradient = compiled_gradient(self.loss, self.optimizer, self.train.max_grad_norm)  # type: ignore[method-assign]

    def to(self, device: torch.device | str) -> None:
        """Move the learner (networks, optimiser state) to `device`; acting stays on the CPU.

        Environments are numpy on the CPU and a step's batch is tiny, so actions
        come from a CPU copy of the actor rather than a device round trip per step.
        """
        self.device = torch.device(device)
        if self.device.type != "cpu":
            self.acting_actor = copy.deepcopy(self.actor)
        for module in self.stacked_modules():
            module.to(self.device)
        self.optimizer.to(self.device)

    def sync_acting(self) -> None:
        """Bring the CPU acting copy up to date with the actor (nothing to do on the CPU)."""
        if self.acting_actor is not self.actor:
            self.acting_actor.load_state_dict(self.actor.state_dict())

    def per_member(self, values: Sequence[float]) -> torch.Tensor:
        """A per-run hyperparameter as a (G,) tensor, repeated for each agent of the run."""
        return torch.tensor(values, dtype=torch.float32, device=self.device).repeat_interleave(self.num_agents)

    def extra_networks(self, obs_dim: int) -> list[nn.Module]:
        """Networks beyond actor and critic that share the actor-critic optimiser."""
        return []

    def stacked_modules(self) -> list[nn.Module]:
        """Every module with member-stacked parameters, in construction order."""
        return list(self.networks)

    def act(self, obs: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """Sample actions (B, G) from observations (B, G, D) with uniform noise (B, G, A), by Gumbel-max."""
        return self.act_gumbel(obs.swapaxes(0, 1), gumbel(noise).swapaxes(0, 1)).swapaxes(0, 1)

    def act_gumbel(self, obs: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """Actions (G, B) for member-first observations (G, B, D) and Gumbel noise (G, B, A): acting's own layout,
        in which each member's product takes its copies as rows with no regrouping per step."""
        logits = self.acting_actor.numpy_forward(obs)
        return (logits + noise).argmax(-1)

    def observe(self, rollout: Rollout) -> None:
        """Called with every collected rollout, before any update (PPDAC keeps its private history)."""

    def update(self, rollout: Rollout) -> Metrics:
        """One gradient step of every member on its loss; returns per-member diagnostics."""
        metrics = self.gradient(rollout)
        self.optimizer.step()
        self.sync_acting()
        return metrics

    def gradient(self, rollout: Rollout) -> Metrics:
        """The loss's gradient, clipped per member, into the optimiser's buffers; the loss's diagnostics."""
        return self.optimizer.gradient(self.loss, self.train.max_grad_norm, rollout)

    def loss(self, rollout: Rollout) -> tuple[torch.Tensor, Metrics]:
        """The sum over members of each member's own loss, and diagnostics."""
        raise NotImplementedError

    def values(self, critic: nn.Module, obs: torch.Tensor) -> torch.Tensor:
        """Each member's own critic on (T, B, G, D) observations: (T, B, G)."""
        steps, envs = obs.shape[:2]
        return time_major(critic(member_major(obs)).squeeze(-1), steps, envs)

    def critic_terms(
        self, critic: nn.Module, rollout: Rollout, rewards: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-member critic loss (G,) (mean squared n-step error) and normalised advantages (T, B, G).

        Under `value_targets = "broadcast"` both are the authors' all-pairs forms.
        """
        values = self.values(critic, rollout.obs)
        with torch.no_grad():
            next_values = bootstrap_values(lambda obs: self.values(critic, obs), rollout)
        returns = nstep_returns(rewards, next_values, rollout.terminated, rollout.truncated, self.train.gamma)
        if self.train.value_targets == "broadcast":
            return broadcast_value_loss(returns, values), broadcast_advantages(returns, values.detach())
        value_loss = sample_mean((returns - values).pow(2))
        return value_loss, normalise(returns - values.detach())

    def log_probs(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """log π(a|o) and the policy entropy for (T, B, G, D) observations: both (T, B, G)."""
        steps, envs = obs.shape[:2]
        logp_all = torch.log_softmax(self.actor(member_major(obs)), -1)
        logp = logp_all.gather(-1, member_major(actions).unsqueeze(-1)).squeeze(-1)
        entropy = -(logp_all.exp() * logp_all).sum(-1)
        return time_major(logp, steps, envs), time_major(entropy, steps, envs)

    def policy_loss(self, logp: torch.Tensor, advantages: torch.Tensor, entropy: torch.Tensor) -> torch.Tensor:
        """Per-member −log π · A minus the entropy bonus, averaged over samples: (G,)."""
        return -sample_mean(logp * advantages.detach()) - self.train.entropy_coef * sample_mean(entropy)

    def state_dict(self) -> dict:
        """Networks and optimiser state, for checkpoints (tensors and plain values only)."""
        return {
            "modules": [m.state_dict() for m in self.stacked_modules()],
            "optimizer": self.optimizer.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        for module, saved in zip(self.stacked_modules(), state["modules"], strict=True):
            module.load_state_dict(saved)
        self.optimizer.load_state_dict(state["optimizer"])
        self.sync_acting()

    def accounting(self) -> list[list[dict[str, float | dict[str, int]]]]:
        """Per run, per agent privacy figures to record; empty for algorithms that share no private data."""
        return [[] for _ in range(self.runs)]
