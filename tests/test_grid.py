"""Grids over any parameters: parsing, refusals, stacking, resuming, and `ppdac sweep grid` end to end."""

import pytest

from ppdac_cli.main import app
from ppdac_core.config import ConfigError, Experiments, RunConfig
from ppdac_core.running.grid import GridConfig, grid_configs, parse_axes, parse_axis, plan_grid, point_label
from ppdac_core.records.storage import Database, NewRun
from tests.conftest import runner

TINY = {"steps": 1200, "eval_every": 400}


def grid(*texts: str, seeds: int = 2) -> GridConfig:
    return GridConfig(parse_axes(texts), env="coin2", seeds=seeds, **TINY)


def test_axes_read_toml_values_and_the_named_sweeps_names() -> None:
    assert parse_axis("lambda=0,0.5,1") == ("lam", (0, 0.5, 1))
    assert parse_axis("trajectory-length=5, 10") == ("trajectory_length", (5, 10))
    assert parse_axis("env.width=5,7") == ("env.width", (5, 7))
    assert parse_axis("env.coop=true,false") == ("env.coop", (True, False))  # an LBF setting
    points = grid("lam=0,1", "zeta=0,0.4").points
    assert points == [{"lam": 0, "zeta": 0}, {"lam": 0, "zeta": 0.4}, {"lam": 1, "zeta": 0}, {"lam": 1, "zeta": 0.4}]
    assert point_label([["lam", [0, 1]], ["zeta", [0, 0.4]]], 3) == "lam=1 zeta=0.4"
    assert all(isinstance(v, float) for v in parse_axis("lam=0,1")[1])  # lam=0 and lam=0.0 are one grid


@pytest.mark.parametrize("texts, message", [
    (["seed=1,2"], "--param 'seed=1,2': seed is not a grid axis; allowed: --seeds sets it for every run"),
    (["train.steps=100,200"], "steps is not a grid axis; allowed: --steps sets it for every run"),
    (["eval_every=10"], "eval_every is not a grid axis; allowed: --eval-every"),
    (["lam=0,0.5,0"], "--param 'lam=0,0.5,0': 0 is repeated; allowed: distinct values"),
    (["lam=nan"], "nan is not finite"),
    (["lam="], "--param 'lam='; allowed: key=value,value,..."),
    (["lam=0,1", "lambda=2"], "--param lam is given twice"),
    ([], "ppdac sweep grid needs --param"),
])
def test_axes_that_cannot_be_a_grid_are_refused(texts: list[str], message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        parse_axes(texts)


def test_unknown_parameters_and_bad_values_are_refused_before_anything_is_written(experiments: Experiments) -> None:
    with pytest.raises(ConfigError, match="--param zet: unknown key for ppdac; allowed: .*zeta"):
        grid_configs(experiments, grid("zet=0,1"))
    with pytest.raises(ConfigError, match=r"--param at lam=0, zeta=2: zeta = 2.0; allowed: 0, or a number from 1e-300 to 1"):
        grid_configs(experiments, grid("lam=0,1", "zeta=0,2"))


def test_grid_runs_stack_where_they_can(experiments: Experiments, db_url: str) -> None:
    db = Database(db_url)
    plan = plan_grid(experiments, db, grid("lam=0,1", "zeta=0,0.4"), workers=1)
    assert plan.total == 8 and [len(job.configs) for job in plan.jobs] == [8]  # λ and ζ are per-run: one stack
    by_length = plan_grid(experiments, db, grid("lam=0,1", "trajectory_length=5,10"), workers=1)
    assert sorted(len(job.configs) for job in by_length.jobs) == [4, 4]  # m changes shapes: one stack per m
    configs = [RunConfig.from_json(text) for job in by_length.jobs for text in job.configs]
    assert {(c.params.lam, c.params.trajectory_length) for c in configs} == {(0, 5), (0, 10), (1, 5), (1, 10)}
    assert by_length.sweep_id != plan.sweep_id


def test_a_grid_resumes_where_it_stopped(experiments: Experiments, db_url: str) -> None:
    db = Database(db_url)
    spec = grid("lam=0,1", "env.width=5,7", seeds=1)
    first = plan_grid(experiments, db, spec, workers=1)
    wanted = grid_configs(experiments, spec)
    for value, config in wanted[:3]:  # three of the four runs finished before the grid was stopped
        new = NewRun("ppdac", "coin2", 1, config.to_json(), config.train.steps, first.sweep_id, value)
        [run_id] = db.start_runs([new])
        db.finish_run(run_id, "finished", config.train.steps, 1.0)
    again = plan_grid(experiments, db, grid("lam=0.0,1.0", "env.width=5,7.0", seeds=1), workers=1)
    assert again.sweep_id == first.sweep_id and (again.total, again.done) == (4, 3)
    assert [text for job in again.jobs for text in job.configs] == [wanted[3][1].to_json()]
    assert [v for job in again.jobs for v in job.values] == [3.0]


def test_sweep_grid_end_to_end_resumes_and_plots_per_parameter(db_url: str, tmp_path) -> None:
    args = ["sweep", "grid", "--param", "lam=0,1", "--seeds", "1", "--steps", "1000", "--eval-every", "500",
            "--workers", "1", "--db", db_url]
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output
    assert "grid lam = [0, 1] (2 points)" in first.output and "PPDAC (λ=0, ζ=0)" in first.output
    again = runner.invoke(app, args)
    assert again.exit_code == 0 and "2/2 runs already finished, 0 to resume, 0 to start" in " ".join(again.output.split())
    out = tmp_path / "plots"
    plotted = runner.invoke(app, ["plot", "--sweep", "1", "--db", db_url, "--out", str(out)])
    assert plotted.exit_code == 0, plotted.output
    assert sorted(p.name for p in out.iterdir()) == [
        "sweep-1-grid-lam.png", "sweep-1-grid-lam.svg", "sweep-1-grid.png", "sweep-1-grid.svg",
    ]


@pytest.mark.parametrize("args, message", [
    (["grid", "--param", "zet=0,1"], "--param zet: unknown key for ppdac"),
    (["grid", "--param", "seed=1,2"], "seed is not a grid axis"),
    (["grid", "--param", "lam=0,1", "--values", "1,2"], "--values is for a named sweep; allowed with grid: --param"),
    (["grid", "--param", "lam=0,1", "--keep-every", "1000"], "--keep-every is for a named sweep"),
    (["lambda", "--param", "zeta=0,1"], "--param is for `ppdac sweep grid`; allowed with lambda: --values"),
    (["gird"], "unknown sweep 'gird'; allowed: lambda, trajectory-length, rho, zeta, grid"),
])
def test_sweep_command_refuses_bad_grids_in_one_line_and_writes_nothing(args: list[str], message: str, tmp_path) -> None:
    path = tmp_path / "results" / "ppdac.db"
    result = runner.invoke(app, ["sweep", *args, "--steps", "1000", "--db", f"sqlite:///{path}"])
    assert result.exit_code == 2
    assert message in " ".join(result.output.split()) and len(result.output.strip().splitlines()) <= 2
    assert not path.exists()
