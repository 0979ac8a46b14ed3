"""Statistics over seeds a reviewer accepts (docs/evaluation.md): mean, median and IQM with t or bootstrap intervals.

The paper's statistic is the mean over seeds with a Student-t interval. With
three seeds and one of them stuck in a poor basin that band spans most of
the plot, so Agarwal et al. ("Deep RL at the edge of the statistical
precipice") recommend the interquartile mean (IQM), percentile bootstrap
intervals, probabilities of improvement and performance profiles. Every
bootstrap here is scipy's (`scipy.stats.bootstrap`) with a fixed seed, so a
figure drawn twice is the same figure; two-sample statistics resample each
side within itself (stratified by side, as rliable does by task).

Arrays are (seeds, points): one row per seed, one column per evaluation step
(or per threshold, per curve), and every statistic is taken down the seeds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from itertools import combinations
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from types import ModuleType

T_975 = (
    12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281,
    2.2010, 2.1788, 2.1604, 2.1448, 2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860,
    2.0796, 2.0739, 2.0687, 2.0639, 2.0595, 2.0555, 2.0518, 2.0484, 2.0452, 2.0423,
)
"""0.975 quantiles of Student's t for 1 to 30 degrees of freedom."""
Z_975 = 1.959963984540054
CONFIDENCE = 0.95
RESAMPLES = 10_000
"""Bootstrap resamples for a number in a table: its bounds move by well under 1% of the spread with another seed."""
CURVE_RESAMPLES = 2_000
"""Bootstrap resamples at each step of a curve: a band drawn at a thousand steps needs less, and costs 5 times less."""
BOOTSTRAP_SEED = 0
"""Fixed, so that a table or figure drawn twice from the same runs is the same."""
FEWEST_BOOTSTRAP_SEEDS = 5
"""Below this a bootstrap's "95%" interval is the seed range in all but name (3 seeds: every resample of one seed
has probability 1/27 > 2.5%, so the percentile bounds are the lowest and highest seed), so the range is reported
as what it is."""
MOST_SPLITS = 200_000
"""Splits of the pooled seeds a permutation test enumerates (10 seeds against 10 have 184,756)."""
DRAWN_SPLITS = 100_000
"""Splits it draws where there are more: the p-value is then within about 0.003 of the exact one."""

STATS = ("mean", "median", "iqm")
INTERVALS = ("t", "bootstrap", "bca")
"""t: Student-t (the mean only); bootstrap: percentile bootstrap; bca: bias-corrected and accelerated bootstrap."""
STAT_NAMES = {"mean": "mean", "median": "median", "iqm": "IQM"}
INTERVAL_NAMES = {"t": "Student-t interval", "bootstrap": "percentile bootstrap", "bca": "BCa bootstrap"}
SCIPY_METHODS = {"bootstrap": "percentile", "bca": "BCa"}


def t_quantile(df: int) -> float:
    """Two-sided 95% quantile of Student's t; beyond the table a Cornish-Fisher expansion (error < 1e-5)."""
    if df < 1:
        raise ValueError(f"degrees of freedom = {df}; allowed: an integer >= 1")
    if df <= len(T_975):
        return T_975[df - 1]
    z = Z_975
    return (
        z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)
        + (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / (384 * df**3)
    )


def t_interval(values: Sequence[float]) -> tuple[float, float]:
    """Mean and half-width of the 95% Student-t interval.

    One value gives a nan half-width: a single seed says nothing about the
    spread, and a zero-width band would claim certainty.
    """
    if len(values) == 0:
        raise ValueError("t_interval needs at least one value")
    mean = float(np.mean(values))
    if len(values) == 1:
        return mean, math.nan
    return mean, t_quantile(len(values) - 1) * float(np.std(values, ddof=1)) / math.sqrt(len(values))


def _scipy_stats() -> ModuleType:
    """scipy.stats, imported when first needed: it takes a good part of a second, and most commands never use it."""
    from scipy import stats

    return stats


def iqm(values: np.ndarray, axis: int = 0) -> np.ndarray:
    """Interquartile mean: the mean of the middle half, a quarter cut at each end (rliable's; 3 seeds cut none)."""
    return _scipy_stats().trim_mean(values, 0.25, axis=axis)


STATISTICS: dict[str, Callable[..., np.ndarray]] = {"mean": np.mean, "median": np.median, "iqm": iqm}


@dataclass(frozen=True)
class Estimator:
    """Which statistic over seeds and which 95% interval: the choice `--stat` and `--interval` make."""

    stat: str = "mean"
    interval: str = "t"

    def __post_init__(self) -> None:
        if self.stat not in STATS:
            raise ValueError(f"--stat {self.stat!r}; allowed: {', '.join(STATS)}")
        if self.interval not in INTERVALS:
            raise ValueError(f"--interval {self.interval!r}; allowed: {', '.join(INTERVALS)}")
        if self.interval == "t" and self.stat != "mean":
            raise ValueError(f"--interval t with --stat {self.stat}: the Student-t interval is the mean's; allowed: bootstrap, bca")

    @classmethod
    def choose(cls, stat: str = "mean", interval: str | None = None) -> Estimator:
        """The paper's t-interval for the mean, a percentile bootstrap for the others, unless `interval` says."""
        return cls(stat, interval or ("t" if stat == "mean" else "bootstrap"))

    @property
    def name(self) -> str:
        return STAT_NAMES[self.stat]

    @property
    def band(self) -> str:
        """How the interval is named in titles: "95% Student-t interval"."""
        return f"{CONFIDENCE:.0%} {INTERVAL_NAMES[self.interval]}"

    def range_only(self, seeds: int) -> bool:
        """Whether `seeds` are too few for this interval, which then reports the seeds' range instead."""
        return self.interval != "t" and seeds < FEWEST_BOOTSTRAP_SEEDS

    def band_for(self, seeds: int) -> str:
        """The interval's name where the fewest seeds of a figure or table are `seeds`."""
        if self.range_only(seeds):
            return f"seed range where fewer than {FEWEST_BOOTSTRAP_SEEDS} seeds, else {self.band}"
        return self.band

    def interval_for(self, seeds: int) -> str:
        """The interval a row of `seeds` seeds has, as a CSV names it: t, bootstrap, bca, or range."""
        return "range" if self.range_only(seeds) else self.interval

    def __call__(self, values: np.ndarray, resamples: int = RESAMPLES) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Statistic, lower and upper bound of each column of a (seeds, points) array.

        One seed has nan bounds (nothing is known of the spread); a column
        whose seeds all agree has its value as both bounds (every resample,
        and the t-interval, agree). A bootstrap of fewer than
        FEWEST_BOOTSTRAP_SEEDS seeds gives the lowest and highest seed.
        """
        values = np.asarray(values, dtype=float)
        if values.ndim != 2 or values.shape[0] == 0:
            raise ValueError(f"values of shape {values.shape}; allowed: (seeds >= 1, points)")
        center = np.asarray(STATISTICS[self.stat](values, axis=0), dtype=float)
        low, high = np.full_like(center, math.nan), np.full_like(center, math.nan)
        if values.shape[0] == 1:
            return center, low, high
        if self.interval == "t":
            half = t_quantile(values.shape[0] - 1) * values.std(axis=0, ddof=1) / math.sqrt(values.shape[0])
            return center, center - half, center + half
        if self.range_only(values.shape[0]):
            return center, values.min(axis=0), values.max(axis=0)
        same = np.all(values == values[:1], axis=0)
        low[same], high[same] = center[same], center[same]
        if not same.all():
            low[~same], high[~same] = bootstrap((values[:, ~same],), STATISTICS[self.stat], self.interval, resamples)
        return center, low, high


def bootstrap(
    samples: tuple[np.ndarray, ...], statistic: Callable[..., np.ndarray], interval: str = "bootstrap",
    resamples: int = RESAMPLES,
) -> tuple[np.ndarray, np.ndarray]:
    """95% bounds of `statistic` by scipy's bootstrap, each sample resampled on its own down axis 0."""
    result = _scipy_stats().bootstrap(
        samples, statistic, axis=0, vectorized=True, paired=False, confidence_level=CONFIDENCE,
        n_resamples=resamples, method=SCIPY_METHODS[interval], rng=np.random.default_rng(BOOTSTRAP_SEED),
    )
    return np.asarray(result.confidence_interval.low), np.asarray(result.confidence_interval.high)


def probability_of_improvement(a: np.ndarray, b: np.ndarray, axis: int = 0) -> np.ndarray:
    """P(A > B): the chance a random seed of A scores above a random seed of B, ties counting half.

    This is the Mann-Whitney U statistic over the n·m pairs, divided by n·m.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return _scipy_stats().mannwhitneyu(a, b, axis=axis).statistic / (a.shape[axis] * b.shape[axis])


@dataclass(frozen=True)
class Comparison:
    """Two sides' scores over seeds: each side's statistic with its interval, their difference and P(A > B)."""

    a: tuple[float, float, float]
    """A's statistic, lower and upper bound."""
    b: tuple[float, float, float]
    difference: tuple[float, float, float]
    """Statistic of A minus statistic of B, with a bootstrap interval (Welch's t-interval for the mean with t)."""
    improvement: tuple[float, float, float]
    """P(A > B) with its percentile bootstrap interval (rliable's choice, whatever the sides' interval)."""
    p_value: float
    """One-sided permutation p-value of P(A > B) (`permutation_p_value`)."""
    splits: int
    """How many splits of the pooled seeds the p-value counts over: all of them when `exact`, else a sample."""
    exact: bool


def compare(a: Sequence[float], b: Sequence[float], estimator: Estimator) -> Comparison:
    """Compare per-seed scores `a` and `b`; a side of one seed leaves the intervals that need its spread nan."""
    xa, xb = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if len(xa) == 0 or len(xb) == 0:
        raise ValueError("compare needs at least one score on each side")
    sides = [tuple(float(v[0]) for v in estimator(x[:, None])) for x in (xa, xb)]
    stat = STATISTICS[estimator.stat]
    difference = float(stat(xa) - stat(xb))
    improvement = float(probability_of_improvement(xa, xb))
    if len(xa) < 2 or len(xb) < 2:
        diff_bounds = poi_bounds = (math.nan, math.nan)
    elif np.all(xa == xa[0]) and np.all(xb == xb[0]):
        diff_bounds, poi_bounds = (difference, difference), (improvement, improvement)
    else:
        if estimator.interval == "t":
            ci = _scipy_stats().ttest_ind(xa, xb, equal_var=False).confidence_interval(CONFIDENCE)
            diff_bounds = (float(ci.low), float(ci.high))
        else:
            def difference_of(x: np.ndarray, y: np.ndarray, axis: int) -> np.ndarray:
                return stat(x, axis=axis) - stat(y, axis=axis)

            diff_bounds = _bounds(bootstrap((xa, xb), difference_of, estimator.interval))
        poi_bounds = _bounds(bootstrap((xa, xb), probability_of_improvement, "bootstrap"))
    p_value, splits, exact = permutation_p_value(xa, xb)
    return Comparison(
        sides[0], sides[1], (difference, *diff_bounds), (improvement, *poi_bounds),  # type: ignore[arg-type]
        p_value, splits, exact,
    )


def permutation_p_value(a: np.ndarray, b: np.ndarray) -> tuple[float, int, bool]:
    """How likely a P(A > B) at least this large is when the seeds' side does not matter: the share of the ways
    of splitting the pooled scores into sides of len(a) and len(b) whose P(A > B) is at least the observed one.

    Exact over every split up to MOST_SPLITS of them (3 seeds against 3 have 20, so p is never below 0.05);
    beyond, over DRAWN_SPLITS drawn with a fixed seed and the observed split, which a draw may miss: a p of 0
    would claim what no sample of splits can show. P(A > B) of a split is its Mann-Whitney U / (n m),
    with ties counting half, i.e. A's sum of mid-ranks less n(n+1)/2: splits are compared by that rank sum.
    Returns the p-value, the number of splits and whether they were all of them.
    """
    n, pooled = len(a), np.concatenate([a, b])
    ranks = _scipy_stats().rankdata(pooled)
    observed = ranks[:n].sum()
    total = math.comb(len(pooled), n)
    if total <= MOST_SPLITS:
        chosen = np.array(list(combinations(range(len(pooled)), n)), dtype=np.intp).reshape(total, n)
    else:
        draws = np.random.default_rng(BOOTSTRAP_SEED).random((DRAWN_SPLITS, len(pooled)))
        chosen = np.argsort(draws, axis=1)[:, :n]
    sums = ranks[chosen].sum(axis=1)
    at_least = np.count_nonzero(sums >= observed)  # sums of mid-ranks are halves: exact in floating point
    if total <= MOST_SPLITS:
        return float(at_least / total), total, True
    return float((at_least + 1) / (len(sums) + 1)), len(sums), False


def _bounds(bounds: tuple[np.ndarray, np.ndarray]) -> tuple[float, float]:
    return float(bounds[0]), float(bounds[1])


def profile(scores: Sequence[float], thresholds: Sequence[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Performance profile: the fraction of runs scoring above each threshold, with 95% percentile bootstrap bounds.

    One run has nan bounds; a threshold every run is above (or none is) has a band of no width.
    """
    above = np.asarray(scores, dtype=float)[:, None] > np.asarray(thresholds, dtype=float)[None, :]
    return Estimator("mean", "bootstrap")(above.astype(float))
