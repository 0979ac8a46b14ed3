"""Ctrl-C, SIGTERM and SIGHUP stop training at the next safe point instead of mid-update."""

from __future__ import annotations

import os
import select
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from ppdac_core.records.storage import process_alive

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class StopRequest:
    """Set by the first stop signal (or by `request`); a second SIGINT interrupts at once."""

    def __init__(self) -> None:
        self.signal: int | None = None

    def __call__(self) -> bool:
        return self.signal is not None

    def request(self, signum: int) -> None:
        """Ask to stop as if `signum` had arrived (the first request wins)."""
        if self.signal is None:
            self.signal = signum

    def _handle(self, signum: int, _frame: Any) -> None:
        if self.signal is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.request(signum)

    @property
    def exit_code(self) -> int:
        """128 + the signal number, as shells report it (130 for Ctrl-C, 143 for SIGTERM, 129 for SIGHUP)."""
        return 128 + (self.signal or signal.SIGINT)


@contextmanager
def stop_on_signals(
    request: StopRequest | None = None, signals: tuple[signal.Signals, ...] = STOP_SIGNALS
) -> Iterator[StopRequest]:
    """Route `signals` (the stop signals by default) to `request` (a new one by default) while the block runs."""
    request = request or StopRequest()
    previous = {sig: signal.signal(sig, request._handle) for sig in signals}
    try:
        yield request
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def stop_when_orphaned(request: StopRequest, then: Callable[[], None], parent: int, every_s: float = 0.5) -> None:
    """Once the process `parent` (its id as the parent itself said) is gone, ask `request` to stop and call
    `then`, from a daemon thread.

    A sweep's workers must not train on for hours when the command that
    started them was killed: this makes them checkpoint, close their runs and
    exit. The watch is on the command's own process, not on this process's
    parent: workers fork from a server process, and a command killed while a
    worker started would already be gone when the worker first looked.
    """

    def watch() -> None:
        wait_for_exit(parent, every_s)
        request.request(signal.SIGTERM)
        then()

    threading.Thread(target=watch, name="ppdac-parent-watch", daemon=True).start()


def wait_for_exit(pid: int, every_s: float) -> None:
    """Return once the process `pid` has ended: at its exit through a pidfd where Linux has them, so a worker
    stops within one update of its command's death rather than training on for up to `every_s`; else by
    looking every `every_s` seconds."""
    try:
        fd = os.pidfd_open(pid)
    except (AttributeError, OSError):  # no pidfds here, or the process is gone already
        while process_alive(pid):
            time.sleep(every_s)
        return
    try:
        select.select([fd], [], [])
    finally:
        os.close(fd)
