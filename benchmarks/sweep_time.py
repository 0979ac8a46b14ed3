"""End-to-end wall time of a sweep or a figure as a user runs it, split into training and evaluation.

    python benchmarks/sweep_time.py sweep lambda --steps 1000000
    python benchmarks/sweep_time.py reproduce fig3a --seeds 10 --steps 1000000
    python benchmarks/sweep_time.py sweep lambda --steps 1000000 --config bfloat16.toml
    python benchmarks/sweep_time.py sweep lambda --steps 500000 --code /tmp/old   # another checkout's code
    python benchmarks/sweep_time.py sweep lambda --steps 500000 --against /tmp/old --pairs 3 --config bfloat16.toml

Runs the real command into a fresh database each time: as configured, and
(sweeps only) with a single evaluation per run (`--eval-every` set to the
budget), so the difference is what the evaluations cost, projected by how many
each run makes (counted at both budgets: a sweep that keeps fewer of its
grid's, `keep_every`, makes a fixed last 20 and a share of the rest). At a budget below the
configured one it projects to the configured steps, and a fixed start-up cost
must not be projected with the steps: compiling the losses takes 40-70 s a
process, once, and at a twentieth of the budget a linear projection would
count it twenty times. So the configured command also runs at `--fixed-steps`
(a tenth of `--steps` unless told), and the two give a line, start-up plus
seconds per step; the projection is that line at the configured steps. Every
measurement runs with the compile mode that the configured budget would get
(PPDAC_COMPILE as set, else `auto`'s choice for that budget) and an inductor
cache of its own, empty at its start: its first command, at `--fixed-steps`,
compiles from scratch as a user's first sweep does, and the rest load what it
compiled (about 6 s), so that the line's slope carries none of compiling's
variation (tens of seconds from one cold run to the next); what the cold run
took beyond the warm one at the same budget is added to the projection once.

With `--against DIR` it measures this checkout and DIR's in turn, `--pairs`
times each, in the order DIR, --code, --code, DIR, DIR, --code, ... so that a
machine that speeds up or slows down steadily over the window weighs on both
alike, and prints each pair's ratio, their median, and the ratio of the two
medians. `--config` is --code's alone; DIR's measurements read DIR's
own experiments.toml.
"""

from __future__ import annotations

import argparse
import os
import sqlite3
import statistics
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


def evaluations_per_run(db: Path) -> float:
    """How many evaluations each run of a measured database made: a sweep that keeps only some of its grid's
    (`keep_every`) makes a fixed last 20 and a share of the rest, which a projection by steps alone would
    count twenty times over."""
    with sqlite3.connect(db) as raw:
        made, runs = raw.execute("select count(*), count(distinct run_id) from evaluations").fetchone()
    return made / runs


def projected_compile_mode(configured: int) -> str:
    """PPDAC_COMPILE for every measurement: as the user set it, else what `auto` gives a run of `configured` steps
    on the CPU (compiled from COMPILE_FROM steps where inductor finds a C++ compiler, as the trainer decides)."""
    mode = compile_mode()
    if mode != "auto":
        return mode
    return "on" if configured >= COMPILE_FROM and compiler_available() else "off"


@dataclass(frozen=True)
class Measurement:
    """One checkout's sweep or figure, end to end, projected to the configured steps."""

    minutes: float
    training: float | None
    evaluation: float | None


@dataclass(frozen=True)
class Job:
    """What to measure, the same for every checkout timed in one window."""

    kind: str
    name: str
    steps: int
    small: int
    configured: int
    seeds: int | None
    mode: str

    def measure(self, code: Path, config: Path | None) -> Measurement:
        """Time `code`'s command into fresh databases under one inductor cache, empty at the start, and print
        what it found.

        The first command compiles from scratch, as a user's first sweep does,
        and the rest load what it compiled: compiling takes 40-70 s and varies by
        tens of seconds between two runs, which a projection to 20 times the
        steps would multiply into minutes. So the line is drawn through two warm
        runs, and the cold run's extra seconds are added once, as measured.
        """
        env = os.environ | {"PYTHONPATH": str(code.resolve()), "PPDAC_COMPILE": self.mode}
        extra = ["--seeds", str(self.seeds)] if self.seeds else []
        extra += ["--config", str(config.resolve())] if config else []
        with tempfile.TemporaryDirectory() as tmp:
            def seconds(db: str, steps: int, *more: str) -> float:
                command = ["ppdac", self.kind, self.name, "--steps", str(steps), *extra, "--db", f"sqlite:///{tmp}/{db}"]
                command += ["--out", f"{tmp}/plots"] if self.kind == "reproduce" else []
                return timed(command + list(more), code, env | {"TORCHINDUCTOR_CACHE_DIR": f"{tmp}/inductor"})

            cold, warm, total = seconds("cold.db", self.small), seconds("small.db", self.small), seconds("full.db", self.steps)
            line = Line.through((self.small, warm), (self.steps, total))
            compiling = cold - warm
            minutes = (line.at(self.configured) + compiling) / 60
            print(f"{self.kind} {self.name} (PPDAC_COMPILE={self.mode}, code {code}"
                  f"{f', config {config}' if config else ''}): {self.small:,} steps per run {cold:.0f} s cold, "
                  f"{warm:.0f} s warm; {self.steps:,} steps {total / 60:.1f} min warm")
            print(f"  start-up {line.fixed + compiling:.0f} s ({compiling:.0f} s of it compiling); projected to "
                  f"{self.configured:,} steps: {minutes:.0f} min", end="")
            if self.kind != "sweep":
                print(flush=True)
                return Measurement(minutes, None, None)
            training = seconds("train.db", self.steps, "--eval-every", str(self.steps))
            made = Line.through(*((steps, evaluations_per_run(Path(tmp) / db))
                                  for steps, db in ((self.small, "small.db"), (self.steps, "full.db"))))
            evaluation = (total - training) / (made.at(self.steps) - 1) * made.at(self.configured) / 60
            print(f" (training {minutes - evaluation:.0f}, evaluation {evaluation:.0f}: at {self.steps:,} steps "
                  f"one evaluation per run took {training / 60:.1f} min; {made.at(self.steps):,.0f} evaluations "
                  f"a run there, {made.at(self.configured):,.0f} projected)", flush=True)
            return Measurement(minutes, minutes - evaluation, evaluation)


def interleaved(job: Job, code: Path, config: Path | None, against: Path, pairs: int) -> list[tuple[Measurement, Measurement]]:
    """`pairs` measurements of each checkout, ordered against, code, code, against, against, code, ...: each pair
    is (against, code), its two measured next to each other."""
    found = []
    for pair in range(pairs):
        order = [(against, None), (code, config)] if pair % 2 == 0 else [(code, config), (against, None)]
        first, second = (job.measure(where, toml) for where, toml in order)
        found.append((first, second) if pair % 2 == 0 else (second, first))
    return found


def pair_ratios(pairs: list[tuple[Measurement, Measurement]]) -> list[float]:
    """Each (against, code) pair's ratio: this checkout's minutes over the other's, measured beside it."""
    return [ours.minutes / theirs.minutes for theirs, ours in pairs]


def summary(pairs: list[tuple[Measurement, Measurement]]) -> list[str]:
    """Each pair's ratio (this checkout over the other), their median, and the ratio of the medians."""
    ratios = pair_ratios(pairs)
    theirs_median = statistics.median(theirs.minutes for theirs, _ in pairs)
    ours_median = statistics.median(ours.minutes for _, ours in pairs)
    lines = [f"pair {k + 1}: {ours.minutes:.0f} against {theirs.minutes:.0f} min, ratio {ratio:.2f}"
             for k, ((theirs, ours), ratio) in enumerate(zip(pairs, ratios, strict=True))]
    lines.append(f"median ratio {statistics.median(ratios):.2f} (range {min(ratios):.2f}-{max(ratios):.2f}); "
                 f"medians {ours_median:.0f} against {theirs_median:.0f} min, ratio {ours_median / theirs_median:.2f}")
    return lines


def job_from(kind: str, name: str, steps: int, fixed_steps: int | None, seeds: int | None,
             config: Path | None) -> Job:
    """The job the arguments describe, or exit with a one-line error naming the bad one."""
    experiments = load_experiments(config)
    if kind == "sweep":
        if name not in experiments.sweeps:
            sys.exit(f"unknown sweep {name!r}; allowed: {', '.join(experiments.sweeps)}")
        configured = experiments.sweeps[name].steps
    else:
        try:
            configured = budget_steps(experiments, figure(name), "paper")
        except ConfigError as err:
            sys.exit(str(err))
    small = fixed_steps or steps // 10
    if not 0 < small < steps:
        sys.exit(f"--fixed-steps {small}; allowed: a budget above 0 and below --steps ({steps})")
    try:
        mode = projected_compile_mode(configured)
    except ConfigError as err:
        sys.exit(str(err))
    return Job(kind, name, steps, small, configured, seeds, mode)


def checkout(path: Path, flag: str) -> Path:
    """`path` if it holds a ppdac checkout, else exit naming the flag."""
    if not (path / "ppdac_cli").is_dir():
        sys.exit(f"{flag} {path}: no ppdac checkout there; allowed: a folder holding ppdac_cli/ and ppdac_core/")
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("kind", choices=("sweep", "reproduce"))
    parser.add_argument("name", help="the sweep (lambda, rho, ...) or the figure (fig3a, ...)")
    parser.add_argument("--steps", type=int, required=True, help="steps per run to measure at")
    parser.add_argument("--fixed-steps", type=int, default=None,
                        help="the smaller budget that separates start-up from per-step cost (default: steps / 10)")
    parser.add_argument("--seeds", type=int, default=None)
    parser.add_argument("--config", type=Path, default=None,
                        help="experiments.toml to read (default: the command's own)")
    parser.add_argument("--code", type=Path, default=Path.cwd(),
                        help="checkout whose ppdac to time, run from its folder (default: this folder)")
    parser.add_argument("--against", type=Path, default=None,
                        help="another checkout to measure in turn with --code, in one window")
    parser.add_argument("--pairs", type=int, default=3, help="with --against: measurements of each (default: 3)")
    args = parser.parse_args()
    job = job_from(args.kind, args.name, args.steps, args.fixed_steps, args.seeds, args.config)
    code = checkout(args.code, "--code")
    if args.against is None:
        job.measure(code, args.config)
        return
    against = checkout(args.against, "--against")
    if args.pairs < 1:
        sys.exit(f"--pairs {args.pairs}; allowed: 1 or more")
    print(*summary(interleaved(job, code, args.config, against, args.pairs)), sep="\n")


if __name__ == "__main__":
    main()
