"""A VMAS scenario as a VecEnv (envs/vmas.py): the layout, time limits, streams that follow each run's seed alone,
checkpoints, and the bundled `navigation2` preset trained, resumed and replayed by every algorithm."""

import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ppdac_core.config import VmasEnvConfig, load_experiments
from tests.conftest import MINIMAL_TOML, REPO, invoke, refused, url

pytest.importorskip("vmas", reason="the vmas extra is not installed: pip install -e '.[vmas]'")

from envs import make_vec_env  # noqa: E402

NAVIGATION = VmasEnvConfig(scenario="navigation", kwargs='{"n_agents": 2, "shared_rew": false}', episode_length=5)


def play(env, actions: np.ndarray) -> list[tuple[np.ndarray, ...]]:  # type: ignore[no-untyped-def]
    return [env.step(a)[:4] for a in actions]


def test_copies_step_in_the_training_layout_and_the_time_limit_is_a_truncation() -> None:
    env = make_vec_env(NAVIGATION, 3)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (3, 2, 18) and obs.dtype == np.float32
    assert (env.num_agents, env.obs_dim, env.num_actions) == (2, 18, 9)
    ends = []
    for step in range(1, 11):
        obs, rewards, terminated, truncated, infos = env.step(np.full((3, 2), 4))
        assert rewards.shape == (3, 2) and not terminated.any()
        ends.append(bool(truncated.all()))
        if truncated.any():
            assert infos["_final_obs"].all() and not np.array_equal(infos["final_obs"], obs), "reset on the same step"
        assert list(env.t) == [step % 5] * 3
    assert ends == [False, False, False, False, True] * 2
    with pytest.raises(ValueError, match=r"actions of shape \(3,\); expected \(3, 2\)"):
        env.step(np.zeros(3, int))


def test_each_agent_is_rewarded_for_its_own_goal() -> None:
    """With shared_rew = false the two agents' rewards differ; with the scenario's shared reward they are equal."""
    actions = np.random.default_rng(0).integers(0, 9, (6, 2, 2))
    own = np.stack([r for _, r, _, _ in play_reset(NAVIGATION, actions)])
    shared = VmasEnvConfig(scenario="navigation", kwargs='{"n_agents": 2, "shared_rew": true}', episode_length=5)
    team = np.stack([r for _, r, _, _ in play_reset(shared, actions)])
    assert not np.allclose(own[..., 0], own[..., 1])
    np.testing.assert_array_equal(team[..., 0], team[..., 1])


def play_reset(config: VmasEnvConfig, actions: np.ndarray, seed: int = 3) -> list[tuple[np.ndarray, ...]]:
    env = make_vec_env(config, actions.shape[1])
    env.reset(seed=seed)
    return play(env, actions)


def test_a_run_plays_the_same_episodes_alone_and_stacked_and_leaves_the_global_streams_alone() -> None:
    """Copies laid out run by run: the second run's copies stacked behind another run's see exactly what they see
    alone, episode ends included; neither touches torch's or numpy's global random state."""
    actions = np.random.default_rng(1).integers(0, 9, (12, 4, 2))
    before = torch.get_rng_state(), np.random.get_state()[1].copy()
    alone, stacked = make_vec_env(NAVIGATION, 2), make_vec_env(NAVIGATION, 4)
    first_alone, _ = alone.reset(seed=8)
    first_stacked, _ = stacked.reset(seed=[7, 8])
    np.testing.assert_array_equal(first_alone, first_stacked[2:])
    for a in actions:
        got_alone, got_stacked = alone.step(a[2:]), stacked.step(a)
        for x, y in zip(got_alone[:4], got_stacked[:4], strict=True):
            np.testing.assert_array_equal(x, y[2:])
    assert not np.array_equal(first_stacked[:2], first_stacked[2:]), "another seed, other worlds"
    assert torch.equal(before[0], torch.get_rng_state()) and np.array_equal(before[1], np.random.get_state()[1])


def test_a_checkpoint_loads_without_pickles_and_resumes_the_same_streams(tmp_path: Path) -> None:
    """Saved mid-episode and loaded into a fresh env: new episodes start from the saved random state, the same
    ones in both, and the episode counts go on."""
    env = make_vec_env(NAVIGATION, 2)
    env.reset(seed=5)
    play(env, np.full((7, 2, 2), 1))
    torch.save(env.state_dict(), tmp_path / "env.pt")
    state = torch.load(tmp_path / "env.pt", weights_only=True)
    copies = [make_vec_env(NAVIGATION, 2) for _ in range(2)]
    for other in copies:
        other.reset(seed=99)
        other.load_state_dict(state)
    np.testing.assert_array_equal(copies[0].restarted, copies[1].restarted)
    assert list(copies[0]._episodes) == [2, 2] and list(copies[0].t) == [0, 0]
    actions = np.random.default_rng(2).integers(0, 9, (6, 2, 2))
    for x, y in zip(play(copies[0], actions), play(copies[1], actions), strict=True):
        np.testing.assert_array_equal(x[0], y[0])


def test_what_ppdac_cannot_train_is_one_line(tmp_path: Path) -> None:
    config = tmp_path / "mine.toml"
    for table, expected in (
        ('scenario = "nowhere"', "scenario = 'nowhere': not a VMAS scenario; allowed: balance"),
        ('scenario = "navigation"\nkwargs = { num_envs = 9 }', "vmas kwargs num_envs: set by ppdac"),
        ('scenario = "navigation"\nkwargs = { n_agent = 2 }', "scenario = 'navigation' with kwargs"),
        ('scenario = "Navigation"', "allowed: a VMAS scenario name"),
    ):
        config.write_text(MINIMAL_TOML + f'[envs.mine]\nkind = "vmas"\n{table}\n')
        refused(invoke("run", "--algo", "iac", "--env", "mine", "--steps", "100", "--config", str(config),
                       "--db", url(tmp_path / "r.db")), expected)
    assert not (tmp_path / "r.db").exists()


def test_reading_experiments_toml_imports_no_simulator() -> None:
    code = ("import sys; from ppdac_core.config import load_experiments; e = load_experiments(); "
            "print(e.envs['navigation2'].env.version, 'vmas' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert done.stdout.split() == ["vmas==1.5.2", "False"], done.stderr


@pytest.mark.slow
def test_the_navigation_preset_trains_resumes_and_replays(tmp_path: Path) -> None:
    """Each algorithm on the bundled preset, an interrupted run resumed to the evaluations a straight run gives,
    and a final policy replayed; episodes cut to 20 steps so that an evaluation is cheap."""
    from ppdac_core.records.storage import Database
    from ppdac_core.running.group import Interrupted, train_group

    db = tmp_path / "ppdac.db"
    short = ["--set", "env.episode_length=20", "--set", "eval_episodes=4"]
    for algo, steps in (("iac", 400), ("seac", 400), ("ppdac", 1000)):
        result = invoke("run", "--algo", algo, "--env", "navigation2", "--steps", str(steps), "--eval-every", "400",
                        *short, "--db", url(db))
        assert result.exit_code == 0, result.output
    assert invoke("eval", "3", "--episodes", "4", "--db", url(db)).exit_code == 0
    run = load_experiments().resolve("iac", "navigation2", {"steps": 800, "eval_every": 400, "seed": 4,
                                                            "env.episode_length": 20, "eval_episodes": 4})
    updates = iter(range(1000))
    with pytest.raises(Interrupted):
        train_group([run], Database(url(db)), checkpoints=True, stop=lambda: next(updates) >= 5)
    assert invoke("resume", "4", "--db", url(db)).exit_code == 0
    with sqlite3.connect(db) as raw:
        assert raw.execute("select count(*) from runs where status = 'finished'").fetchone() == (4,)
        assert raw.execute("select count(*) from policy_evaluations").fetchone() == (1,)
        assert raw.execute("select step from evaluations where run_id = 4 order by step").fetchall() == [(400,), (800,)]
