"""The `ppdac` command: a thin Typer front over ppdac_core.

Every command module is imported to build the command line, so none imports
torch at the top: the commands that train or play import it when they run, and
listing, plotting and privacy accounting start in a fraction of the time (a
test holds them to it).
"""

from __future__ import annotations

from typing import Annotated

import typer

from ppdac_core import __version__

from ppdac_cli import bench, compare, evaluate, inspect, merge, plot, privacy, reproduce, run, sweep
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
    "privacy-audit": privacy.privacy_audit,
    "bench": bench.bench,
    "reproduce": reproduce.reproduce,
    "compare": compare.compare,
    "delete": inspect.delete,
    "thin": inspect.thin,
    "merge": merge.merge,
    "copy": merge.copy,
    "eval": evaluate.eval_,
    "render": evaluate.render,
}
"""Each command by its name; every one is guarded, so an error that escapes it is one line, never a traceback."""
for name, command in COMMANDS.items():
    app.command(name)(guarded(command))


def _version(value: bool) -> None:
    if value:
        typer.echo(f"ppdac {__version__}")
        raise typer.Exit()


@app.callback()
def _options(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print ppdac's version and exit.")
    ] = False,
) -> None:
    """Privacy-preserving decentralized actor-critic: train, sweep, plot and account for privacy."""


def main() -> None:
    app()
