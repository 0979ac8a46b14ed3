"""Several processes write runs and evaluations into one database at full speed.

    python benchmarks/db_concurrency.py --processes 4 --seconds 60
    python benchmarks/db_concurrency.py --db postgresql+psycopg://user@host/ppdac   # a new, empty server database

Each process repeatedly records a run with five evaluations. Afterwards the
evaluations in the database are counted against what the writers report; any
"database is locked" (or a server's deadlock) would surface as an exception in a writer.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from multiprocessing import get_context
from pathlib import Path

from sqlalchemy import func, select

from ppdac_core.records.models import Evaluation, Run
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
    parser.add_argument("--db", help="a new database's URL (default: a new SQLite file in a temporary folder)")
    args = parser.parse_args()
    url = args.db or f"sqlite:///{Path(tempfile.mkdtemp()) / 'concurrency.db'}"
    db = Database(url)
    start = time.time()
    with get_context("spawn").Pool(args.processes) as pool:
        counts = pool.starmap(writer, [(url, w, args.seconds) for w in range(args.processes)])
    elapsed = time.time() - start
    with db.session() as session:
        stored = session.scalar(select(func.count()).select_from(Evaluation))
        runs = session.scalar(select(func.count()).select_from(Run))
    print(f"{args.processes} processes, {elapsed:.0f} s: {sum(counts):,} evaluations written, {stored:,} stored, "
          f"{runs:,} runs; {sum(counts) / elapsed:,.0f} evaluations/s; lost {sum(counts) - stored}")


if __name__ == "__main__":
    main()
