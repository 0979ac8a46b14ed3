"""`ppdac merge`: finished runs recorded apart become one database, each source once, no seed twice, all or nothing."""

import gc
import os
import random
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from ppdac_core.records.storage import CheckpointError, Database, NewRun
from ppdac_core.running import merge as merge_module
from ppdac_core.running.policy import load_policy
from tests.conftest import REPO, invoke, refused, url
from tests.test_data_safety import digests

RUN = ["run", "--algo", "iac", "--env", "coin2", "--steps", "600", "--eval-every", "300"]


def record(folder: Path, *commands: list[str]) -> Path:
    """A database in its own folder, made by real commands (its checkpoints and policies beside it)."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "ppdac.db"
    for args in commands:
        result = invoke(*args, "--db", url(path))
        assert result.exit_code == 0, result.output
    with sqlite3.connect(path) as raw:
        raw.execute("pragma wal_checkpoint(truncate)")
    return path


@pytest.fixture(scope="module")
def machines(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Two machines' databases: one with an IAC run and an unfinished run, one with a PPDAC sweep (privacy
    accounts, a sweep) and a policy evaluation."""
    root = tmp_path_factory.mktemp("machines")
    a = record(root / "a", [*RUN, "--seed", "1"])
    Database(url(a)).start_runs([NewRun("iac", "coin2", 9, '{"unfinished": true}', 600)])
    b = record(root / "b", ["sweep", "zeta", "--values", "0.4,1", "--seeds", "1", "--steps", "1200", "--eval-every", "600",
                            "--workers", "1"], ["eval", "1", "--episodes", "4"])
    return a, b


def copies(machines: tuple[Path, Path], tmp_path: Path) -> tuple[Path, Path]:
    """The machines' databases copied with their files, so a test may do what it likes with them."""
    out = []
    for path in machines:
        shutil.copytree(path.parent, tmp_path / path.parent.name)
        out.append(tmp_path / path.parent.name / path.name)
    return out[0], out[1]


def test_finished_runs_arrive_with_everything_recorded_and_the_sources_stay_as_they_were(
    machines: tuple[Path, Path], tmp_path: Path
) -> None:
    a, b = copies(machines, tmp_path)
    before = {p: digests(p.parent) for p in (a, b)}
    into = tmp_path / "all" / "ppdac.db"
    result = invoke("merge", str(a), url(b), "--into", str(into))
    assert result.exit_code == 0, result.output
    assert all(digests(p.parent) == before[p] for p in (a, b))
    dst, sources = Database(url(into)), [Database(url(a)), Database(url(b))]
    merged = dst.finished_runs()
    theirs = [r for db in sources for r in db.finished_runs()]
    assert [(r.algo, r.seed, r.config) for r in merged] == [(r.algo, r.seed, r.config) for r in theirs]
    for mine, source_run in zip(merged, theirs, strict=True):
        assert [(e.step, e.mean_return, e.agent_returns) for e in mine.evaluations] == [
            (e.step, e.mean_return, e.agent_returns) for e in source_run.evaluations]
        assert [(p.agent, p.zeta, p.rankings, p.tight_epsilon) for p in mine.privacy] == [
            (p.agent, p.zeta, p.rankings, p.tight_epsilon) for p in source_run.privacy]
        assert [(p.episodes, p.mean_return) for p in mine.policy_evaluations] == [
            (p.episodes, p.mean_return) for p in source_run.policy_evaluations]
        ours, original = load_policy(dst, mine), load_policy(sources[source_run.algo == "ppdac"], source_run)
        assert all(torch.equal(ours.actor[k], original.actor[k]) for k in original.actor)
    assert {r.sweep.param if r.sweep else None for r in merged} == {None, "zeta"}
    assert [r.sweep_value for r in merged if r.sweep] == [0.4, 1.0] and len({r.sweep_id for r in merged if r.sweep}) == 1
    assert "1 │" in result.output and "finish them there" in result.output  # a's unfinished run stays behind


def test_a_source_merged_once_is_skipped_the_next_time(machines: tuple[Path, Path], tmp_path: Path) -> None:
    a, b = copies(machines, tmp_path)
    into = tmp_path / "all.db"
    assert invoke("merge", str(a), "--into", str(into)).exit_code == 0
    again = invoke("merge", str(a), str(b), "--into", str(into))
    assert again.exit_code == 0, again.output
    assert "merged before" in again.output
    assert [r.algo for r in Database(url(into)).finished_runs()] == ["iac", "ppdac", "ppdac"]


@pytest.mark.parametrize("case", ["two sources", "source and destination"])
def test_a_seed_of_one_configuration_twice_is_refused_and_nothing_is_written(
    case: str, machines: tuple[Path, Path], tmp_path: Path
) -> None:
    a, _ = copies(machines, tmp_path)
    twin = record(tmp_path / "twin", [*RUN, "--seed", "1"])  # the same run, made on another machine
    into = tmp_path / "all.db"
    if case == "source and destination":
        assert invoke("merge", str(a), "--into", str(into)).exit_code == 0
        gc.collect()  # the first merge's engine closes its connections: SQLite folds its log into the file now
        before = digests(tmp_path)
        refused(invoke("merge", str(twin), "--into", str(into)), "a seed may count once", "run 1 of the destination")
        assert digests(tmp_path) == before
    else:
        refused(invoke("merge", str(a), str(twin), "--into", str(into)), "are seed 1 of one iac configuration")
        assert not into.exists()


def test_foreign_missing_and_self_sources_are_one_line_errors(machines: tuple[Path, Path], tmp_path: Path) -> None:
    a, _ = copies(machines, tmp_path)
    foreign = tmp_path / "theirs.db"
    with sqlite3.connect(foreign) as raw:
        raw.execute("create table runs (id integer primary key, name text)")
    before = digests(tmp_path)
    refused(invoke("merge", str(foreign), "--into", str(tmp_path / "all.db")), "not a ppdac database")
    refused(invoke("merge", str(tmp_path / "nope.db"), "--into", str(tmp_path / "all.db")), "SRC 'sqlite:///", "no database at")
    refused(invoke("merge", str(a), "--into", str(a)), "is the destination itself")
    refused(invoke("merge", str(a), "--into", str(tmp_path)), f"--into 'sqlite:///{tmp_path}' names a folder")
    refused(invoke("merge", str(a), url(a), "--into", str(tmp_path / "all.db")), "are one database")
    assert digests(tmp_path) == before


def test_a_merge_that_fails_part_way_leaves_the_destination_as_it_was(
    machines: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _, b = copies(machines, tmp_path)
    into = record(tmp_path / "dst", [*RUN, "--seed", "5"])
    before = digests(into.parent)
    calls = []

    def second_write_fails(path: Path, state: dict) -> None:
        calls.append(path)
        if len(calls) == 2:
            raise CheckpointError(f"cannot write {path} (No space left on device)")
        real_save(path, state)

    real_save = merge_module.save_checkpoint
    monkeypatch.setattr(merge_module, "save_checkpoint", second_write_fails)
    refused(invoke("merge", str(b), "--into", str(into)), "No space left on device")
    assert digests(into.parent) == before  # no row, no mark, and the first policy written was taken back
    monkeypatch.setattr(merge_module, "save_checkpoint", real_save)
    assert invoke("merge", str(b), "--into", str(into)).exit_code == 0
    assert len(Database(url(into)).finished_runs()) == 3


@pytest.mark.slow
def test_a_merge_killed_at_random_moments_is_all_or_nothing(machines: tuple[Path, Path], tmp_path: Path) -> None:
    """SIGKILL at seeded moments of `ppdac merge` in its own process: each time the destination holds either
    none of the source's runs or all of them, is whole, and a merge run again completes it."""
    _, b = copies(machines, tmp_path)
    moments = random.Random(7)
    code = "from ppdac_cli.main import main; main()"
    for attempt in range(2):
        into = tmp_path / f"all{attempt}.db"
        process = subprocess.Popen([sys.executable, "-c", code, "merge", str(b), "--into", str(into)], cwd=REPO,
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ})
        time.sleep(moments.uniform(1.0, 3.0))
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
        if into.exists():
            with sqlite3.connect(into) as raw:
                assert raw.execute("pragma integrity_check").fetchone() == ("ok",)
                runs = raw.execute("select count(*) from runs").fetchone()[0] if raw.execute(
                    "select count(*) from sqlite_master where name = 'runs'").fetchone()[0] else 0
            assert runs in (0, 2), runs
        assert invoke("merge", str(b), "--into", str(into)).exit_code == 0
        assert len(Database(url(into)).finished_runs()) == 2
