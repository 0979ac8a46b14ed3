"""IAC's, SEAC's and PPDAC's losses pinned term by term to a plain re-computation (tests/reference.py).

Tiny inputs: 2 agents (2 runs of 2 where stacking matters), 4 steps of 2 env
copies with a termination and a truncation, 5 hidden units, coefficients that
differ from each other and from their defaults so that a swapped or dropped
one shows. Values and gradients must agree.
"""

import numpy as np
import pytest
import torch

from ppdac_core.algos.learners import ALGORITHMS
from ppdac_core.algos.base import ActorCritic
from ppdac_core.algos.ppdac import PPDAC
from ppdac_core.config import ConfigError, Experiments, RunConfig
from ppdac_core.maths.rollout import Rollout
from reference import (
    assert_grads_close, clipped, critic_terms, grads, log_policy, members, random_rollout, stacked_grads,
)

OBS, ACTIONS, STEPS, ENVS = 3, 3, 4, 2
SMALL = {
    "hidden": [5], "gamma": 0.9, "value_coef": 0.3, "entropy_coef": 0.07, "max_grad_norm": 0.05, "lr": 0.01,
    "num_envs": ENVS,
}


def tiny_rollout(members_: int) -> Rollout:
    """Random experience with a termination (t=1, copy 0) and a truncation (t=2, copy 1)."""
    rollout = random_rollout(STEPS, ENVS, members_, OBS, ACTIONS, seed=0)
    rollout.terminated[1, 0] = True
    rollout.truncated[2, 1] = True
    return rollout


def build(configs: list[RunConfig], agents: int = 2) -> ActorCritic:
    """The algorithm of `configs`, with the same initial weights every time."""
    torch.manual_seed(0)
    return ALGORITHMS[configs[0].algo](configs, OBS, ACTIONS, agents)


def iac_reference(algo, rollout: Rollout):  # type: ignore[no-untyped-def]
    """IAC of docs/algorithms.md for each agent: −log π · A − 0.07 H + 0.3 (Y − V)², each term a mean over samples."""
    actors, critics = members(algo.actor, 2), members(algo.critic, 2)
    total, value_losses, entropies = torch.tensor(0.0), [], []
    for i in range(2):
        errors, advantages = critic_terms(critics[i], rollout, i, rollout.rewards[:, :, i], 0.9)
        logp, entropy = log_policy(actors[i], rollout.obs[:, :, i], rollout.actions[:, :, i])
        total = total + (-(logp * advantages).mean() - 0.07 * entropy.mean() + 0.3 * errors.mean())
        value_losses.append(errors.mean().item())
        entropies.append(entropy.mean().item())
    return total, value_losses, entropies, actors, critics


def test_iac_loss_term_by_term(experiments: Experiments) -> None:
    algo = build([experiments.resolve("iac", "coin2", SMALL)])
    rollout = tiny_rollout(2)
    expected, value_losses, entropies, actors, critics = iac_reference(algo, rollout)

    loss, metrics = algo.loss(rollout)
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5, abs=1e-6)
    assert metrics["value_loss"].tolist() == pytest.approx(value_losses, rel=1e-5)
    assert metrics["entropy"].tolist() == pytest.approx(entropies, rel=1e-5)
    loss.backward()
    assert_grads_close(stacked_grads(algo.actor), grads(expected, actors))
    assert_grads_close(stacked_grads(algo.critic), grads(expected, critics))


def seac_reference(algo, rollout: Rollout, runs: int, shared: float):  # type: ignore[no-untyped-def]
    """SEAC of docs/algorithms.md for member (r, i): its own terms plus, on every k ≠ i of run r, the same
    terms weighted by shared · π_i(a^k|o^k) / π_k(a^k|o^k)."""
    g = 2 * runs
    actors, critics = members(algo.actor, g), members(algo.critic, g)
    total, ratios, value_losses, entropies = torch.tensor(0.0), [], [], []
    for me in range(g):
        run, i = divmod(me, 2)
        value_total, ratio_means = torch.tensor(0.0), []
        for k in range(2):
            them = run * 2 + k
            obs, acts = rollout.obs[:, :, them], rollout.actions[:, :, them]
            logp_i, _ = log_policy(actors[me], obs, acts)
            with torch.no_grad():
                logp_k, _ = log_policy(actors[them], obs, acts)
            ratio = (logp_i.detach() - logp_k).exp()
            weight = 1.0 if k == i else shared
            errors, advantages = critic_terms(critics[me], rollout, them, rollout.rewards[:, :, them], 0.9)
            value_loss = (ratio * errors).mean()
            total = total + weight * (-(ratio * logp_i * advantages).mean() + 0.3 * value_loss)
            value_total = value_total + weight * value_loss
            ratio_means.append(ratio.mean().item())
        _, entropy = log_policy(actors[me], rollout.obs[:, :, me], rollout.actions[:, :, me])
        total = total - 0.07 * entropy.mean()
        ratios.append(sum(ratio_means) / 2)
        value_losses.append(value_total.item())
        entropies.append(entropy.mean().item())
    return total, ratios, value_losses, entropies, actors, critics


def test_seac_loss_term_by_term_on_two_stacked_runs(experiments: Experiments) -> None:
    configs = [experiments.resolve("seac", "coin2", SMALL | {"shared_coef": 0.6, "seed": s}) for s in (0, 1)]
    algo = build(configs)
    rollout = tiny_rollout(4)
    expected, ratios, value_losses, entropies, actors, critics = seac_reference(algo, rollout, 2, 0.6)
    # the members' policies differ, so the other agent's ratio is not 1: the test sees its direction
    assert all(abs(r - 1) > 0.01 for r in ratios)

    loss, metrics = algo.loss(rollout)
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5, abs=1e-6)
    assert metrics["importance_weight"].tolist() == pytest.approx(ratios, rel=1e-5)
    assert metrics["value_loss"].tolist() == pytest.approx(value_losses, rel=1e-5)
    assert metrics["entropy"].tolist() == pytest.approx(entropies, rel=1e-5)  # of the own policy on own data
    loss.backward()
    assert_grads_close(stacked_grads(algo.actor), grads(expected, actors))
    assert_grads_close(stacked_grads(algo.critic), grads(expected, critics))


def test_update_clips_each_network_per_agent_then_takes_one_adam_step(experiments: Experiments) -> None:
    algo = build([experiments.resolve("iac", "coin2", SMALL)])
    rollout = tiny_rollout(2)
    expected, _, _, actors, critics = iac_reference(algo, rollout)
    for nets in (actors, critics):
        raw = grads(expected, nets)
        norms = [torch.cat([g.flatten() for g in parts]).norm().item() for parts in raw]
        assert min(norms) > 0.05, "every member's gradient must exceed the clip for the test to bite"

    algo.update(rollout)
    for net, old in ((algo.actor, actors), (algo.critic, critics)):
        want = clipped(grads(expected, old), 0.05)
        assert_grads_close(stacked_grads(net), want)
        # Adam's first step moves every coordinate by −lr · g / (|g| + eps): m̂ = g, v̂ = g²
        new = members(net, 2)
        moved = [[a - b for a, b in zip(n.params(), o.params(), strict=True)] for n, o in zip(new, old, strict=True)]
        assert_grads_close(moved, [[-0.01 * g / (g.abs() + 1e-4) for g in parts] for parts in want])


def estimates(estimators: list, obs: torch.Tensor, action: int) -> torch.Tensor:  # type: ignore[type-arg]
    """r̂(o, a): the mean of the ensemble's tanh outputs on (o, one-hot a)."""
    x = torch.cat([obs, torch.nn.functional.one_hot(torch.tensor(action), ACTIONS).float()])
    return torch.stack([net(x)[0] for net in estimators]).mean()


def ppdac_configs(experiments: Experiments, **extra: float) -> list[RunConfig]:
    """Two runs that differ in λ (0.7 and 1.3); critic weights 0.3 (local) and 0.2 (cooperation)."""
    values = SMALL | {"coop_critic_coef": 0.2, "trajectory_length": 2, "pairs_per_update": 2} | extra
    return [experiments.resolve("ppdac", "coin2", values | {"lam": lam, "seed": s}) for s, lam in ((0, 0.7), (1, 1.3))]


def test_ppdac_loss_term_by_term_with_cooperation_rewards_from_the_estimators(experiments: Experiments) -> None:
    algo = build(ppdac_configs(experiments))
    assert isinstance(algo, PPDAC)
    with torch.no_grad():  # push r̂ well away from 0, so that r̂ = 0 could not pass for it
        algo.estimators.net[-1].weight *= 0.2
        algo.estimators.net[-1].bias += torch.linspace(0.3, 0.9, 12).view(12, 1, 1)
    rollout = tiny_rollout(4)
    actors, critics, coops = members(algo.actor, 4), members(algo.critic, 4), members(algo.coop_critic, 4)
    estimators = members(algo.estimators, 12, tanh=True)
    lam = [0.7, 0.7, 1.3, 1.3]
    expected, coop_rewards, coop_losses, local_losses, entropies = torch.tensor(0.0), [], [], [], []
    for g in range(4):
        own = estimators[3 * g:3 * g + 3]  # member g's ensemble: estimators 3g, 3g + 1, 3g + 2
        with torch.no_grad():
            r_hat = torch.tensor([
                [estimates(own, rollout.obs[t, b, g], int(rollout.actions[t, b, g])).item() for b in range(ENVS)]
                for t in range(STEPS)
            ])
        local_errors, local_adv = critic_terms(critics[g], rollout, g, rollout.rewards[:, :, g], 0.9)
        coop_errors, coop_adv = critic_terms(coops[g], rollout, g, r_hat, 0.9)
        logp, entropy = log_policy(actors[g], rollout.obs[:, :, g], rollout.actions[:, :, g])
        expected = expected + (
            -(logp * (local_adv + lam[g] * coop_adv)).mean() - 0.07 * entropy.mean()
            + 0.3 * local_errors.mean() + 0.2 * coop_errors.mean()
        )
        coop_rewards.append(r_hat.mean().item())
        coop_losses.append(coop_errors.mean().item())
        local_losses.append(local_errors.mean().item())
        entropies.append(entropy.mean().item())
    assert min(abs(r) for r in coop_rewards) > 0.1

    loss, metrics = algo.loss(rollout)
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5, abs=1e-6)
    assert metrics["coop_reward"].tolist() == pytest.approx(coop_rewards, rel=1e-5)
    assert metrics["coop_value_loss"].tolist() == pytest.approx(coop_losses, rel=1e-5)
    assert metrics["value_loss"].tolist() == pytest.approx(local_losses, rel=1e-5)
    assert metrics["entropy"].tolist() == pytest.approx(entropies, rel=1e-5)
    loss.backward()
    for net, plain in ((algo.actor, actors), (algo.critic, critics), (algo.coop_critic, coops)):
        assert_grads_close(stacked_grads(net), grads(expected, plain))
    assert all(torch.count_nonzero(p.grad) == 0 for p in algo.estimators.parameters()), "the actor-critic loss must not train r̂"


def test_bradley_terry_step_of_every_estimator_on_its_own_data(experiments: Experiments) -> None:
    algo = build(ppdac_configs(experiments))
    rollout = tiny_rollout(4)
    algo.observe(rollout)
    # ids are t * ENVS + b: trajectories of m = 2 consecutive steps of one copy
    pairs = torch.tensor([[[0, 2], [1, 3]], [[4, 6], [5, 7]]]).expand(4, 2, 2, 2)
    targets = torch.tensor([[0.0, 1.0], [0.5, 0.25], [1.0, 0.0], [0.75, 0.5]])
    estimators = members(algo.estimators, 12, tanh=True)
    total, per_member = torch.tensor(0.0), []
    for g in range(4):
        losses = []
        for net in estimators[3 * g:3 * g + 3]:
            sums = torch.stack([
                torch.stack([
                    sum(estimates([net], rollout.obs[i // ENVS, i % ENVS, g], int(rollout.actions[i // ENVS, i % ENVS, g]))
                        for i in trajectory.tolist())
                    for trajectory in pair
                ])
                for pair in pairs[g]
            ])  # (P, 2): Σ_{t∈σ} r̂(o_t^g, a_t^g)
            log_p = sums - torch.logsumexp(sums, -1, keepdim=True)
            mu = targets[g]
            losses.append(-((1 - mu) * log_p[:, 0] + mu * log_p[:, 1]).mean())
        total = total + sum(losses)
        per_member.append(sum(losses).item() / 3)

    got = algo.train_estimators(pairs, targets)
    assert got.tolist() == pytest.approx(per_member, rel=1e-5)
    want = clipped(grads(total, estimators), 0.05)
    assert_grads_close(stacked_grads(algo.estimators), want)
    moved = [[a - b for a, b in zip(n.params(), o.params(), strict=True)]
             for n, o in zip(members(algo.estimators, 12), estimators, strict=True)]
    assert_grads_close(moved, [[-0.01 * g / (g.abs() + 1e-4) for g in parts] for parts in want])


def test_ppdac_built_for_one_agent_is_refused(experiments: Experiments) -> None:
    with pytest.raises(ConfigError, match="^ppdac needs at least 2 agents to rank for each other; coin2 has 1$"):
        PPDAC([experiments.resolve("ppdac", "coin2", SMALL)], OBS, ACTIONS, 1)


def test_actions_are_sampled_from_the_policy(experiments: Experiments) -> None:
    algo = build([experiments.resolve("iac", "coin2", SMALL)])
    algo.to("cpu")
    assert algo.acting_actor is algo.actor  # on the CPU acting needs no copy of the actor
    last = algo.actor.net[-1]
    with torch.no_grad():  # logits (0, 1, 2) for agent 0 and (2, 0, -inf-ish) for agent 1, whatever the input
        last.weight.zero_()
        last.bias.copy_(torch.tensor([[[0.0, 1.0, 2.0]], [[2.0, 0.0, -30.0]]]))
    n = 30_000
    noise = np.random.default_rng(0).random((n, 2, ACTIONS))
    actions = algo.act(np.zeros((n, 2, OBS), np.float32), noise)
    for agent, logits in enumerate(([0.0, 1.0, 2.0], [2.0, 0.0, -30.0])):
        p = np.exp(logits) / np.exp(logits).sum()  # softmax: (0.090, 0.245, 0.665) and (0.881, 0.119, 0)
        freq = np.bincount(actions[:, agent], minlength=ACTIONS) / n
        assert np.abs(freq - p).max() < 4 * np.sqrt(0.25 / n), (agent, freq, p)
