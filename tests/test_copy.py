"""`ppdac copy`: a consistent copy of a live database, its run files with it, and no writer's marks."""

import os
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from ppdac_cli.main import app
from ppdac_core.config import Experiments
from ppdac_core.records.storage import Database, EvalResult, EvaluationRow, NewRun, Run, Sweep
from ppdac_core.running.group import Interrupted, train_group
from tests.conftest import runner


@pytest.fixture
def live(experiments: Experiments, tmp_path: Path) -> Iterator[Database]:
    """Run 1 finished, with its policy, in sweep 1; run 2 interrupted, with its checkpoint, in sweep 2; run 3
    running in this process, whose evaluation sits in the write-ahead log alone (a reader holds the log open,
    so nothing folds it in)."""
    db = Database(f"sqlite:///{tmp_path / 'src' / 'ppdac.db'}")
    tiny = {"steps": 1000, "eval_every": 500, "eval_episodes": 4}
    train_group([experiments.resolve("iac", "coin2", tiny)], db)
    updates = iter(range(1000))
    with pytest.raises(Interrupted):
        train_group([experiments.resolve("iac", "coin2", tiny | {"seed": 2})], db, checkpoints=True,
                    stop=lambda: next(updates) >= 7)
    with db.session() as session:
        for run_id in (1, 2):
            sweep = Sweep(param="lr", key="lr", algo="iac", env="coin2", values=[run_id], seeds=[1], steps=1000)
            session.add(sweep)
            session.flush()
            session.get_one(Run, run_id).sweep_id = sweep.id
        session.commit()
    [running] = db.start_runs([NewRun("iac", "coin2", 3, experiments.resolve("iac", "coin2", tiny | {"seed": 3}).to_json(),
                                      1000)])
    reader = sqlite3.connect(db.file)
    reader.execute("begin")
    reader.execute("select count(*) from runs").fetchone()
    db.add_evaluations(500, 0.0, [EvaluationRow(running, EvalResult(4, 1.5, 0.0, [0.75, 0.75]), {})])
    yield db
    reader.close()


def test_a_copy_holds_what_the_log_holds_and_no_writer(live: Database, tmp_path: Path) -> None:
    assert sqlite3.connect(f"file:{live.file}?mode=ro&immutable=1", uri=True).execute(
        "select count(*) from evaluations where run_id = 3").fetchone() == (0,)  # the main file alone lacks it
    dest = tmp_path / "elsewhere" / "copy.db"
    result = runner.invoke(app, ["copy", str(live.file), str(dest)])
    assert result.exit_code == 0, result.output
    assert "copied 3 run(s) and 2 file(s)" in " ".join(result.output.split())
    copy = Database(f"sqlite:///{dest}", create=False, readonly=True)
    assert copy.db_id == live.db_id and copy.warnings == []
    assert [ev.mean_return for ev in copy.run(3).evaluations] == [1.5]
    policy, checkpoint = copy.run(1).policy, copy.run(2).checkpoint
    assert (dest.parent / "policies" / policy).read_bytes() == (live.policy_dir / policy).read_bytes()
    assert (dest.parent / "checkpoints" / checkpoint).read_bytes() == (live.checkpoint_dir / checkpoint).read_bytes()
    assert copy.checkpoint_of(2) == dest.parent / "checkpoints" / checkpoint  # the copy resumes from its own file
    with sqlite3.connect(dest) as raw:
        assert raw.execute("select count(*) from meta where key like 'writer:%'").fetchone() == (0,)
    with sqlite3.connect(live.file) as raw:  # the source keeps its writer's mark: it still writes there
        assert raw.execute("select count(*) from meta where key like 'writer:%'").fetchone() == (1,)
    listed = runner.invoke(app, ["runs", "--db", f"sqlite:///{dest}"])
    assert listed.exit_code == 0 and "warning" not in listed.output


def test_a_copy_killed_before_removes_its_partial_file_once_its_process_is_gone(live: Database, tmp_path: Path) -> None:
    dest = tmp_path / "again" / "ppdac.db"
    dest.parent.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    left = dest.parent / f".ppdac.db.{int(dead.stdout)}.partial"
    busy = dest.parent / f".ppdac.db.{os.getppid()}.partial"  # a live process's copy under way: not ours to remove
    for path in (left, busy):
        path.write_bytes(b"half")
    assert runner.invoke(app, ["copy", str(live.file), str(dest)]).exit_code == 0
    assert not left.exists() and busy.exists() and dest.exists()


def test_finished_only_leaves_out_the_running_runs(live: Database, tmp_path: Path) -> None:
    with sqlite3.connect(live.file) as raw:  # pages enough that leaving run 2 out frees some: the copy gives them back
        raw.execute("update evaluations set diagnostics = json_object('pad', printf('%.9000c', 'x')) where run_id = 2")
    dest = tmp_path / "shared" / "ppdac.db"
    result = runner.invoke(app, ["copy", str(live.file), str(dest), "--finished"])
    assert result.exit_code == 0, result.output
    assert "copied 1 run(s), 2 unfinished left out and 1 file(s)" in " ".join(result.output.split())
    assert sorted(p.name for p in dest.parent.iterdir()) == ["policies", "ppdac.db"]
    with sqlite3.connect(f"file:{dest}?mode=ro", uri=True) as raw:
        assert raw.execute("pragma freelist_count").fetchone() == (0,)
    copy = Database(f"sqlite:///{dest}", create=False)
    assert [r.id for r in copy.runs()] == [1] and [s.id for s in copy.sweeps()] == [1]


@pytest.mark.parametrize(("where", "expected"), [
    ("exists", "exists; allowed: a new file (ppdac copy never overwrites)"),
    ("beside", "lies beside"),
    ("blocked", "cannot write"),
])
def test_a_refused_or_failed_copy_leaves_nothing(where: str, expected: str, live: Database, tmp_path: Path) -> None:
    dest = {"exists": tmp_path / "there" / "copy.db", "beside": live.file.with_name("copy.db"),
            "blocked": tmp_path / "blocked" / "copy.db"}[where]
    dest.parent.mkdir(exist_ok=True)
    if where == "exists":
        dest.write_bytes(b"mine")
    if where == "blocked":  # the policies folder's name is taken by a file: the copy fails at its run files
        (dest.parent / "policies").write_bytes(b"")
    result = runner.invoke(app, ["copy", str(live.file), str(dest)])
    assert result.exit_code == 2 and expected in " ".join(result.output.split()), result.output
    assert len(result.output.strip().splitlines()) == 1
    left = sorted(p.name for p in dest.parent.iterdir())
    assert left == {"exists": ["copy.db"], "beside": sorted(p.name for p in live.file.parent.iterdir()),
                    "blocked": ["policies"]}[where]
    if where == "exists":
        assert dest.read_bytes() == b"mine"


def test_a_missing_source_is_named_as_the_argument_it_was_given_as(tmp_path: Path) -> None:
    result = runner.invoke(app, ["copy", str(tmp_path / "nope.db"), str(tmp_path / "out" / "copy.db")])
    assert result.exit_code == 2
    assert result.stderr.startswith(f"error: SRC 'sqlite:///{tmp_path / 'nope.db'}': no database at"), result.stderr
    assert not (tmp_path / "out").exists()
