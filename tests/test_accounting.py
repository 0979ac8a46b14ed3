"""Privacy accounting through dp-accounting, runs' recorded ε(δ), and the black-box audit of the answering path."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ppdac_cli.main import app
from ppdac_core import algos
from ppdac_core.maths.accounting import MOST_ANSWERS, most_answers_within, pld_bound, pld_epsilon, rdp_epsilon
from ppdac_core.running.audit import audit, clopper_pearson
from ppdac_core.config import ConfigError, Experiments, group_key
from ppdac_core.maths.privacy import SMALLEST_ZETA, composed_epsilon, epsilon
from ppdac_core.maths.server import TrajectoryServer
from ppdac_core.records.storage import Database
from ppdac_core.running.group import train_group
from tests.conftest import invoke, refused, runner

dp_accounting = pytest.importorskip("dp_accounting")


@pytest.mark.parametrize("zeta", [0.05, 0.2, 0.4, 0.8, 0.95])
def test_one_answer_costs_the_closed_form(zeta: float) -> None:
    assert pld_epsilon(zeta, 1) == pytest.approx(math.log((3 - 2 * zeta) / zeta), abs=1e-3)
    assert pld_epsilon(zeta, 1) == pytest.approx(epsilon(zeta), abs=1e-3)  # epsilon() is checked against OpenDP


def test_composition_matches_dp_accounting_composing_in_a_loop() -> None:
    accountant = dp_accounting.pld.PLDAccountant(neighboring_relation=dp_accounting.NeighboringRelation.REPLACE_ONE)
    event = dp_accounting.RandomizedResponseDpEvent(noise_parameter=0.8, num_buckets=3)
    for _ in range(12):
        accountant.compose(event)
    assert pld_epsilon(0.8, 12) == pytest.approx(accountant.get_epsilon(1e-6), rel=1e-6)


@pytest.mark.parametrize(("zeta", "times", "tight"), [(0.8, 100, 31.737), (0.95, 25, 2.619), (0.4, 25, 42.618)])
def test_tight_figures_and_where_they_gain_nothing(zeta: float, times: int, tight: float) -> None:
    assert pld_epsilon(zeta, times) == pytest.approx(tight, abs=2e-3)
    # the PLD is discretised pessimistically (by ~1e-3 here), so it may sit a hair above RDP where both are tight
    assert pld_epsilon(zeta, times) <= rdp_epsilon(zeta, times) + 1e-2
    assert rdp_epsilon(zeta, times) <= composed_epsilon(zeta, times) + 1e-6


def test_edges_of_the_accountants() -> None:
    assert pld_epsilon(0.0, 3) == math.inf and pld_epsilon(1.0, 3) == 0.0 and pld_epsilon(0.4, 0) == 0.0
    assert pld_epsilon(0.8, 20, 1e-3) < pld_epsilon(0.8, 20, 1e-9)  # a smaller δ costs more ε
    with pytest.raises(ValueError, match="delta = 1.5"):
        pld_epsilon(0.4, 2, 1.5)


@pytest.mark.parametrize(("zeta", "budget"), [(0.8, 10.0), (0.4, 5.0), (0.95, 1.0)])
def test_most_answers_within_a_budget_is_the_boundary(zeta: float, budget: float) -> None:
    k = most_answers_within(zeta, budget)
    assert pld_epsilon(zeta, k) <= budget < pld_epsilon(zeta, k + 1)


def test_runs_record_the_tight_epsilon_of_their_most_ranked_trajectory(experiments: Experiments, db_url: str) -> None:
    config = experiments.resolve("ppdac", "coin2", {"steps": 3000, "eval_every": 3000, "eval_episodes": 4,
                                                    "zeta": 0.8, "delta": 1e-5})
    (result,) = train_group([config], Database(db_url))
    account = Database(db_url).run(result.run_id).privacy[0]
    assert account.most_ranked > 3 and account.delta == 1e-5
    assert account.tight_epsilon == pytest.approx(pld_epsilon(0.8, account.most_ranked, 1e-5))
    assert account.tight_epsilon < account.composed_epsilon == pytest.approx(account.most_ranked * epsilon(0.8))


def test_privacy_eps_composes_three_ways_and_refuses_bad_counts() -> None:
    result = runner.invoke(app, ["privacy-eps", "--zeta", "0.8", "--times", "100"])
    text = " ".join(result.output.split())
    assert result.exit_code == 0 and "55.96" in text and "31.74" in text and "REPLACE_ONE" in text
    for args, expected in ((["--times", "0"], "--times 0; allowed"), (["--times", "3", "--delta", "0"], "--delta 0")):
        bad = runner.invoke(app, ["privacy-eps", "--zeta", "0.4", *args])
        assert bad.exit_code == 2 and expected in bad.output


def test_clopper_pearson_against_known_values() -> None:
    low, high = clopper_pearson(5, 10, 0.025)  # the textbook two-sided 95% interval for 5 of 10
    assert (low, high) == (pytest.approx(0.1871, abs=1e-4), pytest.approx(0.8129, abs=1e-4))
    assert clopper_pearson(0, 10, 0.05)[0] == 0.0 and clopper_pearson(10, 10, 0.05)[1] == 1.0


def test_the_audit_passes_the_real_mechanism(experiments: Experiments) -> None:
    result = audit(experiments, 0.4, 20_000, 0.95)
    assert not result.violated and 1.5 < result.lower_bound <= result.claimed
    assert result.counts["0"][0] > 14_000 and result.counts["1"][1] > 14_000  # truthful answers dominate


def test_the_audit_catches_a_mechanism_that_lies_half_as_often(monkeypatch: pytest.MonkeyPatch) -> None:
    real = algos.ppdac.randomized_response

    def broken(answers: torch.Tensor, zeta: float, generator: torch.Generator) -> torch.Tensor:
        return real(answers, zeta / 2, generator)

    monkeypatch.setattr(algos.ppdac, "randomized_response", broken)
    result = runner.invoke(app, ["privacy-audit", "--zeta", "0.4", "--samples", "20000"])
    assert result.exit_code == 1 and "VIOLATED" in result.output


def drive(server, updates: int) -> list:  # type: ignore[no-untyped-def]
    """Register rollouts of 25 steps x 4 copies and draw after each, as PPDAC does; the draws (or None)."""
    draws = []
    for u in range(updates):
        server.register((np.arange(25)[:, None] + 25 * u) * 4 + np.arange(4))
        draws.append(server.draw_pairs())
    return draws


def test_without_a_budget_the_server_draws_exactly_as_before() -> None:
    plain, unlimited = TrajectoryServer(4, 400, 10, 8, seed=3), TrajectoryServer(4, 400, 10, 8, seed=3, cap=math.inf)
    for a, b in zip(drive(plain, 12), drive(unlimited, 12), strict=True):
        assert (a is None and b is None) or np.array_equal(a, b)


def test_the_server_never_draws_a_trajectory_past_its_cap() -> None:
    server = TrajectoryServer(4, 400, 10, 12, seed=3, cap=2)  # 24 drawn per update, 10 new trajectories x 2
    draws = drive(server, 30)
    assert server.histogram()[3:].sum() == 0 and server.retired_by_budget == server.histogram()[2]
    assert draws[-1] is not None and any(d is None for d in draws[3:])  # out of fresh trajectories at times


@settings(max_examples=15, deadline=None)
@given(zeta=st.sampled_from([0.3, 0.5, 0.8, 0.95]), budget=st.floats(1.5, 20.0), pairs=st.integers(1, 16),
       capacity=st.integers(200, 2000), updates=st.integers(5, 60))
def test_no_trajectory_ever_spends_more_than_the_budget(
    zeta: float, budget: float, pairs: int, capacity: int, updates: int
) -> None:
    cap = most_answers_within(zeta, budget)
    server = TrajectoryServer(4, capacity, 10, pairs, seed=1, cap=cap)
    drive(server, updates)
    assert server.most_ranked <= cap and pld_epsilon(zeta, server.most_ranked) <= budget


def test_a_budgeted_run_records_what_it_retired_and_stacks_with_no_other(
    experiments: Experiments, db_url: str
) -> None:
    configs = [experiments.resolve("ppdac", "coin2", {"steps": 8000, "eval_every": 8000, "eval_episodes": 4,
                                                      "zeta": 0.8, "max_epsilon": 2.0, "seed": s}) for s in (1, 2)]
    assert group_key(configs[0]) != group_key(configs[1])
    (result,) = train_group(configs[:1], Database(db_url))
    account = Database(db_url).run(result.run_id).privacy[0]
    cap = most_answers_within(0.8, 2.0)
    assert max(int(k) for k in account.histogram) == account.most_ranked == cap
    assert account.tight_epsilon <= 2.0 and account.budget_retired == account.histogram[str(cap)] > 0


def test_a_budget_that_allows_no_answer_is_refused(experiments: Experiments) -> None:
    """By the run's own accountant: with a large δ one answer fits the tight budget but not basic composition's."""
    with pytest.raises(ConfigError, match="max_epsilon = 1 allows no answer; allowed: max_epsilon >= 1.705"):
        experiments.resolve("ppdac", "coin2", {"zeta": 0.4, "max_epsilon": 1.0})
    at_half = {"zeta": 0.4, "max_epsilon": 1.0, "delta": 0.5}  # ε(0.5) of one answer is 0.56 tight, 1.70 basic
    assert experiments.resolve("ppdac", "coin2", at_half).params.max_epsilon == 1.0
    with pytest.raises(ConfigError, match="allowed: max_epsilon >= 1.705, the ε of one answer at zeta = 0.4 .basic"):
        experiments.resolve("ppdac", "coin2", {**at_half, "accountant": "basic"})


def test_privacy_spent_reads_the_recorded_tight_epsilon() -> None:
    from ppdac_core.records.report import privacy_spent
    from ppdac_core.records.storage import PrivacyAccount, Run

    def run(zeta: float, tight: float | None) -> Run:
        return Run(privacy=[PrivacyAccount(agent=0, zeta=zeta, rankings=1, most_ranked=1, tight_epsilon=tight)])

    assert privacy_spent(run(0.4, 12.5)) == 12.5 and privacy_spent(run(0.0, None)) == math.inf
    assert math.isnan(privacy_spent(Run(privacy=[]))) and math.isnan(privacy_spent(run(0.4, None)))


@pytest.mark.slow
def test_reproduce_privacy_utility_draws_score_against_epsilon(db_url: str, tmp_path) -> None:  # type: ignore[no-untyped-def]
    args = ["reproduce", "privacy-utility", "--steps", "1100", "--seeds", "1", "--workers", "2",
            "--out", str(tmp_path), "--db", db_url]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    [sweep] = Database(db_url).sweeps()
    png = tmp_path / f"sweep-{sweep.id}-zeta-privacy-utility.png"
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 20_000
    again = tmp_path / "again"  # `plot` draws it too, from the database alone
    assert runner.invoke(app, ["plot", "--sweep", str(sweep.id), "--out", str(again), "--db", db_url]).exit_code == 0
    assert sorted(p.name for p in again.glob("*.png")) == [f"sweep-{sweep.id}-zeta-privacy-utility.png",
                                                           f"sweep-{sweep.id}-zeta.png"]
    spent = {round(a.zeta, 1): a.tight_epsilon for r in Database(db_url).runs() for a in r.privacy[:1]}
    assert spent[0.0] is None and spent[1.0] == 0.0 and spent[0.8] < spent[0.4] < spent[0.2]


def test_the_budget_is_charged_by_the_chosen_accountant(experiments: Experiments) -> None:
    assert most_answers_within(0.8, 10.0, accountant="basic") == 17  # 17 x 0.5596 = 9.51; 18 answers cost 10.07
    assert most_answers_within(0.8, 10.0, accountant="pld") == 19  # the tight accountant allows more
    assert most_answers_within(0.8, 10.0, accountant="pld") >= most_answers_within(0.8, 10.0, accountant="rdp") >= 17
    with pytest.raises(ConfigError, match="accountant = 'exact'; allowed"):
        experiments.resolve("ppdac", "coin2", {"accountant": "exact"})


def test_the_smallest_zeta_still_has_a_finite_epsilon() -> None:
    """(3 − 2ζ)/ζ overflows below about 1e-308: the logarithm of the quotient read ∞ for a finite ε."""
    assert epsilon(5e-324) == pytest.approx(math.log(3) - math.log(5e-324))
    assert math.isfinite(epsilon(SMALLEST_ZETA))


def test_no_accountant_prints_more_than_basic_composition() -> None:
    """Near ζ = 1 one answer's ε is 3e-10 and the PLD's discretisation alone gave 0.15 for 4,096 of them."""
    raw = pld_bound(0.9999999999, MOST_ANSWERS)
    basic = composed_epsilon(0.9999999999, MOST_ANSWERS)
    assert raw > basic and pld_epsilon(0.9999999999, MOST_ANSWERS) == basic
    assert pld_epsilon(0.4, 100) == pld_bound(0.4, 100) < composed_epsilon(0.4, 100)


def test_a_huge_budget_is_settled_without_composing_thousands_of_answers() -> None:
    pld_bound.cache_clear()
    assert most_answers_within(0.4, 1e9) == math.inf
    assert pld_bound.cache_info().currsize == 0, "basic composition settles it"
    most = most_answers_within(0.4, 30.0)
    assert pld_bound.cache_info().currsize < 12, "a doubling then a bisection of small counts"
    assert pld_epsilon(0.4, most) <= 30.0 < pld_epsilon(0.4, most + 1), "the last count within it (ε grows with it)"


@pytest.mark.parametrize(("args", "expected"), [
    (["--zeta", "5e-324"], "--zeta 4.94066e-324; allowed: 0, or a number from 1e-300 to 1"),
    (["--zeta", "0.4", "--times", "4097"], "--times 4097; allowed: an integer from 1 to 4,096"),
])
def test_privacy_figures_beyond_the_accountants_are_refused(args: list[str], expected: str) -> None:
    refused(invoke("privacy-eps", *args), expected)


def test_privacy_figures_at_the_edges_are_finite_and_marked() -> None:
    result = invoke("privacy-eps", "--zeta", "1e-300", "--zeta", "0.9999999999", "--times", "3")
    assert result.exit_code == 0 and "Traceback" not in result.output
    rows = [line for line in result.stdout.splitlines() if line.startswith("│")]
    assert len(rows) == 2 and not any("∞" in row for row in rows)
    assert all("*" in row for row in rows), "each shows basic composition where it is the smaller, and says so"
