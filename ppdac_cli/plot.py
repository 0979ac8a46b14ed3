"""`ppdac plot` and `ppdac export`: learning curves and sweep summaries from the results database.

By default every run outside a sweep is drawn, one figure per environment, and
every sweep gets its own figure (curves per value and the last-20 aggregate);
`--sweep ID` draws one sweep only, `--run` just the runs named. Failed,
interrupted and not-yet-evaluated runs are left out with a note.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional

import typer

from ppdac_cli.common import (
    DEFAULT_DB, DbOption, check_folder_writable, console, err_console, fail, tensorboard_dir, user_errors,
)
from ppdac_core.config import ALGO_CONFIGS
from ppdac_core.running.grid import GRID, stored_points
from ppdac_cli.statistics import IntervalOption, SeedLinesOption, StatOption, estimator
from ppdac_core.records.report import (
    Group,
    Summary,
    curve,
    group_runs,
    render_curves,
    render_grid,
    render_privacy_utility,
    render_profile,
    render_sweep,
    summarize,
    symbol,
    write_curves_csv,
    write_summary_csv,
)
from ppdac_core.records.protect import refuse_protected
from ppdac_core.maths.stats import Estimator
from ppdac_core.records.storage import Database, Run, Sweep, display_url, is_stale
from ppdac_core.records.tensorboard import export_runs

FORMATS = {"png": ("png",), "svg": ("svg",), "csv": ("csv",), "all": ("png", "svg", "csv")}
DEFAULT_FORMATS = ("png", "svg")
USABLE = ("finished", "running")

EnvOption = Annotated[Optional[str], typer.Option("--env", help="Only this environment.")]
AlgoOption = Annotated[Optional[list[str]], typer.Option("--algo", help="Only this algorithm (repeatable).")]
RunOption = Annotated[Optional[list[int]], typer.Option("--run", help="Only these run ids (repeatable).")]
SweepOption = Annotated[Optional[int], typer.Option("--sweep", help="A sweep's curves and its summary (see `ppdac sweep`).")]


@dataclass(frozen=True)
class Selection:
    """The groups to draw and, for `--sweep`, the sweep they belong to."""

    groups: list[Group]
    sweep: Sweep | None


def plot(
    env: EnvOption = None,
    algo: AlgoOption = None,
    run: RunOption = None,
    sweep: SweepOption = None,
    out: Annotated[Path, typer.Option("--out", help="Folder for the figures.")] = Path("results/plots"),
    format_: Annotated[
        Optional[str], typer.Option("--format", help="png, svg, csv or all (default: png and svg).")
    ] = None,
    db: DbOption = DEFAULT_DB,
    stat: StatOption = "mean",
    interval: IntervalOption = None,
    seeds_lines: SeedLinesOption = None,
    profile: Annotated[
        bool, typer.Option("--profile", help="Also draw each figure's performance profile (runs above each score).")
    ] = False,
) -> None:
    """Draw learning curves with 95% bands (the paper's mean ± t by default): one figure per environment, or a sweep's."""
    if format_ is not None and format_ not in FORMATS:
        raise fail(f"--format {format_!r}; allowed: {', '.join(FORMATS)}")
    est = estimator(stat, interval)
    formats = FORMATS[format_] if format_ else DEFAULT_FORMATS
    check_output_folder(out)
    if sweep is not None or run:
        selections = [select_runs(db, env, algo, run, sweep)]
    else:
        selections = [select_runs(db, env, algo, None, None, required=False)]
        selections += [select_runs(db, env, algo, None, i, required=False) for i in _sweep_ids(db)]
        if not any(s.groups for s in selections):
            raise fail(f"nothing to plot: no finished or running runs with evaluations match in {display_url(db)}")
    written: list[tuple[Path, str]] = []
    for selection in selections:
        written += draw(selection, out, formats, db, est, seeds_lines, profile)
    _print_written(written)


def check_output_folder(out: Path) -> None:
    """`--out` must be a folder this user can write (created if missing), checked before any work."""
    if out.exists() and not out.is_dir():
        raise fail(f"--out {out} is a file; allowed: a folder (created if missing)")
    check_folder_writable(out, "--out")


def safe_name(name: str) -> str:
    """`name` (from the database) as one file name inside the output folder: no separators, no leading dot.

    A name that had to change gets a digest of the original, so two names never share a file.
    """
    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", name).lstrip(".")[:100]
    if safe == name:
        return name
    return f"{safe or 'unnamed'}-{hashlib.sha256(name.encode()).hexdigest()[:8]}"


def output_stem(out: Path, name: str, db: str) -> Path:
    """Where the files named `name` go in `out`; none of them may be the database's."""
    stem = out / safe_name(name)
    with user_errors():
        for suffix in (".png", ".svg", ".csv", "-summary.csv"):
            refuse_protected(stem.with_name(stem.name + suffix), db)
    return stem


def draw(
    selection: Selection, out: Path, formats: Sequence[str], db: str, est: Estimator = Estimator(),
    seed_lines: bool | None = None, profile: bool = False,
) -> list[tuple[Path, str]]:
    """Write one selection's figures (and CSV, and a performance profile if asked) into `out`; (path, what) per file."""
    images = [f for f in formats if f != "csv"]
    written: list[tuple[Path, str]] = []
    if not selection.groups:
        return written
    if selection.sweep is not None:
        s = selection.sweep
        stem = output_stem(out, f"sweep-{s.id}-{s.param}", db)
        curves = [curve(g, est) for g in selection.groups]
        summaries = [summarize(g, estimator=est) for g in selection.groups]
        what = f"sweep {s.id}: {s.algo} on {s.env}, {len(curves)} values of {symbol(s.param)}"
        title = f"{s.env}: {s.algo.upper()} sweep over {symbol(s.param)} ({s.param})"
        if s.param == GRID:
            axes = s.axes or []
            what = f"sweep {s.id}: {s.algo} on {s.env}, a grid of {len(curves)} points"
            title = f"{s.env}: {s.algo.upper()} grid over {' × '.join(symbol(key) for key, _ in axes)}"
        if images and s.param == GRID:
            points = stored_points(axes)
            at = [points[int(g.value or 0)] for g in selection.groups]
            written += [(p, what) for p in render_curves(curves, s.env, stem, images, seed_lines)]
            for key, _ in axes:
                axis_stem = output_stem(out, f"{stem.name}-{key}", db)
                figures = render_grid(summaries, at, key, title, axis_stem, images, seed_lines)
                written += [(p, f"{what}, over {key}") for p in figures]
        elif images:
            written += [(p, what) for p in render_sweep(curves, summaries, s.param, title, stem, images, seed_lines)]
        if images and s.key == "zeta":  # a ζ sweep is the privacy-utility trade-off: drawn as such beside it
            privacy_stem = output_stem(out, f"{stem.name}-privacy-utility", db)
            written += [(p, f"{what}, final score against ε(δ) spent")
                        for p in render_privacy_utility(summaries, privacy_stem, images, seed_lines)]
        if images and profile:
            written += draw_profile(summaries, title, out, stem, db, images, what)
        if "csv" in formats:
            written.append((write_curves_csv(curves, stem.with_name(f"{stem.name}.csv")), what))
            written.append((write_summary_csv(summaries, stem.with_name(f"{stem.name}-summary.csv")), what))
        return written
    for env_name in dict.fromkeys(g.env for g in selection.groups):
        curves = [curve(g, est) for g in selection.groups if g.env == env_name]
        summaries = [summarize(c.group, estimator=est) for c in curves]
        what = f"{env_name}: {len(curves)} curves, {sum(c.n_seeds for c in curves)} runs"
        stem = output_stem(out, env_name, db)
        if images:
            written += [(p, what) for p in render_curves(curves, env_name, stem, images, seed_lines)]
        if images and profile:
            written += draw_profile(summaries, env_name, out, stem, db, images, what)
        if "csv" in formats:
            written.append((write_curves_csv(curves, stem.with_name(f"{stem.name}.csv")), what))
            written.append((write_summary_csv(summaries, stem.with_name(f"{stem.name}-summary.csv")), what))
    return written


def draw_profile(
    summaries: Sequence[Summary], title: str, out: Path, stem: Path, db: str, images: Sequence[str], what: str
) -> list[tuple[Path, str]]:
    """The performance profile of a figure's curves, beside the figure (its name ends in -profile)."""
    profile_stem = output_stem(out, f"{stem.name}-profile", db)
    return [(p, f"{what}, profile") for p in render_profile(summaries, title, profile_stem, images)]


def _sweep_ids(db: str) -> list[int]:
    with user_errors():
        database = Database(db, create=False, readonly=True)
    return [sweep.id for sweep in database.sweeps()]


def export(
    env: EnvOption = None,
    algo: AlgoOption = None,
    run: RunOption = None,
    sweep: SweepOption = None,
    out: Annotated[Path, typer.Option("--out", help="CSV file to write.")] = Path("results/plots/curves.csv"),
    force: Annotated[bool, typer.Option("--force", help="Overwrite existing files (never the database).")] = False,
    tensorboard: Annotated[
        Optional[Path], typer.Option("--tensorboard", help="Instead of CSV: TensorBoard logs of the selected runs here.")
    ] = None,
    db: DbOption = DEFAULT_DB,
    stat: StatOption = "mean",
    interval: IntervalOption = None,
) -> None:
    """Write the curves' numbers as CSV; with --sweep also its summary, to <out>-summary.csv."""
    est = estimator(stat, interval)
    if tensorboard is not None:
        with user_errors():
            tensorboard_dir(tensorboard, "")
        selection = select_runs(db, env, algo, run, sweep)
        runs = [r for g in selection.groups for r in g.runs]
        export_runs(runs, tensorboard)
        console.print(f"wrote TensorBoard logs of {len(runs)} runs under {tensorboard}", soft_wrap=True, highlight=False)
        return
    if not out.name:
        raise fail(f"--out {str(out)!r} names no file; allowed: a file name (CSV)")
    summary = out.with_name(f"{out.stem}-summary.csv")
    for path in (out, summary) if sweep is not None else (out,):
        check_output_file(path, force, db)
    selection = select_runs(db, env, algo, run, sweep)
    curves = [curve(g, est) for g in selection.groups]
    written = [(write_curves_csv(curves, out), f"{len(curves)} curves")]
    if selection.sweep is not None:
        written.append((write_summary_csv([summarize(g, estimator=est) for g in selection.groups], summary), "sweep summary"))
    _print_written(written)


def check_output_file(path: Path, force: bool, db: str) -> None:
    """A file export may write: not a folder, not the database, not an existing file unless `force`; its folder writable."""
    if path.is_dir():
        raise fail(f"--out {path} is a folder; allowed: a file name (CSV)")
    with user_errors():
        refuse_protected(path, db)
    if path.exists() and not force:
        raise fail(f"--out {path} exists; allowed: a new file, or --force to overwrite it")
    check_folder_writable(path.parent, "--out folder")


def select_runs(
    db: str,
    env: str | None,
    algos: Sequence[str] | None,
    run_ids: Sequence[int] | None,
    sweep_id: int | None,
    required: bool = True,
) -> Selection:
    """The runs the options name, grouped into curves; with `required`, none is an error.

    Notes on the runs left out are printed only on success, so an error stays one line.
    """
    notes: list[str] = []
    if sweep_id is not None and run_ids:
        raise fail("--sweep and --run both select runs; give one of them")
    for name in algos or []:
        if name not in ALGO_CONFIGS:
            raise fail(f"unknown algorithm {name!r}; allowed: {', '.join(ALGO_CONFIGS)}")
    with user_errors():
        database = Database(db, create=False, readonly=True)
        every = database.runs(evaluations=False)
        runs = [database.run(i) for i in dict.fromkeys(run_ids)] if run_ids else every
    sweeps = {s.id: s for s in database.sweeps()}
    sweep = None
    if sweep_id is not None:
        if sweep_id not in sweeps:
            known = f"sweeps {', '.join(map(str, sweeps))}" if sweeps else "no sweeps yet"
            raise fail(f"no sweep {sweep_id} in {display_url(db)}; this database has {known}")
        sweep = sweeps[sweep_id]
        runs = [r for r in runs if r.sweep_id == sweep_id]
    elif not run_ids:
        runs = [r for r in runs if r.sweep_id is None]
    if env is not None:
        known_envs = sorted({r.env for r in every})
        if env not in known_envs:
            raise fail(f"no runs on environment {env!r} in {display_url(db)}; environments with runs: {', '.join(known_envs) or 'none'}")
        runs = [r for r in runs if r.env == env]
    if algos:
        runs = [r for r in runs if r.algo in algos]
    if not run_ids:
        with user_errors():
            runs = database.runs(ids=[r.id for r in runs])
    usable = [r for r in runs if r.status in USABLE and not is_stale(r) and r.evaluations]
    if not usable and not required:
        return Selection([], sweep)
    if not usable:
        hint = "".join(f"; {note}" for note in notes)
        raise fail(f"nothing to plot: no finished or running runs with evaluations match in {display_url(db)}{hint}")
    left_out = [r for r in runs if r not in usable]
    if left_out:
        why = ", ".join(f"{r.id} ({_why_left_out(r)})" for r in left_out)
        notes.append(f"left out runs {why}")
    for note in notes:
        err_console.print(f"[dim]note:[/] {note}", soft_wrap=True, highlight=False)
    with user_errors():
        return Selection(group_runs(usable, {i: s.param for i, s in sweeps.items()}), sweep)


def _why_left_out(run: Run) -> str:
    if is_stale(run):
        return "stale: its process is gone"
    return run.status if run.status not in USABLE else "no evaluations"


def _print_written(written: Sequence[tuple[Path, str]]) -> None:
    """One line per file, so paths stay whole and easy to copy."""
    for path, what in written:
        console.print(f"wrote {path}  ({path.stat().st_size / 1024:,.1f} KiB; {what})", soft_wrap=True, highlight=False)
