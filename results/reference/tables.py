"""The result tables of REPRODUCTION.md, computed from the shipped database, so the document cannot drift from it.

    python results/reference/tables.py            # print every table
    python results/reference/tables.py --update   # rewrite them in REPRODUCTION.md, between their markers

Each table sits in REPRODUCTION.md between `<!-- table NAME -->` and `<!-- end table -->`;
tests/test_reproduction_tables.py holds every marked table to what this prints. A panel's
runs are named by id, as results/reference/redraw.sh draws them.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ppdac_core.maths.stats import Estimator, compare, t_interval
from ppdac_core.records.report import Group, group_runs, seed_scores, summarize
from ppdac_core.records.storage import Database

REPO = Path(__file__).resolve().parents[2]
DOCUMENT = REPO / "REPRODUCTION.md"
PANELS = {
    "fig3a": ((97, 108), (115, 120)),
    "fig3a-penalty": ((1, 6), (19, 30)),
    "fig3b": ((121, 138),),
    "fig3b-penalty": ((79, 96),),
    "fig3c": ((139, 156),),
    "fig3a-authors": ((260, 264), (271, 275), (306, 330)),
    "fig3b-authors": ((331, 350), (359, 368)),
    "fig3c-authors": ((223, 240),),
    "fig3d": ((157, 174),),
    "fig3e": ((193, 210),),
    "fig3f": ((175, 192),),
    "fig3f-authors": ((265, 270), (276, 287)),
    "warehouse": ((294, 305),),
}
"""Each Figure 3 panel's runs in the shipped database, as id ranges."""
SWEEPS = {"fig4-lambda": (1, "λ", 0.0), "fig4-rho": (2, "ρ", None), "fig4-trajectory": (3, "m", None),
          "fig4-lambda-authors": (6, "λ", 0.0), "fig4-rho-authors": (7, "ρ", 0.0),
          "fig4-trajectory-authors": (8, "m", 10.0), "privacy-utility-authors": (9, "ζ", 0.0)}
"""Figure 4's sweeps in the shipped database: sweep id, the symbol of its parameter, and the value each other
value is set against (λ = 0: no cooperation; ρ = 0: no threshold; m = 10: the paper's best length; ζ = 0: no privacy), or None."""
CHECKPOINTS = (250_000, 500_000, 1_000_000, 2_000_000, 5_000_000, 10_000_000)
"""The steps at which the along-the-way tables give each curve."""
MARKER = re.compile(r"(<!-- table (?P<name>[\w-]+) -->\n)(.*?)(<!-- end table -->)", re.S)


def _groups(db: Database, ranges: Sequence[tuple[int, int]]) -> list[Group]:
    ids = [i for lo, hi in ranges for i in range(lo, hi + 1)]
    return group_runs(db.runs(ids=ids))


def _num(x: float) -> str:
    """Two decimals, and a value that rounds to zero as 0.00, never -0.00."""
    return f"{round(x, 2) + 0.0:.2f}"


def _p(x: float) -> str:
    """A p-value to two decimals, or to its first digit below 0.01: 5 seeds against 5 allow 1/252 = 0.004, which
    two decimals would print as 0.00."""
    return _num(x) if x >= 0.01 else f"{x:.1g}"


def _span(low: float, high: float) -> str:
    return "—" if np.isnan(low) else f"{_num(low)} to {_num(high)}"


def summary(groups: Sequence[Group], first: str = "curve", baseline: Group | None = None, name: str = "IAC") -> str:
    """Each curve's final score (mean of each seed's last 20 evaluations): the mean with its t interval, the IQM
    with the seeds' range, and, against `baseline`, P(curve > baseline) with its exact one-sided permutation
    p-value. Rows are named by `first`: the curve's label, or the swept parameter's value."""
    against = seed_scores(baseline) if baseline is not None else None
    head = f"| {first} | seeds | final score (mean of last 20 evaluations) | 95% t interval | IQM | seed range |"
    if against is not None:
        head += f" P(> {name}) | permutation p |"
    lines = [head + " per seed |", "|---" * head.count("|") + "|"]
    for g in groups:
        mean, iqm = summarize(g), summarize(g, estimator=Estimator("iqm", "bootstrap"))
        scores = seed_scores(g)
        row = (f"| {g.label if first == 'curve' else f'{g.value:g}'} | {len(scores)} | {_num(mean.center)} | "
               f"{_span(mean.low, mean.high)} | {_num(iqm.center)} | {_span(iqm.low, iqm.high)} |")
        if against is not None:
            c = compare(scores, against, Estimator())
            row += " — | — |" if g is baseline else f" {_num(c.improvement[0])} | {_p(c.p_value)} |"
        lines.append(row + f" {' / '.join(_num(v) for v in scores)} |")
    return "\n".join(lines) + "\n"


def along(groups: Sequence[Group]) -> str:
    """The mean over seeds ± the t interval's half-width at each checkpoint the runs reached."""
    last = min(max(e.step for e in run.evaluations) for g in groups for run in g.runs)
    steps = [s for s in CHECKPOINTS if s <= last]
    lines = ["| steps | " + " | ".join(g.label for g in groups) + " |", "|---" * (len(groups) + 1) + "|"]
    for step in steps:
        cells = []
        for g in groups:
            values = [next(e.mean_return for e in run.evaluations if e.step == step) for run in g.runs]
            mean, half = t_interval(values)
            cells.append(f"{_num(mean)} ± {_num(half)}")
        lines.append(f"| {step:,} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def privacy(groups: Sequence[Group]) -> str:
    """Each ζ's ε per answer, how often its runs' most-ranked trajectory was ranked, and the ε(δ) that trajectory
    spent by the tight accountant: the range over every agent of every seed, since each agent answers for itself."""
    lines = ["| ζ | ε per answer | times the most-ranked trajectory was ranked | its ε(δ) by the tight accountant |",
             "|---|---|---|---|"]
    for g in groups:
        accounts = [a for run in g.runs for a in run.privacy]
        ranked = sorted(a.most_ranked for a in accounts)
        spent = sorted(math.inf if a.tight_epsilon is None else a.tight_epsilon for a in accounts)
        each = "∞" if accounts[0].epsilon is None else f"{accounts[0].epsilon:.2f}"
        delta = "" if accounts[0].delta is None else f" (δ = {accounts[0].delta:g})"
        lines.append(f"| {g.value:g} | {each} | {_range(ranked, '{:,}')} | {_range(spent, '{:.2f}')}{delta} |")
    return "\n".join(lines) + "\n"


def _range(values: Sequence[float], form: str) -> str:
    """The lowest and highest of `values` in `form` (∞ as such), once where they are equal."""
    shown = ["∞" if math.isinf(v) else form.format(v) for v in (values[0], values[-1])]
    return shown[0] if shown[0] == shown[1] else f"{shown[0]} to {shown[1]}"


def tables(db: Database) -> dict[str, str]:
    """Every table by its marker name: PANEL for a panel's summary, PANEL-along for its curves along the way,
    PANEL-privacy for a ζ sweep's privacy accounts."""
    out = {}
    for panel, ranges in PANELS.items():
        groups = _groups(db, ranges)
        out[panel] = summary(groups, baseline=next(g for g in groups if g.algo == "iac"))
        out[f"{panel}-along"] = along(groups)
    for figure, (sweep, symbol, against) in SWEEPS.items():
        finished = [r.id for r in db.sweep_runs(sweep) if r.status == "finished"]
        param = next(row.param for row in db.sweeps() if row.id == sweep)
        groups = sorted(group_runs(db.runs(ids=finished), {sweep: param}), key=lambda g: g.value or 0.0)
        baseline = next(g for g in groups if g.value == against) if against is not None else None
        out[figure] = summary(groups, symbol, baseline, f"{symbol} = {against:g}" if against is not None else "")
        out[f"{figure}-along"] = along(groups)
        if param == "zeta":  # a ζ sweep's privacy accounts get a table of their own: the ε each ζ gives away
            out[f"{figure}-privacy"] = privacy(groups)
    return out


def update(text: str, made: dict[str, str]) -> str:
    """`text` with each marked table replaced by the one made for its name; a marker of no table is an error."""
    def replace(match: re.Match[str]) -> str:
        name = match.group("name")
        if name not in made:
            raise SystemExit(f"REPRODUCTION.md marks a table {name!r}; allowed: {', '.join(made)}")
        return match.group(1) + made[name] + match.group(4)

    return MARKER.sub(replace, text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--db", default=f"sqlite:///{REPO / 'results/reference/ppdac.db'}")
    parser.add_argument("--update", action="store_true", help="rewrite the marked tables of REPRODUCTION.md")
    args = parser.parse_args()
    made = tables(Database(args.db, create=False, readonly=True))
    if args.update:
        DOCUMENT.write_text(update(DOCUMENT.read_text(encoding="utf-8"), made), encoding="utf-8")
    else:
        for name, table in made.items():
            sys.stdout.write(f"<!-- table {name} -->\n{table}<!-- end table -->\n\n")


if __name__ == "__main__":
    main()
