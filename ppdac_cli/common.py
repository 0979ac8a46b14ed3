"""What every command shares: option aliases, the consoles and user-facing error handling."""

from __future__ import annotations

import errno
import functools
import json
import os
import tempfile
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any, Optional, TypeVar

import typer
from rich import box
from rich.console import Console
from rich.markup import escape
from rich.table import Table
from sqlalchemy.exc import SQLAlchemyError

from ppdac_core.config import ConfigError, RunConfig
from ppdac_core.records.report import ReportError
from ppdac_core.records.engine import busy_timeout_s
from ppdac_core.records.storage import (
    DEFAULT_URL, CheckpointError, Database, DatabaseError, display_url, first_line,
)
from ppdac_core.records.tensorboard import require_tensorboard

console = Console()
err_console = Console(stderr=True)

DbOption = Annotated[str, typer.Option("--db", help="SQLAlchemy URL of the results database.")]
ConfigOption = Annotated[
    Optional[Path],
    typer.Option("--config", help="experiments.toml to read (default: ./experiments.toml, else the bundled one)."),
]
DEFAULT_DB = DEFAULT_URL
SettingsOption = Annotated[
    str,
    typer.Option("--settings", help="Named settings: paper (Table 1) or authors (the figures' runs); docs/settings.md."),
]
DeviceOption = Annotated[
    str, typer.Option("--device", help="Where the learner runs: cpu, cuda or cuda:N (envs and acting stay on the CPU).")
]
TensorBoardOption = Annotated[
    Optional[Path],
    typer.Option(
        "--tensorboard",
        help="Log every evaluation live for TensorBoard here (default: the tensorboard.dir key of experiments.toml).",
    ),
]


def tensorboard_dir(option: Path | None, configured: str) -> Path | None:
    """The folder to log to: the option, else experiments.toml's; None for no logs. Checks the package is there."""
    folder = option or (Path(configured) if configured else None)
    if folder is not None:
        require_tensorboard()
        check_folder_writable(folder, "--tensorboard")
    return folder


def listing(title: str) -> Table:
    """A table of many rows (runs, sweeps) drawn to fit 80 columns: no vertical rules, one space between columns.

    A boxed table at 80 columns left the last column 3 characters wide, one value over six lines.
    """
    return Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False, collapse_padding=True)


def check_device(name: str) -> None:
    """Fail now on a `--device` this machine lacks. Any but the CPU loads torch to ask it; the CPU is always
    there, so a sweep's command, whose workers train, starts without torch."""
    if name == "cpu":
        return
    from ppdac_core.running.trainer import resolve_device

    resolve_device(name)


def check_compile() -> None:
    """Fail now on a PPDAC_COMPILE that no run could train under, before any database is made
    (`on` asks torch whether inductor finds a C++ compiler)."""
    from ppdac_core.config.compiling import compile_mode

    if compile_mode() == "on":
        from ppdac_core.running.trainer import checked_compile_mode

        checked_compile_mode()


def check_count(option: str, value: int, most: int, least: int = 1) -> None:
    """A count given on the command line (seeds, workers, threads): an integer from `least` (1) to `most`."""
    if not least <= value <= most:
        raise ConfigError(f"--{option} {value}; allowed: an integer from {least} to {most}")


def warn(database: Database) -> None:
    """Print what the user should know before trusting the database's contents, one line each, on stderr."""
    for message in database.warnings:
        err_console.print(f"[bold yellow]warning:[/] {escape(message)}", soft_wrap=True)


def warn_machine(configs: Sequence[RunConfig], device: str) -> None:
    """Print, on stderr, what would make these runs much slower on this machine than the user expects."""
    from ppdac_core.running.resources import emulated_bfloat16

    message = emulated_bfloat16(configs, device)
    if message is not None:
        err_console.print(f"[bold yellow]warning:[/] {escape(message)}", soft_wrap=True)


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


def database_failure(err: SQLAlchemyError, db: str | None) -> str:
    """One line for an error the database raised mid-command (a lock held too long, a read-only or damaged file)."""
    where = f"database {display_url(db)!r}" if db else "the database"
    reason = first_line(err)
    if "database is locked" in reason:
        return (
            f"{where} is locked: another process held its write lock for more than {busy_timeout_s():g} s; "
            "try again when it is done (PPDAC_DB_TIMEOUT sets how many seconds to wait)"
        )
    if "readonly database" in reason:
        return f"{where} is read-only here; allowed: a database this user can write"
    if "disk I/O error" in reason or "disk is full" in reason:
        return (f"{where} could not be written ({reason}: the disk is full or failing); what was committed is kept, "
                "and a run stopped by it resumes once there is room (ppdac resume)")
    return f"{where} cannot be used: {reason}"


Command = TypeVar("Command", bound=Callable[..., Any])


def guarded(command: Command) -> Command:
    """`command` with any user-facing or database error that escapes it turned into one line (exit status 2)."""

    @functools.wraps(command)
    def guarded_command(*args: Any, **kwargs: Any) -> Any:
        try:
            with user_errors():
                return command(*args, **kwargs)
        except SQLAlchemyError as err:
            raise fail(database_failure(err, kwargs.get("db"))) from None
        except OSError as err:  # an output that cannot be written: a full device, a folder, no permission
            where = f" {err.filename}" if err.filename else ""
            raise fail(f"cannot write{where}: {err.strerror or err}; nothing else was changed") from None
        except ValueError as err:
            if not stored_value_error(err):
                raise
            where = f"database {display_url(kwargs['db'])!r}" if kwargs.get("db") else "the database"
            raise fail(f"{where} holds a value that cannot be read ({first_line(err)}); it is damaged") from None

    return guarded_command  # type: ignore[return-value]


def stored_value_error(err: ValueError) -> bool:
    """Whether `err` came from decoding a stored value: JSON text (a run's config), or a column SQLAlchemy converts
    (a date, a JSON list) in a damaged row. Any other ValueError is a bug and keeps its traceback."""
    return isinstance(err, json.JSONDecodeError) or any(
        f"{os.sep}sqlalchemy{os.sep}" in frame.filename for frame in traceback.extract_tb(err.__traceback__)
    )


def check_folder_writable(path: Path, what: str) -> None:
    """Fail now if `path` cannot become a folder this user writes in, so training fails before it starts, not at
    its first evaluation. Nothing is created: the probe file goes in the nearest folder that exists, and is removed.
    """
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    try:
        if not existing.is_dir():
            raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR))
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as err:
        raise fail(f"{what} {path}: cannot write there ({err.strerror}); allowed: a folder this user can write") from None


def check_can_record(database: Database) -> None:
    """Everything a training command writes, checked before the first run row: the database and its folders."""
    database.check_writable()
    check_folder_writable(database.checkpoint_dir, "checkpoint folder")
    check_folder_writable(database.policy_dir, "policy folder")
