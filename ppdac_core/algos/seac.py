"""Shared experience actor-critic (SPEC 2.2): the non-private baseline.

Agent i also learns from every other agent k's experience (o^k, a^k, r^k), with
the importance weight π_i(a^k|o^k) / π_k(a^k|o^k) (no gradient through it) and
weight `shared_coef`. This reads the other agents' observations, actions and
rewards directly: exactly what PPDAC avoids.
"""

from __future__ import annotations

import torch
from torch import nn

from ppdac_core.algos.base import ActorCritic
from ppdac_core.config import SEACConfig
from ppdac_core.rollout import Rollout, member_major, normalise, nstep_returns


class SEAC(ActorCritic):
    name = "seac"

    def cross(self, net: nn.Module, obs: torch.Tensor) -> torch.Tensor:
        """Every agent i's network on every agent k's observations (T, B, N, D): (T, B, N_i, N_k, out)."""
        steps, envs, n = obs.shape[:3]
        every = member_major(obs).reshape(1, n * steps * envs, -1).expand(n, -1, -1)
        out = net(every).view(n, n, steps, envs, -1)
        return out.permute(2, 3, 0, 1, 4)

    def loss(self, rollout: Rollout) -> tuple[torch.Tensor, dict[str, float]]:
        n = self.num_agents
        shared: SEACConfig = self.config.params  # type: ignore[assignment]
        weights = torch.full((n, n), shared.shared_coef)
        weights.fill_diagonal_(1.0)
        values = self.cross(self.critic, rollout.obs)[..., 0]
        with torch.no_grad():
            next_values = self.cross(self.critic, rollout.next_obs)[..., 0]
        rewards = rollout.rewards.unsqueeze(2).expand(-1, -1, n, -1)
        returns = nstep_returns(rewards, next_values, rollout.terminated, rollout.truncated, self.config.train.gamma)
        logp_all = torch.log_softmax(self.cross(self.actor, rollout.obs), -1)
        actions = rollout.actions.unsqueeze(2).expand(-1, -1, n, -1).unsqueeze(-1)
        logp = logp_all.gather(-1, actions).squeeze(-1)
        own = torch.diagonal(logp, dim1=2, dim2=3).detach()
        ratio = (logp.detach() - own.unsqueeze(2)).exp()
        advantages = normalise(returns - values.detach(), (0, 1))
        policy = (-(ratio * logp * advantages).mean((0, 1)) * weights).sum()
        value = ((ratio * (returns - values).pow(2)).mean((0, 1)) * weights).sum()
        entropy = -(logp_all.exp() * logp_all).sum(-1)
        own_entropy = torch.diagonal(entropy, dim1=2, dim2=3)
        loss = policy + self.config.train.value_coef * value - self.config.train.entropy_coef * own_entropy.mean((0, 1)).sum()
        return loss, {
            "value_loss": value.item() / n,
            "entropy": own_entropy.mean().item(),
            "importance_weight": ratio.mean().item(),
        }
