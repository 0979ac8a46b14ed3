"""The `ppdac` command: a thin Typer front over ppdac_core."""

from __future__ import annotations

import typer

from ppdac_cli import bench, inspect, plot, privacy, reproduce, run, sweep

app = typer.Typer(
    help="Privacy-preserving decentralized actor-critic: train, sweep, plot and account for privacy.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
app.command("run")(run.run)
app.command("resume")(run.resume)
app.command("runs")(inspect.runs)
app.command("show")(inspect.show)
app.command("envs")(inspect.envs)
app.command("sweep")(sweep.sweep)
app.command("sweeps")(sweep.sweeps)
app.command("plot")(plot.plot)
app.command("export")(plot.export)
app.command("privacy-eps")(privacy.privacy_eps)
app.command("bench")(bench.bench)
app.command("reproduce")(reproduce.reproduce)


def main() -> None:
    app()
