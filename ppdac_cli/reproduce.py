"""`ppdac reproduce FIGURE`: run (or resume) the experiment behind one of the paper's figures and draw it."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Optional

import typer

from ppdac_cli.common import (
    DEFAULT_DB,
    ConfigOption,
    DbOption,
    DeviceOption,
    TensorBoardOption,
    check_can_record,
    check_count,
    check_compile,
    check_device,
    console,
    fail,
    tensorboard_dir,
    user_errors,
    warn_machine,
)
from ppdac_cli.plot import Selection, check_output_folder, draw, select_runs
from ppdac_cli.statistics import IntervalOption, StatOption, estimator, summary_table
from ppdac_cli.sweep import AddressOption, Backend, BackendOption, check_backend, describe_plan, execute_plan
from ppdac_core.config import MOST_PROCESSES, MOST_SEEDS, ConfigError, load_experiments
from ppdac_core.records.report import group_runs, summarize
from ppdac_core.running.reproduce import (
    FIGURES, budget_steps, estimate_hours, figure, figure_configs, figure_runs, hours_left, plan_figure,
)
from ppdac_core.running.resources import check_memory
from ppdac_core.running.sweep import SPEED_CORES
from ppdac_core.records.storage import Database

FIT_HOURS = 4.0
"""The default budget is the paper's when that fits in this many hours on 2 cores."""


def reproduce(
    name: Annotated[str, typer.Argument(metavar="FIGURE", help=f"One of {', '.join(FIGURES)}.")],
    budget: Annotated[
        Optional[str], typer.Option(help=f"paper or quick (default: paper if it fits {FIT_HOURS:g} h, else quick).")
    ] = None,
    seeds: Annotated[Optional[int], typer.Option(help="Seeds per curve (default: as the authors ran it, 3 or 5).")] = None,
    settings: Annotated[Optional[str], typer.Option(
        "--settings", help="paper (Table 1) or authors (the figures' runs); default: the one that matches the figure.")
    ] = None,
    steps: Annotated[Optional[int], typer.Option(help="Steps per run, instead of a named budget.")] = None,
    algos: Annotated[Optional[str], typer.Option(
        help="Only these algorithms' curves, e.g. iac,seac (Figure 3 panels; default: all).")] = None,
    workers: Annotated[int, typer.Option(
        help="Parallel worker processes, or CPUs of a local Ray; with --address, the cluster's CPUs, for the estimate."
    )] = os.cpu_count() or 1,
    backend: BackendOption = Backend.local,
    address: AddressOption = None,
    out: Annotated[Path, typer.Option("--out", help="Folder for the figure.")] = Path("results/plots"),
    device: DeviceOption = "cpu",
    tensorboard: TensorBoardOption = None,
    db: DbOption = DEFAULT_DB,
    config: ConfigOption = None,
    stat: StatOption = "mean",
    interval: IntervalOption = None,
) -> None:
    """Run the runs of one of the paper's figures, or of the warehouse study (resumable: finished runs are kept),
    and render the figure."""
    est = estimator(stat, interval)
    with user_errors():
        experiments = load_experiments(config)
        fig = figure(name).only(algos)
        chosen = "given" if settings is not None else "the settings that match this figure; --settings to change"
        settings = settings or fig.settings
        if settings not in experiments.settings:
            raise ConfigError(f"unknown settings {settings!r}; allowed: {', '.join(experiments.settings)}")
        seeds = fig.default_seeds(settings) if seeds is None else seeds
        check_count("seeds", seeds, MOST_SEEDS)
        check_count("workers", workers, MOST_PROCESSES)
        if steps is not None and steps <= 0:
            raise ConfigError(f"--steps {steps}; allowed: an integer >= 1")
        if budget is None:
            paper = budget_steps(experiments, fig, "paper")
            fits = fig.sweep is not None or estimate_hours(figure_runs(experiments, fig, paper, seeds, settings)) <= FIT_HOURS
            budget = "paper" if fits and fig.sweep is None else "quick"
        if steps is None:
            steps = budget_steps(experiments, fig, budget)
        else:
            budget = "custom"
        check_device(device)
        check_compile()
        check_backend(backend, address)
        logs = tensorboard_dir(tensorboard, experiments.tensorboard.dir)
        configs = figure_configs(experiments, fig, steps, seeds, settings)
        check_memory(configs, workers)
        warn_machine(configs, device)
        folder = out / fig.name if fig.sweep is None else out
        check_output_folder(folder)
        database = Database(db)
    check_can_record(database)
    with user_errors():
        plan, configs = plan_figure(experiments, database, fig, steps, seeds, workers, settings)
    if address is None:
        where = f"{workers} worker{'s' if workers != 1 else ''} on a {SPEED_CORES}-core machine"
        if backend is Backend.ray:
            where += ", on a local Ray"
        hours = hours_left(plan, workers)
    else:
        where = f"{workers} tasks at once on the Ray cluster at {address}, each at one core of a {SPEED_CORES}-core machine"
        hours = hours_left(plan, workers, cores=workers)
    console.print(
        f"{fig.name}: {len(configs)} runs on {fig.env} at {steps:,} steps each ({budget} budget), "
        f"{settings} settings ({chosen}); {describe_plan(plan)}; expect about {hours:.1f} h ({where})"
    )
    wanted = {c.to_json() for c in configs}
    if plan.jobs:
        failed = execute_plan(
            plan, database, db, workers, backend, address,
            lambda: [r for r in database.runs(env=fig.env, evaluations=False) if r.config in wanted and r.status == "running"],
            lambda run: f"{run.algo} seed {run.seed} run {run.id}",
            device, logs,
        )
        if failed:
            raise fail(f"{fig.name}: {failed}")
    if plan.sweep_id is not None:
        selection = select_runs(db, None, None, None, plan.sweep_id)
    else:
        first_finished: dict[str, int] = {}  # a configuration that finished twice (the same run, reproduced) counts once
        for r in database.runs(env=fig.env, evaluations=False):
            if r.config in wanted and r.status == "finished":
                first_finished.setdefault(r.config, r.id)
        selection = Selection(group_runs(database.runs(ids=list(first_finished.values()))), None)
    written = draw(selection, folder, ("png", "svg", "csv"), db, est)
    summaries = [summarize(g, estimator=est) for g in selection.groups]
    for path, what in written:
        console.print(f"wrote {path} ({what})", soft_wrap=True, highlight=False)
    console.print(summary_table(summaries, fig.name))
