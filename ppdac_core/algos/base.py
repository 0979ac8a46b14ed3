"""The advantage actor-critic machinery every algorithm shares (SPEC 2, common part).

An algorithm subclasses `ActorCritic` and states only its loss (and, for PPDAC,
what it does before the update). All agents' networks are stacked: member g of
every network belongs to agent g, and no loss term mixes members unless the
algorithm asks for it (SEAC does, on purpose).
"""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import nn

from ppdac_core.config import RunConfig
from ppdac_core.nets import StackedMLP, clip_grad_norm_per_member
from ppdac_core.rollout import Rollout, member_major, normalise, nstep_returns, time_major


def sample_actions(logits: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """One categorical draw per row of `logits` (..., A) by the Gumbel-max trick."""
    uniform = torch.rand(logits.shape, generator=generator).clamp_(min=1e-20)
    return (logits - (-uniform.log()).log()).argmax(-1)


class ActorCritic:
    """Per-agent actor and critic with one Adam optimiser and per-network, per-agent clipping."""

    name: ClassVar[str]

    def __init__(self, config: RunConfig, obs_dim: int, num_actions: int, num_agents: int) -> None:
        train = config.train
        self.config = config
        self.num_agents = num_agents
        self.actor = StackedMLP(num_agents, obs_dim, train.hidden, num_actions)
        self.critic = StackedMLP(num_agents, obs_dim, train.hidden, 1)
        self.networks: list[nn.Module] = [self.actor, self.critic, *self.extra_networks(obs_dim, num_agents)]
        params = [p for net in self.networks for p in net.parameters()]
        self.optimizer = torch.optim.Adam(params, lr=train.lr, eps=train.adam_eps)

    def extra_networks(self, obs_dim: int, num_agents: int) -> list[nn.Module]:
        """Networks beyond actor and critic that share the actor-critic optimiser."""
        return []

    @torch.no_grad()
    def act(self, obs: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Sample every agent's action from (B, N, D) observations; returns (B, N)."""
        logits = self.actor(obs.transpose(0, 1))
        return sample_actions(logits, generator).transpose(0, 1)

    def observe(self, rollout: Rollout) -> None:
        """Called with every collected rollout, before any update (PPDAC keeps its private history)."""

    def update(self, rollout: Rollout) -> dict[str, float]:
        """One gradient step of every agent on its loss; returns diagnostics."""
        loss, metrics = self.loss(rollout)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        for net in self.networks:
            clip_grad_norm_per_member(net.parameters(), self.config.train.max_grad_norm)
        self.optimizer.step()
        return metrics

    def loss(self, rollout: Rollout) -> tuple[torch.Tensor, dict[str, float]]:
        """The sum over agents of each agent's own loss."""
        raise NotImplementedError

    def values(self, critic: nn.Module, obs: torch.Tensor) -> torch.Tensor:
        """Critic values of (T, B, N, D) observations, each agent's own critic: (T, B, N)."""
        steps, envs = obs.shape[:2]
        return time_major(critic(member_major(obs)).squeeze(-1), steps, envs)

    def targets(self, critic: nn.Module, rollout: Rollout, rewards: torch.Tensor) -> torch.Tensor:
        """n-step targets (T, B, N) for `rewards`, bootstrapping from `critic`."""
        with torch.no_grad():
            next_values = self.values(critic, rollout.next_obs)
        return nstep_returns(rewards, next_values, rollout.terminated, rollout.truncated, self.config.train.gamma)

    def critic_terms(self, critic: nn.Module, rollout: Rollout, rewards: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The critic's loss (per-agent mean squared error, summed over agents) and the
        normalised advantages (T, B, N) of `rewards` under it."""
        values = self.values(critic, rollout.obs)
        returns = self.targets(critic, rollout, rewards)
        value_loss = (returns - values).pow(2).mean((0, 1)).sum()
        return value_loss, normalise(returns - values.detach(), (0, 1))

    def accounting(self) -> list[dict[str, float]]:
        """Per-agent privacy figures to record; empty for algorithms that share no private data."""
        return []

    def log_probs(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """log π(a|o) and the policy entropy for (T, B, N, D) observations: both (T, B, N)."""
        steps, envs = obs.shape[:2]
        logp_all = torch.log_softmax(self.actor(member_major(obs)), -1)
        logp = logp_all.gather(-1, member_major(actions).unsqueeze(-1)).squeeze(-1)
        entropy = -(logp_all.exp() * logp_all).sum(-1)
        return time_major(logp, steps, envs), time_major(entropy, steps, envs)

    def policy_loss(self, logp: torch.Tensor, advantages: torch.Tensor, entropy: torch.Tensor) -> torch.Tensor:
        """−log π · A minus the entropy bonus, averaged per agent and summed over agents."""
        per_agent = -(logp * advantages.detach()).mean((0, 1))
        return per_agent.sum() - self.config.train.entropy_coef * entropy.mean((0, 1)).sum()
