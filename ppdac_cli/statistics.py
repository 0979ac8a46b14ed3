"""The statistic options that `plot`, `export`, `compare`, `reproduce` and `sweep` share, and the summary table."""

from __future__ import annotations

import math
from typing import Annotated, Optional

import typer
from rich.table import Table

from ppdac_cli.common import fail
from ppdac_core.records.report import LAST_EVALUATIONS, Summary
from ppdac_core.maths.stats import FEWEST_BOOTSTRAP_SEEDS, INTERVALS, STATS, Estimator

StatOption = Annotated[
    str, typer.Option("--stat", help=f"Statistic over seeds: {', '.join(STATS)} (the paper's: mean).")
]
IntervalOption = Annotated[
    Optional[str], typer.Option(
        "--interval", help=f"95% interval: {', '.join(INTERVALS)} (default: t for the mean, else bootstrap)."
    ),
]
SeedLinesOption = Annotated[Optional[bool], typer.Option(
    "--seeds-lines/--no-seeds-lines", help="Draw each seed thinly under the aggregate (default: when no curve has over 5 seeds).")]


def estimator(stat: str, interval: str | None) -> Estimator:
    """The options as an Estimator; a choice that does not exist, or does not fit the statistic, is a one-line error."""
    try:
        return Estimator.choose(stat, interval)
    except ValueError as err:
        raise fail(str(err)) from None


def span(low: float, high: float) -> str:
    """An interval as text; one seed has none."""
    return "unknown (one seed)" if math.isnan(low) else f"{low:.2f} to {high:.2f}"


def interval_cell(est: Estimator, low: float, high: float, seeds: int) -> str:
    """A row's interval, said to be the seeds' range where they are too few for the bootstrap asked for."""
    return f"{span(low, high)} (seed range)" if est.range_only(seeds) and seeds > 1 else span(low, high)


def summary_table(summaries: list[Summary], title: str) -> Table:
    """Each curve's final score: the statistic over seeds of each seed's last evaluations, with its 95% interval."""
    est = summaries[0].estimator if summaries else Estimator()
    fewest = min((len(s.per_seed) for s in summaries), default=FEWEST_BOOTSTRAP_SEEDS)
    table = Table(title=f"{title}: {est.name} of each seed's last {LAST_EVALUATIONS} evaluations, {est.band_for(fewest)}")
    for column in ("curve", "seeds", est.name, "interval", "per seed"):
        table.add_column(column, justify="left" if column == "curve" else "right")
    for s in summaries:
        table.add_row(
            s.group.label, str(len(s.per_seed)), f"{s.center:.2f}", interval_cell(est, s.low, s.high, len(s.per_seed)),
            " ".join(f"{v:.2f}" for v in s.per_seed),
        )
    return table
