"""Whether the process behind a run or a database writer is alive: on this host the process decides, not a clock."""

from __future__ import annotations

import os
import socket
from datetime import datetime, timedelta, UTC

from ppdac_core.records.models import Run, utcnow

STALE_AFTER_S = 300
"""A running run with no heartbeat for this long is taken to be dead (killed, machine off)."""


HOST = socket.gethostname()


def process_alive(pid: int) -> bool:
    """Whether a process with this id exists on this host (a zombie counts as gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


def process_started(pid: int) -> datetime | None:
    """When the process with this id started (UTC, to the clock tick), from /proc; None where that cannot be read."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/stat", encoding="ascii") as f:
            boot = next(int(line.split()[1]) for line in f if line.startswith("btime "))
    except (OSError, ValueError, IndexError, StopIteration):
        return None
    return datetime.fromtimestamp(boot + ticks / os.sysconf("SC_CLK_TCK"), UTC).replace(tzinfo=None)


WRITER_MARK = "writer:"
"""Key prefix of the meta rows by which a process says it is writing runs: writer:PID:HOST."""


def writer_mark() -> str:
    """This process's mark (the host cut to fit the key's 64 characters)."""
    return f"{WRITER_MARK}{os.getpid()}:{HOST[:40]}"


def process_gone(pid: int, seen: datetime | None) -> bool:
    """Whether the process `pid` of this host, last seen alive at `seen`, is gone: no such process, or one that
    started after it was seen (another that took a dead one's id)."""
    if not process_alive(pid):
        return True
    started = process_started(pid)
    return started is not None and seen is not None and started > seen + timedelta(seconds=2)


def mark_is_dead(key: str, since: str) -> bool:
    """Whether the writer that left this mark is gone: on this host, its process is (or was replaced)."""
    try:
        pid_text, host = key.removeprefix(WRITER_MARK).split(":", 1)
        pid, started = int(pid_text), datetime.fromisoformat(since)
    except ValueError:
        return False
    return host == HOST[:40] and pid > 0 and process_gone(pid, started)


def is_stale(run: Run) -> bool:
    """A run still marked running whose process is gone.

    On the host that runs it the process decides, not the clock: a live
    process in a long evaluation is not stale however old its heartbeat, and
    a process that started after the run's last heartbeat is another that
    took a dead one's id. Elsewhere (another machine of a cluster) the
    heartbeat stopping for STALE_AFTER_S says so.
    """
    if run.status != "running":
        return False
    if run.host == HOST and run.pid is not None:
        return process_gone(run.pid, run.heartbeat_at or run.started_at)
    return run.heartbeat_at is None or (utcnow() - run.heartbeat_at).total_seconds() > STALE_AFTER_S
