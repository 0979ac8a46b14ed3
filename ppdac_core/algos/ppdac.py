"""Privacy-preserving decentralized actor-critic (SPEC 2.3).

Each agent learns, besides its own actor-critic, what the OTHER agents value:
an ensemble of reward estimators trained from the others' rankings of
trajectory pairs, and a cooperation critic on the estimated rewards. The privacy
boundary runs through `update`:

    server.draw_pairs()        ids only                      (server side)
    self.rank(pairs)           own private data -> answers   (agent side, perturbed)
    server.collect(answers)    answers -> others' mean       (server side)
    self.train_estimators(...) own private data + that mean  (agent side)

Agent i's private data (row i of `PrivateHistory` and of each rollout) enters
agent i's computations only; what reaches anyone else is agent i's perturbed
answers. r̂ and the critics' values are computed for a whole rollout in one
batch at update time (after the estimators' step), not when a step is stored.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ppdac_core.algos.base import ActorCritic
from ppdac_core.config import ConfigError, PPDACConfig, RunConfig
from ppdac_core.nets import StackedMLP, clip_grad_norm_per_member
from ppdac_core.privacy import composed_epsilon, epsilon, randomized_response
from ppdac_core.rollout import Rollout, member_major, time_major
from ppdac_core.server import TrajectoryServer


def preference_loss(sums: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Bradley-Terry loss per member, from summed estimated rewards (G, P, 2) and targets μ (G, P).

    μ = 0 means the first trajectory is preferred, 1 the second, 0.5 a tie:
    loss = −(1 − μ) log P̂[σ1 ≻ σ2] − μ log P̂[σ2 ≻ σ1], averaged over pairs: (G,).
    """
    logp = torch.log_softmax(sums, -1)
    return -((1 - targets) * logp[..., 0] + targets * logp[..., 1]).mean(-1)


class PrivateHistory:
    """Every agent's own record of its recent steps, row i for agent i, found by timestep id."""

    def __init__(self, agents: int, capacity: int, obs_dim: int) -> None:
        self.capacity = capacity
        self.obs = torch.zeros(agents, capacity, obs_dim)
        self.actions = torch.zeros(agents, capacity, dtype=torch.int64)
        self.rewards = torch.zeros(agents, capacity)

    def store(self, rollout: Rollout) -> None:
        slots = rollout.ids.flatten() % self.capacity
        self.obs[:, slots] = member_major(rollout.obs)
        self.actions[:, slots] = member_major(rollout.actions)
        self.rewards[:, slots] = member_major(rollout.rewards)

    def lookup(self, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Each agent's own obs (N, *ids.shape, D), actions and rewards (N, *ids.shape) at `ids`."""
        slots = ids % self.capacity
        return self.obs[:, slots], self.actions[:, slots], self.rewards[:, slots]


class PPDAC(ActorCritic):
    name = "ppdac"

    def __init__(self, config: RunConfig, obs_dim: int, num_actions: int, num_agents: int) -> None:
        if num_agents < 2:
            raise ConfigError(f"ppdac needs at least 2 agents to rank for each other; {config.env_name} has {num_agents}")
        super().__init__(config, obs_dim, num_actions, num_agents)
        params: PPDACConfig = config.params  # type: ignore[assignment]
        train = config.train
        self.params = params
        self.num_actions = num_actions
        self.estimators = StackedMLP(
            num_agents * params.ensemble_size, obs_dim + num_actions, train.hidden, 1, out_activation=nn.Tanh()
        )
        self.estimator_optimizer = torch.optim.Adam(self.estimators.parameters(), lr=train.lr, eps=train.adam_eps)
        server_seed, answer_seed = np.random.SeedSequence([train.seed, 1]).generate_state(2)
        self.server = TrajectoryServer(
            train.num_envs, params.server_capacity, params.trajectory_length, params.pairs_per_update, int(server_seed)
        )
        self.history = PrivateHistory(num_agents, self.server.window * train.num_envs, obs_dim)
        self.answer_generator = torch.Generator().manual_seed(int(answer_seed))

    def extra_networks(self, obs_dim: int, num_agents: int) -> list[nn.Module]:
        self.coop_critic = StackedMLP(num_agents, obs_dim, self.config.train.hidden, 1)
        return [self.coop_critic]

    def observe(self, rollout: Rollout) -> None:
        self.history.store(rollout)
        self.server.register(rollout.ids.numpy())

    @torch.no_grad()
    def rank(self, pairs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every agent answers the queries (P, 2, m) from its own data: (perturbed, truthful), both (N, P).

        score_i(σ) = Σ_{t∈σ} r_t^i + V_i(o^i at σ's last step) (Eq. 9); a gap of at
        most ρ is a tie (0.5), else 0 if σ1 scores higher and 1 if σ2 does.
        """
        obs, _, rewards = self.history.lookup(pairs)
        n, p = obs.shape[:2]
        last_values = self.critic(obs[:, :, :, -1].reshape(n, p * 2, -1)).view(n, p, 2)
        score = rewards.sum(-1) + last_values
        gap = score[..., 0] - score[..., 1]
        truthful = torch.where(gap.abs() <= self.params.rho, 0.5, torch.where(gap > 0, 0.0, 1.0))
        return randomized_response(truthful, self.params.zeta, self.answer_generator), truthful

    def estimator_input(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Own observation and one-hot own action, repeated for each ensemble member: (N*E, S, D + A)."""
        onehot = nn.functional.one_hot(actions, self.num_actions).to(obs.dtype)
        x = torch.cat([obs, onehot], -1)
        return x.reshape(self.num_agents, -1, x.shape[-1]).repeat_interleave(self.params.ensemble_size, 0)

    def train_estimators(self, pairs: torch.Tensor, targets: torch.Tensor) -> float:
        """One Adam step of every agent's estimators on its own data of `pairs` against `targets` (N, P)."""
        obs, actions, _ = self.history.lookup(pairs)
        p, m = pairs.shape[0], pairs.shape[2]
        sums = self.estimators(self.estimator_input(obs, actions)).view(-1, p, 2, m).sum(-1)
        loss = preference_loss(sums, targets.repeat_interleave(self.params.ensemble_size, 0)).sum()
        self.estimator_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        clip_grad_norm_per_member(self.estimators.parameters(), self.config.train.max_grad_norm)
        self.estimator_optimizer.step()
        return loss.item() / sums.shape[0]

    @torch.no_grad()
    def cooperation_rewards(self, rollout: Rollout) -> torch.Tensor:
        """r̂ for every step of the rollout, the ensemble mean of each agent's own estimators: (T, B, N)."""
        out = self.estimators(self.estimator_input(member_major(rollout.obs), member_major(rollout.actions)))
        mean = out.view(self.num_agents, self.params.ensemble_size, -1).mean(1)
        return time_major(mean, rollout.steps, rollout.envs)

    def update(self, rollout: Rollout) -> dict[str, float]:
        metrics: dict[str, float] = {}
        pairs = self.server.draw_pairs()
        if pairs is not None:
            pairs_t = torch.from_numpy(pairs)
            answers, truthful = self.rank(pairs_t)
            targets = torch.from_numpy(self.server.collect(answers.numpy()))
            metrics["estimator_loss"] = self.train_estimators(pairs_t, targets)
            metrics["agreement"] = ((truthful - targets).abs() < 0.25).float().mean().item()
        return metrics | super().update(rollout)

    def loss(self, rollout: Rollout) -> tuple[torch.Tensor, dict[str, float]]:
        local_loss, local_adv = self.critic_terms(self.critic, rollout, rollout.rewards)
        coop_rewards = self.cooperation_rewards(rollout)
        coop_loss, coop_adv = self.critic_terms(self.coop_critic, rollout, coop_rewards)
        logp, entropy = self.log_probs(rollout.obs, rollout.actions)
        advantages = local_adv + self.params.lam * coop_adv
        loss = (
            self.policy_loss(logp, advantages, entropy)
            + self.params.local_critic_coef * local_loss
            + self.params.coop_critic_coef * coop_loss
        )
        return loss, {
            "value_loss": local_loss.item() / self.num_agents,
            "coop_value_loss": coop_loss.item() / self.num_agents,
            "coop_reward": coop_rewards.mean().item(),
            "entropy": entropy.mean().item(),
        }

    def accounting(self) -> list[dict[str, float]]:
        zeta, most = self.params.zeta, self.server.most_ranked
        return [
            {
                "agent": i,
                "zeta": zeta,
                "epsilon": epsilon(zeta),
                "rankings": self.server.rankings,
                "most_ranked": most,
                "composed_epsilon": composed_epsilon(zeta, most),
            }
            for i in range(self.num_agents)
        ]
