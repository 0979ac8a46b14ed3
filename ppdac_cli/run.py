"""`ppdac run`: train one algorithm on one environment with a live progress bar."""

from __future__ import annotations

from typing import Annotated, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from ppdac_cli.common import DEFAULT_DB, ConfigOption, DbOption, console, user_errors
from ppdac_core.config import ConfigError, load_experiments, parse_assignment
from ppdac_core.storage import Database
from ppdac_core.trainer import Progress as TrainProgress
from ppdac_core.trainer import train


def run(
    algo: Annotated[str, typer.Option(help="Algorithm: iac, seac or ppdac.")],
    env: Annotated[str, typer.Option(help="Environment preset (see `ppdac envs`).")],
    seed: Annotated[Optional[int], typer.Option(help="Seed of the run (default 0).")] = None,
    steps: Annotated[Optional[int], typer.Option(help="Environment steps (default: the preset's paper budget).")] = None,
    eval_every: Annotated[Optional[int], typer.Option(help="Steps between evaluations.")] = None,
    zeta: Annotated[Optional[float], typer.Option(help="PPDAC: randomized-response probability ζ in [0, 1].")] = None,
    lam: Annotated[Optional[float], typer.Option(help="PPDAC: cooperation factor λ.")] = None,
    rho: Annotated[Optional[float], typer.Option(help="PPDAC: similarity threshold ρ.")] = None,
    trajectory_length: Annotated[Optional[int], typer.Option(help="PPDAC: trajectory length m.")] = None,
    set_: Annotated[
        Optional[list[str]], typer.Option("--set", help="Override any value: key=value (e.g. lr=3e-4, env.width=3).")
    ] = None,
    db: DbOption = DEFAULT_DB,
    config: ConfigOption = None,
) -> None:
    """Train one run and record it, with every evaluation, in the results database."""
    with user_errors():
        overrides = dict(parse_assignment(item) for item in set_ or [])
        flags = {"seed": seed, "steps": steps, "eval_every": eval_every}
        ppdac_flags = {"zeta": zeta, "lam": lam, "rho": rho, "trajectory_length": trajectory_length}
        for key, value in ppdac_flags.items():
            if value is not None and algo != "ppdac":
                raise ConfigError(f"--{key.replace('_', '-')} applies to --algo ppdac only, not {algo!r}")
        overrides |= {key: value for key, value in (flags | ppdac_flags).items() if value is not None}
        run_config = load_experiments(config).resolve(algo, env, overrides)
        database = Database(db)
    console.print(
        f"[bold]{run_config.algo}[/] on [bold]{run_config.env_name}[/], seed {run_config.train.seed}, "
        f"{run_config.train.steps:,} steps -> {db}"
    )
    bar = Progress(
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[speed]:>8,.0f} steps/s"),
        TimeRemainingColumn(),
        TextColumn("{task.fields[latest]}"),
        console=console,
    )
    with bar:
        task = bar.add_task("training", total=run_config.train.steps, speed=0.0, latest="")

        def report(p: TrainProgress) -> None:
            latest = f"return {p.last_eval[1].mean_return:.2f} @ {p.last_eval[0]:,}" if p.last_eval else ""
            bar.update(task, completed=p.steps, speed=p.steps_per_second, latest=latest)

        try:
            result = train(run_config, database, report)
        except KeyboardInterrupt:
            console.print("[yellow]interrupted[/]: the run is marked interrupted in the database")
            raise typer.Exit(130) from None
    table = Table(title=f"run {result.run_id}: {result.status}")
    for column in ("step", "mean return", "std", "per agent"):
        table.add_column(column, justify="right")
    for step, ev in result.evaluations:
        table.add_row(f"{step:,}", f"{ev.mean_return:.3f}", f"{ev.std_return:.3f}", " ".join(f"{r:.2f}" for r in ev.agent_returns))
    console.print(table)
    console.print(f"{result.steps:,} steps in {result.wall_time:.1f} s ({result.steps_per_second:,.0f} steps/s)")
