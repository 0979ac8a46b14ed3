"""`ppdac thin`: a database to share keeps fewer evaluations of its finished runs, and the same final scores."""

import json
import shutil
import sqlite3
from pathlib import Path

import pytest

from ppdac_cli.main import app
from ppdac_core.config import Experiments
from ppdac_core.records.report import Group, seed_scores
from ppdac_core.records.storage import Database, NewRun
from ppdac_core.running.group import Interrupted, train_group
from tests.conftest import runner

STEPS, INTERVAL = 4000, 100


@pytest.fixture(scope="module")
def trained(experiments: Experiments, tmp_path_factory: pytest.TempPathFactory) -> str:
    """Runs 1-2: IAC on coin2, two seeds stacked, 40 evaluations each; run 3: a run still recorded as running."""
    url = f"sqlite:///{tmp_path_factory.mktemp('thin') / 'ppdac.db'}"
    db = Database(url)
    tiny = {"steps": STEPS, "eval_every": INTERVAL, "eval_episodes": 4}
    train_group([experiments.resolve("iac", "coin2", tiny | {"seed": s}) for s in (1, 2)], db)
    db.start_runs([NewRun("iac", "coin2", 3, experiments.resolve("iac", "coin2", tiny).to_json(), STEPS)])
    return url


@pytest.fixture
def copy(trained: str, tmp_path: Path) -> str:
    """A fresh copy of the trained database (and its runs' policies) for each test: thinning cannot be undone."""
    source_path, target = Path(trained.removeprefix("sqlite:///")), tmp_path / "ppdac.db"
    with sqlite3.connect(source_path) as source, sqlite3.connect(target) as dest:
        source.backup(dest)
    shutil.copytree(source_path.parent / "policies", tmp_path / "policies")
    return f"sqlite:///{target}"


def steps(url: str, run_id: int) -> list[int]:
    return [ev.step for ev in Database(url).run(run_id).evaluations]


def test_thinning_keeps_the_multiples_and_the_last_evaluations_and_the_final_scores(copy: str) -> None:
    before = [Database(copy).run(i) for i in (1, 2)]
    assert [ev.step for ev in before[0].evaluations] == list(range(INTERVAL, STEPS + 1, INTERVAL))
    result = runner.invoke(app, ["thin", "1", "2", "--every", "300", "--yes", "--db", copy])
    assert result.exit_code == 0, result.output
    assert "removed 28 of 80 evaluations" in " ".join(result.output.split())
    kept = list(range(300, 2001, 300)) + list(range(2100, STEPS + 1, INTERVAL))  # multiples of 300, then the last 20
    assert steps(copy, 1) == steps(copy, 2) == kept
    after = [Database(copy).run(i) for i in (1, 2)]
    assert seed_scores(Group("iac", "coin2", None, None, tuple(after))) == seed_scores(Group("iac", "coin2", None, None, tuple(before)))
    record = json.loads(runner.invoke(app, ["show", "1", "--json", "--db", copy]).output)
    assert record["thinned"] == {"every": 300, "last": 20}
    shown = " ".join(runner.invoke(app, ["show", "1", "--db", copy]).output.split())
    assert "thinned: the evaluations kept are those at multiples of 300 steps and the last 20" in shown
    assert json.loads(runner.invoke(app, ["show", "3", "--json", "--db", copy]).output)["thinned"] is None


def test_thinning_again_keeps_what_both_keep(copy: str) -> None:
    assert runner.invoke(app, ["thin", "1", "--every", "300", "--yes", "--db", copy]).exit_code == 0
    assert runner.invoke(app, ["thin", "1", "--every", "200", "--keep-last", "30", "--yes", "--db", copy]).exit_code == 0
    assert steps(copy, 1) == [600, 1200, 1800] + list(range(2100, STEPS + 1, INTERVAL))
    run = Database(copy).run(1)
    assert (run.thinned_every, run.thinned_last) == (600, 20)


def test_a_run_that_loses_nothing_is_not_marked_thinned(copy: str) -> None:
    result = runner.invoke(app, ["thin", "1", "--every", "100", "--yes", "--db", copy])
    assert result.exit_code == 0 and "removed 0 of 40 evaluations" in " ".join(result.output.split())
    run = Database(copy).run(1)
    assert (run.thinned_every, run.thinned_last, len(run.evaluations)) == (None, None, 40)


def test_the_file_shrinks(copy: str) -> None:
    path = Path(copy.removeprefix("sqlite:///"))
    with sqlite3.connect(path) as raw:  # evaluations big enough that their pages outweigh the schema's
        raw.execute("update evaluations set diagnostics = json_object('pad', printf('%.4000c', 'x'))")
    Database(copy).checkpoint_wal()
    size = path.stat().st_size
    assert runner.invoke(app, ["thin", "--sweep", "1", "--yes", "--db", copy]).exit_code == 2  # no sweep here
    reader = sqlite3.connect(path)  # another process reading: the main file shrinks only when it stops
    reader.execute("begin")
    reader.execute("select count(*) from evaluations").fetchone()
    thinned = runner.invoke(app, ["thin", "1", "2", "--every", "1000", "--yes", "--db", copy])
    shown = " ".join(thinned.output.split())
    assert thinned.exit_code == 0 and "the database went from 0.4 to 0.2 MiB" in shown, shown
    reader.close()
    Database(copy).checkpoint_wal()
    assert path.stat().st_size < size * 0.7


@pytest.mark.parametrize(("args", "expected"), [
    (["3"], "run 3 is running, not finished; only finished runs are thinned"),
    (["1", "3"], "run 3 is running, not finished"),
    (["1", "--every", "250"], "--every 250; allowed: a multiple of run 1's evaluation interval, 100 steps"),
    (["1", "--every", "0"], "--every 0; allowed: a multiple of run 1's evaluation interval"),
    (["1", "--keep-last", "19"], "--keep-last 19; allowed: 20 or more"),
    (["7"], "no run 7"),
    ([], "give run ids or --sweep N"),
])
def test_bad_thinning_is_one_line_and_changes_nothing(args: list[str], expected: str, copy: str) -> None:
    before = {i: steps(copy, i) for i in (1, 2)}
    result = runner.invoke(app, ["thin", *args, "--yes", "--db", copy])
    assert result.exit_code == 2 and expected in " ".join(result.output.split()), result.output
    assert len(result.output.strip().splitlines()) == 1
    assert {i: steps(copy, i) for i in (1, 2)} == before


def test_thinning_asks_first(copy: str) -> None:
    refused = runner.invoke(app, ["thin", "1", "--db", copy], input="n\n")
    assert refused.exit_code == 1 and "nothing thinned" in refused.output
    assert len(steps(copy, 1)) == STEPS // INTERVAL


def test_a_merge_carries_what_was_thinned(copy: str, tmp_path: Path) -> None:
    assert runner.invoke(app, ["thin", "1", "2", "--every", "500", "--yes", "--db", copy]).exit_code == 0
    into = tmp_path / "merged.db"
    merged = runner.invoke(app, ["merge", copy.removeprefix("sqlite:///"), "--into", str(into)])
    assert merged.exit_code == 0, merged.output
    merged = Database(f"sqlite:///{into}")
    assert [(r.thinned_every, r.thinned_last) for r in merged.runs()] == [(500, 20), (500, 20)]
    assert steps(f"sqlite:///{into}", 1) == steps(copy, 1)


def made(url: str) -> list[tuple]:
    """Every evaluation of runs 1-2 as recorded, all but its wall time; and the runs' thinned marks."""
    with sqlite3.connect(url.removeprefix("sqlite:///")) as raw:
        rows = raw.execute("select run_id, step, episodes, mean_return, std_return, agent_returns, diagnostics "
                           "from evaluations where run_id in (1, 2) order by run_id, step").fetchall()
        marks = raw.execute("select thinned_every, thinned_last from runs where id in (1, 2)").fetchall()
    return [*rows, *marks]


def test_a_group_that_keeps_every_300_steps_makes_just_what_thinning_keeps_stopped_or_not(
    experiments: Experiments, copy: str, tmp_path: Path
) -> None:
    """keep_every 300: the evaluations made are those `ppdac thin --every 300` leaves of the whole grid, with
    the same numbers (each keeps its seed on the grid) and diagnostics, the runs marked thinned from the start;
    stopped between two kept evaluations and resumed, the same again."""
    assert runner.invoke(app, ["thin", "1", "2", "--every", "300", "--yes", "--db", copy]).exit_code == 0
    tiny = {"steps": STEPS, "eval_every": INTERVAL, "eval_episodes": 4}
    configs = [experiments.resolve("iac", "coin2", tiny | {"seed": s}) for s in (1, 2)]
    straight, stopped = (f"sqlite:///{tmp_path / name}" for name in ("straight.db", "stopped.db"))
    train_group(configs, Database(straight), keep_every=300)
    updates = iter(range(100))
    with pytest.raises(Interrupted):
        train_group(configs, Database(stopped), checkpoints=True, keep_every=300, stop=lambda: next(updates) == 9)
    assert steps(stopped, 1) == [300, 600, 900]  # stopped at 1,000, a step of the grid it skips
    train_group(configs, Database(stopped), checkpoints=True, resume=[1, 2])
    assert made(straight) == made(stopped) == made(copy)
    assert made(copy)[-2:] == [(300, 20), (300, 20)]
