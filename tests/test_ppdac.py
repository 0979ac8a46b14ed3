"""PPDAC: the Bradley-Terry loss, the trajectory server, λ = 0 reduction, and the privacy boundary."""

import math

import numpy as np
import pytest
import torch

from ppdac_core.algos.learners import ALGORITHMS
from ppdac_core.algos.ppdac import PPDAC, preference_loss
from ppdac_core.config import ConfigError, Experiments, RunConfig
from ppdac_core.maths.rollout import Rollout
from ppdac_core.maths.server import TrajectoryServer
from ppdac_core.records.storage import Database
from ppdac_core.running.trainer import Trainer, build_algorithm
from ppdac_core.running.group import train


def test_preference_loss_on_two_pairs_by_hand() -> None:
    sums = torch.tensor([[[1.0, 0.0], [0.0, 2.0]]])  # one member, two pairs
    targets = torch.tensor([[0.0, 1.0]])  # first: σ1 preferred; second: σ2 preferred
    expected = (math.log(1 + math.exp(-1)) + math.log(1 + math.exp(-2))) / 2
    assert preference_loss(sums, targets).item() == pytest.approx(expected, abs=1e-6)
    assert preference_loss(torch.zeros(1, 1, 2), torch.tensor([[0.5]])).item() == pytest.approx(math.log(2))


def test_tie_pulls_both_trajectories_equally() -> None:
    sums = torch.tensor([[[0.7, -0.3]]], requires_grad=True)
    preference_loss(sums, torch.tensor([[0.5]])).sum().backward()
    grad = sums.grad[0, 0]
    assert grad[0].item() == pytest.approx(-grad[1].item())
    assert grad[0].item() > 0  # the higher sum is pulled down, the lower one up, by the same amount


def test_server_pairs_are_disjoint_trajectories_of_consecutive_ids_of_one_copy() -> None:
    server = TrajectoryServer(num_envs=4, capacity=400, trajectory_length=10, pairs=8, seed=0)
    assert server.draw_pairs() is None
    for update in range(6):
        ids = (np.arange(25)[:, None] + 25 * update) * 4 + np.arange(4)  # (T, B), id = step * B + env
        server.register(ids)
    pairs = server.draw_pairs()
    assert pairs.shape == (8, 2, 10) and pairs.dtype == np.int64
    trajectories = pairs.reshape(16, 10)
    assert len({tuple(t) for t in trajectories}) == 16
    assert len(set(trajectories.flatten())) == 160  # disjoint
    for t in trajectories:
        assert len(set(t % 4)) == 1  # one env copy
        assert np.all(np.diff(t) == 4)  # consecutive steps of it
        assert t[0] // 4 % 10 == 0  # aligned chunks
        assert t[0] // 4 >= 150 - 100  # inside the window of the last 100 steps per copy
    assert server.most_ranked == 1


def test_server_collect_gives_each_agent_the_mean_of_the_others() -> None:
    server = TrajectoryServer(num_envs=1, capacity=10, trajectory_length=1, pairs=1, seed=0)
    answers = np.array([[0.0, 1.0], [1.0, 1.0], [0.5, 0.0]])
    assert server.collect(answers).tolist() == [[0.75, 0.5], [0.25, 0.5], [0.5, 1.0]]
    assert server.rankings == 2


def test_ppdac_refuses_a_single_agent(experiments: Experiments) -> None:
    with pytest.raises(ConfigError, match="allowed: an environment with >= 2 agents"):
        experiments.resolve("ppdac", "coin1_selfish")  # refused before any run row exists


def run_updates(config: RunConfig, updates: int) -> Trainer:
    trainer = Trainer([config])
    for _ in range(updates):
        trainer.collect()
        rollout = trainer.buffer.rollout()
        trainer.algo.observe(rollout)
        trainer.algo.update(rollout)
    return trainer


def test_lambda_zero_ppdac_reaches_the_same_actor_as_iac(experiments: Experiments) -> None:
    overrides = {"seed": 5, "warmup_steps": 0}
    iac = run_updates(experiments.resolve("iac", "coin2", overrides), 12)
    ppdac = run_updates(experiments.resolve("ppdac", "coin2", overrides | {"lam": 0.0, "zeta": 0.4}), 12)
    for a, b in zip(iac.algo.actor.parameters(), ppdac.algo.actor.parameters(), strict=True):
        assert torch.equal(a, b)
    with_lambda = run_updates(experiments.resolve("ppdac", "coin2", overrides | {"lam": 0.5}), 12)
    assert not torch.equal(next(iac.algo.actor.parameters()), next(with_lambda.algo.actor.parameters()))


def random_rollout(seed: int, steps: int, envs: int, agents: int, obs_dim: int, actions: int, first_id: int) -> Rollout:
    g = torch.Generator().manual_seed(seed)
    return Rollout(
        obs=torch.randn(steps, envs, agents, obs_dim, generator=g),
        actions=torch.randint(0, actions, (steps, envs, agents), generator=g),
        rewards=torch.randn(steps, envs, agents, generator=g),
        next_obs=torch.randn(steps, envs, agents, obs_dim, generator=g),
        terminated=torch.zeros(steps, envs, agents, dtype=torch.bool),
        truncated=torch.zeros(steps, envs, agents, dtype=torch.bool),
        ids=(torch.arange(steps)[:, None] * envs + torch.arange(envs)) + first_id,
    )


def change_agent(rollout: Rollout, j: int) -> Rollout:
    """The same rollout with agent j's observations, actions and rewards replaced."""
    g = torch.Generator().manual_seed(99)
    obs, next_obs, actions, rewards = (x.clone() for x in (rollout.obs, rollout.next_obs, rollout.actions, rollout.rewards))
    obs[:, :, j] = torch.randn(obs[:, :, j].shape, generator=g)
    next_obs[:, :, j] = torch.randn(next_obs[:, :, j].shape, generator=g)
    actions[:, :, j] = (actions[:, :, j] + 1) % 7
    rewards[:, :, j] = rewards[:, :, j] * -3 + 1
    return Rollout(obs, actions, rewards, next_obs, rollout.terminated, rollout.truncated, rollout.ids)


def after_updates(
    algo_name: str, experiments: Experiments, changed: int | None, held_answers: dict | None = None
) -> list[torch.Tensor]:
    """Parameters of every network after 8 updates on random data, agent `changed`'s data altered.

    For PPDAC, an unchanged run records every answer in `held_answers`; a run
    with agent `changed` altered then replays that agent's recorded answers: its
    private data may reach the others only through them, so with them held fixed
    nothing of the others may move. Without `held_answers` nothing is held.
    """
    overrides = {"seed": 1} | ({"pairs_per_update": 4} if algo_name == "ppdac" else {})
    config = experiments.resolve(algo_name, "coin3", overrides)

    algo = build_algorithm([config], 13, 8, 3)
    if isinstance(algo, PPDAC) and held_answers is not None:
        real_rank = algo.rank
        calls = iter(range(1000))

        def rank(pairs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            answers, truthful = real_rank(pairs)
            call = next(calls)
            if changed is None:
                held_answers[call] = answers.clone()
            else:
                answers[changed] = held_answers[call][changed]
            return answers, truthful

        algo.rank = rank  # type: ignore[method-assign]
    for update in range(8):
        rollout = random_rollout(update, 25, 4, 3, 13, 8, first_id=update * 100)
        if changed is not None:
            rollout = change_agent(rollout, changed)
        algo.observe(rollout)
        algo.update(rollout)
    nets = [*algo.networks, *([algo.estimators] if isinstance(algo, PPDAC) else [])]
    return [p.detach().clone() for net in nets for p in net.parameters()]


def member_rows(params: list[torch.Tensor], agent: int, agents: int = 3) -> list[torch.Tensor]:
    """Agent's slice of every stacked parameter (ensembles hold E consecutive members per agent)."""
    out = []
    for p in params:
        per_agent = p.shape[0] // agents
        out.append(p[agent * per_agent : (agent + 1) * per_agent])
    return out


def test_ppdac_agent_updates_depend_on_others_only_through_their_answers(experiments: Experiments) -> None:
    held: dict = {}
    base = after_updates("ppdac", experiments, None, held)
    assert held, "the server must have queried the agents"
    changed = after_updates("ppdac", experiments, 2, held)
    for i in (0, 1):
        for a, b in zip(member_rows(base, i), member_rows(changed, i), strict=True):
            assert torch.equal(a, b)
    assert any(not torch.equal(a, b) for a, b in zip(member_rows(base, 2), member_rows(changed, 2), strict=True))


def test_ppdac_answers_carry_the_influence_when_not_held(experiments: Experiments) -> None:
    held: dict = {}
    base = after_updates("ppdac", experiments, None, held)
    free = after_updates("ppdac", experiments, 2)  # nothing held: agent 2's new answers flow
    moved = [not torch.equal(a, b) for a, b in zip(member_rows(base, 0), member_rows(free, 0), strict=True)]
    assert any(moved)


def test_seac_fails_the_same_information_flow_test(experiments: Experiments) -> None:
    base = after_updates("seac", experiments, None)
    changed = after_updates("seac", experiments, 2)
    assert any(not torch.equal(a, b) for a, b in zip(member_rows(base, 0), member_rows(changed, 0), strict=True))


def test_server_sees_only_integer_ids_and_answers(experiments: Experiments) -> None:
    seen: list[np.ndarray] = []
    trainer = Trainer([experiments.resolve("ppdac", "coin2", {"seed": 0})])
    (server,) = trainer.algo.servers
    for method in ("register", "collect"):
        real = getattr(server, method)

        def spy(array: np.ndarray, real=real):  # type: ignore[no-untyped-def]
            seen.append(array)
            return real(array)

        setattr(server, method, spy)
    for _ in range(8):
        trainer.collect()
        rollout = trainer.buffer.rollout()
        trainer.algo.observe(rollout)
        trainer.algo.update(rollout)
    registered = [a for a in seen if a.dtype == np.int64]
    answered = [a for a in seen if a.dtype != np.int64]
    assert len(registered) == 8 and all(a.shape == (25, 4) for a in registered)
    assert answered and all(set(np.unique(a)) <= {0.0, 0.5, 1.0} for a in answered)
    held = [v for v in vars(server).values() if isinstance(v, np.ndarray)]
    assert held and all(v.dtype == np.int64 for v in held)


def test_short_ppdac_run_records_privacy_and_diagnostics(experiments: Experiments, db_url: str) -> None:
    config = experiments.resolve("ppdac", "coin2", {"zeta": 0.2, "steps": 2000, "eval_every": 1000, "eval_episodes": 10})
    db = Database(db_url)
    result = train(config, db)
    run = db.run(result.run_id)
    assert [a.agent for a in run.privacy] == [0, 1]
    account = run.privacy[0]
    assert account.zeta == 0.2 and account.epsilon == pytest.approx(math.log(2.6 / 0.2))
    assert account.rankings == 32 * 11  # updates from step 1000 to 2000
    counts = {int(k): n for k, n in account.histogram.items()}
    assert sum(k * n for k, n in counts.items()) == 2 * account.rankings  # each ranking ranks two trajectories
    assert sum(counts.values()) == 2000 // 4 // 10 * 4  # 500 steps per copy: 50 trajectories of m = 10 in each of 4
    assert account.most_ranked == max(counts)
    assert account.composed_epsilon == pytest.approx(account.most_ranked * account.epsilon)
    assert run.privacy[1].histogram == account.histogram
    diagnostics = run.evaluations[-1].diagnostics
    assert {"estimator_loss", "agreement", "coop_value_loss"} <= set(diagnostics)


def test_zeta_zero_is_recorded_as_infinite_epsilon(experiments: Experiments, db_url: str) -> None:
    config = experiments.resolve("ppdac", "coin2", {"zeta": 0.0, "steps": 1200, "eval_every": 1200, "eval_episodes": 4})
    db = Database(db_url)
    run = db.run(train(config, db).run_id)
    assert run.privacy[0].epsilon is None and run.privacy[0].composed_epsilon is None


def test_every_algorithm_is_registered() -> None:
    assert set(ALGORITHMS) == {"iac", "seac", "ppdac"}


@pytest.mark.parametrize(("precision", "products"), [("float32", None), ("bfloat16", torch.bfloat16)])
def test_estimator_precision_reaches_the_estimators_and_no_other_network(
    precision: str, products: torch.dtype | None, experiments: Experiments
) -> None:
    learner = Trainer([experiments.resolve("ppdac", "coin2", {"steps": 10_000, "estimator_precision": precision})]).algo
    assert learner.estimators.products is products
    assert all(net.products is None for net in learner.networks)
