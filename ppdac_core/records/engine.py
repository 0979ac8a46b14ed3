"""Connecting to a results database: engines, SQLite's settings, URLs as they may be shown, and its errors.

SQLite connections get foreign keys and a busy timeout (WAL is set once, by the repository, when it creates
a database), so several processes can write one file at once; a reader opens an SQLite file read-only.
"""

from __future__ import annotations

import os
import re
import sqlite3
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlparse

from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import ArgumentError, NoSuchModuleError

DEFAULT_URL = "sqlite:///results/ppdac.db"


class DatabaseError(RuntimeError):
    """The database cannot be used; the message is one line for the user."""


class CheckpointError(RuntimeError):
    """A checkpoint or policy file in the database's folders cannot be written or read; one line for the user."""


BUSY_TIMEOUT_S = 30.0
"""How long a write waits for another process's write lock before it fails; $PPDAC_DB_TIMEOUT (seconds) overrides it."""


CONNECT_TIMEOUT_S = 10
"""How long a connection to a database server may take before it fails: a host that drops packets would
otherwise hold a command (or a cluster task) for the system's TCP timeout, minutes."""


def seconds_setting(name: str, default: float) -> float:
    """A number of seconds from the environment variable `name` if set (0 to a day), else `default`."""
    raw = os.environ.get(name, "")
    try:
        seconds = float(raw) if raw else default
    except ValueError:
        seconds = -1.0
    if not 0 <= seconds <= 86_400:
        raise DatabaseError(f"{name}={raw!r}; allowed: seconds from 0 to 86400")
    return seconds


def busy_timeout_s() -> float:
    """The wait for a held write lock, from $PPDAC_DB_TIMEOUT if set."""
    return seconds_setting("PPDAC_DB_TIMEOUT", BUSY_TIMEOUT_S)


def sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute(f"PRAGMA busy_timeout = {round(busy_timeout_s() * 1000)}")
    cursor.execute("PRAGMA foreign_keys = ON")
    cursor.close()


FILES_ENV = "PPDAC_FILES"
"""The folder of a server database's checkpoints/ and policies/ (default results/); a cluster's nodes share it."""


def checkpoint_dir_for(url: str) -> Path:
    """Checkpoints live beside an SQLite file, else under $PPDAC_FILES/checkpoints (default results/checkpoints)."""
    path = sqlite_file(url)
    return path.parent / "checkpoints" if path is not None else Path(os.environ.get(FILES_ENV) or "results") / "checkpoints"


def sqlite_file(url: str) -> Path | None:
    """The file of an SQLite URL (`sqlite:///file:PATH?mode=ro&uri=true` included), None for memory or a server."""
    parsed = make_url(url)
    name = parsed.database
    if parsed.get_backend_name() != "sqlite" or not name or name == ":memory:":
        return None
    if parsed.query.get("uri") == "true" and name.startswith("file:"):
        name = urlparse(name).path
    return Path(name) if name and name != ":memory:" else None


def anywhere_url(url: str) -> str:
    """The URL with a relative SQLite path made absolute: what a process in another working folder (a cluster
    task) must be given to open the same file, not one of its own."""
    path = sqlite_file(url)
    if path is None or path.is_absolute() or make_url(url).query.get("uri") == "true":
        return url
    return make_url(url).set(database=str(path.resolve())).render_as_string(hide_password=False)


SECRET_KEYS = re.compile(r"(?i)([?&](?:password|passwd|pwd|secret|token|sslpassword)=)[^&]*")


def display_url(url: str) -> str:
    """`url` as printed anywhere: the password masked, whether after the user name (even one holding `@`, up to
    the last `@` before the host) or in the query string, also where SQLAlchemy cannot parse the URL."""
    scheme, sep, rest = url.partition("://")
    if not sep:
        return SECRET_KEYS.sub(r"\1***", url)
    authority, slash, tail = rest.partition("/")
    user, at, host = authority.rpartition("@")
    if at and ":" in user:
        authority = f"{user.split(':', 1)[0]}:***@{host}"
    return SECRET_KEYS.sub(r"\1***", f"{scheme}://{authority}{slash}{tail}")


def make_engine(url: str, create: bool, readonly: bool = False, given_as: str = "--db") -> Engine:
    """An engine for the URL; a SQLite file's folder is made with `create`, else the file must exist.

    `given_as` names where the user gave the URL (an option, or an argument such as SRC), as its errors say.

    `readonly` opens an existing SQLite file read-only; in a folder this user cannot write, and with no
    write-ahead log to read, as immutable too, since SQLite could not make its shared-memory file there.
    """
    shown = display_url(url)
    if url.partition("://")[2].partition("/")[0].count("@") > 1:
        raise DatabaseError(f"{given_as} {shown!r}: an '@' in its user name or password is ambiguous; allowed: write it "
                            "as %40, e.g. postgresql://user:pa%40word@host/db")
    try:
        parsed = make_url(url)
    except (ArgumentError, ValueError) as err:  # ValueError: a port that is not a number
        reason = "" if isinstance(err, ArgumentError) else f" ({first_line(err)})"
        raise DatabaseError(f"{given_as} {shown!r} is not a database URL{reason}; e.g. sqlite:///results/ppdac.db") from None
    try:
        if parsed.get_backend_name() == "sqlite":
            path = sqlite_file(url)
            if path is not None and (path.is_dir() or not path.name):
                raise DatabaseError(f"{given_as} {shown!r} names a folder; allowed: a database file in it, "
                                    "e.g. sqlite:///results/ppdac.db")
            if path is not None and not create and not path.exists():
                raise DatabaseError(
                    f"{given_as} {shown!r}: no database at {path}; allowed: an existing ppdac database "
                    "(run, sweep and reproduce create one)"
                )
            if path is not None and readonly and path.exists():
                engine = create_engine("sqlite://", creator=read_only(path))
                event.listen(engine, "connect", sqlite_pragmas)
                return engine
            if path is not None:
                try:
                    path.parent.mkdir(parents=True, exist_ok=True)
                except OSError as err:
                    raise DatabaseError(f"{given_as} {shown!r}: cannot create {path.parent} ({err.strerror})") from None
            engine = create_engine(parsed, connect_args={"timeout": busy_timeout_s()})
            event.listen(engine, "connect", sqlite_pragmas)
            return engine
        server = {"connect_timeout": CONNECT_TIMEOUT_S} if parsed.get_backend_name() == "postgresql" else {}
        return create_engine(parsed, pool_pre_ping=True, connect_args=server)
    except (NoSuchModuleError, ImportError) as err:
        raise DatabaseError(f"{given_as} {shown!r}: no driver for it ({first_line(err)})") from None
    except ArgumentError as err:
        raise DatabaseError(f"{given_as} {shown!r}: {first_line(err)}") from None


def read_only(path: Path) -> Callable[[], sqlite3.Connection]:
    """A connection factory for the SQLite file at `path`, read-only."""
    wal = path.with_name(path.name + "-wal")
    immutable = not os.access(path.parent, os.W_OK) and not wal.exists()
    uri = f"file:{quote(str(path.resolve()))}?mode=ro" + ("&immutable=1" if immutable else "")
    timeout = busy_timeout_s()
    return lambda: sqlite3.connect(uri, uri=True, timeout=timeout)


def first_line(err: BaseException) -> str:
    """The first line of an error's message (SQLAlchemy appends SQL and a link below it)."""
    return str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
