"""The `ppdac` command: a thin Typer front over ppdac_core."""

from __future__ import annotations

import typer

from ppdac_cli import bench, compare, inspect, plot, privacy, reproduce, run, sweep
from ppdac_cli.common import guarded

app = typer.Typer(
    help="Privacy-preserving decentralized actor-critic: train, sweep, plot and account for privacy.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
COMMANDS = {
    "run": run.run,
    "resume": run.resume,
    "runs": inspect.runs,
    "show": inspect.show,
    "envs": inspect.envs,
    "sweep": sweep.sweep,
    "sweeps": sweep.sweeps,
    "plot": plot.plot,
    "export": plot.export,
    "privacy-eps": privacy.privacy_eps,
    "bench": bench.bench,
    "reproduce": reproduce.reproduce,
    "compare": compare.compare,
}
"""Each command by its name; every one is guarded, so an error that escapes it is one line, never a traceback."""
for name, command in COMMANDS.items():
    app.command(name)(guarded(command))


def main() -> None:
    app()
