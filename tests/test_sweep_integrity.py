"""Sweeps that are identified by their whole configuration, never hang, and leave no orphans or extra seeds."""

import dataclasses
import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from sqlalchemy import update

from ppdac_cli.main import app
from ppdac_core.config import Experiments, RunConfig
from ppdac_core.records.storage import HOST, SCHEMA_VERSION, Database, Meta, NewRun, Run, RunsTaken, Sweep, process_alive
from ppdac_core.running.signals import StopRequest, stop_when_orphaned
from ppdac_core.running.group import Interrupted, train_group
from ppdac_core.running.sweep import Job, check_cluster_address, pack, resumable, run_job
from tests import launcher
from tests.conftest import REPO, runner, writes_held



def sweep_args(db_url: str, *extra: str) -> list[str]:
    return ["sweep", "lambda", "--values", "0,1", "--seeds", "1", "--steps", "1200", "--eval-every", "600",
            "--workers", "1", "--db", db_url, *extra]


def flat(text: str) -> str:
    return " ".join(text.split())


def test_a_sweep_with_another_configuration_reuses_no_run(db_url: str, tmp_path: Path) -> None:
    base = small_evaluations(tmp_path)
    assert runner.invoke(app, sweep_args(db_url, "--config", str(base))).exit_code == 0
    changed = tmp_path / "changed.toml"
    changed.write_text(base.read_text().replace("train = { lr = 1e-4 }", "train = { lr = 3e-3 }", 1))
    again = runner.invoke(app, sweep_args(db_url, "--config", str(changed)))
    assert again.exit_code == 0, again.output
    assert "sweep 2:" in again.output and "0/2 runs already finished" in flat(again.output)
    with sqlite3.connect(db_url.removeprefix("sqlite:///")) as raw:
        assert raw.execute("select count(*) from runs where status = 'finished'").fetchone() == (4,)
    same = runner.invoke(app, sweep_args(db_url, "--config", str(changed)))
    assert "sweep 2:" in same.output and "2/2 runs already finished" in flat(same.output)


def test_many_small_sweeps_in_a_row_never_hang(db_url: str, tmp_path: Path) -> None:
    config = small_evaluations(tmp_path)
    for seeds in range(1, 4):  # a worker forked from the polling parent used to deadlock about 1 in 9
        args = ["sweep", "rho", "--values", "0,1", "--seeds", str(seeds), "--steps", "1000", "--eval-every", "1000",
                "--workers", "2", "--db", db_url, "--config", str(config)]
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output


def sweep_command(db_url: str, config: Path) -> list[str]:
    """A two-run sweep long enough to be stopped mid-way, evaluating every 1,000 steps."""
    return ["sweep", "lambda", "--values", "0,1", "--seeds", "1", "--steps", "4000", "--eval-every", "1000",
            "--workers", "1", "--db", db_url, "--config", str(config)]


def start_sweep(db_url: str, cwd: Path, config: Path) -> launcher.Launched:
    code = "from ppdac_cli.main import main; main()"
    return launcher.popen([sys.executable, "-c", code, *sweep_command(db_url, config)], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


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
        time.sleep(0.01)  # a sweep here trains its 3,000 steps after the first evaluation in ~0.2 s
    raise AssertionError(f"timed out waiting for {what}")


def small_evaluations(tmp_path: Path) -> Path:
    config = tmp_path / "experiments.toml"
    config.write_text((REPO / "experiments.toml").read_text().replace("eval_episodes = 100", "eval_episodes = 4", 1))
    return config


@pytest.mark.slow
def test_killing_the_sweep_closes_its_workers_runs_and_a_rerun_resumes_them(db_url: str, tmp_path: Path) -> None:
    path = db_url.removeprefix("sqlite:///")
    config = small_evaluations(tmp_path)
    process = start_sweep(db_url, tmp_path, config)
    wait_until(lambda: query(path, "select count(*) from evaluations") >= [(2,)], 120, "first evaluations")
    with writes_held(path):
        process.kill()
        process.wait(timeout=30)
    wait_until(lambda: query(path, "select count(*) from runs where status = 'running'") == [(0,)], 60,
               "the orphaned worker to close its runs")
    rows = query(path, "select status, pid, checkpoint is not null from runs")
    assert [(status, ckpt) for status, _, ckpt in rows] == [("interrupted", 1), ("interrupted", 1)]
    wait_until(lambda: not any(process_alive(pid) for _, pid, _ in rows), 30, "the worker to exit")
    rerun = runner.invoke(app, sweep_command(db_url, config))
    assert rerun.exit_code == 0, rerun.output
    assert "0/2 runs already finished, 2 to resume, 0 to start" in flat(rerun.output)
    assert query(path, "select id, status, steps_done from runs") == [(1, "finished", 4000), (2, "finished", 4000)]
    steps = query(path, "select run_id, count(*), count(distinct step) from evaluations group by run_id")
    assert steps == [(1, 4, 4), (2, 4, 4)]  # one evaluation per 1,000 steps, none twice


@pytest.mark.parametrize("whom", ["command", "group"])
@pytest.mark.slow
def test_sigterm_stops_the_sweep_cleanly_with_checkpoints(whom: str, db_url: str, tmp_path: Path) -> None:
    """SIGTERM to the command, or to its whole process group as a closed terminal sends it (the workers' fork
    server included, whose death once made the pool give its workers up for dead: the command returned while they
    were still closing their runs, and its last table said they were running)."""
    path = db_url.removeprefix("sqlite:///")
    process = start_sweep(db_url, tmp_path, small_evaluations(tmp_path))
    wait_until(lambda: query(path, "select count(*) from evaluations") >= [(2,)], 120, "first evaluations")
    with writes_held(path):
        if whom == "group":
            os.killpg(process.pid, signal.SIGTERM)
        else:
            process.send_signal(signal.SIGTERM)
    output = process.communicate(timeout=60)[0]
    assert process.returncode == 143, output
    assert "run the same command again to resume" in flat(output)
    assert query(path, "select status, checkpoint is not null from runs") == [("interrupted", 1)] * 2
    last_table = flat(output).rsplit("local", 1)[-1]
    assert "interrupted" in last_table and "running" not in last_table, output
    resumed = runner.invoke(app, ["resume", "2", "--db", db_url])  # a sweep run resumes like any run, with its group
    assert resumed.exit_code == 0, resumed.output
    assert query(path, "select status, steps_done from runs") == [("finished", 4000)] * 2


@pytest.mark.slow
def test_a_ray_sweep_stops_cleanly_on_sigterm_and_its_rerun_resumes(db_url: str, tmp_path: Path) -> None:
    """On a local Ray instance of one CPU, two unstacked runs are two tasks, one running and one queued. The driver
    cancels both: the queued one never starts, and the running one takes the cancel as a stop at the next safe
    point: it checkpoints and closes its run. The driver once ignored the stop and trained every run to its
    end, and later aborted with a core dump when the task took over 3 s to stop. Its Ray instance stops with it,
    and the runs resume on either backend (here the local one, which starts in a second rather than Ray's
    several)."""
    pytest.importorskip("ray")
    path = db_url.removeprefix("sqlite:///")
    args = ["sweep", "rho", "--values", "0,1", "--seeds", "1", "--steps", "4000", "--eval-every", "1000",
            "--workers", "1", "--no-stack", "--db", db_url, "--config", str(small_evaluations(tmp_path))]
    process = launcher.popen([sys.executable, "-c", "from ppdac_cli.main import main; main()", *args, "--backend", "ray"],
                             cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             start_new_session=True)
    wait_until(lambda: query(path, "select count(*) from evaluations") >= [(2,)], 120, "first evaluations")
    with writes_held(path, for_s=4.0):  # the task reaches its safe point 4 s after the signal, as mid-evaluation
        process.send_signal(signal.SIGTERM)
    output = process.communicate(timeout=30)[0]
    assert process.returncode == 143, output  # Ray's failure handler once aborted the driver 3 s after a SIGTERM
    assert "SIGTERM received" not in output, output
    assert "run the same command again to resume" in flat(output)
    [(status, steps, checkpointed)] = query(path, "select status, steps_done, checkpoint is not null from runs")
    assert status == "interrupted" and checkpointed and steps < 4000
    wait_until(lambda: not session_alive(process.pid), 30, "the driver's Ray instance to stop")
    rerun = runner.invoke(app, args)
    assert rerun.exit_code == 0, rerun.output
    assert "0/2 runs already finished, 1 to resume, 1 to start" in flat(rerun.output), "the queued run never started"
    steps = query(path, "select run_id, count(*), count(distinct step) from evaluations group by run_id")
    assert steps == [(1, 4, 4), (2, 4, 4)]


def session_alive(session: int) -> bool:
    """Whether any process of the session `session` (its leader's pid) is left."""
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and os.getsid(int(entry.name)) == session:
                return True
        except OSError:  # gone meanwhile
            pass
    return False


def test_a_cluster_address_where_nothing_answers_is_refused_at_once(db_url: str) -> None:
    """Ray retries an unreachable head for many minutes; an address for the local backend would be ignored."""
    base = ["sweep", "rho", "--values", "0", "--steps", "1000", "--db", db_url]
    closed = runner.invoke(app, [*base, "--backend", "ray", "--address", "127.0.0.1:1"])
    assert closed.exit_code == 2 and "--address '127.0.0.1:1': no Ray head answers there" in flat(closed.output)
    for bad in ("127.0.0.1", "host:0", "host:65536", ":6379", "a b"):
        result = runner.invoke(app, [*base, "--backend", "ray", "--address", bad])
        assert result.exit_code == 2 and f"--address {bad!r}; allowed: the host:port" in flat(result.output), bad
    ignored = runner.invoke(app, [*base, "--address", "127.0.0.1:6379"])
    assert ignored.exit_code == 2 and "is for --backend ray" in flat(ignored.output)
    assert not Path(db_url.removeprefix("sqlite:///")).exists()
    check_cluster_address("auto")  # Ray's own: the cluster on this machine or RAY_ADDRESS's, which Ray looks up


def test_an_exclusive_start_writes_all_or_nothing_and_yields_to_live_and_finished_runs(db_url: str) -> None:
    db = Database(db_url)
    a, b = (NewRun("iac", "coin2", 1, json.dumps({"run": name}), 100) for name in "ab")
    [first] = db.start_runs([a])  # running, in this live process
    with pytest.raises(RunsTaken) as taken:
        db.start_runs([a, b], exclusive=True)
    assert taken.value.configs == {a.config} and f"runs {first} " in str(taken.value)
    assert [r.id for r in db.runs(evaluations=False)] == [first]  # b was not written either
    db.finish_run(first, "interrupted", 50, 1.0)
    [second, _] = db.start_runs([a, b], exclusive=True)  # an interrupted attempt takes nothing
    with db.session() as session:
        session.execute(update(Run).where(Run.id == second).values(pid=2**22 + 12345))  # its process is gone
        session.commit()
    [third] = db.start_runs([a], exclusive=True)
    db.finish_run(third, "finished", 100, 1.0)
    with pytest.raises(RunsTaken):
        db.start_runs([a], exclusive=True)
    assert len(db.start_runs([a])) == 1  # not exclusive: `ppdac run` may repeat a run on purpose
    sweep = db.sweep_id(Sweep(param="lambda", key="lam", algo="iac", env="coin2", values=[0.0], seeds=[1], steps=100))
    [in_sweep] = db.start_runs([dataclasses.replace(a, sweep_id=sweep)], exclusive=True)  # a sweep's runs are its own
    with pytest.raises(RunsTaken) as taken:
        db.start_runs([dataclasses.replace(a, sweep_id=sweep)], exclusive=True)
    assert f"runs {in_sweep} " in str(taken.value)


def test_resuming_runs_that_a_live_process_trains_is_refused_and_changes_nothing(db_url: str) -> None:
    db = Database(db_url)
    [run_id] = db.start_runs([NewRun("iac", "coin2", 1, "{}", 100)])
    with pytest.raises(RunsTaken):
        db.reopen([run_id], 40)
    assert db.run(run_id).pid == os.getpid() and db.run(run_id).steps_done == 0
    db.finish_run(run_id, "interrupted", 50, 1.0)
    db.reopen([run_id], 40)
    assert db.run(run_id).status == "running"


def test_a_job_trains_around_a_run_another_process_started_after_planning(experiments: Experiments, db_url: str) -> None:
    configs = [experiments.resolve("iac", "coin2", {"seed": s, "steps": 600, "eval_every": 300}) for s in (1, 2)]
    [job] = pack([(0.0, c) for c in configs], workers=1)
    db = Database(db_url)
    [other] = db.start_runs([NewRun("iac", "coin2", 2, configs[1].to_json(), 600)])
    assert run_job(job, db_url, None) == ["finished", "taken"]
    rows = [(r.id, r.seed, r.status) for r in db.runs(evaluations=False)]
    assert rows == [(other, 2, "running"), (other + 1, 1, "finished")]


@pytest.mark.parametrize("command, runs", [
    (["reproduce", "fig3a", "--steps", "1100", "--seeds", "2", "--settings", "paper", "--algos", "iac,seac", "--out",
      "plots"], 4),
    (["sweep", "lambda", "--values", "0,0.5,1", "--seeds", "2", "--steps", "1100", "--eval-every", "550"], 6),
])
@pytest.mark.slow
def test_the_same_plan_started_twice_at_once_trains_each_run_once(command: list[str], runs: int, tmp_path: Path) -> None:
    db_url = f"sqlite:///{tmp_path}/r.db"
    config = small_evaluations(tmp_path)
    code = "from ppdac_cli.main import main; main()"
    processes = [
        launcher.popen([sys.executable, "-c", code, *command, "--workers", "2", "--db", db_url, "--config", str(config)],
                         cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for _ in range(2)
    ]
    outputs = [p.communicate(timeout=240)[0] for p in processes]
    for process, output in zip(processes, outputs, strict=True):
        assert process.returncode == 0 or "being trained by another process" in flat(output), output
    path = db_url.removeprefix("sqlite:///")
    assert query(path, "select count(*), count(distinct config) from runs") == [(runs, runs)]
    assert query(path, "select distinct status from runs") == [("finished",)]
    assert query(path, "select count(*) from sweeps") == [(int(command[0] == "sweep"),)]


@pytest.mark.slow
def test_processes_that_open_one_new_database_at_once_all_get_it(tmp_path: Path) -> None:
    """Six processes, twice: each says it is ready, waits for one signal, then all open the same new file at once."""
    code = ("import sys, time; from pathlib import Path; from ppdac_core.records.storage import Database\n"
            "for attempt in range(2):\n"
            "    url, go = f'sqlite:///{sys.argv[1]}/new{attempt}.db', Path(f'{sys.argv[1]}/go{attempt}')\n"
            "    Path(f'{go}.{sys.argv[2]}').touch()\n"
            "    while not go.exists(): time.sleep(0.001)\n"
            "    Database(url)")
    processes = [launcher.popen([sys.executable, "-c", code, str(tmp_path), str(i)], stderr=subprocess.PIPE)
                 for i in range(6)]
    for attempt in range(2):
        go = tmp_path / f"go{attempt}"
        wait_until(lambda go=go: all(Path(f"{go}.{i}").exists() for i in range(6)), 60, "six processes ready to open")
        go.touch()
    errors = [p.communicate(timeout=60)[1] for p in processes]
    assert [p.returncode for p in processes] == [0] * 6, errors
    for attempt in range(2):
        version = query(f"{tmp_path}/new{attempt}.db", "select value from meta where key = 'schema_version'")
        assert version == [(str(SCHEMA_VERSION),)]


def descendants(pid: int) -> list[int]:
    """The processes below `pid` (its children, theirs, and so on), from /proc."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit():
                parents[int(entry.name)] = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
    found, frontier = [], [pid]
    while frontier:
        below = [child for child, parent in parents.items() if parent in frontier]
        found += below
        frontier = below
    return found


@pytest.mark.slow
def test_workers_of_a_sweep_killed_while_they_start_exit_too(db_url: str, tmp_path: Path) -> None:
    """The parent's id once came from the worker, which a parent dead before the worker's start read as init's.

    Workers fork from multiprocessing's server, so they are the command's grandchildren: the resource tracker,
    the server and the worker make three processes below it.
    """
    process = start_sweep(db_url, tmp_path, small_evaluations(tmp_path))
    workers: list[int] = []

    def spawned() -> bool:
        workers[:] = descendants(process.pid)
        return len(workers) >= 3

    try:
        wait_until(spawned, 60, "a worker to be forked")
        process.kill()
        process.wait(timeout=30)
        wait_until(lambda: not any(process_alive(pid) for pid in workers), 60, "the orphaned workers to exit")
    finally:
        for pid in workers:
            if process_alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_the_orphan_watcher_fires_as_the_parent_exits_not_at_its_next_look() -> None:
    """A worker looking every 0.5 s trained a short sweep to its end before it saw its command gone; the watch
    now wakes at the exit itself (a zombie parent counts as gone), long before a 60 s look would come."""
    parent = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        fired = threading.Event()
        request = StopRequest()
        stop_when_orphaned(request, then=fired.set, parent=parent.pid, every_s=60)
        assert not fired.wait(0.3)
        parent.kill()
        assert fired.wait(5) and request.signal == signal.SIGTERM
    finally:
        parent.kill()
        parent.wait()


def test_the_orphan_watcher_fires_for_a_parent_gone_before_it_started() -> None:
    fired = threading.Event()
    request = StopRequest()
    stop_when_orphaned(request, then=fired.set, parent=2**22 + 1, every_s=0.05)  # not this process's parent
    assert fired.wait(5) and request()


def test_a_retried_job_resumes_the_attempt_a_lost_node_left_instead_of_starting_a_second_copy(
    experiments: Experiments, db_url: str
) -> None:
    """Ray retries a task whose node died; the retry used to leave the first try's runs `running` (their process
    gone) and train new runs of the same seeds from step 0. Here the first try stops after its first checkpoint and
    its runs are left as a lost node leaves them: running, in a process that no longer exists."""
    configs = [experiments.resolve("iac", "coin2", {"seed": s, "steps": 3000, "eval_every": 500}) for s in (1, 2)]
    [job] = pack([(0.0, c) for c in configs], workers=1)
    db = Database(db_url)
    updates = iter(range(1000))
    with pytest.raises(Interrupted):
        train_group(configs, db, checkpoints=True, stop=lambda: next(updates) >= 8)
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    with db.session() as session:
        session.execute(update(Run).values(status="running", pid=gone.pid))
        session.commit()
    first = [(r.id, r.steps_done) for r in db.runs(evaluations=False)]
    assert all(steps > 0 for _, steps in first)
    assert run_job(job, db_url, None) == ["finished", "finished"]
    runs = db.runs()
    assert [(r.id, r.status) for r in runs] == [(i, "finished") for i, _ in first]
    assert [[e.step for e in r.evaluations] for r in runs] == [[500, 1000, 1500, 2000, 2500, 3000]] * 2


def stopped_pair(experiments: Experiments, db_url: str) -> tuple[list[RunConfig], Database, Path]:
    """Two IAC runs stopped as one group after 8 updates, and their checkpoint."""
    configs = [experiments.resolve("iac", "coin2", {"seed": s, "steps": 1000, "eval_every": 500}) for s in (1, 2)]
    db = Database(db_url)
    updates = iter(range(1000))
    with pytest.raises(Interrupted):
        train_group(configs, db, checkpoints=True, stop=lambda: next(updates) >= 8)
    [checkpoint] = {db.checkpoint_of(r.id) for r in db.runs(evaluations=False)}
    return configs, db, checkpoint


def started_anew(job: Job, db: Database, db_url: str) -> list[Run]:
    """The stopped pair's old runs once the job has trained the pair again as new runs 3 and 4."""
    assert run_job(job, db_url, None) == ["finished", "finished"]
    runs = db.runs(evaluations=False)
    assert [(r.id, r.status) for r in runs] == [(1, "interrupted"), (2, "interrupted"), (3, "finished"), (4, "finished")]
    return list(runs[:2])


def test_a_group_whose_checkpoint_cannot_be_used_starts_anew_and_its_old_runs_say_why(
    experiments: Experiments, db_url: str
) -> None:
    configs, db, old = stopped_pair(experiments, db_url)
    old.write_bytes(b"not a checkpoint")
    [job], _, _, _ = resumable(db, {c.to_json() for c in configs}, None)
    assert job.resume == (1, 2)
    for run in started_anew(job, db, db_url):
        assert run.error.startswith(f"not resumed: checkpoint {old} cannot be read")
        assert run.error.endswith("; its runs were started again as new runs")


def test_a_group_whose_checkpoint_is_on_another_nodes_disk_starts_anew_and_its_old_runs_say_where_it_looked(
    experiments: Experiments, db_url: str
) -> None:
    configs, db, old = stopped_pair(experiments, db_url)
    old.unlink()  # as if written to a folder only the lost node could see
    [job] = pack([(0.0, c) for c in configs], workers=1)
    for run in started_anew(job, db, db_url):
        assert run.error == (f"not resumed: its checkpoint is not in {db.checkpoint_dir.resolve()} on {HOST}, where its "
                             "runs were started again as new runs (a cluster's nodes must share that folder: PPDAC_FILES)")


def test_a_killed_drivers_tasks_on_other_hosts_are_closed_by_the_next_driver_on_its_host(db_url: str) -> None:
    """Ray stops a driver's tasks with it, wherever they run; their runs' processes are on other hosts, which no one
    here can see die, and their heartbeats are fresh. The next plan on the driver's host sees the driver gone and
    closes exactly those tasks' runs, so the same command again resumes them at once."""
    db = Database(db_url)
    driver = subprocess.Popen([sys.executable, "-c", "pass"])
    driver.wait()
    db.start_runs([NewRun("iac", "coin2", seed, f'{{"seed": {seed}}}', 1000) for seed in (1, 2, 3)])
    with db.session() as session:  # runs 1 and 2 train on another host, in the processes of two of the driver's tasks
        for run_id, pid in ((1, 11), (2, 12)):
            session.execute(update(Run).where(Run.id == run_id).values(host="elsewhere", pid=pid))
        session.commit()
    for token, pid in (("a", 11), ("b", 12)):
        with db.session() as session:
            session.merge(Meta(key=f"task:{token}", value=json.dumps(
                {"pid": pid, "host": "elsewhere", "driver": f"{driver.pid}:{HOST}", "since": "2026-01-01T00:00:00"})))
            session.commit()
    live = subprocess.Popen(["sleep", "30"])
    try:
        db.mark_task("c", f"{live.pid}:{HOST}")  # run 3's task, whose driver lives: left alone
        resumable(db, set(), None)  # what every plan does first
        assert db.release_orphaned_tasks() == []
        runs = db.runs(evaluations=False)
        assert [r.status for r in runs] == ["interrupted", "interrupted", "running"]
        assert runs[0].error == f"its driver (process {driver.pid} on {HOST}) stopped, and Ray stopped its task with it"
    finally:
        live.kill()
        live.wait()
    assert db.release_orphaned_tasks() == [3]  # once its driver is gone too
