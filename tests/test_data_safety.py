"""No command destroys data: outputs never land on a database's files, whatever links point where.

Every case runs the real CLI on a real database with a finished run and its
policy, and checks that each of its files is byte-identical afterwards.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from datetime import timedelta
from pathlib import Path

import pytest
import torch

from ppdac_core.config import Experiments
from ppdac_core.records import storage
from ppdac_core.records.storage import Database, NewRun, Run, is_stale, process_started, utcnow
from ppdac_core.running.group import Interrupted, train_group
from ppdac_core.running.trainer import Trainer
from tests import launcher
from tests.conftest import REPO, frozen, invoke, refused, url

RUN = ["run", "--algo", "iac", "--env", "coin2", "--steps", "200", "--eval-every", "100"]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder holding db.gif, a database (named like an animation) with one finished run and its policy."""
    folder = tmp_path_factory.mktemp("recorded")
    result = invoke(*RUN, "--db", url(folder / "db.gif"))
    assert result.exit_code == 0, result.output
    with sqlite3.connect(folder / "db.gif") as raw:
        raw.execute("pragma wal_checkpoint(truncate)")
    return folder


@pytest.fixture
def folder(recorded: Path, tmp_path: Path) -> Path:
    target = tmp_path / "work"
    shutil.copytree(recorded, target, ignore=shutil.ignore_patterns("*-wal", "*-shm"))
    return target


def digests(folder: Path) -> dict[str, str]:
    """Every file's digest, but SQLite's shared-memory index and an empty log, which a reader of a WAL database
    makes while it has the file open and which hold no data."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and not p.is_symlink()
            and not p.name.endswith("-shm") and not (p.name.endswith("-wal") and p.stat().st_size == 0)}


def policy(folder: Path) -> Path:
    return next((folder / "policies").iterdir())


Link = Callable[[Path, Path], None]
LINKS: dict[str, Link] = {"same name": lambda target, link: None, "symlink": lambda target, link: link.symlink_to(target),
                          "hard link": lambda target, link: os.link(target, link)}


@pytest.mark.parametrize("link", LINKS)
@pytest.mark.parametrize("target", ["database", "policy"])
def test_render_never_writes_over_the_database_or_its_files(link: str, target: str, folder: Path) -> None:
    victim = folder / "db.gif" if target == "database" else policy(folder)
    out = victim if link == "same name" else folder / "out.gif"
    LINKS[link](victim, out)
    before = digests(folder)
    refused(invoke("render", "1", "--out", str(out), "--force", "--db", url(folder / "db.gif")), victim.name)
    assert digests(folder) == before


@pytest.mark.parametrize("link", LINKS)
def test_export_never_writes_over_the_database(link: str, folder: Path) -> None:
    victim = folder / "db.gif"
    out = victim if link == "same name" else folder / "hard.csv"
    LINKS[link](victim, out)
    before = digests(folder)
    refused(invoke("export", "--out", str(out), "--force", "--db", url(victim)), "db.gif")
    assert digests(folder) == before


def test_a_dangling_link_to_the_wal_is_refused(folder: Path) -> None:
    """SQLite would take a file written at db.gif-wal for the database's log: the link's target is checked by name."""
    out = folder / "wal.csv"
    out.symlink_to(folder / "db.gif-wal")
    refused(invoke("export", "--out", str(out), "--force", "--db", url(folder / "db.gif")), "db.gif-wal")
    assert not (folder / "db.gif-wal").exists()


def test_plot_never_writes_through_a_hard_link_to_the_database(folder: Path) -> None:
    plots = folder / "plots"
    plots.mkdir()
    os.link(folder / "db.gif", plots / "coin2.png")
    before = digests(folder)
    refused(invoke("plot", "--out", str(plots), "--db", url(folder / "db.gif")), "coin2.png", "db.gif")
    assert digests(folder) == before


def no_wait(seconds: float) -> None:
    raise AssertionError(f"waited {seconds} s for another process to finish creating a database that is not ppdac's")


FOREIGN = {
    "its own runs table": ["create table runs (id integer primary key, name text)"],
    "its own meta table": ["create table meta (key text primary key, value text)", "insert into meta values ('owner', 'app')"],
    "a meta table of other columns": ["create table meta (id integer primary key, note text)", "create table runs (x)"],
    "ppdac's tables but no version": ["create table meta (key varchar(64) primary key, value varchar(256))",
                                      "create table sweeps (id integer primary key)"],
}


@pytest.mark.parametrize("schema", FOREIGN)
@pytest.mark.parametrize("command", [RUN, ["runs"], ["plot"], ["sweeps"]], ids=lambda c: c[0])
def test_a_database_that_is_not_ppdacs_is_refused_byte_identical(
    schema: str, command: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Decided from a read-only look, at once: no table added, no column, no switch to WAL, no wait for a creator."""
    monkeypatch.setattr(storage.time, "sleep", no_wait)
    path = tmp_path / "theirs.db"
    with sqlite3.connect(path) as raw:
        for statement in FOREIGN[schema]:
            raw.execute(statement)
    raw.close()
    before = path.read_bytes()
    refused(invoke(*command, "--db", url(path)), "not a ppdac database")
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["theirs.db"]


@pytest.mark.parametrize("command", [["runs"], ["plot"], ["show", "1"], ["export"], ["sweeps"]], ids=lambda c: c[0])
def test_an_empty_file_stays_empty_under_a_read_command(command: list[str], tmp_path: Path) -> None:
    path = tmp_path / "empty.db"
    path.touch()
    refused(invoke(*command, "--db", url(path)), "is empty, not a ppdac database")
    assert path.stat().st_size == 0


def test_an_empty_file_becomes_a_database_when_a_run_is_asked_to_create_it(tmp_path: Path) -> None:
    path = tmp_path / "empty.db"
    path.touch()
    assert invoke(*RUN, "--db", url(path)).exit_code == 0
    with sqlite3.connect(path) as raw:
        assert raw.execute("select count(*) from runs").fetchone() == (1,)


def test_a_damaged_schema_version_is_one_line(folder: Path) -> None:
    with sqlite3.connect(folder / "db.gif") as raw:
        raw.execute("update meta set value = 'three' where key = 'schema_version'")
    before = digests(folder)
    refused(invoke("runs", "--db", url(folder / "db.gif")), "meta table is damaged", "'three'")
    assert digests(folder) == before


def test_reading_a_current_database_writes_nothing(folder: Path) -> None:
    before = digests(folder)
    for command in (["runs"], ["show", "1"], ["export", "--out", str(folder.parent / "c.csv")]):
        assert invoke(*command, "--db", url(folder / "db.gif")).exit_code == 0
    assert digests(folder) == before


@pytest.fixture
def stopped(experiments: Experiments, tmp_path: Path) -> Path:
    """A run stopped at step 800 of 1500 (evaluations at 500), its checkpoint beside the database."""
    config = experiments.resolve("iac", "coin2", {"steps": 1500, "eval_every": 500, "eval_episodes": 2, "seed": 2})
    path = tmp_path / "stopped.db"
    updates = iter(range(1000))
    with pytest.raises(Interrupted):
        train_group([config], Database(url(path)), checkpoints=True, stop=lambda: next(updates) >= 7)
    with sqlite3.connect(path) as raw:
        raw.execute("pragma wal_checkpoint(truncate)")
    return path


@pytest.mark.parametrize(("steps", "evals", "expected"), [
    (10**12, 1, "says 1000000000000 steps; allowed: a multiple of 100 from 0 to 1500"),
    (-5, 1, "says -5 steps"),
    (850, 1, "says 850 steps"),
    (1200, 2, "recorded evaluations at [500] up to there, not at [500, 1000]"),
    (800, 0, "counts 0 evaluations at step 800, where the runs make 1"),
    (800.0, 1, "no whole step and evaluation counts"),
])
def test_a_checkpoints_counters_are_checked_against_the_database(
    steps: object, evals: int, expected: str, stopped: Path
) -> None:
    checkpoint = next((stopped.parent / "checkpoints").iterdir())
    state = torch.load(checkpoint, weights_only=True)
    state["trainer"]["steps"], state["trainer"]["evals_done"] = steps, evals
    torch.save(state, checkpoint)
    before = digests(stopped.parent)
    refused(invoke("resume", "1", "--db", url(stopped)), expected, "it is not used")
    assert digests(stopped.parent) == before


def test_an_untouched_checkpoint_still_resumes(stopped: Path) -> None:
    assert invoke("resume", "1", "--db", url(stopped)).exit_code == 0
    with sqlite3.connect(stopped) as raw:
        assert raw.execute("select step from evaluations order by step").fetchall() == [(500,), (1000,), (1500,)]


def started_run(path: Path, pid: int, heartbeat_age_s: float) -> None:
    db = Database(url(path))
    [run_id] = db.start_runs([NewRun("iac", "coin2", 1, "{}", 1000)])
    with db.session() as session:
        run = session.get_one(Run, run_id)
        run.pid, run.heartbeat_at = pid, utcnow() - timedelta(seconds=heartbeat_age_s)
        session.commit()


def test_a_live_process_with_an_old_heartbeat_is_not_stale(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A long evaluation is no death: on its own host a run is stale only when its process is gone."""
    import ppdac_core.records.storage as storage

    monkeypatch.setattr(storage, "STALE_AFTER_S", 0.5)
    started = process_started(os.getpid())
    assert started is not None
    heartbeat = started + timedelta(seconds=2.5)  # after this process started, past the (shortened) stale window
    time.sleep(max(0.0, (heartbeat - utcnow()).total_seconds() + 1))
    started_run(tmp_path / "r.db", os.getpid(), heartbeat_age_s=(utcnow() - heartbeat).total_seconds())
    db = Database(url(tmp_path / "r.db"))
    assert not is_stale(db.run(1))
    assert db.close_dead_runs() == []
    refused(invoke("resume", "1", "--db", url(tmp_path / "r.db")), "still running")
    with sqlite3.connect(tmp_path / "r.db") as raw:
        raw.execute("update runs set pid = 2147483647")  # no such process: stale at once, whatever the clock says
    assert is_stale(Database(url(tmp_path / "r.db")).run(1))


def test_a_process_that_took_a_dead_runs_id_later_is_not_that_run(tmp_path: Path) -> None:
    started_run(tmp_path / "r.db", os.getpid(), heartbeat_age_s=0)
    with sqlite3.connect(tmp_path / "r.db") as raw:  # the run's last sign of life was before this process began
        raw.execute("update runs set heartbeat_at = '2000-01-01 00:00:00', started_at = '2000-01-01 00:00:00'")
    assert is_stale(Database(url(tmp_path / "r.db")).run(1))


def test_evaluation_says_it_is_alive_at_every_step(experiments: Experiments) -> None:
    config = experiments.resolve("iac", "coin2", {"eval_episodes": 3})
    calls: list[int] = []
    Trainer([config]).evaluate(lambda: calls.append(1))
    assert len(calls) == config.env.episode_length


def test_a_finished_run_is_in_the_main_file_alone(tmp_path: Path) -> None:
    """Copying the .db without its -wal, as people do, keeps every evaluation of a closed run."""
    path = tmp_path / "r.db"
    assert invoke(*RUN, "--db", url(path)).exit_code == 0
    shutil.copy(path, tmp_path / "copy.db")
    with sqlite3.connect(tmp_path / "copy.db") as raw:
        assert raw.execute("select count(*) from evaluations").fetchone() == (2,)
        assert raw.execute("select status from runs").fetchall() == [("finished",)]


def killed_mid_run(path: Path) -> None:
    """`ppdac run` in its own process, killed with SIGKILL once it has committed two evaluations."""
    code = "from ppdac_cli.main import main; main()"
    args = ["run", "--algo", "iac", "--env", "coin2", "--steps", "10000000", "--eval-every", "100", "--db", url(path)]
    process = launcher.popen([sys.executable, "-c", code, *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.2)
            try:
                with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as raw:
                    if raw.execute("select count(*) from evaluations").fetchone()[0] >= 2:
                        break
            except sqlite3.OperationalError:
                continue
    finally:
        process.kill()
        process.wait()
    assert (path.parent / f"{path.name}-wal").stat().st_size > 0, "the evaluations should be in the log"


def test_a_lost_write_ahead_log_is_said_by_runs(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    killed_mid_run(path)
    shutil.copy(path, tmp_path / "copied.db")  # the .db alone, its log left behind
    listing = invoke("runs", "--db", url(tmp_path / "copied.db"))
    assert listing.exit_code == 0
    assert "copied.db-wal is missing" in listing.stderr and "never closed it" in listing.stderr
    assert invoke(*RUN, "--db", url(tmp_path / "copied.db")).exit_code == 0  # a writer records it ...
    later = invoke("runs", "--db", url(tmp_path / "copied.db"))
    assert "copied.db-wal is missing" in later.stderr  # ... so it stays said once the log's absence is not news


def test_a_killed_writers_intact_log_raises_no_alarm_and_keeps_its_evaluations(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    killed_mid_run(path)
    for _ in range(2):  # a reader leaves the log where it is; so the second reader finds it too
        listing = invoke("runs", "--db", url(path))
        assert listing.exit_code == 0 and "warning" not in listing.stderr, listing.stderr
    assert invoke(*RUN, "--db", url(path)).exit_code == 0
    assert "warning" not in invoke("runs", "--db", url(path)).stderr
    with sqlite3.connect(path) as raw:
        assert raw.execute("select count(*) from evaluations where run_id = 1").fetchone()[0] >= 2
        assert raw.execute("select count(*) from meta where key like 'writer:%'").fetchone() == (0,)


@pytest.fixture
def frozen_folder(folder: Path) -> Iterator[Path]:
    """The database's folder made immutable: nothing can be created in it."""
    with frozen(folder):
        yield folder


def test_reading_needs_no_write_permission(frozen_folder: Path, tmp_path: Path) -> None:
    db = url(frozen_folder / "db.gif")
    for command in (["runs"], ["show", "1"], ["sweeps"], ["export", "--out", str(tmp_path / "c.csv")],
                    ["plot", "--out", str(tmp_path / "plots")]):
        result = invoke(*command, "--db", db)
        assert result.exit_code == 0, (command, result.output)
    assert "coin2" in invoke("runs", "--db", db).stdout


FULL_DISK = """
import resource, signal, sys
from pathlib import Path
from ppdac_core.config import load_experiments
from ppdac_core.records.storage import CheckpointError, Database
import ppdac_core.running.group as group

signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG, as on a full disk
group.CHECKPOINT_EVERY_S = 0.0
config = load_experiments(Path(sys.argv[1])).resolve("iac", "coin2", {"steps": 1500, "eval_every": 500, "eval_episodes": 2})
updates = iter(range(100))

def full_after_seven_updates():
    if next(updates) == 7:
        resource.setrlimit(resource.RLIMIT_FSIZE, (150_000, resource.RLIM_INFINITY))
    return False

try:
    group.train_group([config], Database(sys.argv[2]), checkpoints=True, stop=full_after_seven_updates)
except CheckpointError as err:
    print(err)
"""


def test_a_full_disk_during_a_checkpoint_leaves_the_last_one_in_force(tmp_path: Path) -> None:
    path = tmp_path / "r.db"
    out = launcher.run([sys.executable, "-c", FULL_DISK, str(REPO / "experiments.toml"), url(path)],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert "the previous file stays in force" in out.stdout and "File too large" in out.stdout, out.stdout
    checkpoints = list((tmp_path / "checkpoints").iterdir())
    assert [p.suffix for p in checkpoints] == [".pt"], "no temporary file is left to fill the disk"
    assert torch.load(checkpoints[0], weights_only=True)["trainer"]["steps"] == 500
    with sqlite3.connect(path) as raw:
        assert raw.execute("select status, error like '%stays in force%' from runs").fetchall() == [("interrupted", 1)]
    assert invoke("resume", "1", "--db", url(path)).exit_code == 0  # once there is room again
    with sqlite3.connect(path) as raw:
        assert raw.execute("select step from evaluations order by step").fetchall() == [(500,), (1000,), (1500,)]


@pytest.mark.slow
def test_a_database_write_on_a_full_disk_keeps_what_was_committed_and_resumes(tmp_path: Path) -> None:
    """The run's log grows past a real file size limit mid-run: one line, the file whole, the run resumable."""
    path = tmp_path / "r.db"
    # The checkpoint (about 250 kB) fits, the log outgrows the limit within about 20 evaluations.
    code = ("import resource, signal; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
            "resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, resource.RLIM_INFINITY)); "
            "from ppdac_cli.entry import main; main()")
    args = ["run", "--algo", "iac", "--env", "coin2", "--steps", "4000", "--eval-every", "100", "--set", "eval_episodes=2",
            "--db", url(path)]
    out = launcher.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    assert "the disk is full or failing" in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    with sqlite3.connect(path) as raw:
        assert raw.execute("pragma integrity_check").fetchone() == ("ok",)
        steps = [row[0] for row in raw.execute("select step from evaluations order by step")]
    assert 0 < len(steps) < 40 and steps == list(range(100, 100 * len(steps) + 1, 100))
    assert invoke("resume", "1", "--db", url(path)).exit_code == 0  # its process is gone: stale at once
    with sqlite3.connect(path) as raw:
        assert raw.execute("select status, count(*) from runs join evaluations on run_id = runs.id").fetchone() == (
            "finished", 40)
