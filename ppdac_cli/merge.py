"""`ppdac merge SRC... --into DST` gathers the finished runs that separate machines recorded into one database;
`ppdac copy SRC DEST` copies one database whole (or its finished runs) while runs may still write to it."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from ppdac_cli.common import check_can_record, console, user_errors
from ppdac_core.records.storage import Database, display_url


def as_url(text: str) -> str:
    """A database given as a SQLAlchemy URL, or as the path of an SQLite file."""
    return text if "://" in text else f"sqlite:///{text}"


def merge(
    sources: Annotated[list[str], typer.Argument(metavar="SRC...", help="Databases to merge (URLs or SQLite files).")],
    into: Annotated[str, typer.Option("--into", help="The database to merge into (URL or SQLite file; made if new).")],
) -> None:
    """Copy the finished runs of other databases, with everything recorded of them, into one; each source once."""
    from ppdac_core.running.merge import merge as merge_databases  # policies are torch files: loaded only here

    with user_errors():
        results = merge_databases([as_url(s) for s in sources], as_url(into), check_can_record)
    table = Table(title=f"merged into {display_url(as_url(into))}")
    for column in ("source", "runs merged", "left unfinished", "note"):
        table.add_column(column, justify="left" if column in ("source", "note") else "right")
    for r in results:
        note = f"merged before, on {r.before} UTC: skipped" if r.before else ("finish them there, then merge again" if r.left else "")
        table.add_row(r.source, str(r.merged), str(r.left), note)
    console.print(table)


def copy(
    source: Annotated[str, typer.Argument(metavar="SRC", help="The database to copy (URL or SQLite file).")],
    dest: Annotated[Path, typer.Argument(metavar="DEST", help="The new SQLite file, in another folder.")],
    finished: Annotated[bool, typer.Option("--finished", help="Keep only the finished runs (and their sweeps).")] = False,
) -> None:
    """Copy an SQLite database consistently, even while runs write to it, with its runs' checkpoints and policies."""
    from ppdac_core.records.snapshot import copy_database

    with user_errors():
        copied = copy_database(Database(as_url(source), create=False, readonly=True, given_as="SRC"), dest, finished)
    left = f", {copied.left_out} unfinished left out" if finished else ""
    console.print(f"copied {copied.runs} run(s){left} and {copied.files} file(s) to {dest} "
                  f"({copied.size / 2**20:.1f} MiB)", highlight=False)
