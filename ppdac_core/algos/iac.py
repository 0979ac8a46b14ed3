"""Independent actor-critic (SPEC 2.1): every agent learns from its own rewards alone."""

from __future__ import annotations

import torch

from ppdac_core.algos.base import ActorCritic
from ppdac_core.rollout import Rollout, normalise


class IAC(ActorCritic):
    name = "iac"

    def loss(self, rollout: Rollout) -> tuple[torch.Tensor, dict[str, float]]:
        values = self.values(self.critic, rollout.obs)
        returns = self.targets(self.critic, rollout, rollout.rewards)
        value_loss = (returns - values).pow(2).mean((0, 1)).sum()
        advantages = normalise(returns - values.detach(), (0, 1))
        logp, entropy = self.log_probs(rollout.obs, rollout.actions)
        loss = self.policy_loss(logp, advantages, entropy) + self.config.train.value_coef * value_loss
        return loss, {"value_loss": value_loss.item() / self.num_agents, "entropy": entropy.mean().item()}
