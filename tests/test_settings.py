"""Named settings: `paper` (Table 1) and `authors` (what the authors' code ran), and each authors' rule.

The authors' forms are checked against plain re-computations written the way
their code computes: (batch, 1) values minus (batch,) targets, broadcast.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.conftest import invoke, refused
from reference import PlainMLP, log_policy, normalised, returns
from ppdac_core.config import ADDED_LATER, ConfigError, Experiments, RunConfig, group_key, load_experiments
from envs import make_vec_env
from ppdac_core.maths.rollout import broadcast_advantages, broadcast_value_loss, nstep_returns, sample_mean
from ppdac_core.maths.server import TrajectoryServer
from ppdac_core.records.storage import Database
from ppdac_core.running.trainer import Trainer


def column(*values: float) -> torch.Tensor:
    return torch.tensor(values).view(-1, 1, 1)


def test_broadcast_terms_on_a_hand_computed_batch() -> None:
    # Y = (1, 3), V = (0, 2): Y_j - V_i = [[1, 3], [-1, 1]], mean square 3, entries' sample variance 8/3
    y, v = column(1.0, 3.0), column(0.0, 2.0)
    assert broadcast_value_loss(y, v).item() == pytest.approx(3.0)
    assert broadcast_advantages(y, v).flatten().tolist() == pytest.approx([-1 / math.sqrt(8 / 3), 1 / math.sqrt(8 / 3)])
    weights = column(0.5, 2.0)  # w_j (Y_j - V_i)^2: (0.5 (1 + 1) + 2 (9 + 1)) / 4
    assert broadcast_value_loss(y, v, weights).item() == pytest.approx(5.25)


def test_broadcast_terms_equal_the_authors_batch_by_batch_forms() -> None:
    g = torch.Generator().manual_seed(3)
    y, w = torch.randn(25, 4, 3, generator=g), torch.rand(25, 4, 3, generator=g)
    v = torch.randn(25, 4, 3, generator=g, requires_grad=True)
    logp = torch.randn(25, 4, 3, generator=g, requires_grad=True)
    ours = broadcast_value_loss(y, v, w) - sample_mean(logp * broadcast_advantages(y, v.detach()))
    for m in range(3):
        ym, vm, wm, lm = (x[:, :, m].reshape(-1) for x in (y, v, w, logp))
        diff = ym - vm[:, None]  # [i, j] = Y_j - V_i, as (batch,) minus (batch, 1) broadcasts
        theirs = (wm * diff.pow(2)).mean() - (normalised(diff.detach()) * lm).mean()
        ours_grads = torch.autograd.grad(ours[m], (v, logp), retain_graph=True)
        their_grads = torch.autograd.grad(theirs, (v, logp))
        assert ours[m].item() == pytest.approx(theirs.item(), rel=1e-5)
        for a, b in zip(ours_grads, their_grads, strict=True):
            assert torch.allclose(a, b, atol=1e-7, rtol=1e-4)


def test_iac_under_broadcast_targets_is_the_all_pairs_loss(experiments: Experiments) -> None:
    trainer = Trainer([experiments.resolve("iac", "coin2", {"seed": 4, "value_targets": "broadcast"})])
    trainer.collect()
    rollout = trainer.rollout()
    algo = trainer.algo
    value_loss, advantages = algo.critic_terms(algo.critic, rollout, rollout.rewards)
    values = algo.values(algo.critic, rollout.obs)
    with torch.no_grad():
        targets = nstep_returns(rollout.rewards, algo.values(algo.critic, rollout.next_obs), rollout.terminated,
                                rollout.truncated, 0.99)
    for m in range(2):
        diff = targets[:, :, m].reshape(-1) - values[:, :, m].reshape(-1)[:, None]
        assert value_loss[m].item() == pytest.approx(diff.pow(2).mean().item(), rel=1e-5)
        per_sample = normalised(diff.detach()).mean(0)
        assert torch.allclose(advantages[:, :, m].reshape(-1), per_sample, atol=1e-5)


def authors_seac_loss(algo, rollout, value_coef: float, entropy_coef: float, gamma: float) -> torch.Tensor:
    """SEAC as the authors' code computes it, agent by agent, for one run of two agents."""
    actors = [PlainMLP(algo.actor, i) for i in range(2)]
    critics = [PlainMLP(algo.critic, i) for i in range(2)]
    envs = rollout.rewards.shape[1]

    def targets(owner: int) -> torch.Tensor:  # computed in the owner's buffer, with the owner's critic
        with torch.no_grad():
            next_values = critics[owner](rollout.next_obs[:, :, owner])[..., 0]
        return torch.tensor([[float(y) for y in returns(
            rollout.rewards[:, b, owner].tolist(), next_values[:, b].tolist(),
            rollout.terminated[:, b, owner].tolist(), rollout.truncated[:, b, owner].tolist(), gamma,
        )] for b in range(envs)]).T.reshape(-1)

    total = torch.tensor(0.0)
    for i in range(2):
        own_obs = rollout.obs[:, :, i]
        diff = targets(i) - critics[i](own_obs)[..., 0].reshape(-1)[:, None]
        logp, entropy = log_policy(actors[i], own_obs, rollout.actions[:, :, i])
        total = total + value_coef * diff.pow(2).mean() - (normalised(diff.detach()) * logp.reshape(-1)).mean()
        total = total - entropy_coef * entropy.mean()
        k = 1 - i
        diff = targets(k) - critics[i](rollout.obs[:, :, k])[..., 0].reshape(-1)[:, None]
        logp, _ = log_policy(actors[i], rollout.obs[:, :, k], rollout.actions[:, :, k])
        weight = logp.reshape(-1).detach().exp()  # the stored behaviour log-probability was never written: 0
        total = total + value_coef * (weight * diff.pow(2)).mean()
        total = total - (weight * logp.reshape(-1) * normalised(diff.detach())).mean()
    return total


def test_seac_under_the_authors_settings_is_their_loss(experiments: Experiments) -> None:
    config = experiments.resolve("seac", "lbf2", {"seed": 5}, "authors")
    trainer = Trainer([config])
    trainer.collect()
    rollout = trainer.rollout()
    ours, _ = trainer.algo.loss(rollout)
    theirs = authors_seac_loss(trainer.algo, rollout, config.train.value_coef, config.train.entropy_coef, 0.99)
    assert ours.item() == pytest.approx(theirs.item(), rel=1e-5)
    matched = Trainer([experiments.resolve("seac", "lbf2", {"seed": 5})])
    matched.collect()
    assert not math.isclose(matched.algo.loss(matched.rollout())[0].item(), ours.item(), rel_tol=1e-3)


@pytest.mark.parametrize("importance", ["ratio", "target"])
def test_seac_importance_weight_of_identical_agents(experiments: Experiments, importance: str) -> None:
    trainer = Trainer([experiments.resolve("seac", "coin2", {"seed": 0, "importance": importance})])
    with torch.no_grad():
        for p in trainer.algo.actor.parameters():
            p[1:] = p[0]
    trainer.collect()
    rollout = trainer.rollout()
    _, metrics = trainer.algo.loss(rollout)
    if importance == "ratio":
        assert torch.equal(metrics["importance_weight"], torch.ones(2))
        return
    for i in range(2):  # own samples weigh 1, the other agent's π_i(a^k|o^k)
        logp, _ = log_policy(PlainMLP(trainer.algo.actor, i), rollout.obs[:, :, 1 - i], rollout.actions[:, :, 1 - i])
        expected = (1 + logp.detach().exp().mean()) / 2
        assert metrics["importance_weight"][i].item() == pytest.approx(expected.item(), rel=1e-5)


@pytest.mark.parametrize("when", ["at_update", "at_collection"])
def test_ppdac_estimates_rewards_when_its_setting_says(experiments: Experiments, when: str) -> None:
    trainer = Trainer([experiments.resolve("ppdac", "coin2", {"seed": 1, "estimate_rewards": when})])
    algo = trainer.algo
    while trainer.steps < 1000:
        trainer.collect()
        algo.observe(trainer.rollout())
    before = algo.cooperation_rewards(trainer.rollout())
    metrics = algo.update(trainer.rollout())
    after = algo.cooperation_rewards(trainer.rollout())
    assert not torch.allclose(before, after)  # the estimators took a step
    expected = before if when == "at_collection" else after
    assert torch.allclose(metrics["coop_reward"], sample_mean(expected))


def test_the_rows_server_pairs_one_copy_in_two_windows_and_counts_every_chunk_a_row_holds() -> None:
    server = TrajectoryServer(2, 12, 3, 2, seed=0, rows=True)  # 2 copies, a ring of 2 rows of 3, 1 row a side
    ids = np.arange(2)[None] + 2 * np.arange(7)[:, None]  # step s of copy b has id 2 s + b
    server.register(ids[:4])
    assert server.draw_pairs() is None  # one complete row
    server.register(ids[4:])
    pairs = server.draw_pairs()
    # row 0 holds step 6 (new) and steps 1, 2 (the previous round); row 1 steps 3-5; one pair per copy
    rows = {tuple(p) for p in pairs.reshape(4, 3).tolist()}
    assert rows == {(12, 2, 4), (6, 8, 10), (13, 3, 5), (7, 9, 11)}
    for pair in pairs:
        assert len({int(x) % 2 for x in pair.ravel()}) == 1  # both sides from the same copy
    assert server.times_ranked[:, :3].tolist() == [[1, 1, 1], [1, 1, 1]]  # chunks 0, 1 and the begun 2
    assert server.histogram().tolist() == [0, 6]


def test_the_trajectory_server_is_unchanged_by_the_rows_option_being_off() -> None:
    server = TrajectoryServer(2, 12, 3, 2, seed=0)
    ids = np.arange(2)[None] + 2 * np.arange(7)[:, None]
    server.register(ids[:6])
    pairs = server.draw_pairs()
    assert sorted(pairs.ravel().tolist()) == list(range(12))  # 4 whole trajectories of any copies
    server.register(ids[6:])
    assert server.draw_pairs() is None  # chunk 0 left the window, the begun chunk 2 is not a trajectory
    assert server.histogram().tolist() == [0, 4]


@pytest.mark.parametrize("env_name", ["coin2", "lbf2"])
@pytest.mark.parametrize("limit", ["truncation", "termination"])
def test_the_time_limit_is_reported_as_its_setting_says(experiments: Experiments, env_name: str, limit: str) -> None:
    config = experiments.resolve("iac", env_name, {"env.time_limit": limit})
    env = make_vec_env(config.env, 3)
    env.reset(seed=[0, 1, 2])
    length = config.env.episode_length
    for t in range(length):  # doing nothing ends no LBF episode early, and no coin episode
        _, _, terminated, truncated, infos = env.step(np.zeros((3, config.env.agents), np.int64))
        ended, other = (terminated, truncated) if limit == "termination" else (truncated, terminated)
        assert ended.all() == (t == length - 1) and not ended.any() == (t < length - 1) and not other.any()
    assert "final_obs" in infos


@pytest.mark.parametrize(("rules", "coop", "levels"), [
    ("2.0.0", False, {1, 2}), ("1.1.1", False, {1}), ("2.0.0", True, {2}), ("1.1.1", True, {2}),
])
def test_lbf_food_levels_follow_the_lbforaging_version(
    experiments: Experiments, rules: str, coop: bool, levels: set[int]
) -> None:
    """Two level-1 players (S = 2): 2.0.0 draws foods of level 1 or 2, 1.1.1 only 1; a coop food is S in both."""
    config = experiments.resolve("iac", "lbf2", {"env.rules": rules, "env.coop": coop})
    env = make_vec_env(config.env, 4096)
    env.reset(seed=3)
    state = env.state
    both_one = (state.level == 1).all(1)
    drawn = state.food_level[both_one]
    assert set(np.unique(drawn[drawn > 0]).tolist()) == levels
    if not coop:  # over all level draws, a food never reaches S under 1.1.1
        top = np.sort(state.level, 1)[:, :3].sum(1)
        reaches = (state.food_level == top[:, None]).any(1)
        assert reaches.any() == (rules == "2.0.0")


def test_the_authors_lbf_rules_need_the_native_backend(experiments: Experiments) -> None:
    with pytest.raises(ConfigError, match="rules = '1.1.1' with backend = 'lbforaging'; allowed: backend = \"native\""):
        experiments.resolve("iac", "lbf2", {"env.rules": "1.1.1", "env.backend": "lbforaging"})


AUTHORS = {  # algo, env: lr, n_steps, warmup, adam_eps, and the algorithm's own values
    ("iac", "coin2"): (3e-4, 25, 1001, 1e-4, {}),
    ("iac", "lbf2"): (3e-4, 25, 1001, 1e-4, {}),
    ("seac", "coin2"): (3e-4, 5, 21, 1e-3, {"importance": "target", "shared_bootstrap": "owner"}),
    ("seac", "lbf2_coop"): (3e-4, 5, 21, 1e-3, {"importance": "target", "shared_bootstrap": "owner"}),
    ("ppdac", "coin2"): (1e-4, 25, 1001, 1e-4, {"lam": 0.7, "estimate_rewards": "at_collection", "pairing": "rows"}),
    ("ppdac", "coin3"): (1e-4, 25, 1001, 1e-4, {"lam": 0.7, "pairing": "rows"}),
    ("ppdac", "lbf2"): (3e-4, 25, 1001, 1e-4, {"lam": 0.5, "estimate_rewards": "at_collection", "pairing": "rows"}),
}


@pytest.mark.parametrize(("algo", "env"), AUTHORS)
def test_the_authors_settings_hold_their_controller_configs(experiments: Experiments, algo: str, env: str) -> None:
    lr, n_steps, warmup, eps, params = AUTHORS[algo, env]
    config = experiments.resolve(algo, env, {"seed": 2}, "authors")
    assert (config.train.lr, config.train.n_steps, config.train.warmup_steps, config.train.adam_eps) == (
        lr, n_steps, warmup, eps)
    assert config.train.value_targets == "broadcast" and config.settings == "authors"
    for key, value in params.items():
        assert getattr(config.params, key) == value
    assert config.env.time_limit == "termination"
    assert getattr(config.env, "rules", "1.1.1") == "1.1.1"
    assert RunConfig.from_json(config.to_json()) == config
    assert group_key(config) != group_key(experiments.resolve(algo, env, {"seed": 2, **params}))


def test_paper_settings_are_stored_as_runs_always_were(experiments: Experiments) -> None:
    for algo in ("iac", "seac", "ppdac"):
        config = experiments.resolve(algo, "coin2", {}, "paper")
        assert config == experiments.resolve(algo, "coin2")
        data = json.loads(config.to_json())
        assert "settings" not in data
        for section, keys in ADDED_LATER.items():
            assert not set(keys) & set(data[section])
    stored = Path(__file__).resolve().parents[1] / "results" / "reference" / "ppdac.db"
    texts = {r.config for r in Database(f"sqlite:///{stored}", create=False, readonly=True).runs(evaluations=False)}
    assert sum(RunConfig.from_json(t).to_json() == t for t in texts) >= 114


def test_set_overrides_a_setting_and_the_label_names_the_settings(db_url: str) -> None:
    common = ["--algo", "ppdac", "--env", "coin2", "--steps", "1200", "--eval-every", "1200", "--db", db_url]
    assert invoke("run", *common, "--settings", "authors", "--set", "lam=0.3").exit_code == 0
    assert invoke("run", *common).exit_code == 0
    runs = Database(db_url).runs(evaluations=False)
    stored = [RunConfig.from_json(r.config) for r in runs]
    assert [(c.settings, c.params.lam) for c in stored] == [("authors", 0.3), ("paper", 0.5)]
    result = invoke("plot", "--db", db_url, "--out", str(Path(db_url.removeprefix("sqlite:///")).parent / "p"),
                    "--format", "csv")
    assert result.exit_code == 0, result.output
    summary = (Path(db_url.removeprefix("sqlite:///")).parent / "p" / "coin2-summary.csv").read_text()
    assert '"PPDAC (settings=authors, λ=0.3, ζ=0)"' in summary
    assert '"PPDAC (settings=paper, λ=0.5, ζ=0)"' in summary
    listing = " ".join(invoke("runs", "--db", db_url).stdout.split())
    assert "settings=authors λ=0.3" in listing and "settings=paper λ=0.5" in listing and "pairing" not in listing


def test_unknown_settings_are_refused_by_every_command(db_url: str) -> None:
    for args in (["run", "--algo", "iac", "--env", "coin2"], ["sweep", "lambda"], ["sweep", "grid", "--param", "lam=1"],
                 ["reproduce", "fig3a"]):
        refused(invoke(*args, "--settings", "figures", "--db", db_url), "unknown settings 'figures'", "paper, authors")
    assert not Path(db_url.removeprefix("sqlite:///")).exists()


BAD_RULES = {
    'algos = ["qmix"]\nset = { lr = 1e-3 }': "settings.x[0].algos: 'qmix'; allowed: iac, seac, ppdac",
    'envs = ["mpe"]\nset = { lr = 1e-3 }': "settings.x[0].envs: 'mpe'; allowed: a preset",
    'set = { importance = "target" }': "settings.x[0].set: importance: unknown key for iac",
    'algos = ["seac"]\nset = { env.speed = 2 }': "settings.x[0].set: env.speed: unknown key 'speed'",
    'set = { lr = 1e-3 }\nwhy = "no"': "unknown key settings.x[0].why; allowed: algos, envs, set, source",
}


@pytest.mark.parametrize("rule", BAD_RULES)
def test_a_bad_settings_rule_is_one_line_naming_it(tmp_path: Path, rule: str) -> None:
    path = tmp_path / "experiments.toml"
    base = (Path(__file__).resolve().parents[1] / "experiments.toml").read_text()
    path.write_text(f"{base}\n[[settings.x]]\n{rule}\n")
    with pytest.raises(ConfigError) as err:
        load_experiments(path)
    assert BAD_RULES[rule] in str(err.value) and "\n" not in str(err.value)


def test_paper_cannot_be_redefined(tmp_path: Path) -> None:
    path = tmp_path / "experiments.toml"
    path.write_text((Path(__file__).resolve().parents[1] / "experiments.toml").read_text()
                    + '\n[[settings.paper]]\nset = { lr = 1.0 }\n')
    with pytest.raises(ConfigError, match="bad name; allowed: a name other than 'paper'"):
        load_experiments(path)


def test_rows_pairing_needs_pairs_of_every_copy_and_no_budget(experiments: Experiments) -> None:
    with pytest.raises(ConfigError, match="pairs_per_update = 30 cannot be met; allowed: a multiple of num_envs = 4"):
        experiments.resolve("ppdac", "coin2", {"pairing": "rows", "pairs_per_update": 30})
    expected = ('pairing = "rows" with max_epsilon = 0.5: the rows server keeps no budget; '
                'allowed: max_epsilon = 0, or pairing = "trajectories"$')
    with pytest.raises(ConfigError, match=expected):
        experiments.resolve("ppdac", "coin2", {"pairing": "rows", "zeta": 0.4, "max_epsilon": 0.5})


def test_a_bad_value_in_a_rule_names_the_settings_it_came_from(tmp_path: Path, db_url: str) -> None:
    path = tmp_path / "experiments.toml"
    path.write_text((Path(__file__).resolve().parents[1] / "experiments.toml").read_text()
                    + '\n[[settings.mine]]\nset = { lr = "fast" }\n')
    refused(invoke("run", "--algo", "iac", "--env", "coin2", "--settings", "mine", "--config", str(path), "--db", db_url),
            f"{path}, settings.mine: lr = 'fast'; allowed: a finite number")
    assert not Path(db_url.removeprefix("sqlite:///")).exists()


def test_the_rows_server_draws_only_rows_of_its_ring_waits_for_enough_and_counts_each_ranking() -> None:
    """Past the first round the ring still has 2 rows (not steps // m of them); 2 rows a side need 4 rows; a chunk
    drawn in two updates is counted twice."""
    server = TrajectoryServer(2, 12, 3, 2, seed=0, rows=True)
    ids = np.arange(2)[None] + 2 * np.arange(12)[:, None]
    server.register(ids)  # 12 steps: two rounds of the 2-row ring
    for _ in range(2):
        pairs = server.draw_pairs()
        assert pairs.shape == (2, 2, 3) and set(pairs.ravel().tolist()) == set(range(12, 24))  # the last round
    assert server.times_ranked.sum() == 2 * 2 * 2  # 2 draws x 2 rows x 2 copies, each row one chunk
    assert server.times_ranked.max() == 2
    wide = TrajectoryServer(2, 24, 3, 4, seed=0, rows=True)  # 2 rows a side: 4 rows of the ring of 4
    wide.register(ids[:9])
    assert wide.draw_pairs() is None  # 3 rows
    wide.register(ids[9:])
    assert wide.draw_pairs().shape == (4, 2, 3)
