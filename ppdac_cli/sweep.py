"""`ppdac sweep PARAM` runs an ablation (resumable, parallel, stacked); `ppdac sweeps` lists them."""

from __future__ import annotations

import dataclasses
import math
import os
import threading
from collections.abc import Callable, Sequence
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

from ppdac_cli.common import (
    DEFAULT_DB,
    ConfigOption,
    DbOption,
    DeviceOption,
    SettingsOption,
    TensorBoardOption,
    check_can_record,
    check_count,
    check_compile,
    check_device,
    console,
    fail,
    listing,
    tensorboard_dir,
    user_errors,
    warn_machine,
)
from ppdac_cli.plot import select_runs
from ppdac_cli.statistics import IntervalOption, StatOption, estimator, summary_table
from ppdac_core.config import (
    PAPER,
    MOST_PROCESSES, MOST_RUNS, MOST_SEEDS, SWEEP_PARAMS, ConfigError, Experiments, SweepConfig, load_experiments,
)
from ppdac_core.running.grid import GRID, GridConfig, grid_configs, parse_axes, plan_grid, point_label, show
from ppdac_core.records.report import summarize
from ppdac_core.running.signals import StopRequest, stop_on_signals
from ppdac_core.records.storage import Database, Run, Sweep, display_url
from ppdac_core.running.resources import check_memory
from ppdac_core.running.sweep import Job, Plan, check_cluster_address, plan_sweep, run_local, run_ray, sweep_configs


class Backend(StrEnum):
    local = "local"
    ray = "ray"


BackendOption = Annotated[Backend, typer.Option(help="local: a process pool here; ray: tasks on a Ray cluster.")]
AddressOption = Annotated[Optional[str], typer.Option(
    help="Ray cluster address, host:port (with --backend ray; default: a local Ray of --workers CPUs).")]


def parse_values(text: str) -> tuple[float, ...]:
    """`--values` as numbers: at least one, each finite and given once (a sweep of none, or of NaN, means nothing)."""
    allowed = "allowed: distinct finite numbers separated by commas, e.g. 0,0.5,1"
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ConfigError(f"--values {text!r}; {allowed}") from None
    if not values:
        raise ConfigError(f"--values {text!r} gives no value; {allowed}")
    bad = [v for v in values if not math.isfinite(v)] + [v for i, v in enumerate(values) if v in values[:i]]
    if bad:
        raise ConfigError(f"--values {text!r}: {bad[0]:g} is {'repeated' if math.isfinite(bad[0]) else 'not finite'}; {allowed}")
    return values


def sweep(
    param: Annotated[str, typer.Argument(help=f"The value to sweep: {', '.join(SWEEP_PARAMS)}; or {GRID}, with --param.")],
    values: Annotated[Optional[str], typer.Option(help="Comma-separated values (default: experiments.toml).")] = None,
    seeds: Annotated[Optional[int], typer.Option(help="Seeds per value.")] = None,
    env: Annotated[Optional[str], typer.Option(help="Environment preset.")] = None,
    steps: Annotated[Optional[int], typer.Option(help="Steps per run.")] = None,
    eval_every: Annotated[Optional[int], typer.Option(help="Steps between evaluations.")] = None,
    keep_every: Annotated[Optional[int], typer.Option(
        help="Make only the evaluations `ppdac thin --every N` keeps: multiples of N and each run's last 20; "
             "0: every one (default: experiments.toml).")] = None,
    workers: Annotated[int, typer.Option(
        help="Parallel worker processes, or CPUs of a local Ray (default: the number of cores).")] = os.cpu_count() or 1,
    stack: Annotated[bool, typer.Option("--stack/--no-stack", help="Train runs that can share an env as one batched computation.")] = True,
    backend: BackendOption = Backend.local,
    address: AddressOption = None,
    settings: SettingsOption = PAPER,
    device: DeviceOption = "cpu",
    tensorboard: TensorBoardOption = None,
    db: DbOption = DEFAULT_DB,
    config: ConfigOption = None,
    grid_params: Annotated[Optional[list[str]], typer.Option(
        "--param", help=f"With {GRID}: an axis, key=v1,v2,... (repeatable): any training, algorithm or environment value.",
    )] = None,
    stat: StatOption = "mean",
    interval: IntervalOption = None,
) -> None:
    """Run (or resume) a sweep of PPDAC: every value x seed, or with `grid` every combination of the --param values x seed."""
    est = estimator(stat, interval)
    with user_errors():
        experiments = load_experiments(config)
        spec = sweep_spec(experiments, param, values, grid_params, seeds, env, steps, eval_every, settings, keep_every)
        check_count("seeds", spec.seeds, MOST_SEEDS)
        check_count("workers", workers, MOST_PROCESSES)
        check_plan_size(spec)
        if spec.env not in experiments.envs:
            raise ConfigError(f"unknown environment {spec.env!r}; allowed: {', '.join(experiments.envs)}")
        check_device(device)
        check_compile()
        check_backend(backend, address)
        logs = tensorboard_dir(tensorboard, experiments.tensorboard.dir)
        wanted = grid_configs(experiments, spec) if isinstance(spec, GridConfig) else sweep_configs(experiments, spec)
        check_memory([config for _, config in wanted], workers)
        warn_machine([config for _, config in wanted], device)
        database = Database(db)
        check_can_record(database)
        if isinstance(spec, GridConfig):
            plan = plan_grid(experiments, database, spec, workers, stack)
        else:
            plan = plan_sweep(experiments, database, spec, workers, stack)
    if isinstance(spec, GridConfig):
        axes = [[key, list(values)] for key, values in spec.axes]
        shown = " × ".join(f"{key} = [{', '.join(map(show, values))}]" for key, values in axes)
        what = f"grid {shown} ({len(spec.points)} points)"

        def label(run: Run) -> str:
            return f"{point_label(axes, int(run.sweep_value or 0))} seed {run.seed}"
    else:
        what = f"{param} = {list(spec.values)}"

        def label(run: Run) -> str:
            return f"{spec.key}={run.sweep_value:g} seed {run.seed}"
    console.print(
        f"sweep {plan.sweep_id}: {what} on {spec.env} ({spec.settings} settings), {spec.seeds} seeds, "
        f"{wanted[0][1].train.steps:,} steps each; {describe_plan(plan)} on {backend.value}"
    )
    if plan.jobs:
        failed = execute_plan(
            plan, database, db, workers, backend, address, lambda: database.sweep_runs(plan.sweep_id), label,
            device, logs,
        )
        if failed:
            raise fail(f"sweep {plan.sweep_id}: {failed}")
    selection = select_runs(db, None, None, None, plan.sweep_id, required=False)
    if selection.groups:
        console.print(summary_table([summarize(g, estimator=est) for g in selection.groups], f"sweep {plan.sweep_id}"))
    console.print(f"sweep {plan.sweep_id} complete: `ppdac plot --sweep {plan.sweep_id}` draws it")


def sweep_spec(
    experiments: Experiments, param: str, values: str | None, grid_params: Sequence[str] | None,
    seeds: int | None, env: str | None, steps: int | None, eval_every: int | None, settings: str = PAPER,
    keep_every: int | None = None,
) -> SweepConfig | GridConfig:
    """The sweep the options ask for: a named one (experiments.toml's, with the options' changes) or a grid."""
    for name, value in (("steps", steps), ("eval_every", eval_every)):
        if value is not None and value <= 0:
            raise ConfigError(f"--{name.replace('_', '-')} {value}; allowed: an integer >= 1")
    if keep_every is not None and keep_every < 0:
        raise ConfigError(f"--keep-every {keep_every}; allowed: 0 (every evaluation) or an integer >= 1")
    if param == GRID:
        if values is not None:
            raise ConfigError(f"--values is for a named sweep; allowed with {GRID}: --param key=v1,v2,...")
        if keep_every is not None:
            raise ConfigError(f"--keep-every is for a named sweep ({', '.join(SWEEP_PARAMS)}); a {GRID} makes every evaluation")
        return GridConfig(parse_axes(grid_params or []), env or "coin2", 3 if seeds is None else seeds, steps, eval_every,
                          settings=settings)
    if param not in SWEEP_PARAMS:
        raise ConfigError(f"unknown sweep {param!r}; allowed: {', '.join(SWEEP_PARAMS)}, {GRID}")
    if grid_params:
        raise ConfigError(f"--param is for `ppdac sweep {GRID}`; allowed with {param}: --values v1,v2,...")
    base = experiments.sweeps.get(param) or SweepConfig(param=param, values=(1.0,))
    if env is not None and env != base.env and env in experiments.envs:
        # A sweep's budget and evaluation interval belong to its env: moved to another, it takes that one's.
        preset = experiments.envs[env]
        steps, eval_every = steps or preset.budget, eval_every or preset.eval_every
    if keep_every is None and eval_every not in (None, base.eval_every):
        keep_every = 0  # which evaluations to keep goes with the interval it was given for
    changes = {"values": parse_values(values) if values is not None else None, "seeds": seeds, "env": env,
               "steps": steps, "eval_every": eval_every, "settings": settings if settings != PAPER else None,
               "keep_every": keep_every}
    return dataclasses.replace(base, **{k: v for k, v in changes.items() if v is not None})


def describe_plan(plan: Plan) -> str:
    """How much of a plan is done, resumed, new, and left to another live process."""
    new = plan.total - plan.done - plan.resumed - plan.elsewhere
    text = f"{plan.done}/{plan.total} runs already finished, {plan.resumed} to resume, {new} to start"
    if plan.elsewhere:
        text += f", {plan.elsewhere} being trained by another live process (left to it)"
    return f"{text}, in {len(plan.jobs)} job(s)"


def execute_plan(
    plan: Plan,
    database: Database,
    db: str,
    workers: int,
    backend: Backend,
    address: str | None,
    runs: Callable[[], Sequence[Run]],
    label: Callable[[Run], str],
    device: str = "cpu",
    tensorboard: Path | None = None,
) -> str | None:
    """Run a plan's jobs in the background with a progress bar per run (read from the database).

    Returns None when every run finished here, else a one-line account of what did not and what to do.
    """
    unfinished: list[str] = []
    taken: list[str] = []
    errors: list[BaseException] = []
    stop = StopRequest()
    logs = str(tensorboard) if tensorboard is not None else None

    def on_done(job: Job, statuses: list[str]) -> None:
        unfinished.extend(s for s in statuses if s not in ("finished", "taken"))
        taken.extend(s for s in statuses if s == "taken")

    def execute() -> None:
        try:
            if backend is Backend.ray:
                run_ray(plan, db, address, on_done, device, logs, workers, stop)
            else:
                run_local(plan, db, workers, on_done, device, stop, logs)
        except BaseException as err:  # reported by the main thread below
            errors.append(err)

    worker = threading.Thread(target=execute, daemon=True)
    bars = Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        TextColumn("{task.fields[status]}"), console=console,
    )
    tasks: dict[str, TaskID] = {}

    def refresh() -> None:
        for run in runs():
            key = label(run)
            if key not in tasks:
                tasks[key] = bars.add_task(key, total=run.total_steps, status="")
            bars.update(tasks[key], completed=run.steps_done, status=run.status)

    with bars, stop_on_signals(stop):
        worker.start()
        while worker.is_alive():
            refresh()
            worker.join(timeout=1.0)
        refresh()
    if stop():
        console.print("[yellow]interrupted[/]: the runs checkpointed; run the same command again to resume them")
        raise typer.Exit(stop.exit_code)
    if errors:
        return f"stopped: {type(errors[0]).__name__}: {errors[0]}"
    if unfinished:
        return (f"{len(unfinished)} runs did not finish ({', '.join(sorted(set(unfinished)))}); "
                f"run the same command again to resume them")
    if taken or plan.elsewhere:
        return (f"{len(taken) + plan.elsewhere} runs are being trained by another process, which records them; "
                f"run the same command again once it is done to see them all")
    return None


def check_backend(backend: Backend, address: str | None) -> None:
    """Refuse an --address that would be ignored, or where no Ray head answers."""
    if address is None:
        return
    if backend is not Backend.ray:
        raise ConfigError(f"--address {address!r} is for --backend ray; allowed with --backend {backend.value}: no --address")
    check_cluster_address(address)


def check_plan_size(spec: SweepConfig | GridConfig) -> None:
    """Refuse, before resolving any run, a sweep or grid of more runs than one command may plan."""
    if isinstance(spec, GridConfig):
        points, what = math.prod(len(values) for _, values in spec.axes), "points"
    else:
        points, what = len(spec.values), "values"
    if points * spec.seeds > MOST_RUNS:
        raise ConfigError(f"{points:,} {what} x {spec.seeds} seeds = {points * spec.seeds:,} runs; allowed: at most "
                          f"{MOST_RUNS:,} runs in one command (split it into several)")


def sweeps(db: DbOption = DEFAULT_DB) -> None:
    """List the recorded sweeps with their progress."""
    with user_errors():
        database = Database(db, create=False, readonly=True)
        rows = database.sweeps()
        progress = {row.id: database.sweep_runs(row.id) for row in rows}
    table = listing(f"sweeps in {display_url(db)}")
    for column in ("id", "param", "env", "values", "seeds", "steps", "finished", "stopped", "created"):
        table.add_column(column, no_wrap=column in ("id", "seeds", "steps", "finished", "stopped"), overflow="fold")
    for row in rows:
        runs = progress[row.id]
        finished = {(r.sweep_value, r.seed) for r in runs if r.status == "finished"}
        stopped = sum(1 for r in runs if r.status in ("failed", "interrupted") and (r.sweep_value, r.seed) not in finished)
        total = len(row.values) * len(row.seeds)
        table.add_row(
            str(row.id), row.param, row.env, _values_text(row), str(len(row.seeds)),
            f"{row.steps:,}", f"{len(finished)}/{total}", str(stopped), row.created_at.strftime("%Y-%m-%d %H:%M"),
        )
    console.print(table)


def _values_text(row: Sweep) -> str:
    """A sweep's values, or a grid's axes (`lam: 0, 1 × zeta: 0, 0.4`)."""
    if row.axes:
        return " × ".join(f"{key}: {', '.join(map(show, values))}" for key, values in row.axes)
    return ", ".join(f"{v:g}" for v in row.values)
