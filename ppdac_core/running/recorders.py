"""Where a training group's reports go: the results database, TensorBoard and a progress bar, behind one interface.

A `GroupRun` tells every recorder the same three things: an update ended (with
the progress so far), an evaluation was made (one row per run still training),
and the group stopped. A new sink is one more `Recorder` subclass; the loop does
not change. The runs' start and end are not reports but claims on the database
(another process may be training the same configuration), so the group makes
those itself through the run repository.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from ppdac_core.records.storage import Database, EvalResult, EvaluationRow
from ppdac_core.records.tensorboard import TensorBoardLog

HEARTBEAT_EVERY_S = 30.0
"""Least time between two heartbeats of a group's runs: a run whose heartbeat is older than the stale window
and whose process is gone is closed as interrupted by the next command."""


@dataclass
class Progress:
    """What the loop reports after every update, for progress bars."""

    steps: int
    total_steps: int
    steps_per_second: float
    """Environment steps per second of all runs of the group together."""
    last_eval: tuple[int, EvalResult] | None
    """The first run's latest evaluation."""


class Recorder:
    """A sink for a group's reports; each hook does nothing here, and a recorder overrides the ones it keeps."""

    def updated(self, progress: Progress) -> None:
        """An update (and any evaluation after it) is done."""

    def alive(self) -> None:
        """The group is still working: called during long evaluations too, which can outlast a heartbeat."""

    def evaluated(self, steps: int, wall_time: float, rows: Sequence[EvaluationRow]) -> None:
        """An evaluation at `steps`: one row for each run still training."""

    def close(self) -> None:
        """The group stopped, for whatever reason."""


class DatabaseRecorder(Recorder):
    """Every evaluation committed at once, and a heartbeat for the runs still training (`running(run_id)`)."""

    def __init__(self, db: Database, run_ids: Sequence[int], running: Callable[[int], bool]) -> None:
        self.db, self.run_ids, self.running = db, list(run_ids), running
        self.last = time.perf_counter()

    def updated(self, progress: Progress) -> None:
        self.alive()

    def alive(self) -> None:
        if time.perf_counter() - self.last > HEARTBEAT_EVERY_S:
            self.db.heartbeat([i for i in self.run_ids if self.running(i)])
            self.last = time.perf_counter()

    def evaluated(self, steps: int, wall_time: float, rows: Sequence[EvaluationRow]) -> None:
        self.db.add_evaluations(steps, wall_time, rows)


class TensorBoardRecorder(Recorder):
    """Every evaluation, the diagnostics and the privacy account, live, as one TensorBoard run per ppdac run."""

    def __init__(self, folder: Path, run_ids: Sequence[int], names: Sequence[str]) -> None:
        self.member = {run_id: r for r, run_id in enumerate(run_ids)}
        self.log = TensorBoardLog(folder, names)

    def evaluated(self, steps: int, wall_time: float, rows: Sequence[EvaluationRow]) -> None:
        for row in rows:
            self.log.log(self.member[row.run_id], steps, row.result, row.diagnostics, row.accounts)

    def close(self) -> None:
        self.log.close()


class ProgressRecorder(Recorder):
    """Hands the progress after every update to `show` (a progress bar, a sweep's table)."""

    def __init__(self, show: Callable[[Progress], None]) -> None:
        self.show = show

    def updated(self, progress: Progress) -> None:
        self.show(progress)
