"""`plot --stat/--interval/--seeds-lines/--profile`, `export --stat` and `compare` on hand-made runs in a real SQLite file."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from ppdac_core.maths.stats import Estimator, compare, iqm
from ppdac_core.records.storage import Database, Evaluation, Run
from tests.conftest import invoke

FINAL = {"ppdac": (30.0, 31.0, 0.0, 29.0), "iac": (15.0, 16.0, 14.0)}
"""Each seed's flat return: PPDAC has one seed in a zero-reward basin."""


def record(url: str, curves: dict[tuple[str, str], tuple[float, ...]]) -> None:
    """Flat runs in a real SQLite file: each (algo, env) curve's seeds at their values over 25 evaluations."""
    db = Database(url)
    with db.session() as session:
        for (algo, env), values in curves.items():
            for seed, value in enumerate(values, 1):
                params = {"zeta": 0.4, "lam": 1.0} if algo == "ppdac" else {}
                config = {"algo": algo, "env_name": env, "params": params, "train": {"seed": seed, "lr": 1e-4}}
                session.add(Run(
                    algo=algo, env=env, seed=seed, config=json.dumps(config), status="finished", total_steps=2500,
                    steps_done=2500, evaluations=[
                        Evaluation(step=100 * (i + 1), episodes=5, mean_return=value + (i % 2), std_return=0.0,
                                   agent_returns=[value / 2, value / 2], wall_time=1.0)
                        for i in range(25)
                    ],
                ))
        session.commit()


@pytest.fixture(scope="module")
def url(tmp_path_factory: pytest.TempPathFactory) -> str:
    """Four PPDAC seeds (ζ = 0.4) and three IAC seeds on coin2, each flat at its value over 25 evaluations."""
    url = f"sqlite:///{tmp_path_factory.mktemp('stats') / 'ppdac.db'}"
    record(url, {(algo, "coin2"): values for algo, values in FINAL.items()})
    return url


def test_plot_iqm_with_seed_lines_and_profile(url: str, tmp_path: Path) -> None:
    result = invoke("plot", "--db", url, "--out", str(tmp_path), "--stat", "iqm", "--seeds-lines", "--profile",
                    "--format", "all")
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "coin2-profile.png", "coin2-profile.svg", "coin2-summary.csv", "coin2.csv", "coin2.png", "coin2.svg",
    ]
    with (tmp_path / "coin2-summary.csv").open(encoding="utf-8") as f:
        rows = {r["algo"]: r for r in csv.DictReader(f)}
    assert rows["ppdac"]["interval"] == "range"  # 4 seeds: a bootstrap's bounds would be the seed range in all but name
    # Each seed's last 20 evaluations alternate value and value + 1, starting at + 1: mean value + 0.5.
    scores = np.array(FINAL["ppdac"]) + 0.5
    center, low, high = Estimator("iqm", "bootstrap")(scores[:, None])
    assert (low[0], high[0]) == (scores.min(), scores.max())
    assert float(rows["ppdac"]["iqm"]) == pytest.approx(iqm(scores)) == pytest.approx(center[0])
    assert (float(rows["ppdac"]["ci_low"]), float(rows["ppdac"]["ci_high"])) == pytest.approx((low[0], high[0]))
    assert (tmp_path / "coin2-profile.png").stat().st_size > 20_000


def test_export_median_and_refusals(url: str, tmp_path: Path) -> None:
    out = tmp_path / "c.csv"
    result = invoke("export", "--db", url, "--out", str(out), "--stat", "median", "--interval", "bca")
    assert result.exit_code == 0, result.output
    with out.open(encoding="utf-8") as f:
        header = next(csv.reader(f))
    assert header[5:] == ["median", "ci_low", "ci_high", "interval"]
    for args, message in (
        (("--stat", "iqm", "--interval", "t"),
         "--interval t with --stat iqm: the Student-t interval is the mean's; allowed: bootstrap, bca"),
        (("--stat", "max"), "--stat 'max'; allowed: mean, median, iqm"),
    ):
        refused = invoke("plot", "--db", url, "--out", str(tmp_path / "refused"), *args)
        assert refused.exit_code == 2 and message in refused.output.replace("\n", " ")
        assert not (tmp_path / "refused").exists()


def test_compare_prints_both_sides_the_difference_and_p_improvement(url: str) -> None:
    result = invoke("compare", "algo=ppdac", "algo=iac", "--db", url, "--stat", "iqm")
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    expected = compare(np.array(FINAL["ppdac"]) + 0.5, np.array(FINAL["iac"]) + 0.5, Estimator("iqm", "bootstrap"))
    assert "PPDAC (ζ=0.4)" in text and "IAC" in text
    few = "no bootstrap interval with 4 against 3 seeds: it needs 5 a side"
    assert f"difference A − B: {expected.difference[0]:.2f}; {few} (--interval t gives Welch's)" in text
    assert f"P(A > B): {expected.improvement[0]:.2f} (ties count half); {few}" in text
    assert expected.improvement[0] == pytest.approx(9 / 12)
    assert (f"one-sided permutation p-value of P(A > B): {expected.p_value:.3g} (over all 35 splits of the seeds; "
            "with 4 against 3 seeds, 0.0286 is the smallest there is)") in text


def test_compare_gives_bootstrap_intervals_from_five_seeds_a_side_and_welchs_with_fewer(tmp_path: Path) -> None:
    """With 3 seeds a percentile bootstrap's "95%" bounds are the seed range in all but name; from 5 they are
    printed, and the mean's difference has Welch's t interval whatever the seed count."""
    url = f"sqlite:///{tmp_path / 'ppdac.db'}"
    five = {"ppdac": (30.0, 31.0, 0.0, 29.0, 28.0), "iac": (15.0, 16.0, 14.0, 17.0, 13.0)}
    record(url, {(algo, "coin2"): values for algo, values in five.items()} | {("seac", "coin2"): (1.0, 2.0, 3.0)})
    expected = compare(np.array(five["ppdac"]) + 0.5, np.array(five["iac"]) + 0.5, Estimator("iqm", "bootstrap"))
    text = " ".join(invoke("compare", "algo=ppdac", "algo=iac", "--db", url, "--stat", "iqm").output.split())
    assert f"difference A − B: {expected.difference[0]:.2f}, 95% interval {expected.difference[1]:.2f} to" in text
    assert f"P(A > B): {expected.improvement[0]:.2f}, 95% interval {expected.improvement[1]:.2f} to" in text
    welch = compare(np.array(five["iac"]) + 0.5, np.array((1.0, 2.0, 3.0)) + 0.5, Estimator())
    text = " ".join(invoke("compare", "algo=iac", "algo=seac", "--db", url).output.split())
    assert f"difference A − B: {welch.difference[0]:.2f}, 95% interval {welch.difference[1]:.2f} to" in text
    assert "P(A > B): 1.00 (ties count half); no bootstrap interval with 5 against 3 seeds: it needs 5 a side" in text


def test_compare_by_setting_run_ids_and_auc(url: str) -> None:
    # Run 4 is PPDAC's seed 4 (29), runs 5 and 6 IAC's seeds 1 and 2 (15, 16): pooled as one side.
    by_setting = invoke("compare", "zeta=0.4", "run=4+5+6", "--db", url, "--metric", "auc")
    assert by_setting.exit_code == 0, by_setting.output
    text = " ".join(by_setting.output.split())
    assert "runs 4+5+6" in text and "each seed's average return over training" in text
    assert "29.50 15.50 16.50" in text  # flat returns alternating v + 1, v: the average over training is v + 0.5


def test_compare_names_each_curves_environment(tmp_path: Path) -> None:
    # The same PPDAC configuration on two environments: two curves with one label, told apart by their env.
    url = f"sqlite:///{tmp_path / 'ppdac.db'}"
    record(url, {("ppdac", "coin2"): (3.0, 4.0), ("ppdac", "lbf2"): (0.5, 0.7), ("iac", "lbf2"): (0.2, 0.3)})
    result = invoke("compare", "algo=ppdac", "algo=iac", "--db", url)
    assert result.exit_code == 2
    assert "A 'algo=ppdac' matches 2 curves (PPDAC (ζ=0.4) on coin2; PPDAC (ζ=0.4) on lbf2)" in " ".join(
        result.output.split()
    )
    chosen = invoke("compare", "algo=ppdac,env=lbf2", "algo=iac", "--db", url)
    assert chosen.exit_code == 0, chosen.output
    text = " ".join(chosen.output.split())
    assert "PPDAC (ζ=0.4) on lbf2" in text and "IAC on lbf2" in text
    assert "difference A − B: 0.35" in text  # (0.5 + 0.7) / 2 - (0.2 + 0.3) / 2, each seed's last 20 + 0.5


@pytest.mark.parametrize("a, b, message", [
    ("algo=ppdac", "zeta=0.9", "B 'zeta=0.9' matches no curve"),
    ("algo=ppdac", "zet=0.4", "B 'zet=0.4': no setting 'zet'; allowed: algo, env, sweep, run or a setting: lam, lr, zeta"),
    ("algo=ppdac", "iac", "B 'iac': 'iac' is not key=value"),
    ("env=coin2", "algo=iac", "A 'env=coin2' matches 2 curves"),
    ("run=1+x", "algo=iac", "A 'run=1+x': run='1+x'; allowed: run ids joined by +"),
])
def test_compare_refuses_sides_that_name_no_single_curve(url: str, a: str, b: str, message: str) -> None:
    result = invoke("compare", a, b, "--db", url)
    assert result.exit_code == 2
    assert message in " ".join(result.output.split())
    assert "Traceback" not in result.output
