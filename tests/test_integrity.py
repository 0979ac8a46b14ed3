"""Results that belong to exactly one run of one database: checkpoints, resume and kept policies."""

import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from sqlalchemy import update

from ppdac_cli.main import app
from ppdac_core.config import Experiments
from ppdac_core.records.storage import CheckpointError, Database, EvaluationRow, NewRun, Run, TakenOver
from ppdac_core.records.storage import EvalResult
from ppdac_core.running.group import Interrupted, train_group
from tests import launcher
from tests.conftest import runner

OVERRIDES = {"steps": 1500, "eval_every": 500, "eval_episodes": 4}


def interrupted_run(experiments: Experiments, url: str, seed: int) -> Database:
    """A database whose run 1 stopped after 8 updates with a checkpoint."""
    db = Database(url)
    updates = iter(range(1000))
    with pytest.raises(Interrupted):
        train_group([experiments.resolve("iac", "coin2", OVERRIDES | {"seed": seed})], db, checkpoints=True,
                    stop=lambda: next(updates) >= 7)
    return db


def evaluations(db: Database, run_id: int) -> list[tuple[int, float]]:
    return [(e.step, e.mean_return) for e in db.run(run_id).evaluations]


def test_two_databases_in_one_folder_never_share_a_checkpoint(experiments: Experiments, tmp_path: Path) -> None:
    x = interrupted_run(experiments, f"sqlite:///{tmp_path / 'x.db'}", seed=1)
    y = interrupted_run(experiments, f"sqlite:///{tmp_path / 'y.db'}", seed=2)
    assert x.run(1).checkpoint != y.run(1).checkpoint
    assert runner.invoke(app, ["resume", "1", "--db", x.url]).exit_code == 0
    assert y.checkpoint_path(y.run(1)).exists()  # x's resume neither used nor deleted y's checkpoint
    straight = Database(f"sqlite:///{tmp_path / 'straight.db'}")
    train_group([experiments.resolve("iac", "coin2", OVERRIDES | {"seed": 1})], straight)
    assert evaluations(x, 1) == evaluations(straight, 1)


def test_a_checkpoint_of_another_database_is_refused_and_changes_nothing(experiments: Experiments, tmp_path: Path) -> None:
    x = interrupted_run(experiments, f"sqlite:///{tmp_path / 'x.db'}", seed=1)
    y = interrupted_run(experiments, f"sqlite:///{tmp_path / 'y.db'}", seed=2)
    shutil.copy(y.checkpoint_path(y.run(1)), x.checkpoint_path(x.run(1)))  # y's file under x's name
    before = evaluations(x, 1), x.run(1).steps_done, x.run(1).status
    result = runner.invoke(app, ["resume", "1", "--db", x.url])
    assert result.exit_code == 2 and "belongs to another database" in result.output
    assert (evaluations(x, 1), x.run(1).steps_done, x.run(1).status) == before


def test_a_moved_results_folder_still_resumes(experiments: Experiments, tmp_path: Path) -> None:
    interrupted_run(experiments, f"sqlite:///{tmp_path / 'old' / 'ppdac.db'}", seed=1)
    shutil.move(tmp_path / "old", tmp_path / "new")
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    os.chdir(elsewhere)
    moved = f"sqlite:///{tmp_path / 'new' / 'ppdac.db'}"
    result = runner.invoke(app, ["resume", "1", "--db", moved])
    assert result.exit_code == 0, result.output
    assert Database(moved).run(1).status == "finished"


def damage_empty(path: Path) -> None:
    path.write_bytes(b"")


def damage_truncated(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def damage_random(path: Path) -> None:
    path.write_bytes(os.urandom(4096))


def damage_wrong_key(path: Path) -> None:
    state = torch.load(path, weights_only=True)
    del state["trainer"]["algo"]
    torch.save(state, path)


def damage_wrong_shape(path: Path) -> None:
    state = torch.load(path, weights_only=True)
    weight = next(iter(state["trainer"]["algo"]["modules"][0]))
    state["trainer"]["algo"]["modules"][0][weight] = torch.zeros(3, 3)
    torch.save(state, path)


def damage_not_a_dict(path: Path) -> None:
    torch.save([1, 2, 3], path)


@pytest.mark.parametrize("damage", [damage_empty, damage_truncated, damage_random, damage_wrong_key,
                                    damage_wrong_shape, damage_not_a_dict])
def test_a_bad_checkpoint_is_one_line_and_changes_nothing(damage, experiments: Experiments, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    db = interrupted_run(experiments, f"sqlite:///{tmp_path / 'x.db'}", seed=1)
    damage(db.checkpoint_path(db.run(1)))
    with sqlite3.connect(tmp_path / "x.db") as raw:
        before = raw.execute("select status, steps_done, error from runs").fetchall(), \
            raw.execute("select * from evaluations").fetchall()
    result = runner.invoke(app, ["resume", "1", "--db", db.url])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert lines[-1].startswith("error: checkpoint") and "Traceback" not in result.output
    with sqlite3.connect(tmp_path / "x.db") as raw:
        after = raw.execute("select status, steps_done, error from runs").fetchall(), \
            raw.execute("select * from evaluations").fetchall()
    assert after == before and before[0] == [("interrupted", 800, None)]


def test_resume_in_core_refuses_foreign_run_ids(experiments: Experiments, tmp_path: Path) -> None:
    db = interrupted_run(experiments, f"sqlite:///{tmp_path / 'x.db'}", seed=1)
    config = experiments.resolve("iac", "coin2", OVERRIDES | {"seed": 1})
    second = db.start_runs([NewRun("iac", "coin2", 1, config.to_json(), 1500)])[0]
    db.set_checkpoint([second], db.run(1).checkpoint)
    with pytest.raises(CheckpointError, match=r"is of runs \[1\], not of runs \[2\]"):
        train_group([config], db, checkpoints=True, resume=[second])


def test_a_finished_run_keeps_its_final_policy(experiments: Experiments, tmp_path: Path) -> None:
    db = Database(f"sqlite:///{tmp_path / 'x.db'}")
    configs = [experiments.resolve("ppdac", "coin2", OVERRIDES | {"seed": s, "steps": 2000}) for s in (1, 2)]
    results = train_group(configs, db, checkpoints=True)
    assert not list(db.checkpoint_dir.glob("*.pt"))  # the checkpoint goes, the policy stays
    for result in results:
        run = db.run(result.run_id)
        policy = torch.load(db.policy_dir / run.policy, weights_only=True)
        assert policy["run_id"] == run.id and policy["db_id"] == db.db_id and policy["config"] == run.config
        assert policy["steps"] == 2000
        weights = policy["actor"]["net.0.weight"]
        assert weights.shape[0] == 2  # this run's two agents only
    alone = Database(f"sqlite:///{tmp_path / 'alone.db'}")
    train_group(configs[1:], alone)
    stacked, single = (torch.load(d.policy_dir / d.run(i).policy, weights_only=True) for d, i in ((db, 2), (alone, 1)))
    for part in ("actor", "critic"):  # the slice kept is run 2's networks as trained alone (to float rounding)
        assert stacked[part].keys() == single[part].keys()
        assert all(torch.allclose(stacked[part][k], single[part][k], atol=1e-5) for k in stacked[part])


def test_a_failed_run_exits_non_zero_and_says_why(db_url: str) -> None:
    result = runner.invoke(app, ["run", "--algo", "iac", "--env", "coin2", "--steps", "3000", "--eval-every", "1000",
                                 "--set", "lr=1e30", "--set", "eval_episodes=4", "--db", db_url])
    assert result.exit_code == 1
    assert "run 1 failed: NumericalError:" in " ".join(result.output.split())
    assert Database(db_url).run(1).status == "failed"


def test_plot_keeps_configurations_apart_and_leaves_out_dead_attempts(
    experiments: Experiments, db_url: str, tmp_path: Path
) -> None:
    db = Database(db_url)
    tiny = {"steps": 1000, "eval_every": 500, "eval_episodes": 4}
    for seed, extra in ((1, {"lr": 1e-4}), (1, {"lr": 3e-3}), (2, {"lr": 1e-4})):
        train_group([experiments.resolve("iac", "coin2", tiny | {"seed": seed} | extra)], db)
    config = experiments.resolve("iac", "coin2", tiny | {"seed": 3})
    dead = db.start_runs([NewRun("iac", "coin2", 3, config.to_json(), 1000)])[0]  # a killed attempt: "running", process gone
    with sqlite3.connect(db_url.removeprefix("sqlite:///")) as raw:
        raw.execute("insert into evaluations (run_id, step, episodes, mean_return, std_return, agent_returns, "
                    "diagnostics, wall_time) values (?, 500, 4, 9.0, 0.0, '[4.5, 4.5]', '{}', 1.0)", (dead,))
        raw.execute("update runs set pid = 999999999 where id = ?", (dead,))
    result = runner.invoke(app, ["plot", "--db", db_url, "--out", str(tmp_path / "plots"), "--format", "csv"])
    assert result.exit_code == 0, result.output
    assert f"left out runs {dead} (stale: its process is gone)" in " ".join(result.output.split())
    with (tmp_path / "plots" / "coin2.csv").open() as f:
        rows = [line.split(",")[:5] for line in f.read().splitlines()[1:]]
    curves = {(group, n) for group, _, _, _, n in rows}
    assert curves == {("IAC (lr=0.0001)", "2"), ("IAC (lr=0.003)", "1")}


def test_plot_refuses_a_seed_counted_twice(experiments: Experiments, db_url: str, tmp_path: Path) -> None:
    db = Database(db_url)
    config = experiments.resolve("iac", "coin2", {"steps": 500, "eval_every": 500, "eval_episodes": 4, "seed": 1})
    train_group([config], db)
    train_group([config], db)
    result = runner.invoke(app, ["plot", "--db", db_url, "--out", str(tmp_path / "plots")])
    assert result.exit_code == 2
    assert "seed 1 appears in runs 1, 2 with one configuration" in " ".join(result.output.split())


@pytest.mark.parametrize(("flags", "expected"), [
    (["--trajectory-length", "100000"], "the server holds 4 trajectories, and pairs_per_update = 32 needs 64"),
    (["--set", "server_capacity=5"], "allowed: server_capacity >= 640, or pairs_per_update <= 2"),
    (["--set", "pairs_per_update=100000"], "pairs_per_update <= 500"),
    (["--steps", "600", "--set", "warmup_steps=100"], "steps = 600 gives each of 4 copies 150 steps, 60 trajectories"),
    (["--steps", "900"], "steps = 900 ends before the first update at warmup_steps = 1000"),
])
def test_ppdac_that_could_never_rank_is_refused_before_anything_is_written(
    flags: list[str], expected: str, db_url: str
) -> None:
    result = runner.invoke(app, ["run", "--algo", "ppdac", "--env", "coin2", "--steps", "2000", *flags, "--db", db_url])
    assert result.exit_code == 2 and "ppdac would never rank" in result.output
    assert expected in " ".join(result.output.split())
    assert not Path(db_url.removeprefix("sqlite:///")).exists()


def test_ppdac_at_the_smallest_budget_allowed_does_rank(experiments: Experiments, db_url: str) -> None:
    db = Database(db_url)
    (result,) = train_group([experiments.resolve("ppdac", "coin2", {"steps": 1100, "eval_every": 1100,
                                                                    "eval_episodes": 4, "warmup_steps": 600})], db)
    assert db.run(result.run_id).privacy[0].rankings == 32 * 5  # updates at 700, ..., 1100 rank 32 pairs each


def test_sighup_stops_a_run_like_sigterm(db_url: str, tmp_path: Path) -> None:
    args = ["run", "--algo", "iac", "--env", "coin2", "--steps", "200000", "--eval-every", "500",
            "--set", "eval_episodes=4", "--db", db_url]
    process = launcher.popen([sys.executable, "-c", "from ppdac_cli.main import main; main()", *args], cwd=tmp_path,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    path = Path(db_url.removeprefix("sqlite:///"))
    deadline = time.time() + 120
    while time.time() < deadline and not (path.exists() and count_evaluations(path) >= 1):
        time.sleep(0.1)
    process.send_signal(signal.SIGHUP)
    output = process.communicate(timeout=60)[0]
    assert process.returncode == 129, output
    db = Database(db_url)
    assert db.run(1).status == "interrupted" and db.checkpoint_path(db.run(1)).exists()


def count_evaluations(path: Path) -> int:
    with sqlite3.connect(path) as raw:
        try:
            return raw.execute("select count(*) from evaluations").fetchone()[0]
        except sqlite3.OperationalError:  # the schema is not there yet
            return 0


def test_a_database_of_something_else_is_left_untouched(tmp_path: Path) -> None:
    path = tmp_path / "theirs.db"
    with sqlite3.connect(path) as raw:
        raw.execute("create table invoices (id integer primary key, total real)")
    before = path.read_bytes()
    result = runner.invoke(app, ["runs", "--db", f"sqlite:///{path}"])
    assert result.exit_code == 2 and "holds other tables (invoices) and is not a ppdac database" in result.output
    assert path.read_bytes() == before


def test_a_database_from_a_pre_release_of_its_schema_gains_the_missing_columns(db_url: str) -> None:
    Database(db_url)
    with sqlite3.connect(db_url.removeprefix("sqlite:///")) as raw:  # same version number, an older column set
        raw.execute("alter table privacy_accounts drop column tight_epsilon")
        raw.execute("alter table sweeps drop column axes")
    db = Database(db_url)
    with sqlite3.connect(db_url.removeprefix("sqlite:///")) as raw:
        assert "tight_epsilon" in {row[1] for row in raw.execute("pragma table_info(privacy_accounts)")}
        assert "axes" in {row[1] for row in raw.execute("pragma table_info(sweeps)")}
    assert db.runs() == []


def test_a_group_evaluation_is_written_whole_or_not_at_all(tmp_path: Path) -> None:
    db = Database(f"sqlite:///{tmp_path}/r.db")
    ids = db.start_runs([NewRun("ppdac", "coin2", seed, "{}", 1000) for seed in (1, 2)])
    result = EvalResult(episodes=4, mean_return=1.5, std_return=0.5, agent_returns=[1.0, 0.5])

    def account(rankings: int) -> list[dict]:
        return [{"agent": a, "zeta": 0.0, "epsilon": float("inf"), "rankings": rankings, "most_ranked": 1,
                 "composed_epsilon": float("inf"), "histogram": {"1": rankings}, "delta": 1e-6,
                 "tight_epsilon": float("inf"), "budget_retired": 0} for a in range(2)]

    started = db.run(ids[0]).heartbeat_at
    time.sleep(0.01)
    for step, rankings in ((100, 3), (200, 7)):
        db.add_evaluations(step, 1.0, [EvaluationRow(i, result, {"entropy": 1.0}, account(rankings)) for i in ids])
    assert db.run(ids[1]).heartbeat_at > started
    with pytest.raises(TakenOver, match="runs 999 were taken over"):  # no such run: not this process's to write
        db.add_evaluations(300, 2.0, [EvaluationRow(i, result, {}, account(9)) for i in (ids[0], 999)])
    for run_id in ids:
        run = db.run(run_id)
        assert [(e.step, e.wall_time) for e in run.evaluations] == [(100, 1.0), (200, 1.0)]
        last = run.evaluations[-1]
        assert (last.episodes, last.mean_return, last.std_return) == (4, 1.5, 0.5)
        assert (last.agent_returns, last.diagnostics) == ([1.0, 0.5], {"entropy": 1.0})
        assert run.steps_done == 200 and run.status == "running"
        assert sorted((p.agent, p.rankings, p.epsilon, p.histogram) for p in run.privacy) == [
            (0, 7, None, {"1": 7}), (1, 7, None, {"1": 7})
        ]


def take_over(db: Database, run_ids: list[int], pid: int) -> None:
    """What a resume in another live process does to the rows: they are running there from now."""
    with db.session() as session:
        session.execute(update(Run).where(Run.id.in_(run_ids)).values(pid=pid))
        session.commit()


def test_a_process_whose_runs_were_taken_over_writes_nothing_more(tmp_path: Path) -> None:
    """A node declared lost may still be alive (cut off, then back): its process must not write beside the one
    that resumed its runs. Every write checks that this process still trains the runs, in the write's transaction."""
    db = Database(f"sqlite:///{tmp_path}/r.db")
    ids = db.start_runs([NewRun("iac", "coin2", seed, "{}", 1000) for seed in (1, 2)])
    result = EvalResult(episodes=4, mean_return=1.5, std_return=0.5, agent_returns=[1.0, 0.5])
    db.add_evaluations(100, 1.0, [EvaluationRow(i, result, {}) for i in ids])
    other = subprocess.Popen(["sleep", "30"])
    try:
        take_over(db, ids[1:], other.pid)
        with pytest.raises(TakenOver, match=f"runs {ids[1]} were taken over by another process"):
            db.add_evaluations(200, 2.0, [EvaluationRow(i, result, {}) for i in ids])
        with pytest.raises(TakenOver):
            db.heartbeat(ids)
        db.heartbeat(ids[:1])
        db.finish_run(ids[1], "failed", 200, 2.0, "not this process's to close")
        db.finish_run(ids[0], "finished", 100, 1.0)
    finally:
        other.kill()
    runs = db.runs()
    assert [[e.step for e in r.evaluations] for r in runs] == [[100], [100]]
    assert [(r.status, r.pid, r.error) for r in runs] == [("finished", os.getpid(), None), ("running", other.pid, None)]


def test_a_group_whose_runs_are_taken_over_mid_training_stops_and_leaves_them_to_the_other(
    experiments: Experiments, tmp_path: Path
) -> None:
    db = Database(f"sqlite:///{tmp_path}/r.db")
    configs = [experiments.resolve("iac", "coin2", OVERRIDES | {"seed": s}) for s in (1, 2)]
    other = subprocess.Popen(["sleep", "30"])
    updates = iter(range(1000))

    def stop() -> bool:
        if next(updates) == 7:  # after the first evaluation, at step 500 (100 steps an update)
            take_over(db, [1, 2], other.pid)
        return False

    try:
        with pytest.raises(TakenOver, match="runs 1, 2 were taken over"):
            train_group(configs, db, checkpoints=True, stop=stop)
    finally:
        other.kill()
    runs = db.runs()
    assert [(r.status, r.pid, [e.step for e in r.evaluations]) for r in runs] == [("running", other.pid, [500])] * 2
