"""The results database's integrity on both stores: an SQLite file, and a real PostgreSQL server that the tests
start themselves (tests/postgres.py). Each test runs on both unless its SQLite twin lives elsewhere (named in its
docstring); where the two stores differ, the test says how."""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from sqlalchemy import create_engine, inspect, text
from sqlalchemy.engine import make_url

from ppdac_core.records.storage import Database, DatabaseError, EvalResult, EvaluationRow, NewRun, RunsTaken
from ppdac_core.running.group import train
from tests import launcher
from tests.conftest import invoke, refused

CLI = "from ppdac_cli.main import main; main()"


def rows(url: str, sql: str) -> list[tuple]:
    """The rows `sql` selects, read through a connection of our own."""
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            return [tuple(row) for row in conn.execute(text(sql))]
    finally:
        engine.dispose()


def tables(url: str) -> list[str]:
    engine = create_engine(url)
    try:
        return sorted(inspect(engine).get_table_names())
    finally:
        engine.dispose()


def record(db: Database, seed: int, returns: list[float], steps: int | None = None, error: str | None = None) -> int:
    """A run of `seed` with one evaluation per return, at steps 100, 200, ..., finished (failed, if given an error)."""
    [run_id] = db.start_runs([NewRun("iac", "coin2", seed, f'{{"seed": {seed}}}', 100 * len(returns))])
    for i, value in enumerate(returns, 1):
        db.add_evaluations(100 * i, 0.0, [EvaluationRow(run_id, EvalResult(1, value, 0.0, [value]), {"loss": value})])
    db.finish_run(run_id, "finished" if error is None else "failed", steps or 100 * len(returns), 1.0, error)
    return run_id


def test_two_planners_racing_for_the_same_runs_start_each_once(store_url: str) -> None:
    """The check and the write of `start_runs(exclusive=True)` hold the write lock together: SQLite's file lock, a
    server's row lock. Two connections that planned the same run at the same moment start it once between them."""
    databases = [Database(store_url), Database(store_url)]
    for round_ in range(4):
        go, outcomes = threading.Barrier(2), []

        def claim(db: Database, go: threading.Barrier = go, outcomes: list = outcomes,
                  config: str = f'{{"round": {round_}}}') -> None:
            go.wait()
            try:
                outcomes.append(db.start_runs([NewRun("iac", "coin2", 1, config, 1000)], exclusive=True))
            except RunsTaken:
                outcomes.append("taken")

        threads = [threading.Thread(target=claim, args=(db,)) for db in databases]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(60)
        assert sorted(map(str, outcomes))[1] == "taken" and len(outcomes) == 2, outcomes
    assert rows(store_url, "select config, count(*) from runs group by config order by config") == [
        (f'{{"round": {r}}}', 1) for r in range(4)]


@pytest.mark.slow
def test_a_plan_started_twice_at_once_trains_each_run_once_on_a_server(postgres_url: str, tmp_path: Path) -> None:
    """The SQLite twin: tests/test_sweep_integrity.py, test_the_same_plan_started_twice_at_once_trains_each_run_once."""
    command = [sys.executable, "-c", CLI, "sweep", "lambda", "--values", "0,1", "--seeds", "1", "--steps", "1100",
               "--eval-every", "550", "--workers", "1", "--db", postgres_url]
    processes = [launcher.popen(command, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
                 for _ in range(2)]
    outputs = [p.communicate(timeout=240)[0] for p in processes]
    for process, output in zip(processes, outputs, strict=True):
        assert process.returncode == 0 or "being trained by another process" in " ".join(output.split()), output
    assert rows(postgres_url, "select count(*), count(distinct config) from runs") == [(2, 2)]
    assert rows(postgres_url, "select distinct status from runs") == [("finished",)]
    assert rows(postgres_url, "select count(*), count(distinct (run_id, step)) from evaluations") == [(4, 4)]


@pytest.mark.slow
def test_a_run_killed_on_a_server_resumes_to_the_straight_runs_evaluations(postgres_url: str, tmp_path: Path,
                                                                            experiments) -> None:  # type: ignore[no-untyped-def]
    """SIGKILL after the second evaluation, then `ppdac resume`: every evaluation once, each the straight run's.
    The run reads the tests' experiments.toml (4 evaluation episodes) from $PPDAC_EXPERIMENTS, as `experiments` does.
    The SQLite twin: tests/test_reliability.py, test_sigkill_at_seeded_random_moments_then_resume_matches_a_straight_run."""
    args = ["--algo", "iac", "--env", "coin2", "--steps", "3000", "--eval-every", "500", "--seed", "3"]
    process = launcher.popen([sys.executable, "-c", CLI, "run", *args, "--db", postgres_url], cwd=tmp_path,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and process.poll() is None:
        if "evaluations" in tables(postgres_url) and rows(postgres_url, "select count(*) from evaluations")[0][0] >= 2:
            break
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait(30)
    resumed = launcher.run([sys.executable, "-c", CLI, "resume", "1", "--db", postgres_url], cwd=tmp_path,
                             capture_output=True, text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    alone = Database(f"sqlite:///{tmp_path / 'straight.db'}")
    run_id = train(experiments.resolve("iac", "coin2", {"steps": 3000, "eval_every": 500, "seed": 3}), alone).run_id
    expected = [(e.step, e.mean_return, e.agent_returns) for e in alone.run(run_id).evaluations]
    got = Database(postgres_url).run(1).evaluations
    assert [(e.step, e.mean_return, e.agent_returns) for e in got] == expected and len(expected) == 6


def test_an_older_schema_gains_the_columns_it_lacks_and_keeps_its_rows(store_url: str) -> None:
    run_id = record(Database(store_url), 1, [1.0, 2.0])
    engine = create_engine(store_url)
    with engine.begin() as conn:
        conn.execute(text("ALTER TABLE runs DROP COLUMN policy"))
        conn.execute(text("ALTER TABLE runs DROP COLUMN error"))
    engine.dispose()
    db = Database(store_url)
    assert rows(store_url, "select policy from runs") == [(None,)]
    assert rows(store_url, "select error from runs") == [(None,)]
    assert [(e.step, e.mean_return) for e in db.run(run_id).evaluations] == [(100, 1.0), (200, 2.0)]


def test_missing_empty_and_foreign_databases_are_refused_and_left_as_they_were(store_url: str, tmp_path: Path) -> None:
    server = "postgresql" in store_url
    name = make_url(store_url).database
    missing = store_url.replace(name, f"{name}_missing") if server else f"sqlite:///{tmp_path / 'missing.db'}"
    refused(invoke("runs", "--db", missing), "has no database" if server else "no database at")
    if server:  # a command that creates databases makes a new SQLite file, but never a server's database
        refused(invoke("run", "--algo", "iac", "--env", "coin2", "--steps", "500", "--db", missing), "has no database")
    assert not (tmp_path / "missing.db").exists()
    if not server:
        Path(store_url.removeprefix("sqlite:///")).parent.mkdir(parents=True)
        Path(store_url.removeprefix("sqlite:///")).touch()
    refused(invoke("runs", "--db", store_url), "is empty, not a ppdac database")
    assert tables(store_url) == []
    engine = create_engine(store_url)
    with engine.begin() as conn:
        conn.execute(text("CREATE TABLE meta (key TEXT, value TEXT)"))
        conn.execute(text("INSERT INTO meta VALUES ('theirs', 'kept')"))
    engine.dispose()
    refused(invoke("run", "--algo", "iac", "--env", "coin2", "--steps", "500", "--db", store_url),
            "is not a ppdac database")
    assert tables(store_url) == ["meta"] and rows(store_url, "select * from meta") == [("theirs", "kept")]


def test_delete_removes_a_run_with_its_evaluations_and_nothing_else(store_url: str) -> None:
    """The cascade: SQLite deletes a run's rows only with foreign keys switched on per connection; a server always."""
    db = Database(store_url)
    first, second = record(db, 1, [1.0, 2.0]), record(db, 2, [3.0])
    assert invoke("delete", str(first), "--yes", "--db", store_url).exit_code == 0
    assert rows(store_url, "select id from runs") == [(second,)]
    assert rows(store_url, "select run_id, step from evaluations") == [(second, 100)]


def test_thinning_keeps_the_multiples_and_the_last_evaluations(store_url: str) -> None:
    """The step's modulo is SQL on both stores; a run still running is refused with nothing removed
    (the command's own checks are in tests/test_thin.py)."""
    db = Database(store_url)
    finished = record(db, 1, [float(i) for i in range(25)])
    [running] = db.start_runs([NewRun("iac", "coin2", 2, '{"seed": 2}', 1000)])
    with pytest.raises(DatabaseError, match=f"run {running} has not finished"):
        db.thin([finished, running], 500, 20)
    assert len(rows(store_url, f"select step from evaluations where run_id = {finished}")) == 25
    assert db.thin([finished], 500, 20) == (4, 25)
    kept = rows(store_url, f"select step from evaluations where run_id = {finished} order by step")
    assert [step for (step,) in kept] == [500, *range(600, 2501, 100)]


def test_where_the_two_stores_differ_and_where_they_agree(store_url: str) -> None:
    """They differ in ids, where SQLite gives a deleted newest run's id to the next run and a server's sequence
    never gives an id twice, and in the sign of zero, which SQLite drops (it stores a whole REAL as an integer).
    They agree on everything else a run records: floats to the bit (subnormals, the largest double), seeds and
    steps to 2**63 − 1, any unicode, and a NUL in an error message (kept as the text \\x00, since a server's text
    holds no NUL)."""
    server = "postgresql" in store_url
    db = Database(store_url)
    values = [0.1 + 0.2, 5e-324, 1.7976931348623157e308, -0.0, -1e-310]
    run_id = record(db, 2**63 - 1, values, steps=2**63 - 1, error="ζ = 0.4 — ✓ 日本\x00end")
    run = db.run(run_id)
    assert [e.mean_return for e in run.evaluations] == values
    assert math.copysign(1.0, run.evaluations[3].mean_return) == (-1.0 if server else 1.0)
    assert [e.agent_returns for e in run.evaluations] == [[v] for v in values]
    assert (run.seed, run.steps_done, run.error) == (2**63 - 1, 2**63 - 1, "ζ = 0.4 — ✓ 日本\\x00end")
    newest = record(db, 3, [1.0])
    db.delete_runs([newest])
    again = record(db, 4, [1.0])
    assert again == (newest + 1 if server else newest)


def test_a_server_databases_files_go_where_ppdac_files_says(
    postgres_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A server database has no folder of its own: its checkpoints and policies go under results/ of the working
    folder, or under $PPDAC_FILES, the folder a cluster's nodes share."""
    assert Database(postgres_url).checkpoint_dir == Path("results/checkpoints")
    monkeypatch.setenv("PPDAC_FILES", str(tmp_path / "shared"))
    db = Database(postgres_url)
    assert (db.checkpoint_dir, db.policy_dir) == (tmp_path / "shared" / "checkpoints", tmp_path / "shared" / "policies")
