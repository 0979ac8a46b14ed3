"""`ppdac copy`: a consistent copy of an SQLite results database, taken while runs may still be writing to it.

The copy is SQLite's online backup of the file and its write-ahead log, so it
holds every committed transaction and no half of one. It is the same database
in another folder (the same id, so its runs' checkpoints and policies stay
valid and come along), less the marks the source's writers left: they name
processes that write to the source, never to the copy, and kept there they
would read as writers that died and lost their log. It is written beside its
destination and renamed into place, so a copy that is stopped leaves no DEST;
one killed outright leaves its hidden partial file, which the next copy to
that destination removes once its process is gone.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import create_engine, delete, select

from ppdac_core.records.engine import read_only
from ppdac_core.records.models import Meta, Run, Sweep
from ppdac_core.records.processes import WRITER_MARK, process_alive
from ppdac_core.records.storage import Database, DatabaseError, display_url


@dataclass(frozen=True)
class Copied:
    """What a copy holds: its runs, the runs of the source it left out, and the run files it brought."""

    runs: int
    left_out: int
    files: int
    size: int


def copy_database(source: Database, dest: Path, finished_only: bool = False) -> Copied:
    """Copy `source` (an SQLite file) to the new file `dest`, with its runs' checkpoints and policies; with
    `finished_only`, the copy keeps the finished runs alone and the sweeps that still have runs."""
    if source.file is None:
        raise DatabaseError(f"{display_url(source.url)!r} is a server database; allowed: an SQLite file "
                            "(copy a server's database with its own tools, e.g. pg_dump)")
    if dest.exists():
        raise DatabaseError(f"{dest} exists; allowed: a new file (ppdac copy never overwrites)")
    if dest.resolve().parent == source.file.resolve().parent:
        raise DatabaseError(f"{dest} lies beside {source.file}, where the two would share their runs' checkpoint and "
                            "policy files; allowed: a file in another folder")
    dest.parent.mkdir(parents=True, exist_ok=True)
    for stale in dest.parent.glob(f".{dest.name}.*.partial"):
        pid = stale.name.removeprefix(f".{dest.name}.").removesuffix(".partial")
        if pid.isdigit() and not process_alive(int(pid)):
            stale.unlink(missing_ok=True)
    partial = dest.with_name(f".{dest.name}.{os.getpid()}.partial")
    try:
        with closing(read_only(source.file)()) as reading, closing(sqlite3.connect(partial)) as writing:
            reading.backup(writing)
        kept, left = _prune(partial, finished_only)
        copy = Database(f"sqlite:///{partial}", create=False)
        copy.compact()
        size = copy.size() or 0
        copy.engine.dispose()
        files = _bring_files(source, dest.parent, kept)
        os.replace(partial, dest)
    finally:
        partial.unlink(missing_ok=True)
    return Copied(len(kept), left, files, size)


RunFiles = tuple[str | None, str | None]
"""A run's checkpoint and policy file names."""


def _prune(path: Path, finished_only: bool) -> tuple[list[RunFiles], int]:
    """Drop the writers' marks (and, if asked, every unfinished run) in one transaction; the runs kept, and the
    number dropped."""
    engine = create_engine(f"sqlite:///{path}")
    try:
        with engine.begin() as conn:
            conn.exec_driver_sql("PRAGMA foreign_keys = ON")
            conn.execute(delete(Meta).where(Meta.key.startswith(WRITER_MARK, autoescape=True)))
            before = len(conn.execute(select(Run.id)).all())
            if finished_only:
                conn.execute(delete(Run).where(Run.status != "finished"))
                conn.execute(delete(Sweep).where(Sweep.id.not_in(select(Run.sweep_id).where(Run.sweep_id.is_not(None)))))
            kept: list[RunFiles] = [(c, p) for c, p in conn.execute(select(Run.checkpoint, Run.policy))]
        return kept, before - len(kept)
    finally:
        engine.dispose()


def _bring_files(source: Database, folder: Path, kept: list[RunFiles]) -> int:
    """Copy the kept runs' checkpoint and policy files into the copy's folders (named alike: one database); a
    failure removes what this copy wrote before it."""
    wanted = [(source.checkpoint_dir / name, folder / "checkpoints" / name) for name, _ in kept if name]
    wanted += [(source.policy_dir / name, folder / "policies" / name) for _, name in kept if name]
    written: list[Path] = []
    try:
        for origin, target in dict.fromkeys(wanted):
            if origin.exists():
                if not target.parent.is_dir():
                    target.parent.mkdir(parents=True)
                    written.append(target.parent)
                shutil.copy2(origin, target)
                written.append(target)
    except OSError:
        for path in reversed(written):
            if path.is_dir():
                path.rmdir()
            else:
                path.unlink(missing_ok=True)
        raise
    return sum(1 for path in written if not path.is_dir())
