"""What every command shares: option aliases, the consoles and user-facing error handling."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.markup import escape

from ppdac_core.config import ConfigError
from ppdac_core.report import ReportError
from ppdac_core.storage import DEFAULT_URL, DatabaseError
from ppdac_core.trainer import CheckpointError

console = Console()
err_console = Console(stderr=True)

DbOption = Annotated[str, typer.Option("--db", help="SQLAlchemy URL of the results database.")]
ConfigOption = Annotated[
    Optional[Path],
    typer.Option("--config", help="experiments.toml to read (default: ./experiments.toml, else the bundled one)."),
]
DEFAULT_DB = DEFAULT_URL
DeviceOption = Annotated[
    str, typer.Option("--device", help="Where the learner runs: cpu, cuda or cuda:N (envs and acting stay on the CPU).")
]


def fail(message: str) -> typer.Exit:
    """Print one error line; the caller raises the returned Exit (status 2)."""
    err_console.print(f"[bold red]error:[/] {escape(message)}", soft_wrap=True)
    return typer.Exit(2)


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn the core's user-facing errors into one line on stderr and exit status 2."""
    try:
        yield
    except (ConfigError, DatabaseError, CheckpointError, ReportError) as err:
        raise fail(str(err)) from None
