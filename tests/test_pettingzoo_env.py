"""A PettingZoo game of one's own, named in experiments.toml and trained by every algorithm without writing ppdac code."""

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.test import parallel_api_test, parallel_seed_test

from envs import make_vec_env
from envs.pettingzoo import AgentLeft
from ppdac_core.config import ConfigError, load_experiments
from tests.conftest import MINIMAL_TOML, REPO, invoke, refused, url


class Levers(ParallelEnv):
    """Two agents, each paid 1 for pulling its own lever (agent i's is action i), 0 otherwise; 6 steps an episode.

    Each sees a noisy cue of the step; agent 1's view is one longer than agent 0's (padded by ppdac).
    """

    metadata = {"name": "levers_v0", "render_modes": []}

    def __init__(self, length: int = 6, team: bool = False, leave_at: int = 0, box_actions: bool = False) -> None:
        self.possible_agents = ["a0", "a1"]
        self.length, self.team, self.leave_at, self.box_actions = length, team, leave_at, box_actions
        self._rng = np.random.default_rng()
        self.t = 0
        self._observations = {a: spaces.Box(-10.0, 10.0, (2 + i,), np.float32) for i, a in enumerate(self.possible_agents)}
        self._actions = {a: spaces.Box(-1.0, 1.0, (1,)) if box_actions else spaces.Discrete(2) for a in self.possible_agents}

    def observation_space(self, agent: str) -> spaces.Box:
        return self._observations[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._actions[agent]

    def _obs(self) -> dict:
        return {a: np.append(self._rng.normal(size=1 + i), self.t / self.length).astype(np.float32)
                for i, a in enumerate(self.agents)}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.agents, self.t = list(self.possible_agents), 0
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        self.t += 1
        own = {a: float(actions[a] == i) for i, a in enumerate(self.agents)}
        rewards = {a: sum(own.values()) for a in self.agents} if self.team else own
        truncations = {a: self.t >= self.length for a in self.agents}
        terminations = {a: a == "a1" and self.t == self.leave_at for a in self.agents}
        obs = self._obs()
        self.agents = [a for a in self.agents if not (truncations[a] or terminations[a])]
        return obs, rewards, terminations, truncations, {a: {} for a in obs}


def experiments_file(tmp_path: Path, preset: str = "", **kwargs: object) -> Path:
    """experiments.toml with the game as preset `levers`, made with `kwargs`; `preset` adds lines to its table."""
    table = ", ".join(f"{k} = {json.dumps(v)}" for k, v in kwargs.items())
    path = tmp_path / "experiments.toml"
    path.write_text(MINIMAL_TOML + f"""
[envs.levers]
kind = "pettingzoo"
entry = "tests.test_pettingzoo_env:Levers"
kwargs = {{ {table} }}
eval_every = 300
{preset}
""")
    return path


def test_the_game_itself_passes_pettingzoos_own_conformance_tests() -> None:
    parallel_api_test(Levers(), num_cycles=20)
    parallel_seed_test(Levers)


def test_copies_step_as_arrays_with_padding_truncation_and_autoreset(tmp_path: Path) -> None:
    config = load_experiments(experiments_file(tmp_path)).envs["levers"].env
    assert (config.agents, config.obs_dim, config.num_actions) == (2, 3, 2)
    assert config.version == "tests"  # a game of a local module: no distribution to name
    env = make_vec_env(config, 3)
    obs, _ = env.reset(seed=[7])
    assert obs.shape == (3, 2, 3) and np.all(obs[:, 0, 2] == 0.0)  # agent 0's 2 numbers, padded to 3
    again, _ = make_vec_env(config, 3).reset(seed=[7])
    assert np.array_equal(obs, again) and not np.array_equal(obs[0], obs[1])  # seeded, and each copy its own
    for t in range(1, 7):
        obs, rewards, terminated, truncated, infos = env.step(np.array([[0, 1], [1, 0], [0, 0]]))
        assert rewards.tolist() == [[1.0, 1.0], [0.0, 0.0], [1.0, 0.0]]
        assert not terminated.any() and truncated.all() == (t == 6)
    assert np.allclose(infos["final_obs"][:, 0, 1], 1.0) and np.allclose(obs[:, 0, 1], 0.0)  # step 6 of 6, reset


def test_iac_seac_and_ppdac_train_on_it_and_iac_learns(tmp_path: Path) -> None:
    config = experiments_file(tmp_path)
    db = tmp_path / "ppdac.db"
    for algo, steps in (("iac", 3000), ("seac", 1200), ("ppdac", 1200)):
        result = invoke("run", "--algo", algo, "--env", "levers", "--steps", str(steps), "--config", str(config),
                        "--db", url(db))
        assert result.exit_code == 0, result.output
    with sqlite3.connect(db) as raw:
        stored = json.loads(raw.execute("select config from runs where algo = 'ppdac'").fetchone()[0])
        curve = [r for (r,) in raw.execute("select mean_return from evaluations where run_id = 1 order by step")]
        assert raw.execute("select count(*) from privacy_accounts").fetchone()[0] == 2
    assert stored["env_kind"] == "pettingzoo" and stored["env"]["entry"] == "tests.test_pettingzoo_env:Levers"
    assert stored["env"]["version"] == "tests"
    assert curve[-1] > curve[0] + 1.0, curve  # each agent finds its own lever: 6 steps, up to 12 a pair


def test_what_ppdac_cannot_train_is_one_line(tmp_path: Path, db_url: str) -> None:
    team = experiments_file(tmp_path, 'rewards = "team"', team=True)
    refused(invoke("run", "--algo", "ppdac", "--env", "levers", "--steps", "1200", "--config", str(team), "--db", db_url),
            "share one team reward", "iac and seac")
    boxes = experiments_file(tmp_path, box_actions=True)
    refused(invoke("run", "--algo", "iac", "--env", "levers", "--steps", "600", "--config", str(boxes), "--db", db_url),
            "acts in a Box space; allowed: Discrete")
    assert not Path(db_url.removeprefix("sqlite:///")).exists()
    (tmp_path / "bad.toml").write_text(experiments_file(tmp_path).read_text().replace("Levers", "Nowhere"))
    refused(invoke("run", "--algo", "iac", "--env", "levers", "--config", str(tmp_path / "bad.toml"), "--db", db_url),
            "cannot be imported")
    with pytest.raises(ConfigError, match="allowed: module.path:callable"):
        load_experiments(experiments_file(tmp_path)).resolve("iac", "levers", {"env.entry": "no colon"})


def test_an_agent_that_leaves_mid_episode_is_named() -> None:
    config = load_experiments(experiments_file(Path(__import__("tempfile").mkdtemp()), leave_at=3)).envs["levers"].env
    env = make_vec_env(config, 2)
    env.reset(seed=1)
    env.step(np.zeros((2, 2), np.int64))
    env.step(np.zeros((2, 2), np.int64))
    with pytest.raises(AgentLeft, match="agent 'a1' left copy 0 at step 3 while others played on"):
        env.step(np.zeros((2, 2), np.int64))


def test_a_checkpoint_takes_each_copy_up_at_the_episode_it_would_have_played_next(tmp_path: Path) -> None:
    """A game's inner state is not saved: resumed copies start their next episode, with the seed a straight run
    gives that episode."""
    config = load_experiments(experiments_file(tmp_path)).envs["levers"].env
    cut, straight, resumed = (make_vec_env(config, 2) for _ in range(3))
    for env in (cut, straight):
        env.reset(seed=[3])
    actions = np.zeros((2, 2), np.int64)
    for _ in range(8):  # into the second episode of 6 steps
        cut.step(actions)
    resumed.reset(seed=[99])
    resumed.load_state_dict(cut.state_dict())
    for _ in range(11):
        straight.step(actions)
    obs = straight.step(actions)[0]  # step 12: the third episode starts
    assert np.array_equal(resumed.restarted, obs)


def test_an_interrupted_run_resumes_and_finishes(tmp_path: Path) -> None:
    from ppdac_core.records.storage import Database
    from ppdac_core.running.group import Interrupted, train_group

    experiments = load_experiments(experiments_file(tmp_path))
    config = experiments.resolve("iac", "levers", {"steps": 1500, "eval_every": 500, "eval_episodes": 4})
    path = tmp_path / "stopped.db"
    updates = iter(range(1000))
    with pytest.raises(Interrupted):
        train_group([config], Database(url(path)), checkpoints=True, stop=lambda: next(updates) >= 7)
    result = invoke("resume", "1", "--db", url(path))
    assert result.exit_code == 0, result.output
    with sqlite3.connect(path) as raw:
        assert raw.execute("select status, steps_done from runs").fetchall() == [("finished", 1500)]
        assert [s for (s,) in raw.execute("select step from evaluations order by step")] == [500, 1000, 1500]


PRESETS = [
    # preset, its extra, the package it records, agents, actions, steps a short episode here
    ("spread2", "mpe", "mpe2", 2, 5, 25),
    ("rware_tiny2", "rware", "rware", 2, 5, 50),
]


@pytest.mark.slow
@pytest.mark.parametrize(("preset", "extra", "package", "agents", "actions", "length"), PRESETS)
def test_a_bundled_preset_trains_resumes_and_replays(preset: str, extra: str, package: str, agents: int, actions: int,
                                                     length: int, tmp_path: Path) -> None:
    """Each bundled PettingZoo preset, with its extra: PettingZoo's conformance tests on the game as configured, a
    short run of each algorithm, an interrupted one resumed, and its final policy replayed. The warehouse's
    episodes are cut to 50 steps here (500 in the preset), so that an evaluation is cheap."""
    pytest.importorskip(package, reason=f"the {extra} extra is not installed: pip install -e '.[{extra}]'")
    from ppdac_core.config.pettingzoo import make
    from ppdac_core.records.storage import Database
    from ppdac_core.running.group import Interrupted, train_group

    experiments = load_experiments()
    config = experiments.envs[preset].env
    assert (config.agents, config.num_actions, config.version.split("==")[0]) == (agents, actions, package)
    parallel_api_test(make(config.entry, config.kwargs), num_cycles=30)
    parallel_seed_test(lambda: make(config.entry, config.kwargs), num_cycles=10)
    db = tmp_path / "ppdac.db"
    short = ["--set", f"env.episode_length={length}", "--set", "eval_episodes=4"]
    for algo, steps in (("iac", 500), ("seac", 500), ("ppdac", 1000)):
        result = invoke("run", "--algo", algo, "--env", preset, "--steps", str(steps), "--eval-every", "500", *short,
                        "--db", url(db))
        assert result.exit_code == 0, result.output
    assert invoke("eval", "3", "--episodes", "4", "--db", url(db)).exit_code == 0
    run = experiments.resolve("iac", preset, {"steps": 1000, "eval_every": 500, "seed": 4, "env.episode_length": length,
                                              "eval_episodes": 4})
    updates = iter(range(1000))
    with pytest.raises(Interrupted):
        train_group([run], Database(url(db)), checkpoints=True, stop=lambda: next(updates) >= 6)
    assert invoke("resume", "4", "--db", url(db)).exit_code == 0
    with sqlite3.connect(db) as raw:
        assert raw.execute("select count(*) from runs where status = 'finished'").fetchone() == (4,)
        assert raw.execute("select count(*) from policy_evaluations").fetchone() == (1,)


def test_the_gymnasium_adapter_names_what_it_cannot_wrap(tmp_path: Path) -> None:
    """A one-agent env (spaces that are not Tuples) and an id nobody registered are one line each, from the config."""
    for kwargs, expected in (('{ id = "CartPole-v1" }', "observes Box and acts in Discrete; allowed: a Tuple"),
                             ('{ id = "nowhere-v0" }', "allowed: a registered gymnasium id")):
        config = tmp_path / "mine.toml"
        config.write_text(MINIMAL_TOML + f'[envs.mine]\nkind = "pettingzoo"\nentry = "envs.gymnasium_parallel:parallel_env"\n'
                          f"kwargs = {kwargs}\n")
        refused(invoke("run", "--algo", "iac", "--env", "mine", "--steps", "100", "--config", str(config),
                       "--db", url(tmp_path / "x.db")), expected)
        assert not (tmp_path / "x.db").exists()


def test_reading_experiments_toml_imports_no_game() -> None:
    """Every command reads every preset and records a game's version: from package metadata, never by importing
    the game (mpe2 alone took 0.7 s); the warehouse's version comes from the module its id names."""
    code = ("import sys; from ppdac_core.config import load_experiments; e = load_experiments(); "
            "print(e.envs['rware_tiny2'].env.version, sorted({'rware', 'mpe2', 'pygame'} & set(sys.modules)))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert done.stdout.split() == ["rware==2.0.0", "[]"], done.stderr
