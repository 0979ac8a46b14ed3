"""End-to-end wall time of a sweep or a figure as a user runs it, split into training and evaluation.

    python benchmarks/sweep_time.py sweep lambda --steps 1000000
    python benchmarks/sweep_time.py reproduce fig3a --seeds 10 --steps 1000000
    python benchmarks/sweep_time.py sweep lambda --steps 1000000 --config bfloat16.toml
    python benchmarks/sweep_time.py sweep lambda --steps 500000 --code /tmp/old   # another checkout's code

Runs the real command into a fresh database each time: as configured, and
(sweeps only) with a single evaluation per run (`--eval-every` set to the
budget), so the difference is what the evaluations cost. At a budget below the
configured one it projects to the configured steps, and a fixed start-up cost
must not be projected with the steps: compiling the losses takes 40-70 s a
process, once, and at a tenth of the budget a linear projection would count it
ten times. So the configured command also runs at `--fixed-steps` (a tenth of
`--steps` unless told), and the two give a line, start-up plus seconds per step;
the projection is that line at the configured steps. Every measurement runs with
the compile mode that the configured budget would get (PPDAC_COMPILE as set, else
`auto`'s choice for that budget) and an inductor cache of its own, empty: each
compiles from scratch, as a first sweep does, so no measurement gains from
another's compiling (a warm cache takes about 6 s where a cold one takes 40-70).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from ppdac_core.config import ConfigError, load_experiments
from ppdac_core.config.compiling import compile_mode
from ppdac_core.maths.compiled import compiler_available
from ppdac_core.running.reproduce import budget_steps, figure
from ppdac_core.running.trainer import COMPILE_FROM


@dataclass(frozen=True)
class Line:
    """Wall time as start-up plus a cost per step, through two measured budgets."""

    fixed: float
    per_step: float

    @classmethod
    def through(cls, small: tuple[int, float], large: tuple[int, float]) -> Line:
        per_step = (large[1] - small[1]) / (large[0] - small[0])
        return cls(large[1] - per_step * large[0], per_step)

    def at(self, steps: int) -> float:
        return self.fixed + self.per_step * steps


def timed(command: list[str], cwd: Path, env: dict[str, str]) -> float:
    """Seconds the command takes; its output is dropped unless it fails."""
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, cwd=cwd, env=env)
    if done.returncode != 0:
        sys.exit(f"{' '.join(command)} failed:\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
    return time.perf_counter() - start


def projected_compile_mode(configured: int) -> str:
    """PPDAC_COMPILE for every measurement: as the user set it, else what `auto` gives a run of `configured` steps
    on the CPU (compiled from COMPILE_FROM steps where inductor finds a C++ compiler, as the trainer decides)."""
    mode = compile_mode()
    if mode != "auto":
        return mode
    return "on" if configured >= COMPILE_FROM and compiler_available() else "off"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("kind", choices=("sweep", "reproduce"))
    parser.add_argument("name", help="the sweep (lambda, rho, ...) or the figure (fig3a, ...)")
    parser.add_argument("--steps", type=int, required=True, help="steps per run to measure at")
    parser.add_argument("--fixed-steps", type=int, default=None,
                        help="the smaller budget that separates start-up from per-step cost (default: steps / 10)")
    parser.add_argument("--seeds", type=int, default=None)
    parser.add_argument("--config", default=None, help="experiments.toml to read (default: the command's own)")
    parser.add_argument("--code", type=Path, default=Path.cwd(),
                        help="checkout whose ppdac to time, run from its folder (default: this folder)")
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
    small = args.fixed_steps or args.steps // 10
    if not 0 < small < args.steps:
        sys.exit(f"--fixed-steps {small}; allowed: a budget above 0 and below --steps ({args.steps})")
    if not (args.code / "ppdac_cli").is_dir():
        sys.exit(f"--code {args.code}: no ppdac checkout there; allowed: a folder holding ppdac_cli/ and ppdac_core/")
    try:
        mode = projected_compile_mode(configured)
    except ConfigError as err:
        sys.exit(str(err))
    env = os.environ | {"PYTHONPATH": str(args.code.resolve()), "PPDAC_COMPILE": mode}
    extra = ["--seeds", str(args.seeds)] if args.seeds else []
    extra += ["--config", str(Path(args.config).resolve())] if args.config else []
    with tempfile.TemporaryDirectory() as tmp:
        def seconds(db: str, steps: int, *more: str) -> float:
            command = ["ppdac", args.kind, args.name, "--steps", str(steps), *extra, "--db", f"sqlite:///{tmp}/{db}"]
            command += ["--out", f"{tmp}/plots"] if args.kind == "reproduce" else []
            return timed(command + list(more), args.code, env | {"TORCHINDUCTOR_CACHE_DIR": f"{tmp}/inductor-{db}"})

        total = seconds("full.db", args.steps)
        print(f"{args.kind} {args.name} at {args.steps:,} steps per run (PPDAC_COMPILE={mode}, code {args.code}): "
              f"{total / 60:.1f} min end to end")
        training = None
        if args.kind == "sweep":
            training = seconds("train.db", args.steps, "--eval-every", str(args.steps))
            print(f"  with one evaluation per run: {training / 60:.1f} min, so evaluations take "
                  f"{(total - training) / 60:.1f} min")
        if configured == args.steps:
            return
        line = Line.through((small, seconds("small.db", small)), (args.steps, total))
        print(f"  start-up {line.fixed:.0f} s (from a run of {small:,} steps); projected to {configured:,} steps: "
              f"{line.at(configured) / 60:.0f} min", end="")
        if training is None:
            print()
            return
        evaluation = (total - training) / args.steps * configured
        print(f" (training {(line.at(configured) - evaluation) / 60:.0f}, evaluation {evaluation / 60:.0f})")


if __name__ == "__main__":
    main()
