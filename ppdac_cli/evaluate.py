"""`ppdac eval` and `ppdac render`: look at what a run learned, from its stored policy."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from ppdac_cli.common import DEFAULT_DB, DbOption, DeviceOption, check_count, check_device, console, user_errors
from ppdac_core.config import ConfigError
from ppdac_core.records.protect import refuse_protected
from ppdac_core.records.storage import Database

RunArgument = Annotated[int, typer.Argument(metavar="RUN", help="Run id (see `ppdac runs`).")]
SeedOption = Annotated[int, typer.Option(help="Seed of the episodes (their starts and the action noise).")]
MAX_EPISODES = 100_000
MAX_RENDERED = 20
"""Episodes one animation may show (each is up to a hundred drawn frames)."""
MAX_SEED = 2**63 - 1


def eval_(
    run_id: RunArgument,
    episodes: Annotated[int, typer.Option(help="Episodes, played in parallel copies.")] = 1000,
    seed: SeedOption = 0,
    device: DeviceOption = "cpu",
    db: DbOption = DEFAULT_DB,
) -> None:
    """Re-evaluate a run's stored policy (finished, interrupted or stale) and record it apart from its curve."""
    from ppdac_core.running.policy import evaluate_policy

    with user_errors():
        check_count("episodes", episodes, MAX_EPISODES)
        check_count("seed", seed, MAX_SEED, least=0)
        check_device(device)
        database = Database(db, create=False)
        row = evaluate_policy(database, database.run(run_id), episodes, seed, device)
    table = Table(title=f"run {run_id}: {row.source} ({row.policy_steps:,} steps), {episodes:,} episodes, seed {seed}")
    for column in ("", "mean return", "95% interval"):
        table.add_column(column, justify="right")
    table.add_row("total", f"{row.mean_return:.3f}", _interval(row.mean_return, row.half_width))
    for i, (mean, half) in enumerate(zip(row.agent_returns, row.agent_half_widths, strict=True)):
        table.add_row(f"agent {i}", f"{mean:.3f}", _interval(mean, half))
    console.print(table)
    console.print(f"recorded as policy evaluation {row.id} of run {run_id} (not part of its training curve)")


def _interval(mean: float, half: float | None) -> str:
    return "—" if half is None or math.isnan(half) else f"{mean - half:.3f} to {mean + half:.3f}"


def render(
    run_id: RunArgument,
    out: Annotated[Path, typer.Option("--out", help="Animation to write: .gif, or .mp4 with the video extra.")],
    episodes: Annotated[int, typer.Option(help="Episodes to show, one after another.")] = 1,
    seed: SeedOption = 0,
    force: Annotated[bool, typer.Option("--force", help="Write over an existing file.")] = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Draw episodes of a run's stored policy as an animation: rooms or field, step and returns so far."""
    from ppdac_core.running.policy import load_policy
    from ppdac_core.running.render import check_format, record, write_animation

    with user_errors():
        check_count("episodes", episodes, MAX_RENDERED)
        check_count("seed", seed, MAX_SEED, least=0)
        check_format(out)
        refuse_protected(out, db)
        if out.is_dir() or (out.exists() and not force):
            raise ConfigError(f"--out {str(out)!r} exists; allowed: a new file, or --force to replace a file")
        database = Database(db, create=False, readonly=True)
        policy = load_policy(database, database.run(run_id))
        frames = record(policy, episodes, seed)
        path = write_animation(frames, policy, out)
    console.print(f"wrote {path} ({len(frames)} frames, {episodes} episode(s) of run {run_id}, {policy.source})",
                  soft_wrap=True, highlight=False)
