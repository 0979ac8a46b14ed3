"""The performance table of README: `ppdac bench` on the configurations the targets name.

    python benchmarks/perf_table.py [--repeats 3] [--steps 20000]

Prints a markdown table (and writes results/bench.json) with training env
steps/s, evaluation env steps/s (every run's 100 episodes at once), CPU s per
1,000 steps, peak memory and time to first step, plus the bare environments'
speed, and each training speed's target with whether it is met.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

from ppdac_core.running.bench import bench

CASES = [  # algo, env, stacked runs, processes they are split over
    ("ppdac", "coin2", 1, 1),
    ("iac", "coin2", 1, 1),
    ("seac", "coin2", 1, 1),
    ("iac", "coin2", 15, 1),
    ("iac", "coin2", 15, 2),
    ("ppdac", "coin2", 15, 1),
    ("ppdac", "coin2", 15, 2),
    ("ppdac", "coin3", 1, 1),
    ("iac", "coin3", 1, 1),
    ("ppdac", "coin10", 1, 1),
    ("iac", "coin10", 1, 1),
    ("ppdac", "lbf2", 1, 1),
    ("iac", "lbf2", 1, 1),
    ("seac", "lbf2", 1, 1),
    ("seac", "coin2", 15, 2),
    ("iac", "lbf2", 15, 2),
    ("ppdac", "lbf2", 15, 2),
    ("seac", "lbf2", 15, 2),
]
TARGETS: dict[tuple[str, str, int, int], float | str] = {
    ("ppdac", "coin2", 1, 1): 17_000,  # the target of docs/performance.md
    ("iac", "coin2", 1, 1): 30_000,
    ("iac", "coin2", 15, 2): 250_000,
    ("ppdac", "coin2", 15, 2): 100_000,
    ("ppdac", "coin3", 1, 1): 4_700,  # measured floors less 15%
    ("iac", "coin3", 1, 1): 8_700,
    ("ppdac", "coin10", 1, 1): 2_900,
    ("iac", "coin10", 1, 1): 8_700,
    **{(algo, "lbf2", runs, procs): "coin2" for algo in ("ppdac", "iac", "seac") for runs, procs in ((1, 1), (15, 2))},
}
"""Least training env steps/s per case; "coin2" means within 1.3x of the same case on coin2."""
LBF_SLACK = 1.3


def target(case: tuple[str, str, int, int], measured: dict[tuple[str, str, int, int], float]) -> float | None:
    """The case's least acceptable speed, or None where it has no target."""
    goal = TARGETS.get(case)
    if isinstance(goal, str):
        algo, _, runs, procs = case
        return measured[(algo, goal, runs, procs)] / LBF_SLACK
    return goal


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", type=int, default=20_000)
    args = parser.parse_args()
    rows = []
    print(
        "| algo | env | runs | processes | env steps/s | eval env steps/s | CPU s / 1k steps | peak MB | first step s "
        "| bare env steps/s (4 / 1024 copies) | target env steps/s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    measured: dict[tuple[str, str, int, int], float] = {}
    for algo, env, runs, processes in CASES:
        steps = args.steps if runs == 1 else max(args.steps // 4, 5000)
        r = bench(algo, env, runs, steps, args.repeats, processes=processes)
        rows.append(asdict(r))
        measured[(algo, env, runs, processes)] = r.steps_per_second
        goal = target((algo, env, runs, processes), measured)
        verdict = "" if goal is None else f"{goal:,.0f} {'✓' if r.steps_per_second >= goal else '✗'}"
        print(
            f"| {algo} | {env} | {runs} | {processes} | {r.steps_per_second:,.0f} | {r.eval_steps_per_second:,.0f} | "
            f"{r.cpu_s_per_1000:.3f} | "
            f"{r.peak_rss_mb:,.0f} | {r.first_step_s:.2f} | {r.bare_env_steps_per_second:,.0f} / "
            f"{r.bare_env_1024_steps_per_second or float('nan'):,.0f} | {verdict} |",
            flush=True,
        )
    Path("results").mkdir(exist_ok=True)
    Path("results/bench.json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
