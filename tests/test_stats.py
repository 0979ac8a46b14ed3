"""Statistics over seeds against values worked out by hand or by scipy directly, on small fixed data."""

from itertools import pairwise
import math
import re

import numpy as np
import pytest
from scipy import stats as sp

from ppdac_core.maths import stats
from ppdac_core.records.report import Group, ReportError, curve, seed_scores, summarize
from ppdac_core.maths.stats import (
    BOOTSTRAP_SEED,
    DRAWN_SPLITS,
    RESAMPLES,
    T_975,
    Estimator,
    compare,
    iqm,
    permutation_p_value,
    probability_of_improvement,
    profile,
    t_interval,
    t_quantile,
)
from tests.test_report import make_run


def scipy_bounds(samples: tuple, statistic, method: str = "percentile") -> tuple[float, float]:
    """What scipy's bootstrap gives with the settings ppdac uses, called directly."""
    ci = sp.bootstrap(samples, statistic, confidence_level=0.95, n_resamples=RESAMPLES, method=method,
                      rng=np.random.default_rng(BOOTSTRAP_SEED)).confidence_interval
    return float(ci.low), float(ci.high)


def column(values: list[float]) -> np.ndarray:
    return np.array(values, dtype=float)[:, None]


def test_iqm_cuts_a_quarter_at_each_end() -> None:
    assert iqm(np.array([1.0, 2.0, 3.0, 4.0])) == 2.5  # middle two: 2, 3
    assert iqm(np.array([1.0, 2, 3, 4, 5, 6, 7, 100])) == 4.5  # the outlier seed is cut: mean of 3, 4, 5, 6
    assert iqm(np.array([0.0, 30.0, 30.0])) == 20.0  # three seeds: int(0.75) = 0 cut, the mean
    assert iqm(np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [50.0, 8.0]])).tolist() == [2.5, 0.0]


def test_median_with_ties_and_the_mean_t_interval() -> None:
    center, low, high = Estimator("median", "bootstrap")(column([1.0, 1.0, 2.0]))
    assert center[0] == 1.0
    center, low, high = Estimator()(column([1.0, 2.0, 6.0]))
    mean, half = t_interval([1.0, 2.0, 6.0])
    assert (center[0], low[0], high[0]) == pytest.approx((mean, mean - half, mean + half))
    assert high[0] - center[0] == pytest.approx(4.3027 * math.sqrt(7) / math.sqrt(3))


@pytest.mark.parametrize("stat, method", [("mean", "bootstrap"), ("iqm", "bootstrap"), ("median", "bootstrap"), ("iqm", "bca")])
def test_bootstrap_bounds_are_scipys(stat: str, method: str) -> None:
    seeds = [0.0, 14.0, 15.5, 15.0, 16.0, 30.0, 14.5, 15.0]  # one seed in a zero-reward basin, one outlier above
    statistic = {"mean": np.mean, "median": np.median, "iqm": iqm}[stat]
    center, low, high = Estimator(stat, method)(column(seeds))
    assert center[0] == pytest.approx(float(statistic(np.array(seeds))))
    expected = scipy_bounds((np.array(seeds),), statistic, {"bootstrap": "percentile", "bca": "BCa"}[method])
    assert (low[0], high[0]) == pytest.approx(expected)
    assert low[0] <= center[0] <= high[0]


def test_each_column_is_its_own_sample() -> None:
    values = np.array([[0.0, 5.0], [30.0, 5.0], [31.0, 6.0], [12.0, 7.0], [16.0, 2.0]])
    center, low, high = Estimator("iqm", "bootstrap")(values)
    for j in range(2):
        assert (low[j], high[j]) == pytest.approx(scipy_bounds((values[:, j],), iqm))
    agreed = np.column_stack([np.full(5, 4.0), values[:, 1]])  # five seeds that agree: no width, and no bootstrap
    center, low, high = Estimator("iqm", "bootstrap")(agreed)
    assert (low[0], high[0]) == (4.0, 4.0) and (low[1], high[1]) == pytest.approx(scipy_bounds((values[:, 1],), iqm))


def test_a_bootstrap_of_fewer_than_five_seeds_is_said_to_be_their_range() -> None:
    """With 3 seeds every resample of a single seed has probability 1/27 > 2.5%: the percentile bounds are the lowest
    and highest seed, so the range is given, and named, for what it is; the t interval is unaffected."""
    four = column([1.0, 9.0, 4.0, 6.0])
    for estimator in (Estimator("iqm", "bootstrap"), Estimator("mean", "bca")):
        assert [float(v[0]) for v in estimator(four)[1:]] == [1.0, 9.0]
        assert estimator.interval_for(4) == "range" and estimator.interval_for(5) == estimator.interval
        assert estimator.band_for(4).startswith("seed range where fewer than 5 seeds, else 95% ")
        assert estimator.band_for(5) == estimator.band
    assert Estimator().interval_for(3) == "t" and Estimator().band_for(3) == "95% Student-t interval"
    mean, half = t_interval([1.0, 9.0, 4.0, 6.0])
    assert float(Estimator()(four)[1][0]) == pytest.approx(mean - half) and mean - half < 1.0


@pytest.mark.parametrize("estimator", [Estimator(), Estimator("iqm", "bootstrap"), Estimator("median", "bca")])
def test_one_seed_has_no_interval_and_equal_seeds_one_of_no_width(estimator: Estimator) -> None:
    center, low, high = estimator(column([7.0]))
    assert center[0] == 7.0 and math.isnan(low[0]) and math.isnan(high[0])
    center, low, high = estimator(column([4.0, 4.0, 4.0]))
    assert (center[0], low[0], high[0]) == (4.0, 4.0, 4.0)


def test_bad_choices_are_refused_with_what_is_allowed() -> None:
    with pytest.raises(ValueError, match="--interval t with --stat iqm: the Student-t interval is the mean's; allowed: bootstrap, bca"):
        Estimator("iqm", "t")
    with pytest.raises(ValueError, match="--stat 'mode'; allowed: mean, median, iqm"):
        Estimator("mode")
    with pytest.raises(ValueError, match="--interval 'wild'; allowed: t, bootstrap, bca"):
        Estimator("mean", "wild")
    assert Estimator.choose("iqm") == Estimator("iqm", "bootstrap") and Estimator.choose() == Estimator("mean", "t")


def test_probability_of_improvement_counts_ties_half() -> None:
    # Pairs (a, b): (1,0) (2,0) (3,0) (3,2) win, (2,2) ties, the other four lose: (4 + 0.5) / 9.
    assert probability_of_improvement(np.array([1.0, 2.0, 3.0]), np.array([0.0, 2.0, 5.0])) == pytest.approx(0.5)
    assert probability_of_improvement(np.array([3.0, 4.0]), np.array([1.0, 2.0, 2.0])) == 1.0
    assert probability_of_improvement(np.array([2.0, 2.0]), np.array([2.0])) == 0.5


def test_compare_gives_each_side_the_difference_and_p_improvement_as_scipy_does() -> None:
    a, b = [30.0, 31.0, 0.0, 29.0], [15.0, 16.0, 14.0]
    result = compare(a, b, Estimator("iqm", "bootstrap"))
    assert result.a[0] == pytest.approx(29.5) and result.b[0] == pytest.approx(15.0)
    assert result.difference[0] == pytest.approx(14.5)
    assert result.difference[1:] == pytest.approx(scipy_bounds(
        (np.array(a), np.array(b)), lambda x, y, axis: iqm(x, axis) - iqm(y, axis)))
    assert result.improvement[0] == pytest.approx(9 / 12)  # the seed at 0 loses to all three of B
    assert result.improvement[1:] == pytest.approx(scipy_bounds((np.array(a), np.array(b)), probability_of_improvement))


def test_the_permutation_p_value_counts_the_splits_of_the_pooled_seeds() -> None:
    """Hand-counted: pooled 3, 5, 1, 4 rank 2, 4, 1, 3; A = {3, 5} has rank sum 6, and of the 6 two-seed sides
    {1,2} 3, {1,3} 4, {1,4} 5, {2,3} 5, {2,4} 6, {3,4} 7, two reach 6."""
    assert permutation_p_value(np.array([3.0, 5.0]), np.array([1.0, 4.0])) == (pytest.approx(2 / 6), 6, True)
    apart = compare([10.0, 11.0, 12.0], [1.0, 2.0, 3.0], Estimator())
    assert (apart.p_value, apart.splits, apart.exact) == (pytest.approx(1 / 20), 20, True)  # the least 3 vs 3 allow
    assert compare([1.0, 2.0, 3.0], [10.0, 11.0, 12.0], Estimator()).p_value == 1.0
    assert compare([1.0, 1.0], [1.0, 1.0], Estimator()).p_value == 1.0  # ties: every split is as extreme
    assert permutation_p_value(np.array([2.0, 1.0]), np.array([1.0, 0.0]))[0] == pytest.approx(2 / 6)  # mid-ranks
    drawn = permutation_p_value(np.arange(12.0, 24.0), np.arange(12.0))  # C(24, 12) > MOST_SPLITS: sampled
    # exactly 1 / C(24, 12) = 3.7e-7; no draw of 10^5 meets a split that extreme, and the observed one counts
    assert drawn == (1 / (DRAWN_SPLITS + 1), DRAWN_SPLITS, False)



def test_a_sampled_permutation_p_value_is_near_the_exact_one(monkeypatch: pytest.MonkeyPatch) -> None:
    a, b = np.array([3.0, 5.0, 8.0, 2.0, 9.0]), np.array([1.0, 4.0, 6.0, 0.5, 7.5])
    exact, splits, is_exact = permutation_p_value(a, b)
    assert (splits, is_exact) == (252, True) and 0.1 < exact < 0.5
    monkeypatch.setattr(stats, "MOST_SPLITS", 252)
    assert permutation_p_value(a, b) == (exact, 252, True)  # exactly as many splits as it enumerates: all of them
    monkeypatch.setattr(stats, "MOST_SPLITS", 251)
    drawn, splits, is_exact = permutation_p_value(a, b)
    assert (splits, is_exact) == (DRAWN_SPLITS, False) and drawn == pytest.approx(exact, abs=0.005)
    assert permutation_p_value(a, b)[0] == drawn  # drawn with a fixed seed: the same p every time


def test_compare_with_t_uses_welchs_interval_for_the_difference() -> None:
    a, b = [30.0, 31.0, 0.0], [15.0, 16.0, 14.0]
    result = compare(a, b, Estimator())
    ci = sp.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    assert result.difference == pytest.approx((np.mean(a) - 15.0, ci.low, ci.high))
    assert result.a[1:] == pytest.approx((np.mean(a) - t_interval(a)[1], np.mean(a) + t_interval(a)[1]))


def test_compare_with_one_seed_or_all_equal_seeds() -> None:
    one = compare([5.0], [1.0, 2.0], Estimator("iqm", "bootstrap"))
    assert one.improvement[0] == 1.0 and math.isnan(one.improvement[1]) and math.isnan(one.difference[2])
    same = compare([3.0, 3.0], [3.0, 3.0, 3.0], Estimator("iqm", "bootstrap"))
    assert same.difference == (0.0, 0.0, 0.0) and same.improvement == (0.5, 0.5, 0.5)
    for estimator in (Estimator(), Estimator("mean", "bca")):  # Welch's and BCa intervals are nan on such data
        apart = compare([3.0, 3.0], [1.0, 1.0, 1.0], estimator)
        assert apart.difference == (2.0, 2.0, 2.0) and apart.improvement == (1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="^compare needs at least one score on each side$"):
        compare([], [1.0], Estimator())
    with pytest.raises(ValueError, match="^t_interval needs at least one value$"):
        t_interval([])


@pytest.mark.parametrize("values", [np.array([1.0, 2.0]), np.empty((0, 3))])
def test_an_estimator_takes_seeds_by_points_with_at_least_one_seed(values: np.ndarray) -> None:
    message = f"values of shape {values.shape}; allowed: (seeds >= 1, points)"
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        Estimator()(values)


def test_profile_is_the_fraction_above_each_threshold_with_scipys_band() -> None:
    scores = [0.0, 10.0, 10.0, 20.0, 30.0]
    fraction, low, high = profile(scores, [-1.0, 5.0, 10.0, 35.0])
    assert fraction.tolist() == [1.0, 0.8, 0.4, 0.0]  # a score at the threshold is not above it
    assert (low[0], high[0], low[3], high[3]) == (1.0, 1.0, 0.0, 0.0)
    assert (low[1], high[1]) == pytest.approx(scipy_bounds((np.array([0.0, 1.0, 1.0, 1.0, 1.0]),), np.mean))
    few = profile(scores[:4], [5.0])  # four runs: the band is their range
    assert [float(v[0]) for v in few] == [0.75, 0.0, 1.0]


def test_auc_is_the_average_return_over_the_steps_and_final_the_last_evaluations() -> None:
    # Trapezoids over steps 0, 10, 20 with returns 0, 10, 10: area 50 + 100 = 150 over 20 steps.
    group = Group("iac", "coin2", None, None, (make_run("iac", {0: 0.0, 10: 10.0, 20: 10.0}), make_run("iac", {5: 4.0})))
    assert seed_scores(group, "auc") == (7.5, 4.0)
    assert seed_scores(group, "final", last=2) == (10.0, 4.0)
    with pytest.raises(ReportError, match="--metric 'best'; allowed: final, auc"):
        seed_scores(group, "best")


def test_summary_and_curve_take_the_estimator() -> None:
    runs = tuple(make_run("ppdac", {0: v, 1: v}) for v in (0.0, 30.0, 31.0, 29.0))
    group = Group("ppdac", "coin2", None, None, runs)
    summary = summarize(group, estimator=Estimator("iqm", "bootstrap"))
    assert summary.center == pytest.approx(29.5) and summary.estimator.stat == "iqm"
    assert (summary.low, summary.high) == pytest.approx(scipy_bounds((np.array([0.0, 30.0, 31.0, 29.0]),), iqm))
    c = curve(group, Estimator("median", "bootstrap"))
    assert c.center == [29.5, 29.5] and c.low[0] == c.low[1]


def test_t_quantile_is_scipys_to_the_tables_rounding_then_to_the_expansions_error() -> None:
    """The table (4 decimals) up to its last row, which is its own value and not the expansion's;
    beyond it the Cornish-Fisher expansion, within 2e-6 of scipy (its largest error is 1.75e-6)."""
    for df in range(1, len(T_975) + 1):
        assert abs(t_quantile(df) - sp.t.ppf(0.975, df)) <= 5e-5
    assert t_quantile(len(T_975)) == T_975[-1] == 2.0423
    assert max(abs(t_quantile(df) - sp.t.ppf(0.975, df)) for df in range(len(T_975) + 1, 2000)) < 2e-6
    with pytest.raises(ValueError, match=r"degrees of freedom = 0; allowed: an integer >= 1"):
        t_quantile(0)
    assert t_quantile(1) == pytest.approx(12.706, abs=1e-3)
    assert t_quantile(2) == pytest.approx(4.303, abs=1e-3)
    assert t_quantile(30) == pytest.approx(2.042, abs=1e-3)
    # Past the table: the expansion continues it smoothly toward 1.96.
    assert t_quantile(31) == pytest.approx(2.0395, abs=1e-4)
    assert t_quantile(120) == pytest.approx(1.9799, abs=1e-4)
    quantiles = [t_quantile(df) for df in range(1, 200)]
    assert all(a > b for a, b in pairwise(quantiles)) and quantiles[-1] > 1.96


def test_compare_edges_one_seed_on_either_side_two_seeds_and_one_side_constant() -> None:
    """One seed on the second side leaves the intervals nan as on the first; two seeds a side are enough
    for them; one constant side is not a degenerate comparison (only both constant is); BCa is BCa."""
    one_b = compare([1.0, 2.0], [5.0], Estimator("iqm", "bootstrap"))
    assert one_b.improvement[0] == 0.0 and math.isnan(one_b.improvement[1]) and math.isnan(one_b.difference[1])
    two = compare([1.0, 2.0], [0.0, 0.5], Estimator())
    ci = sp.ttest_ind([1.0, 2.0], [0.0, 0.5], equal_var=False).confidence_interval(0.95)
    assert two.difference == pytest.approx((1.25, ci.low, ci.high))
    a, b = [3.0, 3.0, 3.0], [1.0, 2.0, 4.0]
    for x, y in ((a, b), (b, a)):
        half = compare(x, y, Estimator("mean", "bootstrap"))
        assert half.difference[1] < half.difference[0] < half.difference[2]
        assert half.improvement[1] < half.improvement[2]
    a, b = [30.0, 31.0, 0.0, 29.0, 27.0], [15.0, 16.0, 14.0, 18.0]
    bca = compare(a, b, Estimator("mean", "bca"))
    assert bca.difference[1:] == pytest.approx(scipy_bounds(
        (np.array(a), np.array(b)), lambda x, y, axis: np.mean(x, axis) - np.mean(y, axis), "BCa"))
    assert bca.difference[1:] != pytest.approx(scipy_bounds(
        (np.array(a), np.array(b)), lambda x, y, axis: np.mean(x, axis) - np.mean(y, axis)))
