"""Sweeps: planning and stacking, resuming, parallel writers into one SQLite file."""

import sqlite3
from pathlib import Path

import pytest

from ppdac_cli.main import app
from ppdac_cli.sweep import sweep_spec
from ppdac_core.config import Experiments, RunConfig, SweepConfig
from ppdac_core.records.storage import Database
from ppdac_core.running.reproduce import FIGURES, figure_runs, hours_left
from ppdac_core.running.sweep import Plan, job_cost, pack, plan_runs, plan_sweep, run_cost, run_local, task_environment
from ppdac_core.running.group import Interrupted, train_group
from tests.conftest import runner

TINY = {"steps": 1200, "eval_every": 400}


def tiny_sweep(param: str = "lambda", values: tuple[float, ...] = (0.0, 1.0), seeds: int = 2) -> SweepConfig:
    return SweepConfig(param=param, values=values, seeds=seeds, **TINY)


def evaluations(db_url: str) -> list[tuple]:
    with sqlite3.connect(db_url.removeprefix("sqlite:///")) as raw:
        return raw.execute(
            "select r.sweep_value, r.seed, e.step from evaluations e join runs r on r.id = e.run_id order by 1, 2, 3"
        ).fetchall()


def test_plan_stacks_runs_that_share_an_env_and_splits_them_over_workers(experiments: Experiments, db_url: str) -> None:
    db = Database(db_url)
    plan = plan_sweep(experiments, db, tiny_sweep(values=(0.0, 0.5, 1.0), seeds=3), workers=2)
    assert plan.total == 9 and plan.done == 0
    assert sorted(len(job.configs) for job in plan.jobs) == [4, 5]
    unstacked = plan_sweep(experiments, db, tiny_sweep(values=(0.0, 0.5, 1.0), seeds=3), workers=2, stack=False)
    assert unstacked.sweep_id == plan.sweep_id and len(unstacked.jobs) == 9
    by_length = plan_sweep(experiments, db, tiny_sweep("trajectory-length", (5.0, 10.0)), workers=2)
    assert sorted(len(job.configs) for job in by_length.jobs) == [2, 2]  # m changes shapes: one group per value


def test_packing_spreads_the_costliest_group_over_the_workers(experiments: Experiments) -> None:
    fig3a = figure_runs(experiments, FIGURES["fig3a"], 10_000_000, seeds=3)
    jobs = pack([(0.0, c) for c in fig3a], workers=2)
    algos = [{RunConfig.from_json(text).algo for text in job.configs} for job in jobs]
    assert [len(job.configs) for job in jobs] == [6, 6, 3, 3]
    assert algos == [{"ppdac"}, {"ppdac"}, {"seac"}, {"iac"}]  # costliest first
    assert sorted(text for job in jobs for text in job.configs) == sorted(c.to_json() for c in fig3a)


def test_parallel_workers_write_every_evaluation_into_one_sqlite_file(experiments: Experiments, db_url: str) -> None:
    db = Database(db_url)
    plan = plan_sweep(experiments, db, tiny_sweep(values=(0.0, 0.5, 1.0), seeds=2), workers=2, stack=False)
    statuses: list[str] = []
    run_local(plan, db_url, workers=2, on_done=lambda job, s: statuses.extend(s))
    assert statuses == ["finished"] * 6
    rows = evaluations(db_url)
    assert len(rows) == 6 * 3
    assert {(v, s) for v, s, _ in rows} == {(v, s) for v in (0.0, 0.5, 1.0) for s in (1, 2)}


def test_sweep_command_resumes_skipping_finished_and_rerunning_failed(db_url: str) -> None:
    args = ["sweep", "lambda", "--values", "0,1", "--seeds", "2", "--steps", "1200", "--eval-every", "400", "--workers", "1",
            "--db", db_url]
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output
    assert "0/4 runs already finished" in " ".join(first.output.split())
    path = db_url.removeprefix("sqlite:///")
    with sqlite3.connect(path) as raw:
        raw.execute("update runs set status = 'failed' where sweep_value = 1.0 and seed = 2")
    again = runner.invoke(app, args)
    assert again.exit_code == 0, again.output
    assert "3/4 runs already finished, 0 to resume, 1 to start" in " ".join(again.output.split())
    with sqlite3.connect(path) as raw:
        assert raw.execute("select count(*) from runs where status = 'finished'").fetchone() == (4,)
        assert raw.execute("select count(*) from runs").fetchone() == (5,)
    listing = runner.invoke(app, ["sweeps", "--db", db_url])
    assert listing.exit_code == 0 and "4/4" in listing.output


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["sweep", "gamma"], "unknown sweep 'gamma'"),
        (["sweep", "lambda", "--values", "a,b"], "--values 'a,b'"),
        (["sweep", "lambda", "--seeds", "0"], "--seeds 0"),
        (["sweep", "lambda", "--env", "maze"], "unknown environment 'maze'"),
        (["sweep", "trajectory-length", "--values", "2.5", "--steps", "100"], "trajectory_length = 2.5"),
        (["sweep", "lambda", "--keep-every", "-1"], "--keep-every -1; allowed: 0 (every evaluation) or an integer >= 1"),
        (["sweep", "rho", "--eval-every", "300", "--keep-every", "1000"],
         "keep_every = 1000 is not a multiple of eval_every = 300; allowed: 0 (every evaluation) or a multiple"),
    ],
)
def test_bad_sweeps_are_one_line_errors(args: list[str], expected: str, db_url: str) -> None:
    result = runner.invoke(app, [*args, "--db", db_url])
    assert result.exit_code == 2, result.output
    assert expected in " ".join(result.output.split()) and "Traceback" not in result.output
    assert not Path(db_url.removeprefix("sqlite:///")).exists()


def test_a_sweep_that_keeps_fewer_evaluations_is_recorded_so_and_its_runs_serve_the_same_sweep(db_url: str) -> None:
    """The runs of `--keep-every 1000` evaluate at 1,000 and at the last 20 steps of their grid; their
    configuration is the same experiment, so the sweep asked for again with every evaluation finds them finished."""
    args = ["sweep", "lambda", "--values", "0", "--seeds", "1", "--steps", "3000", "--eval-every", "100", "--db", db_url]
    sparse = runner.invoke(app, [*args, "--keep-every", "1000"])
    assert sparse.exit_code == 0, sparse.output
    run = Database(db_url).run(1)
    assert [e.step for e in run.evaluations] == [1000, *range(1100, 3001, 100)]
    assert (run.thinned_every, run.thinned_last) == (1000, 20)
    again = runner.invoke(app, args)
    assert again.exit_code == 0 and "1/1 runs already finished, 0 to resume, 0 to start" in " ".join(again.output.split())


def test_a_sweeps_kept_evaluations_go_with_the_interval_they_were_set_for(experiments: Experiments) -> None:
    """experiments.toml's ablations evaluate every 1,000 steps and keep what thinning to 10^4 keeps; another
    interval (or env) makes every evaluation unless --keep-every comes with it."""
    assert sweep_spec(experiments, "lambda", None, None, None, None, 50_000, None).keep_every == 10_000
    assert sweep_spec(experiments, "lambda", None, None, None, None, None, 1000).keep_every == 10_000
    assert sweep_spec(experiments, "lambda", None, None, None, None, None, 500).keep_every == 0
    assert sweep_spec(experiments, "lambda", None, None, None, "spread2", None, None).keep_every == 0
    assert sweep_spec(experiments, "lambda", None, None, None, None, None, 500, keep_every=5000).keep_every == 5000


def test_a_resumed_group_is_costed_for_the_steps_it_has_left(experiments: Experiments, db_url: str) -> None:
    db = Database(db_url)
    configs = [experiments.resolve("iac", "coin2", {"seed": s, "steps": 2000, "eval_every": 400}) for s in (1, 2)]
    updates = iter(range(100))
    with pytest.raises(Interrupted):
        train_group(configs, db, checkpoints=True, stop=lambda: next(updates) == 11)  # after 12 updates of 100 steps
    plan = plan_runs(db, [(0.0, c) for c in configs], None, workers=1)
    [job] = plan.jobs
    assert job.resume == (1, 2) and job.steps_done == 1200
    assert job_cost(job) == pytest.approx(0.4 * sum(run_cost(c) for c in configs))
    assert hours_left(plan, workers=1) == pytest.approx(2 * job_cost(job) / 3600)  # one process: one core's share
    fresh = plan_runs(Database(f"{db_url}-other"), [(0.0, c) for c in configs], None, workers=1)
    assert hours_left(fresh, workers=2) == pytest.approx(2 * sum(run_cost(c) for c in configs) / 3600)


def test_hours_left_follow_the_workers_that_share_the_jobs(experiments: Experiments) -> None:
    """SPEED is both cores' throughput: four equal jobs on two workers take their summed cost, on one worker twice
    that, and more workers than cores gain nothing; a lone job never spreads over both cores."""
    configs = [experiments.resolve("iac", "coin2", {"seed": s, "steps": 10**6}) for s in (1, 2, 3, 4)]
    jobs = pack([(0.0, c) for c in configs], workers=2, stack=False)
    plan = Plan(sweep_id=None, total=4, done=0, jobs=jobs)
    assert len(jobs) == 4
    both = sum(run_cost(c) for c in configs) / 3600
    assert [hours_left(plan, w) for w in (1, 2, 8)] == pytest.approx([2 * both, both, both])
    assert [hours_left(plan, w, cores=8) for w in (4, 8)] == pytest.approx([both / 2, both / 2])  # a cluster's cores
    lone = Plan(sweep_id=None, total=1, done=0, jobs=jobs[:1])
    assert hours_left(lone, 2) == pytest.approx(2 * run_cost(configs[0]) / 3600)


def test_a_sweep_moved_to_another_env_takes_that_envs_budget_and_evaluation_interval(experiments: Experiments) -> None:
    """experiments.toml's zeta sweep is coin2's (evaluations every 1,000 steps, 10^7 steps); on spread2 it would
    evaluate twenty times as often as spread2's preset and train five times its budget, unless the options say so."""
    own = sweep_spec(experiments, "zeta", None, None, None, None, None, None)
    assert (own.env, own.steps, own.eval_every) == ("coin2", 10_000_000, 1000)
    moved = sweep_spec(experiments, "zeta", None, None, None, "spread2", None, None)
    preset = experiments.envs["spread2"]
    assert (moved.env, moved.steps, moved.eval_every) == ("spread2", preset.budget, preset.eval_every)
    assert (moved.steps, moved.eval_every) == (2_000_000, 20_000)
    asked = sweep_spec(experiments, "zeta", None, None, None, "spread2", 50_000, 500)
    assert (asked.steps, asked.eval_every) == (50_000, 500)
    same = sweep_spec(experiments, "zeta", None, None, None, "coin2", None, None)
    assert (same.steps, same.eval_every) == (10_000_000, 1000)


def test_ray_tasks_get_the_drivers_settings(monkeypatch: pytest.MonkeyPatch, db_url: str) -> None:
    """A cluster's workers do not inherit the driver's environment: its PPDAC_ settings travel in the runtime_env,
    and for a server database so does the folder of its checkpoints."""
    db = Database(db_url)
    for name in ("PPDAC_COMPILE", "PPDAC_CHECKPOINT_EVERY_S", "PPDAC_DB_TIMEOUT", "PPDAC_FILES"):
        monkeypatch.delenv(name, raising=False)
    assert task_environment(db_url, db) is None
    monkeypatch.setenv("PPDAC_COMPILE", "on")
    monkeypatch.setenv("PPDAC_DB_TIMEOUT", "30")
    assert task_environment(db_url, db) == {"env_vars": {"PPDAC_COMPILE": "on", "PPDAC_DB_TIMEOUT": "30"}}
    server = Database.__new__(Database)  # never connected: only its URL says where its checkpoints go
    server.url = "postgresql://host/db"
    monkeypatch.setenv("PPDAC_COMPILE", "off")
    env_vars = task_environment(server.url, server)["env_vars"]  # type: ignore[index]
    assert env_vars == {"PPDAC_COMPILE": "off", "PPDAC_DB_TIMEOUT": "30", "PPDAC_FILES": str(Path("results").resolve())}
