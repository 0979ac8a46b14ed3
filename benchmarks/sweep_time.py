"""End-to-end wall time of a sweep or a figure as a user runs it, split into training and evaluation.

    python benchmarks/sweep_time.py sweep lambda --steps 1000000
    python benchmarks/sweep_time.py reproduce fig3a --seeds 10 --steps 1000000
    python benchmarks/sweep_time.py sweep lambda --steps 1000000 --config bfloat16.toml

Runs the real command twice into a fresh database each time: once as
configured, once with a single evaluation per run (sweeps only; `--eval-every`
set to the budget), so the difference is what the evaluations cost. At a
budget below the configured one it projects both parts linearly to the
configured steps (per-step costs do not change with the budget; start-up is a
few seconds) and says so.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ppdac_core.config import ConfigError, load_experiments
from ppdac_core.running.reproduce import budget_steps, figure


def timed(command: list[str]) -> float:
    """Seconds the command takes; its output is dropped unless it fails."""
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"{' '.join(command)} failed:\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("kind", choices=("sweep", "reproduce"))
    parser.add_argument("name", help="the sweep (lambda, rho, ...) or the figure (fig3a, ...)")
    parser.add_argument("--steps", type=int, required=True, help="steps per run to measure at")
    parser.add_argument("--seeds", type=int, default=None)
    parser.add_argument("--config", default=None, help="experiments.toml to read (default: the command's own)")
    args = parser.parse_args()
    experiments = load_experiments(Path(args.config) if args.config else None)
    if args.kind == "sweep":
        if args.name not in experiments.sweeps:
            sys.exit(f"unknown sweep {args.name!r}; allowed: {', '.join(experiments.sweeps)}")
        configured = experiments.sweeps[args.name].steps
    else:
        try:
            configured = budget_steps(experiments, figure(args.name), "paper")
        except ConfigError as err:
            sys.exit(str(err))
    scale = configured / args.steps
    seeds = ["--seeds", str(args.seeds)] if args.seeds else []
    seeds += ["--config", args.config] if args.config else []
    with tempfile.TemporaryDirectory() as tmp:
        def command(db: str, *extra: str) -> list[str]:
            base = ["ppdac", args.kind, args.name, "--steps", str(args.steps), *seeds, "--db", f"sqlite:///{tmp}/{db}"]
            return base + (["--out", f"{tmp}/plots"] if args.kind == "reproduce" else []) + list(extra)

        total = timed(command("full.db"))
        print(f"{args.kind} {args.name} at {args.steps:,} steps per run: {total / 60:.1f} min end to end")
        if args.kind == "sweep":
            training = timed(command("train.db", "--eval-every", str(args.steps)))
            evaluation = total - training
            print(f"  with one evaluation per run: {training / 60:.1f} min, so evaluations take {evaluation / 60:.1f} min")
            if scale != 1:
                print(
                    f"  projected to {configured:,} steps: {total * scale / 60:.0f} min "
                    f"(training {training * scale / 60:.0f}, evaluation {evaluation * scale / 60:.0f})"
                )
        elif scale != 1:
            print(f"  projected to {configured:,} steps: {total * scale / 60:.0f} min")


if __name__ == "__main__":
    main()
