"""`ppdac compare A B`: two curves' scores over seeds, their difference and the probability that A beats B.

Each side is a comma-separated list of filters, `key=value`: `algo`, `env`,
`sweep` (an id: that sweep's runs), `run` (ids joined by `+`: those runs,
pooled whatever their configuration), or any setting in which runs differ,
by its name in the curves' labels (`zeta=0.4`, `lam=1`) or in full
(`params.zeta`, `train.lr`). Without `run` a side must name exactly one curve.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Any

import typer
from rich.table import Table

from ppdac_cli.common import DEFAULT_DB, DbOption, console, fail
from ppdac_cli.plot import EnvOption, select_runs
from ppdac_cli.statistics import IntervalOption, StatOption, estimator, interval_cell, span
from ppdac_core.records.report import LAST_EVALUATIONS, METRICS, Group, seed_scores, settings
from ppdac_core.maths.stats import FEWEST_BOOTSTRAP_SEEDS, Comparison, Estimator, compare as compare_scores

SELECTORS = ("algo", "env", "sweep", "run")


@dataclass(frozen=True)
class Side:
    """One side of a comparison: how its curve is called, and the runs it names."""

    label: str
    groups: tuple[Group, ...]


def parse_side(text: str, which: str) -> tuple[dict[str, str], dict[str, str]]:
    """A side's filters: (selectors, settings), each key given once."""
    selectors: dict[str, str] = {}
    wanted: dict[str, str] = {}
    for item in (part.strip() for part in text.split(",")):
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise fail(f"{which} {text!r}: {item!r} is not key=value; allowed: filters such as algo=ppdac,zeta=0.4 or run=3+4+5")
        key, value = key.strip(), value.strip()
        target = selectors if key in SELECTORS else wanted
        if key in target:
            raise fail(f"{which} {text!r}: {key} is given twice; allowed: each filter once")
        target[key] = value
    return selectors, wanted


def _ids(which: str, text: str, key: str, value: str) -> list[int]:
    try:
        ids = [int(v) for v in value.split("+")]
    except ValueError:
        raise fail(f"{which} {text!r}: {key}={value!r}; allowed: run ids joined by +, e.g. run=3+4+5") from None
    if key == "sweep" and len(ids) != 1:
        raise fail(f"{which} {text!r}: sweep={value!r}; allowed: one sweep id")
    return ids


def _same(value: Any, wanted: str) -> bool:
    """A setting's value equals the text given: as numbers where both are, else as text (true/false for booleans)."""
    if isinstance(value, bool):
        return wanted.lower() == str(value).lower()
    try:
        return math.isclose(float(value), float(wanted), rel_tol=1e-9, abs_tol=1e-12)
    except (TypeError, ValueError):
        return str(value) == wanted


def _setting(flat: dict[str, Any], key: str) -> list[str]:
    """The full keys a filter's key names: itself, or every key whose last part it is."""
    return [key] if key in flat else [k for k in flat if k.rsplit(".", 1)[-1] == key]


def curve_name(group: Group) -> str:
    """A curve's label with its environment: labels name only what differs within one environment."""
    return f"{group.label} on {group.env}"


def select_side(db: str, text: str, which: str, env: str | None) -> Side:
    """The curve (or pooled runs) a side's filters name; anything else is a one-line error naming what there is."""
    selectors, wanted = parse_side(text, which)
    run_ids = _ids(which, text, "run", selectors["run"]) if "run" in selectors else None
    sweep_id = _ids(which, text, "sweep", selectors["sweep"])[0] if "sweep" in selectors else None
    algos = [selectors["algo"]] if "algo" in selectors else None
    selection = select_runs(db, selectors.get("env", env), algos, run_ids, sweep_id)
    flats = {g: {k: v for k, v in settings(g.runs[0]).items() if "." in k} for g in selection.groups}
    known = sorted({k.rsplit(".", 1)[-1] for flat in flats.values() for k in flat})
    for key in wanted:
        matches = {k for flat in flats.values() for k in _setting(flat, key)}
        if not matches:
            raise fail(f"{which} {text!r}: no setting {key!r}; allowed: {', '.join(SELECTORS)} or a setting: {', '.join(known)}")
        if len(matches) > 1:
            raise fail(f"{which} {text!r}: {key!r} names {', '.join(sorted(matches))}; allowed: one of those in full")
    groups = tuple(
        g for g in selection.groups
        if all(any(_same(flats[g][k], value) for k in _setting(flats[g], key)) for key, value in wanted.items())
    )
    if not groups:
        curves = "; ".join(curve_name(g) for g in selection.groups)
        raise fail(f"{which} {text!r} matches no curve; the other filters leave: {curves}")
    if run_ids is None and len(groups) > 1:
        curves = "; ".join(curve_name(g) for g in groups)
        raise fail(f"{which} {text!r} matches {len(groups)} curves ({curves}); allowed: filters naming one, or run=ID+ID to pool runs")
    label = curve_name(groups[0]) if len(groups) == 1 else f"runs {selectors['run']}"
    return Side(label, groups)


def compare(
    a: Annotated[str, typer.Argument(metavar="A", help="One side's filters, e.g. algo=ppdac,zeta=0.4 or run=3+4+5.")],
    b: Annotated[str, typer.Argument(metavar="B", help="The other side's filters.")],
    metric: Annotated[str, typer.Option("--metric", help=(
        f"Each seed's score: final (mean of its last {LAST_EVALUATIONS} evaluations) or auc (average over training)."
    ))] = "final",
    env: EnvOption = None,
    stat: StatOption = "mean",
    interval: IntervalOption = None,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Compare two curves: each side's score with its 95% interval, the difference, and P(A > B) with its exact
    permutation p-value (bootstrap intervals from 5 seeds a side)."""
    if metric not in METRICS:
        raise fail(f"--metric {metric!r}; allowed: {', '.join(METRICS)}")
    est = estimator(stat, interval)
    sides = [select_side(db, a, "A", env), select_side(db, b, "B", env)]
    scores = [tuple(v for g in side.groups for v in seed_scores(g, metric)) for side in sides]
    result = compare_scores(scores[0], scores[1], est)
    console.print(comparison_table(sides, scores, result, est, metric))
    d, p = result.difference, result.improvement
    sizes = f"{len(scores[0])} against {len(scores[1])} seeds"
    fewest = min(len(v) for v in scores)
    no_bootstrap = f"no bootstrap interval with {sizes}: it needs {FEWEST_BOOTSTRAP_SEEDS} a side"
    if est.range_only(fewest):
        console.print(f"difference A − B: {d[0]:.2f}; {no_bootstrap} (--interval t gives Welch's)", highlight=False)
    else:
        console.print(f"difference A − B: {d[0]:.2f}, 95% interval {span(*d[1:])} ({_difference_method(est)})", highlight=False)
    if fewest < FEWEST_BOOTSTRAP_SEEDS:  # always a percentile bootstrap, whatever the sides' interval
        console.print(f"P(A > B): {p[0]:.2f} (ties count half); {no_bootstrap}", highlight=False)
    else:
        console.print(f"P(A > B): {p[0]:.2f}, 95% interval {span(*p[1:])} (percentile bootstrap; ties count half)",
                      highlight=False)
    if result.exact:
        splits = f"all {result.splits:,} splits of the seeds; with {sizes}, {1 / result.splits:.3g} is the smallest there is"
    else:
        splits = (f"{result.splits:,} random splits of the {sizes} and the observed one; "
                  f"{1 / (result.splits + 1):.3g} is the smallest it can give")
    console.print(f"one-sided permutation p-value of P(A > B): {result.p_value:.3g} (over {splits})", highlight=False)


def comparison_table(
    sides: Sequence[Side], scores: Sequence[tuple[float, ...]], result: Comparison, est: Estimator, metric: str
) -> Table:
    """Each side's curve, seeds, statistic with its interval, and per-seed scores."""
    what = "each seed's average return over training"
    if metric == "final":
        what = f"the mean of each seed's last {LAST_EVALUATIONS} evaluations"
    table = Table(title=f"{est.name} over seeds of {what}, {est.band_for(min(len(v) for v in scores))}")
    for column in ("side", "curve", "seeds", est.name, "interval", "per seed"):
        table.add_column(column, justify="left" if column in ("side", "curve") else "right")
    for name, side, values, stat in zip("AB", sides, scores, (result.a, result.b), strict=True):
        per_seed = " ".join(f"{v:.2f}" for v in values)
        table.add_row(name, side.label, str(len(values)), f"{stat[0]:.2f}", interval_cell(est, *stat[1:], len(values)), per_seed)
    return table


def _difference_method(est: Estimator) -> str:
    return "Welch's t" if est.interval == "t" else f"{est.band.removeprefix('95% ')}, each side resampled on its own"

