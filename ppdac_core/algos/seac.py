"""Shared experience actor-critic (docs/algorithms.md): the non-private baseline.

Agent i also learns from every other agent k's experience (o^k, a^k, r^k) of its
run, with the importance weight π_i(a^k|o^k) / π_k(a^k|o^k) (no gradient through
it) and weight `shared_coef`. This reads the other agents' observations,
actions and rewards directly: exactly what PPDAC avoids. The authors' variant
(`importance = "target"`, `shared_bootstrap = "owner"`, docs/settings.md)
weights by π_i(a^k|o^k) alone and bootstraps k's targets with k's critic.
"""

from __future__ import annotations

import torch
from torch import nn

from ppdac_core.algos.base import ActorCritic, Metrics
from ppdac_core.maths.rollout import (
    Rollout,
    bootstrap_values,
    broadcast_advantages,
    broadcast_value_loss,
    normalise,
    nstep_returns,
    sample_mean,
)


class SEAC(ActorCritic):
    name = "seac"

    def within_run(self, x: torch.Tensor) -> torch.Tensor:
        """(T, B, G, ...) -> (T, B, G, N, ...): for member (r, i), the data of every agent k of run r."""
        t, b, _ = x.shape[:3]
        n = self.num_agents
        per_run = x.reshape(t, b, self.runs, 1, n, *x.shape[3:])
        return per_run.expand(t, b, self.runs, n, n, *x.shape[3:]).reshape(t, b, self.members, n, *x.shape[3:])

    def cross(self, net: nn.Module, obs: torch.Tensor) -> torch.Tensor:
        """Every member's network on every same-run agent's observations (T, B, G, D): (T, B, G, N, out)."""
        t, b = obs.shape[:2]
        x = self.within_run(obs).permute(2, 0, 1, 3, 4).reshape(self.members, t * b * self.num_agents, -1)
        return net(x).view(self.members, t, b, self.num_agents, -1).permute(1, 2, 0, 3, 4)

    def loss(self, rollout: Rollout) -> tuple[torch.Tensor, Metrics]:
        n = self.num_agents
        shared = torch.tensor([c.params.shared_coef for c in self.configs], device=self.device).repeat_interleave(n)
        own = torch.eye(n, dtype=torch.bool, device=self.device).repeat(self.runs, 1)
        weights = torch.where(own, 1.0, shared[:, None])
        values = self.cross(self.critic, rollout.obs)[..., 0]
        members = torch.arange(self.members, device=self.device)
        own_index = members % n
        with torch.no_grad():
            next_values = bootstrap_values(lambda obs: self.cross(self.critic, obs)[..., 0], rollout)
            if self.configs[0].params.shared_bootstrap == "owner":
                next_values = self.within_run(next_values[:, :, members, own_index])
        returns = nstep_returns(
            self.within_run(rollout.rewards), next_values,
            self.within_run(rollout.terminated), self.within_run(rollout.truncated), self.train.gamma,
        )
        logp_all = torch.log_softmax(self.cross(self.actor, rollout.obs), -1)
        logp = logp_all.gather(-1, self.within_run(rollout.actions).unsqueeze(-1)).squeeze(-1)
        behaviour = self.within_run(logp.detach()[:, :, members, own_index])  # π_k(a^k|o^k), (T, B, G, N)
        if self.configs[0].params.importance == "target":
            behaviour = torch.where(own, behaviour, 0.0)
        ratio = (logp.detach() - behaviour).exp()
        if self.train.value_targets == "broadcast":
            advantages = broadcast_advantages(returns, values.detach())
            errors = broadcast_value_loss(returns, values, ratio)
        else:
            advantages = normalise(returns - values.detach())
            errors = sample_mean(ratio * (returns - values).pow(2))
        policy = (-sample_mean(ratio * logp * advantages) * weights).sum(-1)
        value = (errors * weights).sum(-1)
        entropy = sample_mean(-(logp_all.exp() * logp_all).sum(-1)[:, :, members, own_index])
        loss = policy + self.train.value_coef * value - self.train.entropy_coef * entropy
        return loss.sum(), {
            "value_loss": value.detach(),
            "entropy": entropy.detach(),
            "importance_weight": sample_mean(ratio).mean(-1),
        }
