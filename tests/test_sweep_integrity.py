"""Sweeps that are identified by their whole configuration, never hang, and leave no orphans or extra seeds."""

import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

from typer.testing import CliRunner

from ppdac_cli.main import app
from ppdac_core.storage import process_alive
from tests.conftest import REPO

runner = CliRunner()


def sweep_args(db_url: str, *extra: str) -> list[str]:
    return ["sweep", "lambda", "--values", "0,1", "--seeds", "1", "--steps", "1200", "--eval-every", "600",
            "--workers", "1", "--db", db_url, *extra]


def flat(text: str) -> str:
    return " ".join(text.split())


def test_a_sweep_with_another_configuration_reuses_no_run(db_url: str, tmp_path: Path) -> None:
    assert runner.invoke(app, sweep_args(db_url)).exit_code == 0
    changed = tmp_path / "experiments.toml"
    changed.write_text((REPO / "experiments.toml").read_text().replace("train = { lr = 1e-4 }", "train = { lr = 3e-3 }", 1))
    again = runner.invoke(app, sweep_args(db_url, "--config", str(changed)))
    assert again.exit_code == 0, again.output
    assert "sweep 2:" in again.output and "0/2 runs already finished" in flat(again.output)
    with sqlite3.connect(db_url.removeprefix("sqlite:///")) as raw:
        assert raw.execute("select count(*) from runs where status = 'finished'").fetchone() == (4,)
    same = runner.invoke(app, sweep_args(db_url, "--config", str(changed)))
    assert "sweep 2:" in same.output and "2/2 runs already finished" in flat(same.output)


def test_many_small_sweeps_in_a_row_never_hang(db_url: str) -> None:
    for seeds in range(1, 4):  # a worker forked from the polling parent used to deadlock about 1 in 9
        args = ["sweep", "rho", "--values", "0,1", "--seeds", str(seeds), "--steps", "1000", "--eval-every", "1000",
                "--workers", "2", "--db", db_url]
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output


def start_sweep(db_url: str, cwd: Path, config: Path) -> subprocess.Popen:
    code = "from ppdac_cli.main import main; main()"
    args = ["sweep", "lambda", "--values", "0,1", "--seeds", "1", "--steps", "12000", "--eval-every", "1000",
            "--workers", "1", "--db", db_url, "--config", str(config)]
    return subprocess.Popen([sys.executable, "-c", code, *args], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def query(path: str, sql: str) -> list[tuple]:
    if not Path(path).exists():
        return []
    with sqlite3.connect(path) as raw:
        try:
            return raw.execute(sql).fetchall()
        except sqlite3.OperationalError:  # not created yet
            return []


def wait_until(predicate, timeout: float, what: str) -> None:  # type: ignore[no-untyped-def]
    deadline = time.time() + timeout
    while time.time() < deadline:
        if predicate():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def small_evaluations(tmp_path: Path) -> Path:
    config = tmp_path / "experiments.toml"
    config.write_text((REPO / "experiments.toml").read_text().replace("eval_episodes = 100", "eval_episodes = 4", 1))
    return config


def test_killing_the_sweep_closes_its_workers_runs_and_a_rerun_resumes_them(db_url: str, tmp_path: Path) -> None:
    path = db_url.removeprefix("sqlite:///")
    config = small_evaluations(tmp_path)
    process = start_sweep(db_url, tmp_path, config)
    wait_until(lambda: query(path, "select count(*) from evaluations") >= [(2,)], 120, "first evaluations")
    process.kill()
    process.wait(timeout=30)
    wait_until(lambda: query(path, "select count(*) from runs where status = 'running'") == [(0,)], 60,
               "the orphaned worker to close its runs")
    rows = query(path, "select status, pid, checkpoint is not null from runs")
    assert [(status, ckpt) for status, _, ckpt in rows] == [("interrupted", 1), ("interrupted", 1)]
    wait_until(lambda: not any(process_alive(pid) for _, pid, _ in rows), 30, "the worker to exit")
    rerun = subprocess.run([sys.executable, "-c", "from ppdac_cli.main import main; main()", "sweep", "lambda",
                            "--values", "0,1", "--seeds", "1", "--steps", "12000", "--eval-every", "1000",
                            "--workers", "1", "--db", db_url, "--config", str(config)],
                           cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert "0/2 runs already finished, 2 to resume, 0 to start" in flat(rerun.stdout)
    assert query(path, "select id, status, steps_done from runs") == [(1, "finished", 12000), (2, "finished", 12000)]
    steps = query(path, "select run_id, count(*), count(distinct step) from evaluations group by run_id")
    assert steps == [(1, 12, 12), (2, 12, 12)]  # one evaluation per 1,000 steps, none twice


def test_sigterm_stops_the_sweep_cleanly_with_checkpoints(db_url: str, tmp_path: Path) -> None:
    path = db_url.removeprefix("sqlite:///")
    process = start_sweep(db_url, tmp_path, small_evaluations(tmp_path))
    wait_until(lambda: query(path, "select count(*) from evaluations") >= [(2,)], 120, "first evaluations")
    process.send_signal(signal.SIGTERM)
    output = process.communicate(timeout=60)[0]
    assert process.returncode == 143, output
    assert "run the same command again to resume" in flat(output)
    assert query(path, "select status, checkpoint is not null from runs") == [("interrupted", 1)] * 2
    resumed = runner.invoke(app, ["resume", "2", "--db", db_url])  # a sweep run resumes like any run, with its group
    assert resumed.exit_code == 0, resumed.output
    assert query(path, "select status, steps_done from runs") == [("finished", 12000)] * 2
