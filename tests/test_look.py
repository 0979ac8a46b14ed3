"""See what was learned: `ppdac eval`, `ppdac render` and TensorBoard logs, on real short runs."""

from itertools import pairwise
import dataclasses
import glob
import json
import sqlite3
from pathlib import Path

import pytest
from PIL import Image

from ppdac_cli.main import app
from ppdac_core.records import storage
from ppdac_core.config import Experiments
from ppdac_core.running.policy import load_policy, play
from ppdac_core.records.storage import Database, Evaluation, NewRun, Sweep
from ppdac_core.running.group import Interrupted, train_group
from ppdac_core.running.trainer import eval_seed
from tests.conftest import runner

TINY = {"steps": 1500, "eval_every": 500, "eval_episodes": 20, "seed": 4}


@pytest.fixture(scope="module")
def trained(experiments: Experiments, tmp_path_factory: pytest.TempPathFactory) -> str:
    """Run 1: a finished PPDAC coin2 run; run 2: an IAC run interrupted after 8 updates."""
    url = f"sqlite:///{tmp_path_factory.mktemp('look') / 'ppdac.db'}"
    db = Database(url)
    train_group([experiments.resolve("ppdac", "coin2", TINY)], db, checkpoints=True)
    updates = iter(range(1000))
    with pytest.raises(Interrupted):
        train_group([experiments.resolve("iac", "coin2", TINY)], db, checkpoints=True, stop=lambda: next(updates) >= 7)
    return url


def test_the_final_policy_replays_the_last_training_evaluation_exactly(trained: str) -> None:
    db = Database(trained)
    run = db.run(1)
    policy = load_policy(db, run)
    assert policy.source == "final policy" and policy.steps == 1500
    last = run.evaluations[-1]
    returns = play(policy, 20, eval_seed(4, len(run.evaluations) - 1))  # the seed and episodes of that evaluation
    assert returns.sum(1).mean() == pytest.approx(last.mean_return, abs=1e-12)
    assert list(returns.mean(0)) == pytest.approx(last.agent_returns, abs=1e-12)


def test_eval_records_apart_from_the_curve_with_intervals(trained: str) -> None:
    before = len(Database(trained).run(1).evaluations)
    result = runner.invoke(app, ["eval", "1", "--episodes", "300", "--seed", "9", "--db", trained])
    assert result.exit_code == 0, result.output
    assert "final policy (1,500 steps), 300 episodes, seed 9" in " ".join(result.output.split())
    run = Database(trained).run(1)
    assert len(run.evaluations) == before
    (row,) = [r for r in run.policy_evaluations if r.seed == 9]
    returns = play(load_policy(Database(trained), run), 300, 9)
    total = returns.sum(1)
    assert row.episodes == 300 and row.mean_return == pytest.approx(total.mean())
    half = 1.968 * total.std(ddof=1) / 300**0.5  # t(0.975, 299) = 1.968
    assert row.half_width == pytest.approx(half, rel=1e-3)
    assert row.agent_returns == pytest.approx(list(returns.mean(0)))


def test_eval_of_an_interrupted_run_uses_its_checkpoint(trained: str) -> None:
    result = runner.invoke(app, ["eval", "2", "--episodes", "50", "--db", trained])
    assert result.exit_code == 0, result.output
    assert "checkpoint at step 800" in " ".join(result.output.split())


@pytest.mark.parametrize(("args", "expected"), [
    (["eval", "1", "--episodes", "0"], "--episodes 0; allowed: an integer from 1"),
    (["eval", "99"], "no run 99"),
    (["eval", "1", "--seed", "-1"], "--seed -1; allowed: an integer from 0"),
    (["render", "1", "--out", "x.png"], "allowed: a file ending in .gif or .mp4"),
    (["render", "1", "--out", "x.gif", "--episodes", "0"], "--episodes 0"),
])
def test_bad_eval_and_render_input_is_one_line(args: list[str], expected: str, trained: str) -> None:
    result = runner.invoke(app, [*args, "--db", trained])
    assert result.exit_code == 2 and expected in " ".join(result.output.split()), result.output
    assert len(result.output.strip().splitlines()) == 1


def test_a_run_without_any_stored_policy_is_a_one_line_error(experiments: Experiments, db_url: str) -> None:
    db = Database(db_url)
    db.start_runs([NewRun("iac", "coin2", 1, experiments.resolve("iac", "coin2").to_json(), 1000)])
    result = runner.invoke(app, ["eval", "1", "--db", db_url])
    assert result.exit_code == 2 and "has no stored policy" in result.output


@pytest.fixture(scope="module")
def short(experiments: Experiments, tmp_path_factory: pytest.TempPathFactory) -> str:
    """A finished IAC coin2 run whose episodes last 8 steps, so drawing them is quick."""
    url = f"sqlite:///{tmp_path_factory.mktemp('short') / 'ppdac.db'}"
    config = experiments.resolve("iac", "coin2", {"steps": 500, "eval_every": 500, "eval_episodes": 4,
                                                  "env.episode_length": 8})
    train_group([config], Database(url))
    return url


@pytest.mark.slow
def test_render_writes_a_gif_of_whole_episodes(short: str, tmp_path: Path) -> None:
    out = tmp_path / "episode.gif"
    result = runner.invoke(app, ["render", "1", "--out", str(out), "--episodes", "2", "--db", short])
    assert result.exit_code == 0, result.output
    with Image.open(out) as gif:
        assert gif.n_frames == 2 * 9  # each episode's 8 steps and its end
        assert gif.size[0] >= 300 and gif.size[1] >= 400
    again = runner.invoke(app, ["render", "1", "--out", str(out), "--db", short])
    assert again.exit_code == 2 and "exists" in again.output
    assert runner.invoke(app, ["render", "1", "--out", str(out), "--force", "--db", short]).exit_code == 0


def scalars(folder: Path, tag: str) -> list[tuple[int, float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (path,) = glob.glob(str(folder))
    events = EventAccumulator(path)
    events.Reload()
    return [(e.step, e.value) for e in events.Scalars(tag)]


def test_tensorboard_logs_every_evaluation_live_and_export_writes_the_same(db_url: str, tmp_path: Path) -> None:
    pytest.importorskip("tensorboard")
    logs = tmp_path / "tb"
    args = ["run", "--algo", "ppdac", "--env", "coin2", "--steps", "2000", "--eval-every", "500", "--seed", "2",
            "--set", "eval_episodes=5", "--tensorboard", str(logs), "--db", db_url]
    assert runner.invoke(app, args).exit_code == 0
    with sqlite3.connect(db_url.removeprefix("sqlite:///")) as raw:
        recorded = raw.execute("select step, mean_return from evaluations order by step").fetchall()
    live = scalars(logs / "coin2" / "ppdac" / "seed-2-run-1", "eval/mean_return")
    assert [s for s, _ in live] == [s for s, _ in recorded]
    assert [v for _, v in live] == pytest.approx([v for _, v in recorded], abs=1e-6)
    trained_at = [s for s, _ in scalars(logs / "coin2" / "ppdac" / "seed-2-run-1", "train/estimator_loss")]
    assert trained_at == [1000, 1500, 2000]  # no update before the 1,000 warm-up steps
    exported = tmp_path / "exported"
    assert runner.invoke(app, ["export", "--tensorboard", str(exported), "--db", db_url]).exit_code == 0
    assert scalars(exported / "coin2" / "ppdac" / "seed-2-run-1", "eval/mean_return") == live
    trained = scalars(logs / "coin2" / "ppdac" / "seed-2-run-1", "train/estimator_loss")
    assert scalars(exported / "coin2" / "ppdac" / "seed-2-run-1", "train/estimator_loss") == trained


@pytest.fixture
def listed(experiments: Experiments, db_url: str) -> Database:
    """Runs 1-2 stacked (PPDAC, ζ 0 and 0.4), run 3 IAC at another lr, run 4 a dead attempt."""
    db = Database(db_url)
    tiny = {"steps": 1100, "eval_every": 1100, "eval_episodes": 4}
    train_group([experiments.resolve("ppdac", "coin2", tiny | {"seed": 1, "zeta": z}) for z in (0.0, 0.4)], db,
                checkpoints=True)
    train_group([experiments.resolve("iac", "coin2", tiny | {"seed": 1, "lr": 3e-3})], db)
    dead = db.start_runs([NewRun("iac", "coin2", 2, experiments.resolve("iac", "coin2", tiny).to_json(), 700)])[0]
    with sqlite3.connect(db_url.removeprefix("sqlite:///")) as raw:
        raw.execute("update runs set pid = 999999999 where id = ?", (dead,))
    return db


def test_runs_filters_fit_80_columns_and_name_what_differs(listed: Database, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "80")
    table = runner.invoke(app, ["runs", "--algo", "ppdac", "--db", listed.url])
    assert table.exit_code == 0
    rows = [line for line in table.output.splitlines() if line.split() and line.split()[0].isdigit()]
    assert all(len(line) <= 80 for line in table.output.splitlines())
    assert "finished" in rows[0] and "ζ=0" in rows[0] and "ζ=0.4" in " ".join(rows)
    stale = runner.invoke(app, ["runs", "--status", "stale", "--json", "--db", listed.url])
    records = json.loads(stale.output)
    assert [(r["id"], r["status"]) for r in records] == [(4, "stale")]
    for args, expected in ((["--status", "done"], "--status 'done'; allowed: running, stale"),
                           (["--env", "maze"], "--env 'maze'; allowed: coin2"),
                           (["--sweep", "3"], "--sweep 3; allowed: none in this database")):
        bad = runner.invoke(app, ["runs", *args, "--db", listed.url])
        assert bad.exit_code == 2 and expected in bad.output


def test_sweeps_fit_80_columns_with_every_column_and_value(db_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The widest sweep of experiments.toml: a boxed table cut its name and date to an ellipsis at 80 columns."""
    db = Database(db_url)
    with db.session() as session:
        session.add(Sweep(param="trajectory-length", key="trajectory_length", algo="ppdac", env="coin2",
                          values=[1, 5, 10, 15, 20, 50], seeds=[1, 2, 3], steps=10_000_000))
        session.commit()
    monkeypatch.setenv("COLUMNS", "80")
    table = runner.invoke(app, ["sweeps", "--db", db_url])
    assert table.exit_code == 0
    lines = table.output.splitlines()
    assert all(len(line) <= 80 for line in lines) and "…" not in table.output
    at = next(i for i, line in enumerate(lines) if "param" in line)
    names = ["id", "param", "env", "values", "seeds", "steps", "finished", "stopped", "created"]
    assert lines[at].split() == names
    starts = [lines[at].index(f" {name} ") + 1 for name in names] + [80]
    body = [line.ljust(80) for line in lines[at + 2:] if line.strip()]
    cells = {name: " ".join(line[lo:hi].strip() for line in body).split()
             for name, (lo, hi) in zip(names, pairwise(starts), strict=True)}
    assert "".join(cells["param"]) == "trajectory-length" and " ".join(cells["values"]) == "1, 5, 10, 15, 20, 50"
    assert cells["steps"] == ["10,000,000"] and cells["finished"] == ["0/18"] and len("".join(cells["created"])) == 15


def test_runs_lists_each_runs_latest_return_and_loads_runs_by_id(
    experiments: Experiments, db_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    db = Database(db_url)
    config = experiments.resolve("iac", "coin2").to_json()
    ids = db.start_runs([NewRun("iac", "coin2", seed, config, 1000) for seed in (1, 2, 3)])
    with db.session() as session:  # stored out of step order: the latest is the largest step, not the last row
        for step, value in ((300, 3.5), (100, 1.5), (200, 2.5)):
            session.add(Evaluation(run_id=ids[0], step=step, episodes=4, mean_return=value, std_return=0.0,
                                   agent_returns=[value], wall_time=1.0))
        session.add(Evaluation(run_id=ids[2], step=100, episodes=4, mean_return=-0.25, std_return=0.0,
                               agent_returns=[-0.25], wall_time=1.0))
        session.commit()
    assert db.last_returns() == {ids[0]: 3.5, ids[2]: -0.25}
    listing = json.loads(runner.invoke(app, ["runs", "--json", "--db", db_url]).output)
    assert [(r["id"], r["last_return"]) for r in listing] == [(ids[0], 3.5), (ids[1], None), (ids[2], -0.25)]
    table = runner.invoke(app, ["runs", "--db", db_url]).output
    assert "3.50" in table and "-0.25" in table
    monkeypatch.setattr(storage, "IDS_PER_QUERY", 2)  # three ids take two statements
    chosen = db.runs(ids=[ids[2], ids[0], ids[2], ids[1]])
    assert [r.id for r in chosen] == ids and [e.step for e in chosen[0].evaluations] == [100, 200, 300]


def test_show_prints_config_diagnostics_privacy_and_json(listed: Database) -> None:
    text = " ".join(runner.invoke(app, ["show", "2", "--db", listed.url]).output.split())
    assert "params:" in text and "zeta=0.4" in text and "diagnostics" in text and "privacy agent 1: ζ=0.4" in text
    record = json.loads(runner.invoke(app, ["show", "2", "--json", "--db", listed.url]).output)
    assert record["config"]["params"]["zeta"] == 0.4
    assert record["privacy"][0]["epsilon"] == pytest.approx(1.7047, abs=1e-3)  # ln((3 - 0.8) / 0.4)
    assert [e["step"] for e in record["evaluations"]] == [1100]


def test_delete_removes_rows_and_files_together_after_confirmation(listed: Database) -> None:
    policy = listed.policy_dir / listed.run(3).policy
    assert policy.exists()
    refused = runner.invoke(app, ["delete", "3", "--db", listed.url], input="n\n")
    assert refused.exit_code == 1 and policy.exists()
    partial = runner.invoke(app, ["delete", "1", "--yes", "--db", listed.url])
    assert partial.exit_code == 2 and "trained stacked with runs 2" in partial.output
    done = runner.invoke(app, ["delete", "3", "1", "2", "--db", listed.url], input="y\n")
    assert done.exit_code == 0 and "deleted run(s) 3, 1, 2 and 3 file(s)" in " ".join(done.output.split())
    assert not policy.exists() and [r.id for r in listed.runs()] == [4]


def test_version() -> None:
    from ppdac_core import __version__

    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output.strip() == f"ppdac {__version__}"


def test_the_gymnasium_adapter_renders_rgb_frames_that_record_video_writes(tmp_path: Path) -> None:
    pytest.importorskip("moviepy")
    import gymnasium
    from gymnasium.wrappers import RecordVideo

    import envs.adapters  # noqa: F401  (registers the id)

    from envs.adapters import coin_config

    config = dataclasses.replace(coin_config("coin2"), episode_length=8)  # short episodes draw quickly
    env = gymnasium.make("ppdac/CoinGathering-v0", config=config, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype.name == "uint8" and frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 10
    video = RecordVideo(env, str(tmp_path), episode_trigger=lambda e: e == 0, disable_logger=True)
    video.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, _ = video.step(video.action_space.sample())
        done = terminated or truncated
    video.close()
    (mp4,) = tmp_path.glob("*.mp4")
    assert mp4.stat().st_size > 2_000


def test_the_pettingzoo_adapter_renders_and_refuses_unknown_modes() -> None:
    from envs.adapters import CoinParallelEnv
    from ppdac_core.config import ConfigError

    env = CoinParallelEnv(render_mode="rgb_array")
    env.reset(seed=1)
    assert env.render().shape[2] == 3
    assert CoinParallelEnv().render() is None
    with pytest.raises(ConfigError, match="render_mode 'human'; allowed: None or 'rgb_array'"):
        CoinParallelEnv(render_mode="human")


@pytest.mark.slow
def test_render_draws_the_native_lbf_field(experiments: Experiments, db_url: str, tmp_path: Path) -> None:
    db = Database(db_url)
    train_group([experiments.resolve("iac", "lbf2", {"steps": 500, "eval_every": 500, "eval_episodes": 4})], db)
    out = tmp_path / "lbf.gif"
    result = runner.invoke(app, ["render", "1", "--out", str(out), "--db", db_url])
    assert result.exit_code == 0, result.output
    with Image.open(out) as gif:
        frames = gif.n_frames
    assert 2 <= frames <= 26  # an episode of at most 25 steps and its end


@pytest.mark.parametrize("command", [["run", "--algo", "iac", "--env", "coin2", "--steps", "500"], ["export"]])
def test_an_unwritable_tensorboard_folder_is_one_line_before_anything_runs(command: list[str], db_url: str) -> None:
    pytest.importorskip("tensorboard")
    result = runner.invoke(app, [*command, "--tensorboard", "/proc/ppdac-tb", "--db", db_url])
    assert result.exit_code == 2 and "--tensorboard /proc/ppdac-tb: cannot write there" in result.output
    assert "Traceback" not in result.output


def test_a_sweep_logs_each_run_under_its_sweep_and_value(db_url: str, tmp_path: Path) -> None:
    pytest.importorskip("tensorboard")
    logs = tmp_path / "tb"
    args = ["sweep", "rho", "--values", "0,1", "--seeds", "1", "--steps", "1000", "--eval-every", "1000",
            "--workers", "1", "--tensorboard", str(logs), "--db", db_url]
    assert runner.invoke(app, args).exit_code == 0
    runs = sorted(str(p.relative_to(logs)) for p in logs.glob("*/*/*"))
    assert runs == ["sweep-1/value-0/seed-1-run-1", "sweep-1/value-1/seed-1-run-2"]
    assert len(scalars(logs / runs[1], "eval/mean_return")) == 1


def test_render_writes_mp4_with_the_video_extra(short: str, tmp_path: Path) -> None:
    pytest.importorskip("imageio_ffmpeg")
    out = tmp_path / "episode.mp4"
    result = runner.invoke(app, ["render", "1", "--out", str(out), "--db", short])
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 2_000 and out.read_bytes()[4:8] == b"ftyp"


def test_a_run_resumed_from_an_older_config_text_keeps_a_policy_that_loads(experiments: Experiments, db_url: str) -> None:
    db = Database(db_url)
    config = experiments.resolve("iac", "coin2", {"steps": 1500, "eval_every": 500, "eval_episodes": 4})
    updates = iter(range(1000))
    with pytest.raises(Interrupted):
        train_group([config], db, checkpoints=True, stop=lambda: next(updates) >= 7)
    old_text = config.to_json().replace(', "warmup_steps": 1000', "")  # as stored before a key existed
    assert old_text != config.to_json()
    with sqlite3.connect(db_url.removeprefix("sqlite:///")) as raw:
        raw.execute("update runs set config = ?", (old_text,))
    state_path = db.checkpoint_path(db.run(1))
    state = __import__("torch").load(state_path, weights_only=True)
    state["configs"] = [old_text]
    __import__("torch").save(state, state_path)
    train_group([config], db, checkpoints=True, resume=[1])
    policy = load_policy(db, db.run(1))  # checked against the stored text, not a re-serialisation
    assert policy.source == "final policy" and policy.steps == 1500


@pytest.mark.parametrize("env", ["coin2", "lbf2"])
def test_a_reused_picture_draws_each_state_as_a_fresh_one_does(env: str, experiments: Experiments) -> None:
    """An animation draws every frame on one figure: nothing of a frame may stay on the next."""
    import numpy as np

    from envs import make_vec_env
    from envs.draw import Picture

    config = experiments.resolve("iac", env, {}).env
    vec = make_vec_env(config, 1)
    vec.reset(seed=[3])
    reused = Picture(config, 2)
    for t in range(6):
        state = {f.name: np.array(getattr(vec.state, f.name)[0]) for f in dataclasses.fields(vec.state)}
        image = reused.draw(state, [0.5 * t, -t], f"step {t}")
        assert np.array_equal(image, Picture(config, 2).draw(state, [0.5 * t, -t], f"step {t}")), t
        vec.step(np.array([[4, 4]]) if env == "coin2" else np.array([[t % 5, (t + 2) % 5]]))
