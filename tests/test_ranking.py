"""PPDAC's protocol on known data: scores and ρ, randomized response per run, the server's targets,
the order of one update, and the count of how often each trajectory was ranked."""

import copy
import math

import numpy as np
import pytest
import torch

from ppdac_core.algos.ppdac import PPDAC
from ppdac_core.config import Experiments
from ppdac_core.maths.nets import StackedLinear
from ppdac_core.maths.privacy import composed_epsilon
from ppdac_core.maths.rollout import Rollout
from ppdac_core.maths.server import TrajectoryServer, window_steps
from reference import members

OBS, ACTIONS, STEPS, ENVS = 3, 3, 4, 2
SMALL = {"hidden": [5], "num_envs": ENVS, "trajectory_length": 2, "pairs_per_update": 2}

# Per member: id -> (reward, obs[0]); the critic is set to V(o) = max(o[0], 0). Ids are t * ENVS + b.
# Pair A is σ1 = ids (0, 2) against σ2 = (1, 3), pair B is (4, 6) against (5, 7).
# score(σ) = r(first) + r(last) + V(o at last); a large obs[0] at a FIRST step must not count.
DATA = [
    # member 0 (ρ = 0.25). A: (1 + 0) + .5 = 1.5 vs (.5 + .5) + .25 = 1.25: gap .25 <= ρ, a tie -> 0.5
    #                      B: 0 + 0 + 0 = 0 vs .25 + 0 + .25 = .5: gap -.5 -> 1 (rewards alone would tie)
    {0: (1, 5), 2: (0, 0.5), 1: (0.5, 0), 3: (0.5, 0.25), 4: (0, 5), 6: (0, 0), 5: (0.25, 0), 7: (0, 0.25)},
    # member 1 (ρ = 0.25). A: 1.5 + 0 = 1.5 vs .75 + .25 = 1: gap .5 -> 0.  B: .5 + .125 vs .5: gap .125 -> 0.5
    {0: (1, 0), 2: (0.5, 0), 1: (0, 0), 3: (0.75, 0.25), 4: (0.5, 0), 6: (0, 0.125), 5: (0.5, 0), 7: (0, 0)},
    # member 2 (run 2, ρ = 1). A: the same gap .5 is now a tie -> 0.5.  B: 0 vs 1 + 1: gap -2 -> 1
    {0: (1, 0), 2: (0.5, 0), 1: (0, 0), 3: (0.75, 0.25), 4: (0, 0), 6: (0, 0), 5: (1, 0), 7: (1, 0)},
    # member 3 (ρ = 1). A: 2 vs 0: gap 2 -> 0.  B: 0 vs 1.5: gap -1.5 -> 1 (agrees with member 2)
    {0: (2, 0), 2: (0, 0), 1: (0, 0), 3: (0, 0), 4: (0, 0), 6: (0, 0), 5: (1.5, 0), 7: (0, 0)},
]
TRUTHFUL = [[0.5, 1.0], [0.0, 0.5], [0.5, 1.0], [0.0, 1.0]]
PAIRS = torch.tensor([[[0, 2], [1, 3]], [[4, 6], [5, 7]]])


def known_rollout() -> Rollout:
    obs = torch.zeros(STEPS, ENVS, 4, OBS)
    rewards = torch.zeros(STEPS, ENVS, 4)
    for g, table in enumerate(DATA):
        for i, (reward, first) in table.items():
            rewards[i // ENVS, i % ENVS, g] = reward
            obs[i // ENVS, i % ENVS, g, 0] = first
    flags = torch.zeros(STEPS, ENVS, 4, dtype=torch.bool)
    return Rollout(
        obs=obs, actions=torch.zeros(STEPS, ENVS, 4, dtype=torch.int64), rewards=rewards, next_obs=obs.clone(),
        terminated=flags, truncated=flags.clone(), ids=torch.arange(STEPS * ENVS).view(STEPS, ENVS),
    )


def two_runs(experiments: Experiments, zetas: tuple[float, float] = (0.0, 0.0)) -> PPDAC:
    configs = [
        experiments.resolve("ppdac", "coin2", SMALL | {"rho": rho, "zeta": zeta, "seed": seed})
        for seed, (rho, zeta) in enumerate(zip((0.25, 1.0), zetas, strict=True))
    ]
    torch.manual_seed(0)
    algo = PPDAC(configs, OBS, ACTIONS, 2)
    layers = [m for m in algo.critic.net if isinstance(m, StackedLinear)]
    with torch.no_grad():  # V(o) = relu(o[0]) through hidden unit 0, for every member
        for layer in layers:
            layer.weight.zero_()
            layer.bias.zero_()
            layer.weight[:, 0, 0] = 1.0
    algo.observe(known_rollout())
    return algo


def test_answers_follow_the_scores_with_each_runs_rho(experiments: Experiments) -> None:
    algo = two_runs(experiments)
    answers, truthful = algo.rank(PAIRS.expand(4, 2, 2, 2))
    assert truthful.tolist() == TRUTHFUL
    assert answers.tolist() == TRUTHFUL  # ζ = 0: every answer is the truthful one


def test_randomized_response_uses_each_runs_own_zeta(experiments: Experiments) -> None:
    algo = two_runs(experiments, zetas=(0.0, 1.0))
    lied = 0
    for _ in range(30):
        answers, truthful = algo.rank(PAIRS.expand(4, 2, 2, 2))
        assert torch.equal(answers[:2], truthful[:2])
        lied += int((answers[2:] != truthful[2:]).sum())
    # ζ = 1 answers uniformly: 2/3 of 120 answers differ from the truth; all 120 equal has chance 3^-120
    assert 50 <= lied <= 110


def test_the_server_returns_each_agent_the_mean_of_the_others_answers(experiments: Experiments) -> None:
    config = experiments.resolve("ppdac", "coin3", SMALL | {"zeta": 0.0})
    torch.manual_seed(0)
    algo = PPDAC([config], OBS, ACTIONS, 3)
    # zero observations: V = 0 (zero biases). Agents 0 and 1 earn nothing: every pair ties (0.5). Agent 2
    # earns 2t + b at step t of copy b: trajectories differ by at least 2 > ρ, so it answers 0 or 1.
    rewards = torch.zeros(STEPS, ENVS, 3)
    rewards[:, :, 2] = 2 * torch.arange(STEPS)[:, None] + torch.arange(ENVS)
    flags = torch.zeros(STEPS, ENVS, 3, dtype=torch.bool)
    rollout = Rollout(
        obs=torch.zeros(STEPS, ENVS, 3, OBS), actions=torch.zeros(STEPS, ENVS, 3, dtype=torch.int64),
        rewards=rewards, next_obs=torch.zeros(STEPS, ENVS, 3, OBS),
        terminated=flags, truncated=flags, ids=torch.arange(STEPS * ENVS).view(STEPS, ENVS),
    )
    algo.observe(rollout)
    twin = copy.deepcopy(algo)
    pairs, truthful, targets = algo.query()
    assert truthful[:2].eq(0.5).all() and truthful[2].ne(0.5).all()
    assert torch.equal(pairs[0], pairs[1]) and torch.equal(pairs[0], pairs[2])  # every agent gets the same query
    assert sorted(pairs[0].flatten().tolist()) == list(range(8))  # all 4 trajectories, disjoint
    for i in range(3):
        others = [j for j in range(3) if j != i]
        assert targets[i].tolist() == pytest.approx([sum(truthful[j, p].item() for j in others) / 2 for p in range(2)])
    assert algo.servers[0].rankings == 2
    # agreement: the others' mean lies less than 0.25 from the agent's own truthful answer. Agents 0 and 1
    # see (0.5 + 0 or 1) / 2, exactly 0.25 off: that is not agreement; agent 2 sees 0.5, 0.5 off.
    gaps = [[abs(truthful[i, p].item() - targets[i, p].item()) for p in range(2)] for i in range(3)]
    assert gaps == [[0.25, 0.25], [0.25, 0.25], [0.5, 0.5]]
    agreement = twin.update(rollout)["agreement"]
    assert agreement.tolist() == [sum(gap < 0.25 for gap in row) / 2 for row in gaps]


def test_one_update_answers_then_trains_the_estimators_then_the_actor_critic(experiments: Experiments) -> None:
    algo = two_runs(experiments)
    rollout = known_rollout()
    twin = copy.deepcopy(algo)  # the same servers' generators: the same pairs
    pairs, truthful, targets = twin.query()
    estimator_loss = twin.train_estimators(pairs, targets)
    trained = members(twin.estimators, 12, tanh=True)
    metrics = algo.update(rollout)

    assert metrics["estimator_loss"].tolist() == pytest.approx(estimator_loss.tolist(), rel=1e-6)
    # two agents per run: agent i's target is the other's answer; agreement is how often the two gave the same
    same = [[float(truthful[g, p] == truthful[g ^ 1, p]) for p in range(2)] for g in range(4)]
    assert metrics["agreement"].tolist() == [sum(row) / 2 for row in same]
    # r̂ comes from the estimators after their step: a zero action, one-hot (1, 0, 0), and each member's own obs
    x = torch.cat([rollout.obs, torch.zeros(STEPS, ENVS, 4, ACTIONS)], -1)
    x[..., OBS] = 1.0
    r_hat = [torch.stack([net(x[:, :, g]) for net in trained[3 * g:3 * g + 3]]).mean().item() for g in range(4)]
    assert metrics["coop_reward"].tolist() == pytest.approx(r_hat, rel=1e-5)


def register_chunks(server: TrajectoryServer, chunks: int) -> None:
    """Register `chunks` trajectories' worth of steps of every copy, ids step * copies + copy."""
    steps = chunks * server.length
    server.register(np.arange(steps * server.num_envs).reshape(steps, server.num_envs) + server.steps * server.num_envs)


def test_histogram_counts_every_trajectory_including_those_that_left_the_window() -> None:
    # window 4 steps = 2 trajectories per copy; slots = 4 // 2 + 2 = 4, reused from the 5th trajectory on
    server = TrajectoryServer(num_envs=1, capacity=4, trajectory_length=2, pairs=1, seed=0)
    register_chunks(server, 2)
    assert server.histogram().tolist() == [2]  # two trajectories, neither ranked
    for _ in range(3):
        server.draw_pairs()  # the only pair: both trajectories, three times
    assert server.histogram().tolist() == [0, 0, 0, 2] and server.most_ranked == 3
    register_chunks(server, 2)  # trajectories 3, 4 enter, 1, 2 leave the window (their slots still count)
    server.draw_pairs()
    assert server.histogram().tolist() == [0, 2, 0, 2]
    register_chunks(server, 4)  # slots reused: 1..4 retire into the histogram; 5..8 arrive unranked
    assert server.histogram().tolist() == [4, 2, 0, 2] and server.histogram().dtype == np.int64
    assert server.most_ranked == 3


@pytest.mark.parametrize("rows", [False, True])
@pytest.mark.parametrize("rollout", [1, 3, 7])
def test_a_rollout_registered_at_once_is_as_its_steps_one_by_one(rows: bool, rollout: int) -> None:
    # window 6 steps, m = 2, slots 5: a 7-step rollout is longer than the window and reuses slots within itself
    servers = [TrajectoryServer(num_envs=2, capacity=12, trajectory_length=2, pairs=2, seed=0, rows=rows)
               for _ in range(2)]
    for k in range(30 // rollout + 2):
        ids = np.arange(rollout * 2).reshape(rollout, 2) + k * rollout * 2
        servers[0].register(ids)
        for step in ids:
            servers[1].register(step[None])
        for server in servers:
            server.draw_pairs()
        assert servers[0].steps == servers[1].steps
        for field in ("ids", "times_ranked", "retired"):
            assert getattr(servers[0], field).tolist() == getattr(servers[1], field).tolist()
    assert servers[0].histogram().sum() > 0 and servers[0].retired.sum() > 0


def test_histogram_survives_a_checkpoint() -> None:
    server = TrajectoryServer(num_envs=2, capacity=4, trajectory_length=2, pairs=1, seed=0)
    for _ in range(5):
        register_chunks(server, 1)
        server.draw_pairs()
    copy_ = TrajectoryServer(num_envs=2, capacity=4, trajectory_length=2, pairs=1, seed=1)
    copy_.load_state_dict(server.state_dict())
    assert copy_.histogram().tolist() == server.histogram().tolist()
    assert server.histogram().sum() == 10 and server.histogram() @ np.arange(server.histogram().size) == 10


def test_accounting_rows_carry_the_histogram(experiments: Experiments) -> None:
    algo = two_runs(experiments, zetas=(0.4, 0.8))
    for _ in range(3):
        algo.query()
    for run, server, zeta in zip(algo.accounting(), algo.servers, (0.4, 0.8), strict=True):
        hist = server.histogram()
        assert [row["agent"] for row in run] == [0, 1]
        for row in run:
            assert row["histogram"] == {str(k): int(n) for k, n in enumerate(hist) if n}
            assert sum(int(k) * n for k, n in row["histogram"].items()) == 3 * 2 * 2  # 3 queries x 2 pairs x 2
            assert row["most_ranked"] == max(int(k) for k in row["histogram"])
            assert row["composed_epsilon"] == pytest.approx(row["most_ranked"] * np.log((3 - 2 * zeta) / zeta))


@pytest.mark.parametrize("zeta", [0.0, 0.4])
def test_composed_epsilon_of_k_rankings(zeta: float) -> None:
    eps = np.log((3 - 2 * zeta) / zeta) if zeta else np.inf  # ln(5.5) = 1.7047 at ζ = 0.4
    assert composed_epsilon(zeta, 0) == 0.0  # never ranked: nothing revealed, even without noise
    assert composed_epsilon(zeta, 1) == pytest.approx(eps)
    assert composed_epsilon(zeta, 3) == pytest.approx(3 * eps)


def test_the_window_is_each_copys_share_of_the_capacity_and_whole_rows_under_rows() -> None:
    """1,030 ids over 4 copies: 257 steps each, 250 when the window is a ring of 10-step rows; never less than one
    trajectory. The server and the configuration's feasibility check both read it here."""
    assert window_steps(4, 1030, 10) == 257
    assert window_steps(4, 1030, 10, rows=True) == 250
    assert window_steps(4, 12, 10) == window_steps(4, 12, 10, rows=True) == 10
    assert TrajectoryServer(4, 1030, 10, pairs=2, seed=0, rows=True).window == 250
    assert TrajectoryServer(4, 1030, 10, pairs=2, seed=0).window == 257


@pytest.mark.parametrize(("settings", "rows", "cap"), [
    ({"pairing": "rows", "pairs_per_update": ENVS}, True, math.inf),
    ({"zeta": 0.4, "max_epsilon": 4.0, "delta": 0.5, "accountant": "basic"}, False, 2),  # 2 × 1.705; the PLD allows 4
    ({"zeta": 0.4, "max_epsilon": 1.0, "delta": 0.5}, False, 1),  # ε(0.5) of one answer is 0.56 by the PLD
    ({"zeta": 0.4}, False, math.inf),  # max_epsilon = 0: no budget
])
def test_each_runs_server_draws_and_budgets_by_that_runs_settings(
    experiments: Experiments, settings: dict, rows: bool, cap: float
) -> None:
    algo = PPDAC([experiments.resolve("ppdac", "coin2", SMALL | settings)], OBS, ACTIONS, 2)
    (server,) = algo.servers
    assert (server.rows, server.cap) == (rows, cap)
