"""Crash safety: signals, SIGKILL, resume, NaN, schema versions, concurrent writers, bad paths."""

import math
import os
import random
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from envs.coin import CoinGatheringVecEnv
from ppdac_cli.main import app
from ppdac_core.config import Experiments
from ppdac_core.records.storage import SCHEMA_VERSION, Database, DatabaseError, NewRun
from ppdac_core.running.group import Interrupted, accumulate, non_finite, train, train_group
from tests import launcher
from tests.conftest import runner, writes_held

RUN_ARGS = ["--algo", "ppdac", "--env", "coin2", "--steps", "4000", "--eval-every", "500", "--seed", "3", "--set", "eval_episodes=10"]
OVERRIDES = {"steps": 4000, "eval_every": 500, "seed": 3, "eval_episodes": 10}


def start_run(db_url: str, cwd: Path) -> launcher.Launched:
    code = "from ppdac_cli.main import main; main()"
    return launcher.popen([sys.executable, "-c", code, "run", *RUN_ARGS, "--db", db_url], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def wait_for_evaluations(path: str, count: int, process: launcher.Launched, timeout: float = 120) -> None:
    """Wait until `path` holds `count` evaluations, polled every 10 ms: a run here records one every ~0.1 s."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        assert process.poll() is None, process.stdout.read()
        if os.path.exists(path):
            with sqlite3.connect(path) as raw:
                try:
                    if raw.execute("select count(*) from evaluations").fetchone()[0] >= count:
                        return
                except sqlite3.OperationalError:
                    pass
        time.sleep(0.01)
    raise AssertionError("no evaluations appeared")


def evaluation_interval(path: str, process: launcher.Launched, timeout: float = 120) -> float:
    """The seconds between the first two evaluations that `process` itself records of run 1 (a resumed run
    keeps the earlier ones up to its checkpoint, reopening it in the same transaction that takes it over)."""
    seen: list[float] = []
    base = None
    deadline = time.time() + timeout
    while len(seen) < 3 and time.time() < deadline:
        assert process.poll() is None, process.stdout.read()
        pid, count = None, 0
        if os.path.exists(path):
            with sqlite3.connect(path) as raw:
                try:
                    pid, count = raw.execute("select pid, (select count(*) from evaluations) from runs where id = 1").fetchone()
                except (sqlite3.OperationalError, TypeError):  # not created yet
                    pass
        if pid == process.pid:
            base = count if base is None else base
            while len(seen) < count - base + 1:
                seen.append(time.perf_counter())
        time.sleep(0.005)
    assert len(seen) == 3, "no evaluations appeared"
    return seen[2] - seen[1]


def evaluations(path: str, run_id: int) -> list[tuple]:
    with sqlite3.connect(path) as raw:
        return raw.execute(
            "select step, mean_return, agent_returns from evaluations where run_id = ? order by step", (run_id,)
        ).fetchall()


def straight(experiments: Experiments, tmp_path: Path) -> list[tuple]:
    url = f"sqlite:///{tmp_path / 'straight.db'}"
    run_id = train(experiments.resolve("ppdac", "coin2", OVERRIDES), Database(url)).run_id
    return evaluations(str(tmp_path / "straight.db"), run_id)


@pytest.mark.slow
def test_sigterm_checkpoints_and_resume_matches_a_straight_run(experiments: Experiments, db_url: str, tmp_path: Path) -> None:
    path = db_url.removeprefix("sqlite:///")
    process = start_run(db_url, tmp_path)
    wait_for_evaluations(path, 2, process)
    with writes_held(path):
        process.send_signal(signal.SIGTERM)
    output = process.communicate(timeout=60)[0]
    assert process.returncode == 143, output
    assert "ppdac resume 1" in " ".join(output.split())
    with sqlite3.connect(path) as raw:
        assert raw.execute("select status from runs").fetchone() == ("interrupted",)
    resumed = runner.invoke(app, ["resume", "1", "--db", db_url])
    assert resumed.exit_code == 0, resumed.output
    assert evaluations(path, 1) == straight(experiments, tmp_path)
    with sqlite3.connect(path) as raw:
        assert raw.execute("select status, steps_done from runs").fetchone() == ("finished", 4000)


@pytest.mark.slow
def test_after_sigkill_the_run_is_stale_and_resumes_from_its_checkpoint(
    experiments: Experiments, db_url: str, tmp_path: Path
) -> None:
    path = db_url.removeprefix("sqlite:///")
    process = start_run(db_url, tmp_path)
    wait_for_evaluations(path, 3, process)
    process.kill()
    process.wait(timeout=30)
    with sqlite3.connect(path) as raw:  # consistent: readable, the run still says running
        assert raw.execute("pragma integrity_check").fetchone() == ("ok",)
        assert raw.execute("select status from runs").fetchone() == ("running",)
    listing = runner.invoke(app, ["runs", "--db", db_url])  # its process is gone: stale at once, no 5-minute wait
    assert "stale" in listing.output
    resumed = runner.invoke(app, ["resume", "1", "--db", db_url])
    assert resumed.exit_code == 0, resumed.output
    assert evaluations(path, 1) == straight(experiments, tmp_path)


def test_a_run_whose_process_is_alive_is_not_resumed(experiments: Experiments, db_url: str) -> None:
    db = Database(db_url)
    run_id = db.start_runs([NewRun("iac", "coin2", 1, experiments.resolve("iac", "coin2").to_json(), 1000)])[0]
    db.set_checkpoint([run_id], "x.pt")  # recorded as trained by this very process, which is alive
    refused = runner.invoke(app, ["resume", str(run_id), "--db", db_url])
    assert refused.exit_code == 2 and "still running" in refused.output
    with sqlite3.connect(db_url.removeprefix("sqlite:///")) as raw:  # another host, silent for an hour
        raw.execute("update runs set host = 'elsewhere', heartbeat_at = datetime(heartbeat_at, '-1 hour')")
    assert "stale" in runner.invoke(app, ["runs", "--db", db_url]).output


def test_resume_refuses_finished_and_unknown_runs(experiments: Experiments, db_url: str) -> None:
    train(experiments.resolve("iac", "coin2", {"steps": 500, "eval_every": 500, "eval_episodes": 4}), Database(db_url))
    finished = runner.invoke(app, ["resume", "1", "--db", db_url])
    assert finished.exit_code == 2 and "already finished" in finished.output
    unknown = runner.invoke(app, ["resume", "7", "--db", db_url])
    assert unknown.exit_code == 2 and "no run 7" in unknown.output


def test_a_nan_marks_the_run_failed_with_step_and_quantity(
    experiments: Experiments, db_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_step = CoinGatheringVecEnv.step

    def poisoned(self, actions):  # type: ignore[no-untyped-def]
        obs, rewards, terminated, truncated, infos = real_step(self, actions)
        if self.num_envs == 4 and self.counters[0] > 400:  # from env step 1,604 on
            rewards = rewards + np.float32("nan")
        return obs, rewards, terminated, truncated, infos

    monkeypatch.setattr(CoinGatheringVecEnv, "step", poisoned)
    db = Database(db_url)
    (result,) = train_group([experiments.resolve("iac", "coin2", {"steps": 3000, "eval_every": 1000, "eval_episodes": 4})], db)
    assert result.status == "failed"
    assert "value_loss became non-finite at step 1700" in result.error  # the first update that saw it
    run = db.run(result.run_id)
    assert run.status == "failed" and run.error == result.error
    assert [e.step for e in run.evaluations] == [1000]  # nothing recorded after the fault
    assert all(math.isfinite(e.mean_return) for e in run.evaluations)


def test_an_older_schema_is_migrated_forward(db_url: str) -> None:
    Database(db_url)
    path = db_url.removeprefix("sqlite:///")
    with sqlite3.connect(path) as raw:  # turn it into a version-1 database
        for table, column in (("runs", "checkpoint"), ("runs", "member"), ("runs", "host"), ("runs", "pid"),
                              ("runs", "policy"), ("sweeps", "fingerprint"), ("sweeps", "axes"),
                              ("privacy_accounts", "histogram"), ("privacy_accounts", "delta"),
                              ("privacy_accounts", "tight_epsilon"), ("privacy_accounts", "budget_retired")):
            raw.execute(f"alter table {table} drop column {column}")
        raw.execute("update meta set value = '1' where key = 'schema_version'")
    Database(db_url)
    with sqlite3.connect(path) as raw:
        columns = {row[1] for row in raw.execute("pragma table_info(runs)")}
        assert {"checkpoint", "member", "host", "pid", "policy"} <= columns
        assert {row[1] for row in raw.execute("pragma table_info(privacy_accounts)")} >= {"histogram", "tight_epsilon"}
        assert {row[1] for row in raw.execute("pragma table_info(sweeps)")} >= {"fingerprint", "axes"}
        assert raw.execute("select value from meta where key = 'schema_version'").fetchone() == (str(SCHEMA_VERSION),)


def test_a_newer_schema_is_refused_and_left_untouched(db_url: str) -> None:
    Database(db_url)
    path = db_url.removeprefix("sqlite:///")
    with sqlite3.connect(path) as raw:
        raw.execute("update meta set value = '99' where key = 'schema_version'")
        raw.execute("drop table sweeps")
    before = Path(path).read_bytes()
    with pytest.raises(DatabaseError, match="schema version 99, written by a newer ppdac"):
        Database(db_url)
    result = runner.invoke(app, ["runs", "--db", db_url])
    assert result.exit_code == 2 and "newer ppdac" in result.output and len(result.output.strip().splitlines()) == 1
    assert Path(path).read_bytes() == before


def test_an_unwritable_database_path_is_a_one_line_error() -> None:
    result = runner.invoke(app, ["run", "--algo", "iac", "--env", "coin2", "--steps", "100", "--db", "sqlite:////proc/ppdac/x.db"])
    assert result.exit_code == 2
    assert "cannot create /proc/ppdac" in result.output and len(result.output.strip().splitlines()) == 1


@pytest.mark.slow
def test_concurrent_writers_lose_no_evaluation(store_url: str) -> None:
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "db_concurrency.py"
    out = subprocess.run([sys.executable, str(script), "--processes", "4", "--seconds", "0.5", "--db", store_url],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    written, stored = re.search(r"([\d,]+) evaluations written, ([\d,]+) stored", out.stdout).groups()
    assert written == stored and int(written.replace(",", "")) > 0
    assert out.stdout.strip().endswith("lost 0")


@pytest.mark.parametrize("env", ["lbf2", "coin3"])
def test_stop_between_evaluations_then_resume_matches_a_straight_run(
    env: str, experiments: Experiments, tmp_path: Path
) -> None:
    algo = "iac" if env == "lbf2" else "ppdac"
    config = experiments.resolve(algo, env, {"steps": 1500, "eval_every": 500, "eval_episodes": 5, "seed": 2})
    url = f"sqlite:///{tmp_path / 'stopped.db'}"
    db = Database(url)
    updates = iter(range(1000))
    with pytest.raises(Interrupted):
        train_group([config], db, checkpoints=True, stop=lambda: next(updates) >= 7)
    assert db.run(1).status == "interrupted" and db.run(1).steps_done == 800  # the 8th update asked to stop
    train_group([config], db, checkpoints=True, resume=[1])
    other = f"sqlite:///{tmp_path / 'straight.db'}"
    run_id = train(config, Database(other)).run_id
    assert evaluations(str(tmp_path / "stopped.db"), 1) == evaluations(str(tmp_path / "straight.db"), run_id)


@pytest.mark.parametrize(("every_s", "saved_at"), [(60.0, [500]), (0.0, [500, 1000, 1500])])
def test_checkpoints_are_written_at_the_first_evaluation_then_once_a_minute(
    every_s: float, saved_at: list[int], experiments: Experiments, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A checkpoint at every evaluation cost sweeps evaluating every 10 updates about 4% of their time; none
    is written after the last evaluation (the run is finished, its policy kept)."""
    import ppdac_core.running.checkpoints as checkpoint_io
    import ppdac_core.running.group as group

    steps: list[int] = []
    real = checkpoint_io.save_checkpoint

    def recording(path: Path, state: dict) -> None:
        if "trainer" in state:  # the finished run's policy goes through here too
            steps.append(state["trainer"]["steps"])
        real(path, state)

    monkeypatch.setattr(checkpoint_io, "save_checkpoint", recording)
    monkeypatch.setattr(group, "CHECKPOINT_EVERY_S", every_s)
    config = experiments.resolve("iac", "coin2", {"steps": 2000, "eval_every": 500, "eval_episodes": 2, "seed": 1})
    db = Database(f"sqlite:///{tmp_path / 'x.db'}")
    train_group([config], db, checkpoints=True)
    assert steps == saved_at
    assert [row[0] for row in evaluations(str(tmp_path / "x.db"), 1)] == [500, 1000, 1500, 2000]


@pytest.mark.slow
def test_sigkill_at_seeded_random_moments_then_resume_matches_a_straight_run(
    experiments: Experiments, db_url: str, tmp_path: Path
) -> None:
    """Fault injection: the run and then its resumption are each killed at a moment drawn from a seeded stream
    (mid-update, mid-evaluation, mid-commit or mid-checkpoint, wherever it falls); the database stays whole
    and the final curve is the straight run's, every evaluation once.

    The moment is a seeded fraction of the interval that the process itself took between two evaluations,
    after the second of them (so after the first checkpoint, which follows the first evaluation): a fixed
    delay outlasted the whole run on a fast machine."""
    path = db_url.removeprefix("sqlite:///")
    fractions = random.Random(2026)
    code = "from ppdac_cli.main import main; main()"
    process = start_run(db_url, tmp_path)
    for _ in range(2):
        time.sleep(fractions.random() * evaluation_interval(path, process))
        assert process.poll() is None, "the run ended before it could be killed"
        process.kill()
        process.wait(timeout=30)
        with sqlite3.connect(path) as raw:
            assert raw.execute("pragma integrity_check").fetchone() == ("ok",)
        process = launcher.popen([sys.executable, "-c", code, "resume", "1", "--db", db_url], cwd=tmp_path,
                                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    output = process.communicate(timeout=120)[0]
    assert process.returncode == 0, output
    steps = [row[0] for row in evaluations(path, 1)]
    assert steps == sorted(set(steps)) == list(range(500, 4001, 500))
    assert evaluations(path, 1) == straight(experiments, tmp_path)


def test_non_finite_names_each_run_whose_diagnostic_is_not_finite() -> None:
    import torch

    nan, inf = float("nan"), float("inf")
    metrics = {"a": torch.tensor([1.0, nan, 1.0, 1.0]), "b": torch.tensor([1.0, 1.0, 1.0, -inf]), "c": torch.ones(4)}
    assert non_finite(metrics, runs=2) == [("a", 0), ("b", 1)]  # two runs of two agents: members 1 and 3
    assert non_finite({"a": torch.ones(4)}, runs=2) == [] and non_finite({}, runs=2) == []


def test_accumulate_adds_each_diagnostic_without_holding_on_to_the_update_s_tensors() -> None:
    import torch

    sums: dict = {}
    first = {"a": torch.tensor([1.0, 2.0]), "b": torch.tensor([3.0, 4.0])}
    accumulate(sums, first)
    first["a"].fill_(100.0)  # the update's own tensor: the sums must not see it
    accumulate(sums, {"a": torch.tensor([0.5, 0.5]), "b": torch.tensor([1.0, 1.0])})  # the same keys: in one call
    accumulate(sums, {"a": torch.tensor([1.0, 1.0]), "c": torch.tensor([7.0, 8.0])})  # a new key, one missing
    assert {k: v.tolist() for k, v in sums.items()} == {"a": [2.5, 3.5], "b": [4.0, 5.0], "c": [7.0, 8.0]}
