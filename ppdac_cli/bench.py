"""`ppdac bench`: training speed, CPU time, memory and start-up of one algorithm on one environment."""

from __future__ import annotations

from typing import Annotated, Optional

import typer
from rich.table import Table

from ppdac_cli.common import (
    ConfigOption,
    DeviceOption,
    SettingsOption,
    check_count,
    check_compile,
    check_device,
    console,
    fail,
    user_errors,
    warn_machine,
)
from ppdac_core.config import (
    MOST_PROCESSES, PAPER, ConfigError, default_experiments_path, load_experiments, parse_assignment,
)
from ppdac_core.running.bench import DEFAULT_STEPS
from ppdac_core.running.resources import check_memory


def bench(
    algo: Annotated[str, typer.Option(help="Algorithm: iac, seac or ppdac.")] = "ppdac",
    env: Annotated[str, typer.Option(help="Environment preset.")] = "coin2",
    runs: Annotated[int, typer.Option(help="Runs (seeds) stacked into one batched computation.")] = 1,
    steps: Annotated[int, typer.Option(help="Training steps per run and repeat.")] = DEFAULT_STEPS,
    repeats: Annotated[int, typer.Option(help="Fresh processes measured; medians are reported.")] = 3,
    threads: Annotated[int, typer.Option(help="Intra-op threads of torch (1 suits single runs).")] = 1,
    processes: Annotated[int, typer.Option(help="Split the runs over this many concurrent processes.")] = 1,
    settings: SettingsOption = PAPER,
    device: DeviceOption = "cpu",
    set_: Annotated[
        Optional[list[str]], typer.Option("--set", help="Override any value: key=value (e.g. estimator_precision=bfloat16).")
    ] = None,
    json_: Annotated[bool, typer.Option("--json", help="Print machine-readable JSON.")] = False,
    config: ConfigOption = None,
) -> None:
    """Measure env steps/s of training (no evaluation) and of evaluation, CPU s per 1,000 steps, peak memory,
    time to first rollout, the updates made, and the bare env's steps/s, under the named settings."""
    from ppdac_core.running.bench import bench as run_bench

    with user_errors():
        for name, value in (("runs", runs), ("repeats", repeats), ("threads", threads), ("processes", processes)):
            check_count(name, value, MOST_PROCESSES)
        if processes > runs:
            raise ConfigError(f"--processes {processes} for --runs {runs}; allowed: at most one process per run")
        overrides = dict(parse_assignment(item) for item in set_ or [])
        resolved = load_experiments(config).resolve(algo, env, {**overrides, "steps": steps}, settings)
        check_memory([resolved] * runs, processes)
        warn_machine([resolved], device)
        check_device(device)
        check_compile()
    try:
        result = run_bench(algo, env, runs, steps, repeats, threads, processes, device,
                           config or default_experiments_path(), settings, overrides)
    except RuntimeError as err:  # a measuring process failed: its last line says why
        raise fail(str(err)) from None
    if json_:
        typer.echo(result.to_json())
        return
    given = "".join(f", {key}={value}" for key, value in overrides.items())
    table = Table(title=f"{algo} on {env} ({settings} settings{given}): {runs} run(s) in {processes} process(es), "
                        f"{threads} thread(s) on {device}, {steps:,} steps, median of {repeats}")
    table.add_column("measure")
    table.add_column("value", justify="right")
    table.add_row("training env steps/s (all runs)", f"{result.steps_per_second:,.0f}")
    table.add_row("CPU s per 1,000 steps", f"{result.cpu_s_per_1000:.3f}")
    table.add_row("evaluation env steps/s (all runs' episodes at once)", f"{result.eval_steps_per_second:,.0f}")
    table.add_row("learning updates per process", f"{result.updates:,}")
    table.add_row("losses through torch.compile", "yes" if result.compiled else "no (PPDAC_COMPILE, docs/usage.md)")
    table.add_row("warm-up before the timed steps (s), compiling included", f"{result.warm_up_s:.2f}")
    table.add_row("peak memory (MB)", f"{result.peak_rss_mb:,.0f}")
    table.add_row("time to first rollout (s)", f"{result.first_step_s:.2f}")
    table.add_row("bare env steps/s (training copies)", f"{result.bare_env_steps_per_second:,.0f}")
    many = result.bare_env_1024_steps_per_second
    table.add_row("bare env steps/s (1,024 copies)", "— (copies stepped in a loop)" if many is None else f"{many:,.0f}")
    console.print(table)
