"""The `ppdac` command's entry point: Ctrl-C while the command starts is one line, not an import's traceback.

Loading the CLI imports torch, matplotlib and SQLAlchemy, which takes seconds;
a SIGINT then used to surface as a KeyboardInterrupt deep inside an import.
Until the command itself runs (and takes over SIGINT), nothing has been
written, so the process just says so and exits with 130, as shells report a
Ctrl-C.
"""

from __future__ import annotations

import os
import signal
import sys
from types import FrameType


def _interrupted_while_starting(_signum: int, _frame: FrameType | None) -> None:
    sys.stderr.write("error: interrupted while starting; nothing was written\n")
    sys.stderr.flush()
    os._exit(130)


def main() -> None:
    """Load the CLI with Ctrl-C answered quietly, then run it with Python's usual Ctrl-C."""
    previous = signal.signal(signal.SIGINT, _interrupted_while_starting)
    from ppdac_cli.main import main as run

    signal.signal(signal.SIGINT, previous)
    run()
