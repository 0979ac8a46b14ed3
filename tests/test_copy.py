"""`ppdac copy`: a consistent copy of a live database, its run files with it, and no writer's marks."""

import sqlite3
from pathlib import Path

import pytest

from ppdac_cli.main import app
from ppdac_core.config import Experiments
from ppdac_core.records.storage import Database, EvalResult, EvaluationRow, NewRun
from ppdac_core.running.group import train_group
from tests.conftest import runner


@pytest.fixture
def live(experiments: Experiments, tmp_path: Path) -> Database:
    """Run 1 finished in sweep-less training, with its policy; run 2 still running in this process, whose last
    evaluation sits in the write-ahead log alone (a reader holds the log open, so nothing folds it in)."""
    db = Database(f"sqlite:///{tmp_path / 'src' / 'ppdac.db'}")
    train_group([experiments.resolve("iac", "coin2", {"steps": 1000, "eval_every": 500, "eval_episodes": 4})], db)
    config = experiments.resolve("iac", "coin2", {"steps": 1000, "seed": 2}).to_json()
    [running] = db.start_runs([NewRun("iac", "coin2", 2, config, 1000)])
    reader = sqlite3.connect(db.file)
    reader.execute("begin")
    reader.execute("select count(*) from runs").fetchone()
    db.add_evaluations(500, 0.0, [EvaluationRow(running, EvalResult(4, 1.5, 0.0, [0.75, 0.75]), {})])
    yield db
    reader.close()


def test_a_copy_holds_what_the_log_holds_and_no_writer(live: Database, tmp_path: Path) -> None:
    assert sqlite3.connect(f"file:{live.file}?mode=ro&immutable=1", uri=True).execute(
        "select count(*) from evaluations where run_id = 2").fetchone() == (0,)  # the main file alone lacks it
    dest = tmp_path / "elsewhere" / "copy.db"
    result = runner.invoke(app, ["copy", str(live.file), str(dest)])
    assert result.exit_code == 0, result.output
    assert "copied 2 run(s) and 1 file(s)" in " ".join(result.output.split())
    copy = Database(f"sqlite:///{dest}", create=False, readonly=True)
    assert copy.db_id == live.db_id and copy.warnings == []
    assert [ev.mean_return for ev in copy.run(2).evaluations] == [1.5]
    assert (dest.parent / "policies" / copy.run(1).policy).read_bytes() == (live.policy_dir / copy.run(1).policy).read_bytes()
    with sqlite3.connect(dest) as raw:
        assert raw.execute("select count(*) from meta where key like 'writer:%'").fetchone() == (0,)
    with sqlite3.connect(live.file) as raw:  # the source keeps its writer's mark: it still writes there
        assert raw.execute("select count(*) from meta where key like 'writer:%'").fetchone() == (1,)
    listed = runner.invoke(app, ["runs", "--db", f"sqlite:///{dest}"])
    assert listed.exit_code == 0 and "warning" not in listed.output


def test_finished_only_leaves_out_the_running_runs(live: Database, tmp_path: Path) -> None:
    dest = tmp_path / "shared" / "ppdac.db"
    result = runner.invoke(app, ["copy", str(live.file), str(dest), "--finished"])
    assert result.exit_code == 0 and "copied 1 run(s), 1 unfinished left out" in " ".join(result.output.split())
    assert [r.id for r in Database(f"sqlite:///{dest}", create=False).runs()] == [1]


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
