"""Independent actor-critic (docs/algorithms.md): every agent learns from its own rewards alone."""

from __future__ import annotations

import torch

from ppdac_core.algos.base import ActorCritic, Metrics
from ppdac_core.maths.rollout import Rollout, sample_mean


class IAC(ActorCritic):
    name = "iac"

    def loss(self, rollout: Rollout) -> tuple[torch.Tensor, Metrics]:
        value_loss, advantages = self.critic_terms(self.critic, rollout, rollout.rewards)
        logp, entropy = self.log_probs(rollout.obs, rollout.actions)
        loss = self.policy_loss(logp, advantages, entropy) + self.train.value_coef * value_loss
        return loss.sum(), {"value_loss": value_loss.detach(), "entropy": sample_mean(entropy.detach())}
