"""`ppdac run`: train one algorithm on one environment with a live progress bar."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from ppdac_cli.common import (
    DEFAULT_DB,
    ConfigOption,
    DbOption,
    DeviceOption,
    SettingsOption,
    TensorBoardOption,
    check_can_record,
    check_compile,
    check_device,
    console,
    err_console,
    tensorboard_dir,
    user_errors,
    warn_machine,
)
from ppdac_core.config import PAPER, ConfigError, RunConfig, load_experiments, parse_assignment
from ppdac_core.running.resources import check_memory
from ppdac_core.running.signals import stop_on_signals
from ppdac_core.records.storage import Database, display_url, is_stale

if TYPE_CHECKING:
    from ppdac_core.running.recorders import Progress as TrainProgress
    from ppdac_core.running.group import TrainResult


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
    max_epsilon: Annotated[
        Optional[float], typer.Option(help="PPDAC: privacy budget ε(δ) per trajectory (0: none); the server retires what reaches it.")
    ] = None,
    set_: Annotated[
        Optional[list[str]], typer.Option("--set", help="Override any value: key=value (e.g. lr=3e-4, env.width=3).")
    ] = None,
    settings: SettingsOption = PAPER,
    device: DeviceOption = "cpu",
    tensorboard: TensorBoardOption = None,
    db: DbOption = DEFAULT_DB,
    config: ConfigOption = None,
) -> None:
    """Train one run and record it, with every evaluation, in the results database."""
    with user_errors():
        overrides = dict(parse_assignment(item) for item in set_ or [])
        flags = {"seed": seed, "steps": steps, "eval_every": eval_every}
        ppdac_flags = {"zeta": zeta, "lam": lam, "rho": rho, "trajectory_length": trajectory_length,
                       "max_epsilon": max_epsilon}
        for key, value in ppdac_flags.items():
            if value is not None and algo != "ppdac":
                raise ConfigError(f"--{key.replace('_', '-')} applies to --algo ppdac only, not {algo!r}")
        overrides |= {key: value for key, value in (flags | ppdac_flags).items() if value is not None}
        experiments = load_experiments(config)
        run_config = experiments.resolve(algo, env, overrides, settings)
        logs = tensorboard_dir(tensorboard, experiments.tensorboard.dir)
        check_device(device)
        check_compile()
        check_memory([run_config])
        warn_machine([run_config], device)
        database = Database(db)
    check_can_record(database)
    console.print(
        f"[bold]{run_config.algo}[/] on [bold]{run_config.env_name}[/] ({run_config.settings} settings), "
        f"seed {run_config.train.seed}, "
        f"{run_config.train.steps:,} steps -> {display_url(db)}"
    )
    show_results(train_with_progress([run_config], database, db, device=device, tensorboard=logs))


def resume(
    run_id: Annotated[int, typer.Argument(metavar="RUN", help="Run id (see `ppdac runs`).")],
    device: DeviceOption = "cpu",
    tensorboard: TensorBoardOption = None,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Continue an interrupted, failed or stale run from its last checkpoint, exactly as if it had not stopped."""
    with user_errors():
        logs = tensorboard_dir(tensorboard, "")
        check_device(device)
        check_compile()
        database = Database(db, create=False)
        run = database.run(run_id)
        if run.status == "finished":
            raise ConfigError(f"run {run_id} already finished; nothing to resume")
        if run.status == "running" and not is_stale(run):
            raise ConfigError(
                f"run {run_id} is still running (process {run.pid} on {run.host}); stop it first"
            )
        path = database.checkpoint_path(run)
        if path is None or not path.exists():
            raise ConfigError(
                f"run {run_id} has no checkpoint (it stopped before its first evaluation); start it again with "
                f"`ppdac run`, or `ppdac sweep` / `ppdac reproduce` again for a run of theirs"
            )
        group = [r for r in database.runs(evaluations=False) if r.checkpoint == run.checkpoint]
        group.sort(key=lambda r: r.member or 0)
        configs = [RunConfig.from_json(r.config) for r in group]
        from ppdac_core.running.group import verify_checkpoint

        verify_checkpoint(database, [r.id for r in group], configs)
    check_can_record(database)
    names = ", ".join(str(r.id) for r in group)
    console.print(f"resuming run(s) {names} from {path} at step {run.steps_done:,}")
    show_results(train_with_progress(configs, database, db, [r.id for r in group], device, logs))


def train_with_progress(
    configs: list[RunConfig],
    database: Database,
    db: str,
    resume: list[int] | None = None,
    device: str = "cpu",
    tensorboard: Path | None = None,
) -> list[TrainResult]:
    """Train (or resume) with a progress bar; Ctrl-C or SIGTERM checkpoints and exits non-zero."""
    from ppdac_core.running.group import Interrupted, train_group

    bar = Progress(
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[speed]:>8,.0f} steps/s"),
        TimeRemainingColumn(),
        TextColumn("{task.fields[latest]}"),
        console=console,
        transient=True,
    )
    with user_errors(), bar, stop_on_signals() as stop:
        task = bar.add_task("training", total=configs[0].train.steps, speed=0.0, latest="")

        def report(p: TrainProgress) -> None:
            latest = f"return {p.last_eval[1].mean_return:.2f} @ {p.last_eval[0]:,}" if p.last_eval else ""
            bar.update(task, completed=p.steps, speed=p.steps_per_second, latest=latest)

        try:
            return train_group(configs, database, report, checkpoints=True, stop=stop, resume=resume, device=device,
                               tensorboard=tensorboard)
        except Interrupted as stopped:
            bar.stop()
            first = stopped.run_ids[0]
            console.print(
                f"[yellow]interrupted[/]: run {first} is marked interrupted; continue it with "
                f"`ppdac resume {first} --db {display_url(db)}`"
            )
            raise typer.Exit(stop.exit_code) from None


def show_results(results: list[TrainResult]) -> None:
    """Each run's summary table; a run that failed is an error line and exit status 1."""
    for result in results:
        show_result(result)
    failed = [r for r in results if r.status != "finished"]
    for result in failed:
        err_console.print(f"[bold red]error:[/] run {result.run_id} {result.status}: {escape(result.error or '')}", soft_wrap=True)
    if failed:
        raise typer.Exit(1)


def show_result(result: TrainResult) -> None:
    """The summary table printed when training ends."""
    table = Table(title=f"run {result.run_id}: {result.status}")
    for column in ("step", "mean return", "std", "per agent"):
        table.add_column(column, justify="right")
    for step, ev in result.evaluations:
        table.add_row(f"{step:,}", f"{ev.mean_return:.3f}", f"{ev.std_return:.3f}", " ".join(f"{r:.2f}" for r in ev.agent_returns))
    console.print(table)
    console.print(f"{result.steps:,} steps in {result.wall_time:.1f} s ({result.steps_per_second:,.0f} steps/s)")
