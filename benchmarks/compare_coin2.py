"""Compare PPDAC, IAC and SEAC on coin2 with several seeds (issue: PPDAC and SEAC on the shared core).

Runs every (algorithm, seed) to the same budget in a process pool, records them
in an SQLite file, and prints the mean total return over seeds, with its 95%
Student-t half-width, at regular points of training.

    python benchmarks/compare_coin2.py --steps 1000000 --seeds 3 --workers 2
"""

from __future__ import annotations

import argparse
import math
from concurrent.futures import ProcessPoolExecutor
from statistics import mean, stdev

from ppdac_core.config import load_experiments
from ppdac_core.storage import Database
from ppdac_core.trainer import train

T_95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571}


def one_run(args: tuple[str, int, int, str, dict]) -> tuple[str, int, float]:
    algo, seed, steps, url, extra = args
    config = load_experiments().resolve(algo, "coin2", {"seed": seed, "steps": steps} | extra)
    result = train(config, Database(url))
    return algo, seed, result.steps_per_second


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--db", default="sqlite:///results/compare_coin2.db")
    parser.add_argument("--every", type=int, default=100_000, help="steps between printed rows")
    args = parser.parse_args()
    db = Database(args.db)
    labels = {"iac": ("iac", {}), "seac": ("seac", {}), "ppdac": ("ppdac", {"zeta": 0.0})}
    jobs = [(algo, seed, args.steps, args.db, extra) for algo, extra in labels.values() for seed in range(1, args.seeds + 1)]
    with ProcessPoolExecutor(args.workers) as pool:
        for algo, seed, speed in pool.map(one_run, jobs):
            print(f"finished {algo} seed {seed}: {speed:,.0f} steps/s", flush=True)
    curves: dict[str, dict[int, list[float]]] = {}
    for run in db.runs(env="coin2"):
        if run.status != "finished" or run.total_steps != args.steps:
            continue
        for ev in run.evaluations:
            curves.setdefault(run.algo, {}).setdefault(ev.step, []).append(ev.mean_return)
    header = f"{'step':>10} " + " ".join(f"{algo:>20}" for algo in labels)
    print(header)
    for step in range(args.every, args.steps + 1, args.every):
        cells = []
        for algo in labels:
            values = curves.get(algo, {}).get(step, [])
            if len(values) >= 2:
                half = T_95.get(len(values) - 1, 1.96) * stdev(values) / math.sqrt(len(values))
                cells.append(f"{mean(values):>9.2f} ± {half:<8.2f}")
            else:
                cells.append(f"{(values or [math.nan])[0]:>20.2f}")
        print(f"{step:>10,} " + " ".join(f"{c:>20}" for c in cells))


if __name__ == "__main__":
    main()
