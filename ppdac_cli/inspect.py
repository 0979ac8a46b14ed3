"""`ppdac runs`, `show RUN` and `envs` read what is recorded and configured; `delete` and `thin` prune the records."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Annotated, Any, Optional

import typer
from rich.table import Table

from ppdac_cli.common import DEFAULT_DB, ConfigOption, DbOption, console, listing, user_errors, warn
from ppdac_core.config import ALGO_CONFIGS, ConfigError, load_experiments
from ppdac_core.records.report import LAST_EVALUATIONS, setting_name, settings, symbol, varying_keys
from ppdac_core.records.storage import Database, Run, display_url, is_stale


STATUSES = ("running", "stale", "finished", "failed", "interrupted")
IGNORED_SETTINGS = ("algo", "env_name", "env_kind")
"""Settings `runs` never lists as differing: they have columns of their own."""


def runs(
    algo: Annotated[Optional[str], typer.Option(help="Only this algorithm.")] = None,
    env: Annotated[Optional[str], typer.Option(help="Only this environment.")] = None,
    status: Annotated[Optional[str], typer.Option(help=f"Only runs in this state: {', '.join(STATUSES)}.")] = None,
    sweep: Annotated[Optional[int], typer.Option(help="Only the runs of this sweep.")] = None,
    json_: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """List the recorded runs, with the settings in which they differ."""
    with user_errors():
        database = Database(db, create=False, readonly=True)
        warn(database)
        every = database.runs(evaluations=False)
        rows = filter_runs(every, algo, env, status, sweep)
        returns = database.last_returns()
    differs = differences(rows)
    if json_:
        print(json.dumps([run_record(run, differs[run.id], returns.get(run.id)) for run in rows], indent=2))
        return
    table = listing(f"runs in {display_url(db)}")
    for column, justify in (("id", "right"), ("algo", "left"), ("env", "left"), ("seed", "right"),
                            ("status", "left"), ("steps", "right"), ("return", "right"), ("sweep", "right")):
        table.add_column(column, justify=justify, no_wrap=True)  # type: ignore[arg-type]
    table.add_column("differs", overflow="fold")
    for run in rows:
        last = returns.get(run.id)
        table.add_row(
            str(run.id), run.algo, run.env, str(run.seed), state(run), f"{_short(run.steps_done)}/{_short(run.total_steps)}",
            f"{last:.2f}" if last is not None else "", str(run.sweep_id or ""),
            " ".join(f"{symbol(k)}={_value(v)}" for k, v in differs[run.id]),
        )
    console.print(table)


def state(run: Run) -> str:
    """A run's status as the user needs it: `stale` when it says running but its process is gone."""
    return "stale" if is_stale(run) else run.status


def filter_runs(
    every: Sequence[Run], algo: str | None, env: str | None, status: str | None, sweep: int | None
) -> list[Run]:
    """The runs the filters select; a value that matches nothing there is can is a ConfigError naming what is."""
    checks = (
        ("--algo", algo, sorted(ALGO_CONFIGS)),
        ("--env", env, sorted({r.env for r in every})),
        ("--status", status, list(STATUSES)),
        ("--sweep", sweep, sorted({r.sweep_id for r in every if r.sweep_id is not None})),
    )
    for flag, value, allowed in checks:
        if value is not None and value not in allowed:
            shown = ", ".join(map(str, allowed)) or "none in this database"
            raise ConfigError(f"{flag} {value!r}; allowed: {shown}")
    return [
        r for r in every
        if (algo is None or r.algo == algo) and (env is None or r.env == env)
        and (status is None or state(r) == status) and (sweep is None or r.sweep_id == sweep)
    ]


def differences(rows: Sequence[Run]) -> dict[int, list[tuple[str, Any]]]:
    """Each run's values of the settings (seed aside) that differ between the listed runs of its algorithm."""
    flats = {run.id: settings(run) for run in rows}
    out: dict[int, list[tuple[str, Any]]] = {}
    for algo in {run.algo for run in rows}:
        ids = [run.id for run in rows if run.algo == algo]
        keys = [k for k in varying_keys([flats[i] for i in ids], ()) if k not in IGNORED_SETTINGS]
        out |= {i: [(setting_name(k, keys), flats[i].get(k, "—")) for k in keys] for i in ids}
    return out


def run_record(run: Run, differs: Sequence[tuple[str, Any]], last_return: float | None) -> dict[str, Any]:
    """A run as plain JSON values; `last_return` is its latest evaluation's mean return (None before the first)."""
    return {
        "id": run.id, "algo": run.algo, "env": run.env, "seed": run.seed, "status": state(run),
        "steps_done": run.steps_done, "total_steps": run.total_steps, "sweep": run.sweep_id,
        "sweep_value": run.sweep_value, "last_return": last_return,
        "steps_per_second": run.steps_per_second, "error": run.error, "differs": dict(differs),
        "thinned": {"every": run.thinned_every, "last": run.thinned_last} if run.thinned_every else None,
        "started_at": run.started_at.isoformat(), "finished_at": run.finished_at.isoformat() if run.finished_at else None,
    }


def _short(n: int) -> str:
    """1,500 as 1.5k, 10,000,000 as 10M: steps fit an 80-column terminal."""
    for size, suffix in ((10**9, "G"), (10**6, "M"), (10**3, "k")):
        if n >= size:
            return f"{n / size:.3g}{suffix}"
    return str(n)


def _value(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def show(
    run_id: Annotated[int, typer.Argument(metavar="RUN", help="Run id (see `ppdac runs`).")],
    json_: Annotated[bool, typer.Option("--json", help="Print JSON instead of tables.")] = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Print one run: its configuration, evaluations, latest diagnostics, privacy account and re-evaluations."""
    with user_errors():
        run = Database(db, create=False, readonly=True).run(run_id)
    if json_:
        record = run_record(run, (), run.evaluations[-1].mean_return if run.evaluations else None)
        record |= {
            "config": json.loads(run.config),
            "evaluations": [{"step": e.step, "episodes": e.episodes, "mean_return": e.mean_return,
                             "std_return": e.std_return, "agent_returns": e.agent_returns,
                             "diagnostics": e.diagnostics} for e in run.evaluations],
            "privacy": [{"agent": p.agent, "zeta": p.zeta, "epsilon": p.epsilon, "rankings": p.rankings,
                         "most_ranked": p.most_ranked, "composed_epsilon": p.composed_epsilon,
                         "delta": p.delta, "tight_epsilon": p.tight_epsilon, "histogram": p.histogram}
                        for p in run.privacy],
            "policy_evaluations": [{"source": e.source, "policy_steps": e.policy_steps, "episodes": e.episodes,
                                    "seed": e.seed, "mean_return": e.mean_return, "half_width": e.half_width}
                                   for e in run.policy_evaluations],
        }
        del record["differs"]
        print(json.dumps(record, indent=2))
        return
    console.print(f"[bold]run {run.id}[/]: {run.algo} on {run.env}, seed {run.seed}, {state(run)}, "
                  f"{run.steps_done:,}/{run.total_steps:,} steps", highlight=False)
    if run.error:
        console.print(f"[red]error:[/] {run.error}", highlight=False)
    if run.thinned_every:
        console.print(f"[bold]thinned[/]: the evaluations kept are those at multiples of {run.thinned_every:,} "
                      f"steps and the last {run.thinned_last}", highlight=False)
    flat = settings(run)
    for section in ("params", "train", "env"):
        items = [(k.split(".", 1)[1], v) for k, v in flat.items() if k.startswith(section + ".")]
        if items:
            console.print(f"[bold]{section}[/]: " + ", ".join(f"{k}={_value(v)}" for k, v in items), highlight=False)
    table = Table(title="evaluations", title_justify="left")
    for column in ("step", "episodes", "mean return", "std", "per agent"):
        table.add_column(column, justify="right")
    for ev in run.evaluations:
        table.add_row(
            f"{ev.step:,}", str(ev.episodes), f"{ev.mean_return:.3f}", f"{ev.std_return:.3f}",
            " ".join(f"{r:.2f}" for r in ev.agent_returns),
        )
    console.print(table)
    if run.evaluations and run.evaluations[-1].diagnostics:
        diagnostics = run.evaluations[-1].diagnostics
        console.print("[bold]diagnostics[/] (since the evaluation before the last): "
                      + ", ".join(f"{k}={v:.4g}" for k, v in diagnostics.items()), highlight=False)
    for p in run.privacy:
        eps = "∞" if p.epsilon is None else f"{p.epsilon:.3f}"
        composed = "∞" if p.composed_epsilon is None else f"{p.composed_epsilon:.2f}"
        console.print(f"[bold]privacy[/] agent {p.agent}: ζ={p.zeta:g}, ε={eps} per ranking, {p.rankings:,} rankings, "
                      f"most-ranked trajectory {p.most_ranked}x (composed ε {composed})", highlight=False)
    for e in run.policy_evaluations:
        half = "" if e.half_width is None else f" ± {e.half_width:.3f}"
        console.print(f"[bold]re-evaluated[/] {e.source}: {e.mean_return:.3f}{half} over {e.episodes:,} episodes "
                      f"(seed {e.seed})", highlight=False)


def envs(config: ConfigOption = None) -> None:
    """List the environment presets of experiments.toml."""
    with user_errors():
        experiments = load_experiments(config)
    table = Table(title=f"environments in {experiments.path}")
    for column in ("name", "kind", "agents", "setting", "budget", "eval every"):
        table.add_column(column)
    for name, preset in experiments.envs.items():
        e = preset.env
        if e.kind == "vmas":  # its agents as its arguments say: reading them from a world would load torch
            agents = str(json.loads(e.kwargs).get("n_agents", "?"))
            setting = f"{e.scenario} ({e.version}), {e.episode_length} steps an episode"
        elif e.kind == "pettingzoo":
            setting = f"{e.entry} ({e.version}), {e.rewards} rewards"
            try:
                agents = str(e.agents)
            except ConfigError as err:  # the game cannot be made here: say why in its row, list the others
                agents, setting = "?", f"{setting}: {err}"
        else:
            agents = str(e.agents)
            setting = (
                f"{e.width}x{e.height}, {len(e.levers)} levers" if e.kind == "coin"
                else f"{e.size}x{e.size}, {e.foods} foods{', coop' if e.coop else ''}"
                f"{f', sight {e.sight}' if e.sight else ''}, {e.backend} backend"
            )
        table.add_row(name, e.kind, agents, setting, f"{preset.budget:,}", f"{preset.eval_every:,}")
    console.print(table)


def _chosen(database: Database, run_ids: list[int] | None, sweep: int | None) -> tuple[list[Run], list[int]]:
    """Every recorded run, and the ids named (run ids, or a sweep's runs): each once, each one that exists."""
    if bool(run_ids) == (sweep is not None):
        raise ConfigError("give run ids or --sweep N (one of them)")
    every = database.runs(evaluations=False)
    if sweep is not None:
        if sweep not in {s.id for s in database.sweeps()}:
            raise ConfigError(f"no sweep {sweep} in {display_url(database.url)}")
        run_ids = [r.id for r in every if r.sweep_id == sweep]
    chosen = list(dict.fromkeys(run_ids or []))
    known = {r.id for r in every}
    for run_id in chosen:
        if run_id not in known:
            database.run(run_id)  # the one-line "no run N" error
    return every, chosen


def _confirm(yes: bool, question: str, done: str) -> None:
    """Ask before a change that cannot be undone (unless --yes); a no is exit 1, with `nothing <done>` said."""
    if not yes and not typer.confirm(question, default=False):
        console.print(f"nothing {done}")
        raise typer.Exit(1)


def delete(
    run_ids: Annotated[Optional[list[int]], typer.Argument(metavar="RUN...", help="Run ids to delete.")] = None,
    sweep: Annotated[Optional[int], typer.Option(help="Delete this sweep and all its runs.")] = None,
    yes: Annotated[bool, typer.Option("--yes", help="Do not ask for confirmation.")] = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Delete runs (or a sweep) with their evaluations, privacy accounts, checkpoints and stored policies."""
    with user_errors():
        database = Database(db, create=False)
        every, chosen = _chosen(database, run_ids, sweep)
        known = {r.id: r for r in every}
        for run_id in chosen:
            run = known[run_id]
            if state(run) == "running":
                raise ConfigError(f"run {run_id} is running (process {run.pid} on {run.host}); stop it first")
            partners = [r.id for r in every if r.checkpoint and r.checkpoint == run.checkpoint and r.id not in chosen]
            if partners:
                raise ConfigError(f"run {run_id} was trained stacked with runs {', '.join(map(str, partners))} and "
                                  f"shares their checkpoint; delete them together")
    what = f"sweep {sweep} and its {len(chosen)} run(s)" if sweep is not None else f"run(s) {', '.join(map(str, chosen))}"
    _confirm(yes, f"Delete {what}, with their evaluations, checkpoints and policies, from {display_url(db)}?", "deleted")
    with user_errors():
        files = database.delete_runs(chosen, sweep)
    removed = [path for path in files if path.exists()]
    for path in removed:
        path.unlink(missing_ok=True)
    console.print(f"deleted {what} and {len(removed)} file(s)")


def thin(
    run_ids: Annotated[Optional[list[int]], typer.Argument(metavar="RUN...", help="Finished runs to thin.")] = None,
    every: Annotated[int, typer.Option("--every", help="Keep the evaluations at multiples of this many steps.")] = 10_000,
    keep_last: Annotated[int, typer.Option(
        "--keep-last", help=f"Also keep each run's last evaluations (at least {LAST_EVALUATIONS}: its final score).")]
        = LAST_EVALUATIONS,
    sweep: Annotated[Optional[int], typer.Option(help="Thin this sweep's runs.")] = None,
    yes: Annotated[bool, typer.Option("--yes", help="Do not ask for confirmation.")] = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Keep only every --every steps' evaluations of finished runs, and each one's last: a database to share stays
    small, while each run's final score is unchanged."""
    with user_errors():
        database = Database(db, create=False)
        every_run, chosen = _chosen(database, run_ids, sweep)
        if keep_last < LAST_EVALUATIONS:
            raise ConfigError(f"--keep-last {keep_last}; allowed: {LAST_EVALUATIONS} or more (a run's final score "
                              f"is the mean of its last {LAST_EVALUATIONS} evaluations)")
        named = set(chosen)
        for run in (r for r in every_run if r.id in named):
            if run.status != "finished":
                raise ConfigError(f"run {run.id} is {state(run)}, not finished; only finished runs are thinned "
                                  "(their curve is complete)")
            interval = json.loads(run.config)["train"]["eval_every"]
            if every < 1 or every % interval:
                raise ConfigError(f"--every {every}; allowed: a multiple of run {run.id}'s evaluation interval, "
                                  f"{interval:,} steps")
    what = f"sweep {sweep}'s {len(chosen)} run(s)" if sweep is not None else f"run(s) {', '.join(map(str, chosen))}"
    _confirm(yes, f"Keep only the evaluations at multiples of {every:,} steps and the last {keep_last} of {what} in "
                  f"{display_url(db)}?", "thinned")
    with user_errors():
        size = database.size()
        removed, total = database.thin(chosen, every, keep_last)
        database.compact()
        after = database.size()
    console.print(f"thinned {what}: removed {removed:,} of {total:,} evaluations"
                  + (f"; the database went from {size / 2**20:.1f} to {after / 2**20:.1f} MiB" if size and after else ""),
                  highlight=False)
