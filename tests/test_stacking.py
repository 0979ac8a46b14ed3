"""Runs stacked into one batched computation give the same results as the same runs alone."""

import numpy as np
import torch
import pytest

from envs import make_vec_env
from ppdac_core.maths import rng
from ppdac_core.algos.base import gumbel
from ppdac_core.config import ConfigError, Experiments
from ppdac_core.records.storage import Database
from ppdac_core.running.trainer import ACTION_NOISE, RunLayout, Trainer, action_noise
from ppdac_core.running.group import train, train_group

VARIANTS = {
    "iac": [{}, {}, {}],
    "seac": [{}, {}, {}],
    "ppdac": [{"zeta": 0.0}, {"zeta": 0.4}, {"lam": 1.0, "rho": 0.5}],
}


@pytest.mark.parametrize("algo", sorted(VARIANTS))
def test_stacked_runs_match_runs_alone(algo: str, experiments: Experiments, db_url: str) -> None:
    configs = [
        experiments.resolve(algo, "coin2", {"seed": seed, "steps": 2500, "eval_every": 1250, "eval_episodes": 20} | extra)
        for seed, extra in zip((1, 2, 3), VARIANTS[algo], strict=True)
    ]
    db = Database(db_url)
    stacked = train_group(configs, db)
    alone = [train(config, db) for config in configs]
    for s, a in zip(stacked, alone, strict=True):
        assert [(step, e.mean_return, e.agent_returns) for step, e in s.evaluations] == [
            (step, e.mean_return, e.agent_returns) for step, e in a.evaluations
        ]
    assert len({tuple(e.mean_return for _, e in r.evaluations) for r in stacked}) == 3  # the runs do differ
    if algo == "ppdac":
        for s, a in zip(stacked, alone, strict=True):
            assert [p.most_ranked for p in db.run(s.run_id).privacy] == [p.most_ranked for p in db.run(a.run_id).privacy]


def test_runs_that_differ_in_more_than_seed_and_per_run_values_cannot_stack(experiments: Experiments) -> None:
    configs = [experiments.resolve("ppdac", "coin2", {"seed": 1}), experiments.resolve("ppdac", "coin2", {"trajectory_length": 5})]
    with pytest.raises(ConfigError, match="differ only in seed"):
        Trainer(configs)


def test_layout_round_trip() -> None:
    layout = RunLayout(runs=3, copies=4, agents=2)
    x = np.arange(3 * 4 * 2 * 5).reshape(12, 2, 5)
    members = layout.to_members(x)
    assert members.shape == (4, 6, 5)
    np.testing.assert_array_equal(members[1, 2 * 2 + 1], x[2 * 4 + 1, 1])  # copy 1, run 2, agent 1
    np.testing.assert_array_equal(layout.to_env(members), x)
    acting = layout.to_acting(x)
    assert acting.shape == (6, 4, 5)
    np.testing.assert_array_equal(acting[2 * 2 + 1, 3], x[2 * 4 + 3, 1])  # run 2, agent 1, copy 3
    np.testing.assert_array_equal(layout.to_members(x[None], 1)[0], members)
    np.testing.assert_array_equal(layout.to_acting(x[None], 1)[0], acting)
    actions = x[..., 0]
    np.testing.assert_array_equal(layout.from_acting(layout.to_acting(actions)), actions)
    alone = RunLayout(runs=1, copies=4, agents=2)
    np.testing.assert_array_equal(alone.to_acting(x[:4]), x[:4].swapaxes(0, 1))
    np.testing.assert_array_equal(alone.from_acting(alone.to_acting(actions[:4])), actions[:4])
    flags = np.zeros((2, 12), bool)
    flags[1, 4 + 3] = True  # step 1: run 1, copy 3
    assert np.argwhere(layout.flags(flags)).tolist() == [[1, 3, 2], [1, 3, 3]]


def test_a_rollouts_noise_drawn_at_once_is_each_steps_own() -> None:
    """The rollout-wide draw gives step t exactly the noise step t would draw alone (counter first + t)."""
    keys = rng.stream_keys([3, 9], 4, ACTION_NOISE)
    noise = action_noise(keys, 17, 5, (2, 6))
    assert noise.shape == (5, 8, 2, 6)
    for t in range(5):
        alone = rng.uniform(keys, np.full(len(keys), 17 + t, np.uint64), site=0, shape=(2, 6))
        np.testing.assert_array_equal(noise[t], gumbel(alone))


def test_draws_of_every_site_at_once_are_each_sites_own() -> None:
    keys = rng.stream_keys([5], 3, 0)
    counters = np.array([0, 7, 2**40], np.uint64)
    every = rng.uniform_sites(keys, counters, 3, (4,))
    assert every.shape == (3, 3, 4)
    for site in range(3):
        np.testing.assert_array_equal(every[:, site], rng.uniform(keys, counters, site=site, shape=(4,)))


def advance(trainer: Trainer) -> None:
    """One iteration of the training loop: collect, let the algorithm observe, update once warmed up."""
    trainer.collect()
    rollout = trainer.rollout()
    trainer.algo.observe(rollout)
    if trainer.steps >= trainer.configs[0].train.warmup_steps:
        trainer.algo.update(rollout)


def member_state(trainer: Trainer, run: int) -> list[torch.Tensor]:
    """Run `run`'s slice of every stacked parameter and Adam moment (a module may hold several rows per member)."""
    algo = trainer.algo
    tensors = [p.detach() for m in algo.stacked_modules() for p in m.parameters()]
    tensors += algo.optimizer.exp_avg + algo.optimizer.exp_avg_sq
    return [t[run * t.shape[0] // algo.runs:(run + 1) * t.shape[0] // algo.runs].clone() for t in tensors]


@pytest.mark.parametrize(
    ("algo", "env", "common"),
    [(algo, env, {}) for algo in sorted(VARIANTS) for env in ("coin2", "lbf2")] + [("ppdac", "coin2", {"ensemble_size": 2})],
    ids=lambda value: ("-".join(f"{k}={v}" for k, v in value.items()) or "defaults") if isinstance(value, dict) else value,
)
def test_a_six_stack_keeps_every_member_bit_identical_to_the_member_alone(
    algo: str, env: str, common: dict, experiments: Experiments
) -> None:
    """Reductions over samples, the bias gradients and the fused Adam's tail once rounded by stack size and
    position: stacked runs matched alone for a few thousand steps, then their actions parted (a λ sweep's
    member differed from itself alone by 0.3 in return at 3·10^5 steps). Every parameter, moment and action
    must stay equal to the bit, past the 9th to 19th updates where the rounding differences first showed.
    With ensemble_size 2 a run's fourth estimator once sat alone in a chunk of its own (ppdac_core/maths/nets.py)."""
    extras = [({"lam": 0.1 * k, "zeta": 0.1 * k} if algo == "ppdac" else {}) | common for k in range(6)]
    configs = [experiments.resolve(algo, env, {"seed": k + 1, "steps": 10**6} | extra) for k, extra in enumerate(extras)]
    stacked, alone = Trainer(configs), [Trainer([c]) for c in configs]
    n = stacked.env.num_agents
    for _ in range(22):
        advance(stacked)
        for run, single in enumerate(alone):
            advance(single)
            np.testing.assert_array_equal(stacked.buffer.actions[:, :, run * n:(run + 1) * n], single.buffer.actions)
    for run, single in enumerate(alone):
        for a, b in zip(member_state(stacked, run), member_state(single, 0), strict=True):
            assert torch.equal(a, b)


def test_a_rollout_holds_the_observations_the_env_gave_and_at_an_episodes_end_its_last_one(experiments: Experiments) -> None:
    """Two stacked coin2 runs replayed on a fresh env with the actions they took: obs[t] is what the env showed
    before step t, next_obs[t] what it showed after, and where the episode ended there (the fourth rollout's last
    step), the episode's last observation, not the next episode's first."""
    configs = [experiments.resolve("iac", "coin2", {"seed": s, "steps": 10_000}) for s in (1, 2)]
    trainer = Trainer(configs)
    layout = trainer.layout
    replay = make_vec_env(configs[0].env, trainer.env.num_envs)
    obs, _ = replay.reset(seed=trainer.seeds)
    ended_here = 0
    for _ in range(4):
        trainer.collect()
        buffer = trainer.buffer
        for t in range(len(buffer.obs)):
            np.testing.assert_array_equal(buffer.obs[t], layout.to_members(obs))
            obs, _, terminated, truncated, infos = replay.step(layout.to_env(buffer.actions[t]))
            last = np.where((terminated | truncated)[:, None, None], infos.get("final_obs", obs), obs)
            np.testing.assert_array_equal(buffer.next_obs[t], layout.to_members(last))
            ended_here += int((last != obs).any())
    assert ended_here == 1


def test_a_rollout_holds_each_steps_id_and_the_episode_ends_the_env_gave(experiments: Experiments) -> None:
    """Two stacked coin2 runs over their first 100-step episodes: step t of copy b has id t * 4 + b in every run,
    the fourth rollout's last step truncates every copy (no coin game terminates), and nothing else ends."""
    trainer = Trainer([experiments.resolve("iac", "coin2", {"seed": s, "steps": 10_000}) for s in (1, 2)])
    for rollout in range(4):
        trainer.collect()
        buffer = trainer.buffer
        np.testing.assert_array_equal(buffer.ids, np.arange(rollout * 100, (rollout + 1) * 100).reshape(25, 4))
    assert not buffer.terminated.any()
    assert buffer.truncated[-1].all() and not buffer.truncated[:-1].any()
