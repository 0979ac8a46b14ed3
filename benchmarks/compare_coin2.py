"""Compare PPDAC, IAC and SEAC on coin2 with several seeds (the PPDAC/SEAC issue's benchmark).

Each algorithm's seeds train stacked in one process (identical to training them
alone); the algorithms run in parallel processes. Everything is recorded in an
SQLite file; at the end the mean total return over seeds, with its 95%
Student-t half-width, is printed at regular points of training.

    python benchmarks/compare_coin2.py --steps 5000000 --seeds 3
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor

from ppdac_core.config import load_experiments
from ppdac_core.records.report import t_interval
from ppdac_core.records.storage import Database
from ppdac_core.running.group import train_group

ALGOS = {"iac": {}, "seac": {}, "ppdac": {"zeta": 0.0}}


def one_group(args: tuple[str, int, int, str]) -> tuple[str, list[float]]:
    algo, seeds, steps, url = args
    experiments = load_experiments()
    configs = [experiments.resolve(algo, "coin2", {"seed": s, "steps": steps} | ALGOS[algo]) for s in range(1, seeds + 1)]
    return algo, [r.steps_per_second * len(configs) for r in train_group(configs, Database(url))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--workers", type=int, default=3)
    parser.add_argument("--db", default="sqlite:///results/compare_coin2.db")
    parser.add_argument("--every", type=int, default=250_000, help="steps between printed rows")
    args = parser.parse_args()
    jobs = [(algo, args.seeds, args.steps, args.db) for algo in ("ppdac", "iac", "seac")]
    with ProcessPoolExecutor(args.workers) as pool:
        for algo, speeds in pool.map(one_group, jobs):
            print(f"finished {algo}: {speeds[0]:,.0f} env steps/s for its {args.seeds} stacked seeds", flush=True)
    curves: dict[str, dict[int, list[float]]] = {}
    for run in Database(args.db).runs(env="coin2"):
        if run.status == "finished" and run.total_steps == args.steps:
            for ev in run.evaluations:
                curves.setdefault(run.algo, {}).setdefault(ev.step, []).append(ev.mean_return)
    print(f"{'step':>10} " + " ".join(f"{algo:>22}" for algo in ALGOS))
    for step in range(args.every, args.steps + 1, args.every):
        cells = []
        for algo in ALGOS:
            values = curves.get(algo, {}).get(step, [])
            mean, half = t_interval(values) if values else (float("nan"), float("nan"))
            cells.append(f"{mean:8.2f} ± {half:<6.2f} (n={len(values)})")
        print(f"{step:>10,} " + " ".join(f"{c:>22}" for c in cells))


if __name__ == "__main__":
    main()
