"""`ppdac privacy-eps`: the ε of randomized response for given ζ, or what a recorded run has spent (docs/privacy.md).

A run of IAC or SEAC has no privacy account; that is an answer, not an error:
it prints what the algorithm shares (nothing, or raw experience) and exits 0.
"""

from __future__ import annotations

import json
import math
from typing import Annotated, Optional

import typer
from rich.table import Table

from ppdac_cli.common import DEFAULT_DB, ConfigOption, DbOption, console, fail, user_errors
from ppdac_core.maths.accounting import DEFAULT_DELTA, MOST_ANSWERS, NEIGHBOURING, pld_bound, pld_epsilon, rdp_epsilon
from ppdac_core.config import load_experiments
from ppdac_core.maths.privacy import SMALLEST_ZETA, composed_epsilon, epsilon, truthful_probability
from ppdac_core.records.storage import Database, Run

NO_ACCOUNT = {
    "iac": "shares nothing between agents: no privacy cost",
    "seac": "shares raw experience between agents: no privacy guarantee",
}
ASSUMPTION = (
    "The guarantee assumes each trajectory's data is disjoint from every other's "
    "(an agent's observations in different trajectories are distinct steps), "
    "so ε composes only over the rankings of the same trajectory: k rankings cost k·ε."
)


def privacy_eps(
    zeta: Annotated[
        Optional[list[float]], typer.Option("--zeta", help="Randomized-response probability ζ in [0, 1] (repeatable).")
    ] = None,
    times: Annotated[Optional[int], typer.Option("--times", help="Answers about one trajectory, to compose.")] = None,
    delta: Annotated[float, typer.Option("--delta", help="δ of the tight ε(δ) (PLD and RDP accountants).")] = DEFAULT_DELTA,
    run_id: Annotated[Optional[int], typer.Option("--run", help="A recorded run whose privacy account to print.")] = None,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Print the ε of ranking answers for ζ (one, or --times K composed), or a run's per-agent account."""
    if not zeta and run_id is None:
        raise fail("give --zeta Z (repeatable) or --run RUN")
    for z in zeta or []:
        if not (z == 0.0 or SMALLEST_ZETA <= z <= 1.0):
            raise fail(f"--zeta {z:g}; allowed: 0, or a number from {SMALLEST_ZETA:g} to 1")
    if times is not None and not 1 <= times <= MOST_ANSWERS:
        raise fail(f"--times {times}; allowed: an integer from 1 to {MOST_ANSWERS:,}")
    if not 0.0 < delta < 1.0:
        raise fail(f"--delta {delta:g}; allowed: a number in (0, 1)")
    if zeta and times is not None:
        _print_composed(zeta, times, delta)
    elif zeta:
        _print_zetas(zeta)
    if run_id is not None:
        with user_errors():
            run = Database(db, create=False, readonly=True).run(run_id)
        _print_run(run, delta)


def _print_composed(zetas: list[float], times: int, delta: float) -> None:
    table = Table(title=f"{times:,} answers about one trajectory: ε spent, three ways (δ = {delta:g})")
    for column in ("ζ", "ε per answer", f"basic: {times}·ε", "tight PLD ε(δ)", "RDP ε(δ)"):
        table.add_column(column, justify="right")
    for z in zetas:
        basic = composed_epsilon(z, times)
        marked = [eps_text(value) + ("*" if basic <= raw and basic < math.inf and value == basic else "")
                  for value, raw in ((pld_epsilon(z, times, delta), pld_bound(z, times, delta)),
                                     (rdp_epsilon(z, times, delta), math.inf))]
        table.add_row(f"{z:g}", eps_text(epsilon(z)), eps_text(basic), *marked)
    console.print(table)
    console.print(f"neighbouring datasets: {NEIGHBOURING} (dp-accounting REPLACE_ONE); * marks where the accountant's "
                  "own bound was not below basic composition's k·ε, which is shown instead: ε per answer large "
                  "(the tight figure then equals it), or so small that the PLD's discretisation exceeds it",
                  highlight=False, soft_wrap=True)


def eps_text(value: float | None) -> str:
    """ε for people: ∞ for no privacy (stored as None), four significant digits otherwise."""
    return "∞" if value is None or math.isinf(value) else f"{value:.4g}"


def _print_zetas(zetas: list[float]) -> None:
    if len(zetas) == 1:
        z = zetas[0]
        eps = epsilon(z)
        meaning = " (no privacy: every answer is truthful)" if z == 0 else " (answers are uniform: they reveal nothing)" if z == 1 else ""
        console.print(f"ζ = {z:g}: ε = ln((3 − 2ζ)/ζ) = {eps_text(eps)}{meaning}", highlight=False, soft_wrap=True)
        console.print(
            f"truthful answer with probability 1 − 2ζ/3 = {truthful_probability(z):.4g}, "
            f"each other answer with ζ/3 = {z / 3:.4g}",
            highlight=False,
            soft_wrap=True,
        )
        return
    table = Table(title="randomized response: ε = ln((3 − 2ζ)/ζ) per ranking")
    for column in ("ζ", "ε", "P(truthful) = 1 − 2ζ/3", "P(each other) = ζ/3"):
        table.add_column(column, justify="right")
    for z in zetas:
        table.add_row(f"{z:g}", eps_text(epsilon(z)), f"{truthful_probability(z):.4g}", f"{z / 3:.4g}")
    console.print(table)


def _print_run(run: Run, delta: float) -> None:
    name = f"run {run.id} ({run.algo.upper()} on {run.env})"
    if run.algo in NO_ACCOUNT:
        console.print(f"{name} {NO_ACCOUNT[run.algo]}", highlight=False, soft_wrap=True)
        return
    if not run.privacy:
        zeta = json.loads(run.config)["params"].get("zeta")
        configured = f", ζ = {zeta:g}, ε = {eps_text(epsilon(zeta))} per ranking" if zeta is not None else ""
        console.print(f"{name}{configured}: no privacy account recorded yet (it has no evaluation)", highlight=False, soft_wrap=True)
        return
    table = Table(title=f"{name}: privacy per agent")
    for column in ("agent", "ζ", "ε per ranking", "rankings answered", "most rankings of one trajectory",
                   "its basic ε (k·ε)", f"its tight ε(δ = {delta:g})"):
        table.add_column(column, justify="right")
    for account in run.privacy:
        table.add_row(
            str(account.agent), f"{account.zeta:g}", eps_text(account.epsilon), f"{account.rankings:,}",
            f"{account.most_ranked:,}", eps_text(account.composed_epsilon),
            eps_text(pld_epsilon(account.zeta, account.most_ranked, delta)),
        )
    console.print(table)
    _print_histogram(run, delta)
    console.print(f"neighbouring datasets: {NEIGHBOURING}", highlight=False, soft_wrap=True)
    console.print(ASSUMPTION, highlight=False, soft_wrap=True)


def _print_histogram(run: Run, delta: float) -> None:
    """How many trajectories were ranked how often, with each count's composed ε (every agent answered alike)."""
    account = run.privacy[0]
    if account.histogram is None:
        console.print("how often each trajectory was ranked: not recorded (run from before the histogram)", highlight=False)
        return
    table = Table(title="trajectories by times ranked (the same for every agent)")
    for column in ("times ranked k", "trajectories", "basic ε (k·ε)", f"tight ε(δ = {delta:g})"):
        table.add_column(column, justify="right")
    for times, count in sorted(account.histogram.items(), key=lambda item: int(item[0])):
        table.add_row(times, f"{count:,}", eps_text(composed_epsilon(account.zeta, int(times))),
                      eps_text(pld_epsilon(account.zeta, int(times), delta)))
    console.print(table)


def privacy_audit(
    zeta: Annotated[float, typer.Option("--zeta", help="Randomized-response probability ζ in [0, 1].")],
    samples: Annotated[int, typer.Option(help="Answers collected under each of the two datasets.")] = 20_000,
    confidence: Annotated[float, typer.Option(help="Confidence of the lower bound on ε.")] = 0.95,
    config: ConfigOption = None,
) -> None:
    """Audit the answering path from outside: a lower confidence bound on its real ε; exit 1 if above the claim."""
    from ppdac_core.running.audit import audit

    if not 0.0 <= zeta <= 1.0:
        raise fail(f"--zeta {zeta:g}; allowed: a number in [0, 1]")
    if not 100 <= samples <= 10_000_000:
        raise fail(f"--samples {samples}; allowed: an integer from 100 to 10,000,000")
    if not 0.5 <= confidence < 1.0:
        raise fail(f"--confidence {confidence:g}; allowed: a number in [0.5, 1)")
    with user_errors():
        result = audit(load_experiments(config), zeta, samples, confidence)
    table = Table(title=f"ζ = {zeta:g}: answers of agent 0 to one query, {samples:,} under each dataset")
    for column in ("answer", "D (truthful 0)", "D' (truthful 1)"):
        table.add_column(column, justify="right")
    for answer, (first, second) in result.counts.items():
        table.add_row(answer, f"{first:,}", f"{second:,}")
    console.print(table)
    verdict = "VIOLATED: the mechanism leaks more than it claims" if result.violated else "consistent with the claim"
    console.print(
        f"ε lower bound ({confidence:.0%} confidence, Clopper–Pearson): {result.lower_bound:.4f}; "
        f"claimed ε = {eps_text(result.claimed)}: {verdict}", highlight=False, soft_wrap=True,
    )
    if result.violated:
        raise typer.Exit(1)
