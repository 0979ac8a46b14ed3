"""The CLI through Typer's runner: real runs into a real SQLite file, one-line errors."""

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from ppdac_cli.main import app
from tests.conftest import invoke, runner


def test_run_then_runs_and_show(db_url: str) -> None:
    result = invoke("run", "--algo", "iac", "--env", "coin2", "--steps", "2000", "--eval-every", "1000", "--seed", "1", "--db", db_url)
    assert result.exit_code == 0, result.output
    assert "run 1: finished" in result.output
    listing = invoke("runs", "--db", db_url)
    assert listing.exit_code == 0 and "coin2" in listing.output and "finished" in listing.output
    shown = invoke("show", "1", "--db", db_url)
    assert shown.exit_code == 0 and "2,000" in shown.output and "seed 1" in shown.output and "lr=0.0001" in shown.output


def test_set_overrides_are_recorded(db_url: str) -> None:
    result = invoke("run", "--algo", "iac", "--env", "coin2", "--steps", "500", "--set", "lr=0.002", "--set", "env.width=3", "--db", db_url)
    assert result.exit_code == 0, result.output
    path = db_url.removeprefix("sqlite:///")
    with sqlite3.connect(path) as raw:
        (config,) = raw.execute("select config from runs").fetchone()
    assert '"lr": 0.002' in config and '"width": 3' in config


def test_envs_lists_presets() -> None:
    result = invoke("envs")
    assert result.exit_code == 0 and "coin2" in result.output and "coin3" in result.output


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["run", "--algo", "dqn", "--env", "coin2"], "unknown algorithm 'dqn'"),
        (["run", "--algo", "iac", "--env", "maze"], "unknown environment 'maze'"),
        (["run", "--algo", "iac", "--env", "coin2", "--steps", "-5"], "steps = -5"),
        (["run", "--algo", "iac", "--env", "coin2", "--set", "bogus=1"], "--set bogus"),
        (["run", "--algo", "iac", "--env", "coin2", "--db", "nonsense"], "not a database URL"),
        (["run", "--algo", "iac", "--env", "coin2", "--db", "foo://x"], "no driver"),
        (["show", "99"], "no database at"),
    ],
)
def test_bad_input_is_one_line_and_changes_nothing(args: list[str], expected: str, db_url: str, tmp_path: Path) -> None:
    if "--db" not in args:
        args = [*args, "--db", db_url]
    result = invoke(*args)
    assert result.exit_code == 2
    assert expected in result.output
    assert "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1
    path = Path(db_url.removeprefix("sqlite:///"))
    if path.exists():
        with sqlite3.connect(path) as raw:
            assert raw.execute("select count(*) from runs").fetchone() == (0,)


PROBE = """
import json, sys
from typer.testing import CliRunner
from ppdac_cli.main import app
loaded = {}
for args in json.loads(sys.argv[1]):
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, (args, result.output)
    loaded[" ".join(args[:2])] = "torch" in sys.modules
print(json.dumps(loaded))
"""


@pytest.mark.slow
def test_commands_that_only_read_start_without_torch(db_url: str, tmp_path: Path) -> None:
    """Importing torch is most of a command's start-up; listing, plotting and accounting never need it, nor does a
    sweep's command, whose workers train (they fork from a server that has torch loaded).

    The last command trains in-process, which must load torch: the probe sees a loaded module.
    """
    assert invoke("run", "--algo", "iac", "--env", "coin2", "--steps", "500", "--db", db_url).exit_code == 0
    db = ["--db", db_url]
    commands = [
        ["--help"], ["envs"], ["privacy-eps", "--zeta", "0.4"], ["runs", *db], ["show", "1", *db], ["sweeps", *db],
        ["plot", "--out", str(tmp_path / "plots"), *db], ["export", "--out", str(tmp_path / "runs.csv"), *db],
        ["compare", "run=1", "run=1", *db],
        ["sweep", "rho", "--values", "0", "--seeds", "1", "--steps", "1200", "--eval-every", "1200", "--workers", "1", *db],
        ["run", "--algo", "iac", "--env", "coin2", "--steps", "500", *db],
    ]
    done = subprocess.run([sys.executable, "-c", PROBE, json.dumps(commands)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    loaded = json.loads(done.stdout)
    assert [name for name, torch_loaded in loaded.items() if torch_loaded] == ["run --algo"]


@pytest.mark.slow
def test_bench_measures_under_the_named_settings() -> None:
    """One fresh process trains and evaluates, and every figure the table shows is a measured, positive number.
    The timed steps come after the warm-up, where every rollout updates: the authors' SEAC updates every 20 steps,
    75 times in 1,500, Table 1's every 100, 15 times (tests/test_bounded.py's bench under the default settings
    counts those): the count of updates shows that the measuring process trained under the settings asked for."""
    args = ["bench", "--algo", "seac", "--steps", "1500", "--repeats", "1", "--settings", "authors", "--json"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["settings"] == "authors"
    assert report["steps"] == 1500 and len(report["samples"]) == 1
    for key in ("steps_per_second", "eval_steps_per_second", "peak_rss_mb", "first_step_s", "warm_up_s",
                "bare_env_steps_per_second"):
        assert report[key] > 0, key
    assert report["updates"] == 75 and not report["compiled"]  # the suite trains plainly (tests/conftest.py)
    refused = runner.invoke(app, ["bench", "--settings", "nope", "--steps", "1500"])
    assert refused.exit_code == 2 and "unknown settings 'nope'; allowed: paper, authors" in refused.output


def test_bench_trains_on_the_episodes_a_run_has(monkeypatch: pytest.MonkeyPatch) -> None:
    """The measuring process steps its env only by training: an extra step before the warm-up once put every
    coin episode's end one step inside a rollout, which a run never has, so the timed training paid for every
    next value (and, compiled, for a second graph) where runs pay for the last step's."""
    import time

    from ppdac_core.running import bench
    from ppdac_core.running.trainer import Trainer

    inside = []
    collected = Trainer.rollout

    def rollout(self: Trainer):  # type: ignore[no-untyped-def]
        made = collected(self)
        inside.append(made.truncated_inside)
        return made

    monkeypatch.setattr(Trainer, "rollout", rollout)
    sample = bench.child("iac", "coin2", 1, 500, time.time())
    assert sample.first_step_s > 0 and sample.updates == 5
    assert len(inside) == 15 and not any(inside)


def test_bench_measures_the_values_it_is_set_and_says_so() -> None:
    """--set reaches the measuring process: Table 1's IAC updates every 4 x 25 steps, 15 times in 1,500; with
    n_steps = 5, every 20, 75 times. The report names what was set; a value the key does not take is refused."""
    args = ["bench", "--algo", "iac", "--steps", "1500", "--repeats", "1", "--set", "n_steps=5", "--json"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["updates"] == 75 and report["overrides"] == {"n_steps": 5}
    refused = runner.invoke(app, ["bench", "--steps", "1500", "--set", "estimator_precision=half"])
    assert refused.exit_code == 2
    assert "estimator_precision = 'half'; allowed: \"float32\" or \"bfloat16\"" in refused.output
