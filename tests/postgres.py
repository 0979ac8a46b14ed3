"""A real PostgreSQL server for the tests, started by them in a temporary folder: Debian's `postgresql` package
(its `initdb` and `pg_ctl`, on PATH or under /usr/lib/postgresql), listening on a Unix socket only.

As root the server runs as the `postgres` user, which the package creates; PostgreSQL refuses to run as root.
Where no server can be started the tests that need one are skipped, with the reason in the suite's summary.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
import tempfile
import uuid
from pathlib import Path

SERVER_SETTINGS = ("-c", "listen_addresses=", "-c", "fsync=off", "-c", "synchronous_commit=off",
                   "-c", "full_page_writes=off", "-c", "max_connections=200")
"""Speed over durability: the tests kill ppdac's processes, never the server."""


def _tool(name: str) -> str | None:
    found = shutil.which(name)
    if found is None:
        candidates = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))
        found = candidates[-1] if candidates else None
    return found


def _run(name: str, command: list[str]) -> None:
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    if done.returncode:
        lines = (done.stderr or done.stdout).strip().splitlines()
        raise RuntimeError(f"{name} failed: {lines[-1] if lines else f'exit status {done.returncode}'}")


class Server:
    """One server per test process, started on first use; each test gets a database of its own on it."""

    def __init__(self) -> None:
        self.folder = Path(tempfile.mkdtemp(prefix="ppdac-pg-"))
        self.socket = self.folder / "socket"
        self.data = self.folder / "data"
        self.socket.mkdir()
        initdb, pg_ctl = _tool("initdb"), _tool("pg_ctl")
        if initdb is None or pg_ctl is None:
            raise RuntimeError("PostgreSQL's initdb and pg_ctl are not installed (Debian: apt-get install postgresql)")
        as_user: list[str] = []
        if os.geteuid() == 0:
            try:
                account = pwd.getpwnam("postgres")
            except KeyError:
                raise RuntimeError("running as root and there is no postgres user to run the server as") from None
            os.chown(self.folder, account.pw_uid, account.pw_gid)
            os.chown(self.socket, account.pw_uid, account.pw_gid)
            as_user = ["runuser", "-u", "postgres", "--"]
        self._pg_ctl = [*as_user, pg_ctl, "-D", str(self.data)]
        _run("initdb", [*as_user, initdb, "-D", str(self.data), "-U", "postgres", "--auth=trust", "-E", "UTF8", "--no-sync"])
        options = " ".join([f"-k {self.socket}", *(a if a == "-c" else f"'{a}'" for a in SERVER_SETTINGS)])
        _run("pg_ctl start", [*self._pg_ctl, "-w", "-o", options, "-l", str(self.folder / "server.log"), "start"])

    def url(self, database: str) -> str:
        """The SQLAlchemy URL of `database` on this server."""
        return f"postgresql+psycopg://postgres@/{database}?host={self.socket}"

    def new_database(self) -> str:
        """A new, empty database's URL."""
        name = f"t_{uuid.uuid4().hex[:12]}"
        self.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def drop(self, url: str) -> None:
        from sqlalchemy.engine import make_url

        self.execute(f'DROP DATABASE IF EXISTS "{make_url(url).database}" WITH (FORCE)')

    def execute(self, sql: str) -> None:
        import psycopg

        with psycopg.connect(host=str(self.socket), user="postgres", dbname="postgres", autocommit=True) as conn:
            conn.execute(sql)

    def stop(self) -> None:
        subprocess.run([*self._pg_ctl, "-m", "immediate", "stop"], capture_output=True, timeout=60)
        shutil.rmtree(self.folder, ignore_errors=True)
