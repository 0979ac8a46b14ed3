"""`ppdac runs`, `ppdac show RUN` and `ppdac envs`: read what is recorded and configured."""

from __future__ import annotations

import json
from typing import Annotated, Optional

import typer
from rich.table import Table

from ppdac_cli.common import DEFAULT_DB, ConfigOption, DbOption, console, user_errors
from ppdac_core.config import load_experiments
from ppdac_core.storage import Database, display_url, is_stale


def runs(
    algo: Annotated[Optional[str], typer.Option(help="Only this algorithm.")] = None,
    env: Annotated[Optional[str], typer.Option(help="Only this environment.")] = None,
    db: DbOption = DEFAULT_DB,
) -> None:
    """List the recorded runs."""
    with user_errors():
        rows = Database(db).runs(algo=algo, env=env)
    table = Table(title=f"runs in {display_url(db)}")
    for column in ("id", "algo", "env", "seed", "status", "steps", "steps/s", "last return", "started"):
        table.add_column(column, justify="right" if column in ("id", "seed", "steps", "steps/s", "last return") else "left")
    for run in rows:
        last = run.evaluations[-1].mean_return if run.evaluations else None
        table.add_row(
            str(run.id), run.algo, run.env, str(run.seed), "stale" if is_stale(run) else run.status,
            f"{run.steps_done:,}/{run.total_steps:,}",
            f"{run.steps_per_second:,.0f}" if run.steps_per_second else "",
            f"{last:.3f}" if last is not None else "",
            run.started_at.strftime("%Y-%m-%d %H:%M"),
        )
    console.print(table)


def show(
    run_id: Annotated[int, typer.Argument(metavar="RUN", help="Run id (see `ppdac runs`).")],
    db: DbOption = DEFAULT_DB,
) -> None:
    """Print one run's configuration and evaluations."""
    with user_errors():
        run = Database(db).run(run_id)
    console.print(f"[bold]run {run.id}[/]: {run.algo} on {run.env}, seed {run.seed}, {run.status}")
    if run.error:
        console.print(f"[red]error:[/] {run.error}", highlight=False)
    console.print_json(json.dumps(json.loads(run.config)))
    table = Table(title="evaluations")
    for column in ("step", "episodes", "mean return", "std", "per agent"):
        table.add_column(column, justify="right")
    for ev in run.evaluations:
        table.add_row(
            f"{ev.step:,}", str(ev.episodes), f"{ev.mean_return:.3f}", f"{ev.std_return:.3f}",
            " ".join(f"{r:.2f}" for r in ev.agent_returns),
        )
    console.print(table)


def envs(config: ConfigOption = None) -> None:
    """List the environment presets of experiments.toml."""
    with user_errors():
        experiments = load_experiments(config)
    table = Table(title=f"environments in {experiments.path}")
    for column in ("name", "kind", "agents", "setting", "budget", "eval every"):
        table.add_column(column)
    for name, preset in experiments.envs.items():
        e = preset.env
        setting = (
            f"{e.width}x{e.height}, {len(e.levers)} levers" if e.kind == "coin"
            else f"{e.size}x{e.size}, {e.foods} foods{', coop' if e.coop else ''}"
            f"{f', sight {e.sight}' if e.sight else ''}, {e.backend} backend"
        )
        table.add_row(name, e.kind, str(e.agents), setting, f"{preset.budget:,}", f"{preset.eval_every:,}")
    console.print(table)
