"""Does training learn? IAC on a one-agent coin room whose lever spawns a coin for the puller.

    python benchmarks/learning.py --steps 300000

Prints every evaluation (mean total return over 100 episodes) and the gain over
the first one. A random policy scores about 3 here; pulling the lever and
walking to the coin scores far more.
"""

from __future__ import annotations

import argparse

from ppdac_core.config import load_experiments
from ppdac_core.records.storage import Database
from ppdac_core.running.group import train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=300_000)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--env", default="coin1_selfish")
    parser.add_argument("--db", default="sqlite:///results/learning.db")
    args = parser.parse_args()
    config = load_experiments().resolve("iac", args.env, {"steps": args.steps, "seed": args.seed})
    result = train(config, Database(args.db))
    for step, ev in result.evaluations:
        print(f"{step:>9,}  {ev.mean_return:8.2f}")
    first, last = result.evaluations[0][1].mean_return, result.evaluations[-1][1].mean_return
    print(f"first {first:.2f} -> last {last:.2f} (gain {last - first:+.2f}) at {result.steps_per_second:,.0f} steps/s")


if __name__ == "__main__":
    main()
