"""`ppdac plot`, `export` and `privacy-eps` through Typer's runner, on real short runs in a real SQLite file."""

import csv
import math
import re
from pathlib import Path

import pytest

from ppdac_core.config import Experiments
from ppdac_core.maths.privacy import composed_epsilon, epsilon
from ppdac_core.records.storage import Database, NewRun, Run, Sweep
from ppdac_core.running.group import train
from tests.conftest import invoke

TINY = {"eval_every": 500, "eval_episodes": 5}


@pytest.fixture(scope="module")
def recorded(experiments: Experiments, tmp_path_factory: pytest.TempPathFactory) -> tuple[str, int]:
    """IAC and PPDAC (ζ = 0.4) with two seeds each, one failed run and a two-value ζ sweep."""
    url = f"sqlite:///{tmp_path_factory.mktemp('plots') / 'ppdac.db'}"
    db = Database(url)
    for seed in (1, 2):
        train(experiments.resolve("iac", "coin2", {**TINY, "steps": 1000, "seed": seed}), db)
        train(experiments.resolve("ppdac", "coin2", {**TINY, "steps": 1500, "seed": seed, "zeta": 0.4}), db)
    failed = db.start_runs([NewRun("iac", "coin2", 3, "{}", 1000)])[0]
    db.finish_run(failed, "failed", 0, 1.0, error="boom")
    with db.session() as session:
        sweep = Sweep(param="zeta", key="zeta", algo="ppdac", env="coin2", values=[0.2, 0.8], seeds=[1, 2], steps=1000)
        session.add(sweep)
        session.commit()
        sweep_id = sweep.id
    for value in (0.2, 0.8):
        for seed in (1, 2):
            run_id = train(experiments.resolve("ppdac", "coin2", {**TINY, "steps": 1000, "seed": seed, "zeta": value}), db).run_id
            with db.session() as session:
                run = session.get_one(Run, run_id)
                run.sweep_id, run.sweep_value = sweep_id, value
                session.commit()
    return url, sweep_id


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(encoding="utf-8") as f:
        return list(csv.DictReader(f))


def assert_figures(stem: Path) -> None:
    png, svg = stem.with_name(stem.name + ".png"), stem.with_name(stem.name + ".svg")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert "<svg" in svg.read_text(encoding="utf-8")[:2000] and svg.stat().st_size > 20_000


def test_plot_draws_one_figure_per_environment_and_per_sweep(recorded: tuple[str, int], tmp_path: Path) -> None:
    url, sweep_id = recorded
    result = invoke("plot", "--db", url, "--out", str(tmp_path))
    assert result.exit_code == 0, result.output
    assert_figures(tmp_path / "coin2")
    assert_figures(tmp_path / f"sweep-{sweep_id}-zeta")
    assert_figures(tmp_path / f"sweep-{sweep_id}-zeta-privacy-utility")  # a ζ sweep is also the trade-off's figure
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "coin2.png", "coin2.svg", f"sweep-{sweep_id}-zeta-privacy-utility.png", f"sweep-{sweep_id}-zeta-privacy-utility.svg",
        f"sweep-{sweep_id}-zeta.png", f"sweep-{sweep_id}-zeta.svg",
    ]
    assert "coin2.png" in result.output and "coin2.svg" in result.output
    assert "(failed)" in result.output


def test_csv_format_and_export_write_the_curves(recorded: tuple[str, int], tmp_path: Path) -> None:
    url, _ = recorded
    result = invoke("plot", "--db", url, "--out", str(tmp_path), "--format", "csv")
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "coin2-summary.csv", "coin2.csv", "sweep-1-zeta-summary.csv", "sweep-1-zeta.csv"
    ]
    assert [(r["group"], r["n_seeds"]) for r in read_csv(tmp_path / "coin2-summary.csv")] == [("PPDAC (ζ=0.4)", "2"), ("IAC", "2")]
    rows = read_csv(tmp_path / "coin2.csv")
    assert [(r["group"], r["step"], r["n_seeds"]) for r in rows] == [
        ("PPDAC (ζ=0.4)", "500", "2"), ("PPDAC (ζ=0.4)", "1000", "2"), ("PPDAC (ζ=0.4)", "1500", "2"),
        ("IAC", "500", "2"), ("IAC", "1000", "2"),
    ]
    assert all(float(r["ci_low"]) <= float(r["mean"]) <= float(r["ci_high"]) for r in rows)

    out = tmp_path / "iac.csv"
    exported = invoke("export", "--db", url, "--algo", "iac", "--out", str(out))
    assert exported.exit_code == 0, exported.output
    assert read_csv(out) == rows[3:]


def test_sweep_gets_its_summary_figure_and_rows(recorded: tuple[str, int], tmp_path: Path) -> None:
    url, sweep_id = recorded
    result = invoke("plot", "--db", url, "--out", str(tmp_path), "--sweep", str(sweep_id), "--format", "all")
    assert result.exit_code == 0, result.output
    stem = tmp_path / f"sweep-{sweep_id}-zeta"
    assert_figures(stem)
    summary = read_csv(tmp_path / f"{stem.name}-summary.csv")
    assert [(r["group"], r["value"], r["n_seeds"], r["last_evaluations"]) for r in summary] == [
        ("PPDAC (ζ=0.2)", "0.2", "2", "2"), ("PPDAC (ζ=0.8)", "0.8", "2", "2"),
    ]
    assert {r["group"] for r in read_csv(tmp_path / f"{stem.name}.csv")} == {"PPDAC (ζ=0.2)", "PPDAC (ζ=0.8)"}


def test_run_ids_select_the_runs(recorded: tuple[str, int], tmp_path: Path) -> None:
    url, _ = recorded
    result = invoke("export", "--db", url, "--run", "1", "--run", "3", "--out", str(tmp_path / "c.csv"))
    assert result.exit_code == 0, result.output
    assert {(r["group"], r["n_seeds"]) for r in read_csv(tmp_path / "c.csv")} == {("IAC", "2")}


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["plot", "--env", "maze"], "no runs on environment 'maze'"),
        (["plot", "--run", "99"], "no run 99"),
        (["plot", "--sweep", "42"], "no sweep 42"),
        (["plot", "--format", "gif"], "--format 'gif'"),
        (["export", "--algo", "dqn"], "unknown algorithm 'dqn'"),
        (["plot", "--sweep", "1", "--run", "1"], "give one of them"),
        (["plot", "--algo", "seac"], "nothing to plot"),
    ],
)
def test_bad_selection_is_one_line(args: list[str], expected: str, recorded: tuple[str, int], tmp_path: Path) -> None:
    url, _ = recorded
    result = invoke(*args, "--db", url, "--out", str(tmp_path / "out"))
    assert result.exit_code == 2
    assert expected in result.output and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_empty_database_has_nothing_to_plot(db_url: str, tmp_path: Path) -> None:
    Database(db_url)
    result = invoke("plot", "--db", db_url, "--out", str(tmp_path / "out"))
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1
    assert "nothing to plot" in result.output


@pytest.mark.parametrize(
    ("zeta", "expected"),
    [("0.4", ["1.705", "0.7333", "0.1333"]), ("0", ["ε = ln((3 − 2ζ)/ζ) = ∞", "no privacy"]), ("1", ["= 0 ", "0.3333"])],
)
def test_privacy_eps_for_one_zeta(zeta: str, expected: list[str]) -> None:
    result = invoke("privacy-eps", "--zeta", zeta)
    assert result.exit_code == 0, result.output
    for text in expected:
        assert text in result.output


def test_privacy_eps_table_and_bad_zeta() -> None:
    table = invoke("privacy-eps", "--zeta", "0", "--zeta", "0.2", "--zeta", "0.4", "--zeta", "0.8")
    assert table.exit_code == 0 and all(s in table.output for s in ("∞", "2.565", "1.705", "0.5596"))
    for bad in ("1.5", "-0.1", "nan"):
        result = invoke("privacy-eps", "--zeta", bad)
        assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1
        assert "allowed: 0, or a number from 1e-300 to 1" in result.output
    assert invoke("privacy-eps").exit_code == 2


def test_privacy_eps_of_a_real_ppdac_run(db_url: str) -> None:
    trained = invoke(
        "run", "--algo", "ppdac", "--env", "coin2", "--steps", "1500", "--eval-every", "500",
        "--set", "zeta=0.4", "--set", "eval_episodes=5", "--db", db_url,
    )
    assert trained.exit_code == 0, trained.output
    (account, *_) = Database(db_url).run(1).privacy
    assert account.rankings == 32 * 6  # updates at steps 1000, 1100, ..., 1500
    assert sum(int(k) * n for k, n in account.histogram.items()) == 2 * account.rankings
    result = invoke("privacy-eps", "--run", "1", "--db", db_url)
    assert result.exit_code == 0, result.output
    composed = account.most_ranked * epsilon(0.4)
    assert "1.705" in result.output and f"{composed:.4g}" in result.output
    assert f"{account.rankings:,}" in result.output
    for times, count in account.histogram.items():  # one row per count: k, trajectories, k·ε
        assert re.search(rf"│ +{times} │ +{count:,} │ +{composed_epsilon(0.4, int(times)):.4g} │", result.output)
    assert "disjoint" in result.output and math.isclose(account.composed_epsilon, composed)


def test_privacy_eps_of_runs_without_an_account(experiments: Experiments, db_url: str) -> None:
    db = Database(db_url)
    for algo in ("iac", "seac"):
        train(experiments.resolve(algo, "coin2", {**TINY, "steps": 500}), db)
    iac = invoke("privacy-eps", "--run", "1", "--db", db_url)
    seac = invoke("privacy-eps", "--run", "2", "--db", db_url)
    assert iac.exit_code == 0 and "shares nothing between agents: no privacy cost" in iac.output
    assert seac.exit_code == 0 and "shares raw experience between agents: no privacy guarantee" in seac.output
    missing = invoke("privacy-eps", "--run", "9", "--db", db_url)
    assert missing.exit_code == 2 and "no run 9" in missing.output
