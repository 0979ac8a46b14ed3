"""Privacy-preserving decentralized actor-critic (docs/algorithms.md).

Each agent learns, besides its own actor-critic, what the OTHER agents value:
an ensemble of reward estimators trained from the others' rankings of
trajectory pairs, and a cooperation critic on the estimated rewards. The privacy
boundary runs through `update`:

    server.draw_pairs()        ids only                      (server side)   } self.query()
    self.rank(pairs)           own private data -> answers   (agent side)    }
    server.collect(answers)    answers -> others' mean       (server side)   }
    self.train_estimators(...) own private data + that mean  (agent side)

Agent i's private data (its row of `PrivateHistory` and of each rollout)
enters agent i's computations only; what reaches anyone else is agent i's
perturbed answers. Several runs may be stacked (G = R x N members); each run
has its own server, which sees only its own run's ids and answers. r̂ and the
critics' values are computed for a whole rollout in one batch: r̂ at update
time, after the estimators' step, or under `estimate_rewards = "at_collection"`
(the authors' code) when the rollout is observed, before it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from ppdac_core.maths.accounting import most_answers_within, pld_epsilon
from ppdac_core.algos.base import ActorCritic, Metrics
from ppdac_core.config import ConfigError, PPDACConfig, RunConfig
from ppdac_core.maths.compiled import compiled_gradient
from ppdac_core.maths.nets import StackedMLP
from ppdac_core.maths.optim import Adam
from ppdac_core.maths.privacy import composed_epsilon, epsilon, randomized_response
from ppdac_core.maths.rollout import Rollout, member_major, sample_mean, time_major
from ppdac_core.maths.server import TrajectoryServer


def preference_loss(sums: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Bradley-Terry loss per member, from summed estimated rewards (G, P, 2) and targets μ (G, P).

    μ = 0 means the first trajectory is preferred, 1 the second, 0.5 a tie:
    loss = −(1 − μ) log P̂[σ1 ≻ σ2] − μ log P̂[σ2 ≻ σ1], averaged over pairs: (G,).
    """
    logp = torch.log_softmax(sums, -1)
    return -((1 - targets) * logp[..., 0] + targets * logp[..., 1]).mean(-1)


class PrivateHistory:
    """Every member's own record of its recent steps, row g for member g, found by timestep id."""

    def __init__(self, members: int, capacity: int, obs_dim: int) -> None:
        self.capacity = capacity
        self.obs = torch.zeros(members, capacity, obs_dim)
        self.actions = torch.zeros(members, capacity, dtype=torch.int64)
        self.rewards = torch.zeros(members, capacity)

    def to(self, device: torch.device) -> None:
        self.obs, self.actions, self.rewards = (x.to(device) for x in (self.obs, self.actions, self.rewards))

    def store(self, rollout: Rollout) -> None:
        slots = rollout.ids.flatten() % self.capacity
        self.obs[:, slots] = member_major(rollout.obs)
        self.actions[:, slots] = member_major(rollout.actions)
        self.rewards[:, slots] = member_major(rollout.rewards)

    def positions(self, ids: torch.Tensor) -> torch.Tensor:
        """Where member g's steps ids[g] (G, ...) lie in its rows flattened, g * capacity + slot: one
        index_select per field reads them, twice as fast as indexing by (row, slot)."""
        rows = torch.arange(ids.shape[0], device=ids.device).view(-1, *([1] * (ids.dim() - 1)))
        return (rows * self.capacity + ids % self.capacity).view(-1)

    def obs_at(self, ids: torch.Tensor) -> torch.Tensor:
        """Member g's own observations (G, ..., D) at ids[g] (G, ...)."""
        return self.obs.view(-1, self.obs.shape[-1]).index_select(0, self.positions(ids)).view(*ids.shape, -1)

    def actions_at(self, ids: torch.Tensor) -> torch.Tensor:
        """Member g's own actions (G, ...) at ids[g]."""
        return self.actions.view(-1).index_select(0, self.positions(ids)).view(ids.shape)

    def rewards_at(self, ids: torch.Tensor) -> torch.Tensor:
        """Member g's own rewards (G, ...) at ids[g]."""
        return self.rewards.view(-1).index_select(0, self.positions(ids)).view(ids.shape)


class PPDAC(ActorCritic):
    name = "ppdac"

    def __init__(self, configs: Sequence[RunConfig], obs_dim: int, num_actions: int, num_agents: int) -> None:
        if num_agents < 2:
            raise ConfigError(
                f"ppdac needs at least 2 agents to rank for each other; {configs[0].env_name} has {num_agents}"
            )
        super().__init__(configs, obs_dim, num_actions, num_agents)
        params: list[PPDACConfig] = [c.params for c in configs]  # type: ignore[misc]
        first = params[0]
        self.params = params
        self.ensemble = first.ensemble_size
        self.lam = self.per_member([p.lam for p in params]).view(1, 1, -1)
        self.rho = self.per_member([p.rho for p in params]).view(-1, 1)
        self.estimators = StackedMLP(
            self.members * self.ensemble, obs_dim + num_actions, self.train.hidden, 1,
            products=torch.bfloat16 if first.estimator_precision == "bfloat16" else None,
        )
        """r̂ = tanh of their output, the tanh taken where it is used: `estimator_losses` takes it on the (pair, side,
        step) view it sums over, so that the compiled backward recomputes it in one vectorised loop rather than
        element by element with an index division for each (docs/performance.md, "Estimator head")."""
        self.estimator_optimizer = Adam([self.estimators], lr=self.train.lr, eps=self.train.adam_eps)
        self.servers: list[TrajectoryServer] = []
        self.answer_generators: list[torch.Generator] = []
        for config, p in zip(configs, params, strict=True):
            server_seed, answer_seed = np.random.SeedSequence([config.train.seed, 1]).generate_state(2)
            self.servers.append(
                TrajectoryServer(
                    self.train.num_envs, p.server_capacity, p.trajectory_length, p.pairs_per_update, int(server_seed),
                    most_answers_within(p.zeta, p.max_epsilon, p.delta, p.accountant) if p.max_epsilon > 0 else math.inf,
                    rows=p.pairing == "rows",
                )
            )
            self.answer_generators.append(torch.Generator().manual_seed(int(answer_seed)))
        self.history = PrivateHistory(self.members, self.servers[0].window * self.train.num_envs, obs_dim)
        self.collected_rewards: torch.Tensor | None = None
        """r̂ of the rollout last observed, when it is estimated at collection."""

    def compile(self) -> None:
        super().compile()
        self.estimator_gradient = compiled_gradient(  # type: ignore[method-assign]
            self.estimator_objective, self.estimator_optimizer, self.train.max_grad_norm)

    def extra_networks(self, obs_dim: int) -> list[nn.Module]:
        self.coop_critic = StackedMLP(self.members, obs_dim, self.train.hidden, 1)
        return [self.coop_critic]

    def stacked_modules(self) -> list[nn.Module]:
        return [*self.networks, self.estimators]

    def to(self, device: torch.device | str) -> None:
        super().to(device)
        self.lam, self.rho = self.lam.to(self.device), self.rho.to(self.device)
        self.estimator_optimizer.to(self.device)
        self.history.to(self.device)

    def observe(self, rollout: Rollout) -> None:
        self.history.store(rollout)
        self.collected_rewards = None
        if self.params[0].estimate_rewards == "at_collection":
            self.collected_rewards = self.cooperation_rewards(rollout)
        ids = rollout.ids.cpu().numpy()
        for server in self.servers:
            server.register(ids)

    @torch.no_grad()
    def rank(self, pairs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every member answers its run's queries (G, P, 2, m) from its own data: (perturbed, truthful), (G, P).

        score_g(σ) = Σ_{t∈σ} r_t^g + V_g(o^g at σ's last step) (Eq. 9); a gap of at
        most ρ is a tie (0.5), else 0 if σ1 scores higher and 1 if σ2 does.
        """
        g, p = pairs.shape[:2]
        last_values = self.critic(self.history.obs_at(pairs[..., -1]).view(g, p * 2, -1)).view(g, p, 2)
        score = self.history.rewards_at(pairs).sum(-1) + last_values
        gap = score[..., 0] - score[..., 1]
        truthful = torch.where(gap.abs() <= self.rho, 0.5, torch.where(gap > 0, 0.0, 1.0))
        n = self.num_agents
        answers = torch.cat([
            randomized_response(truthful[r * n:(r + 1) * n], params.zeta, generator)
            for r, (params, generator) in enumerate(zip(self.params, self.answer_generators, strict=True))
        ])
        return answers, truthful

    def estimator_input(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Own observation and one-hot own action, repeated for each ensemble member: (G*E, S, D + A)."""
        onehot = nn.functional.one_hot(actions, self.num_actions).to(obs.dtype)
        x = torch.cat([obs, onehot], -1)
        return x.reshape(self.members, -1, x.shape[-1]).repeat_interleave(self.ensemble, 0)

    def estimator_losses(self, pairs: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """Every estimator's loss (G*E,) on its member's own data of `pairs` against `targets` (G, P)."""
        obs, actions = self.history.obs_at(pairs), self.history.actions_at(pairs)
        p, m = pairs.shape[1], pairs.shape[3]
        sums = torch.tanh(self.estimators(self.estimator_input(obs, actions)).view(-1, p, 2, m)).sum(-1)
        return preference_loss(sums, targets.repeat_interleave(self.ensemble, 0))

    def estimator_gradient(self, pairs: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """The estimators' clipped gradient into their optimiser's buffers, as `gradient` is for the actor-critic;
        every estimator's loss (G*E,)."""
        return self.estimator_optimizer.gradient(self.estimator_objective, self.train.max_grad_norm, pairs, targets)

    def estimator_objective(self, pairs: torch.Tensor, targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """What the estimators' step minimises, the sum of `estimator_losses`, and those losses."""
        losses = self.estimator_losses(pairs, targets)
        return losses.sum(), losses.detach()

    def train_estimators(self, pairs: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """One Adam step of every member's estimators on its own data of `pairs` against `targets` (G, P).

        Returns the per-member loss (G,), averaged over its ensemble.
        """
        losses = self.estimator_gradient(pairs, targets)
        self.estimator_optimizer.step()
        return losses.view(self.members, self.ensemble).mean(1)

    @torch.no_grad()
    def cooperation_rewards(self, rollout: Rollout) -> torch.Tensor:
        """r̂ for every step of the rollout, the ensemble mean of each member's own estimators: (T, B, G)."""
        out = torch.tanh(self.estimators(self.estimator_input(member_major(rollout.obs), member_major(rollout.actions))))
        mean = out.view(self.members, self.ensemble, -1).mean(1)
        return time_major(mean, rollout.steps, rollout.envs)

    def query(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """One round of the protocol: the servers draw pairs, the agents answer, the servers
        return each agent the mean of the others' answers. Returns (pairs, truthful, targets)."""
        drawn = [server.draw_pairs() for server in self.servers]
        if any(d is None for d in drawn):
            return None
        pairs = torch.from_numpy(np.repeat(np.stack(drawn), self.num_agents, 0)).to(self.device)
        answers, truthful = self.rank(pairs)
        n = self.num_agents
        targets = np.concatenate([
            server.collect(answers[r * n:(r + 1) * n].cpu().numpy()) for r, server in enumerate(self.servers)
        ])
        return pairs, truthful, torch.from_numpy(targets).to(self.device)

    def update(self, rollout: Rollout) -> Metrics:
        metrics: Metrics = {}
        round_ = self.query()
        if round_ is not None:
            pairs, truthful, targets = round_
            metrics["estimator_loss"] = self.train_estimators(pairs, targets)
            metrics["agreement"] = ((truthful - targets).abs() < 0.25).float().mean(1)
        return metrics | super().update(rollout)

    def loss(self, rollout: Rollout) -> tuple[torch.Tensor, Metrics]:
        first = self.params[0]
        local_loss, local_adv = self.critic_terms(self.critic, rollout, rollout.rewards)
        coop_rewards = self.collected_rewards
        if coop_rewards is None:
            coop_rewards = self.cooperation_rewards(rollout)
        coop_loss, coop_adv = self.critic_terms(self.coop_critic, rollout, coop_rewards)
        logp, entropy = self.log_probs(rollout.obs, rollout.actions)
        loss = (
            self.policy_loss(logp, local_adv + self.lam * coop_adv, entropy)
            + self.train.value_coef * local_loss
            + first.coop_critic_coef * coop_loss
        )
        return loss.sum(), {
            "value_loss": local_loss.detach(),
            "coop_value_loss": coop_loss.detach(),
            "coop_reward": sample_mean(coop_rewards),
            "entropy": sample_mean(entropy.detach()),
        }

    def state_dict(self) -> dict:
        return super().state_dict() | {
            "estimator_optimizer": self.estimator_optimizer.state_dict(),
            "servers": [server.state_dict() for server in self.servers],
            "answer_generators": [g.get_state() for g in self.answer_generators],
            "history": {"obs": self.history.obs, "actions": self.history.actions, "rewards": self.history.rewards},
        }

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.estimator_optimizer.load_state_dict(state["estimator_optimizer"])
        for server, saved in zip(self.servers, state["servers"], strict=True):
            server.load_state_dict(saved)
        for generator, saved in zip(self.answer_generators, state["answer_generators"], strict=True):
            generator.set_state(saved)
        for name, value in state["history"].items():
            getattr(self.history, name).copy_(value)

    def accounting(self) -> list[list[dict[str, float | dict[str, int]]]]:
        """Per run, per agent: ε per ranking, rankings answered, and how often each trajectory was ranked.

        `histogram` maps times ranked (as text, a JSON key) to how many trajectories
        were ranked that often; every agent of a run answered the same queries.
        `tight_epsilon` is the most-ranked trajectory's ε(δ) by the PLD accountant.
        """
        accounts = []
        for params, server in zip(self.params, self.servers, strict=True):
            most = server.most_ranked
            row = {
                "zeta": params.zeta,
                "epsilon": epsilon(params.zeta),
                "rankings": server.rankings,
                "most_ranked": most,
                "composed_epsilon": composed_epsilon(params.zeta, most),
                "histogram": {str(k): int(n) for k, n in enumerate(server.histogram()) if n},
                "delta": params.delta,
                "tight_epsilon": pld_epsilon(params.zeta, most, params.delta),
                "budget_retired": server.retired_by_budget,
            }
            accounts.append([{"agent": i, **row} for i in range(self.num_agents)])
        return accounts
