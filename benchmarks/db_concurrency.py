"""Several processes write runs and evaluations into one SQLite file at full speed.

    python benchmarks/db_concurrency.py --processes 4 --seconds 60

Each process repeatedly records a run with five evaluations. Afterwards the
evaluations in the file are counted against what the writers report; any
"database is locked" would surface as an exception in a writer.
"""

from __future__ import annotations

import argparse
import sqlite3
import tempfile
import time
from multiprocessing import get_context
from pathlib import Path

from ppdac_core.records.storage import Database, EvalResult, EvaluationRow, NewRun


def writer(url: str, worker: int, seconds: float) -> int:
    db = Database(url)
    written = 0
    deadline = time.time() + seconds
    while time.time() < deadline:
        [run_id] = db.start_runs([NewRun("iac", "coin2", worker, "{}", 1000)])
        for step in range(1, 6):
            db.add_evaluations(step * 100, 0.0, [EvaluationRow(run_id, EvalResult(1, float(step), 0.0, [float(step)]), {})])
            written += 1
        db.finish_run(run_id, "finished", 500, 1.0)
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--processes", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=60.0)
    args = parser.parse_args()
    path = Path(tempfile.mkdtemp()) / "concurrency.db"
    url = f"sqlite:///{path}"
    Database(url)
    start = time.time()
    with get_context("spawn").Pool(args.processes) as pool:
        counts = pool.starmap(writer, [(url, w, args.seconds) for w in range(args.processes)])
    elapsed = time.time() - start
    with sqlite3.connect(path) as raw:
        stored = raw.execute("select count(*) from evaluations").fetchone()[0]
        runs = raw.execute("select count(*) from runs").fetchone()[0]
    print(f"{args.processes} processes, {elapsed:.0f} s: {sum(counts):,} evaluations written, {stored:,} stored, "
          f"{runs:,} runs; {sum(counts) / elapsed:,.0f} evaluations/s; lost {sum(counts) - stored}")


if __name__ == "__main__":
    main()
