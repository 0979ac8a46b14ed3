"""An algorithm of one's own in one file: IAC on a team reward, each agent's own plus a share of the others'.

It is not private (every agent learns from every agent's reward); it shows the
extension points: a learner that states only its loss, its own settings, and
`register`, after which `experiments.toml` accepts an `[algos.team_iac]` table
and every command takes `--algo team_iac` (docs/development.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ppdac_core.algos.base import ActorCritic, Metrics
from ppdac_core.algos.learners import register
from ppdac_core.config import AlgoSettings, check, non_negative
from ppdac_core.maths.rollout import Rollout, sample_mean


@dataclass(frozen=True)
class TeamIACConfig(AlgoSettings):
    """How much of the other agents' reward each agent adds to its own (0: IAC)."""

    title = "Team IAC"
    team_weight: float = field(default=1.0, metadata=check(non_negative, "a number >= 0"))


class TeamIAC(ActorCritic):
    name = "team_iac"

    def loss(self, rollout: Rollout) -> tuple[torch.Tensor, Metrics]:
        steps, envs, _ = rollout.rewards.shape
        own = rollout.rewards.view(steps, envs, self.runs, self.num_agents)
        others = own.sum(-1, keepdim=True) - own
        rewards = (own + self.configs[0].params.team_weight * others).view(steps, envs, -1)
        value_loss, advantages = self.critic_terms(self.critic, rollout, rewards)
        logp, entropy = self.log_probs(rollout.obs, rollout.actions)
        loss = self.policy_loss(logp, advantages, entropy) + self.train.value_coef * value_loss
        return loss.sum(), {"value_loss": value_loss.detach(), "entropy": sample_mean(entropy.detach())}


def install() -> None:
    """Register the algorithm (once per process, before experiments.toml is loaded)."""
    register(TeamIAC, TeamIACConfig)
