"""Files that no output of ppdac may overwrite: a database, its journal files, its checkpoints and policies.

A name compare misses a hard link or a symbolic link to the database, so an
existing output is compared by identity (device and inode, links followed);
one that does not exist yet by its resolved path, since a dangling link can
still name a `-wal` file that SQLite will create and then trust.
"""

from __future__ import annotations

import os
from pathlib import Path

from sqlalchemy.exc import ArgumentError

from ppdac_core.records.storage import DatabaseError, checkpoint_dir_for, display_url, sqlite_file

JOURNAL_SUFFIXES = ("-wal", "-shm", "-journal")


def protected_files(url: str) -> list[Path]:
    """The database file with its journal files (existing or not) and every file in its checkpoint and policy folders."""
    try:
        path = sqlite_file(url)
    except (ArgumentError, ValueError):
        return []
    files = [] if path is None else [path, *(path.with_name(path.name + s) for s in JOURNAL_SUFFIXES)]
    checkpoints = checkpoint_dir_for(url)
    for folder in (checkpoints, checkpoints.parent / "policies"):
        if folder.is_dir():
            files.extend(entry for entry in folder.iterdir() if entry.is_file())
    return files


def _identity(path: Path) -> tuple[int, int] | None:
    try:
        info = os.stat(path)
    except OSError:
        return None
    return info.st_dev, info.st_ino


def refuse_protected(path: Path, url: str, option: str = "--out") -> None:
    """A one-line DatabaseError if writing `path` would write over the database at `url` or one of its files."""
    protected = protected_files(url)
    target = _identity(path)
    if target is not None:
        hit = next((p for p in protected if _identity(p) == target), None)
    else:
        resolved = path.resolve()
        hit = next((p for p in protected if p.resolve() == resolved), None)
    if hit is not None:
        raise DatabaseError(
            f"{option} {path} is the database's own {hit.name} ({display_url(url)}); allowed: any other file"
        )
