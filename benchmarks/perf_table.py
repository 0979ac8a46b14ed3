"""The performance tables of docs/performance.md: `ppdac bench` on the configurations the targets name, and the
floor each key case is held to.

    python benchmarks/perf_table.py [--repeats 3] [--steps 20000]
    python benchmarks/perf_table.py --floors-only [--readme]
    python benchmarks/perf_table.py --floors-only --sweep-against /tmp/old [--readme]

Prints a markdown table (and writes results/bench.json) with training env
steps/s, evaluation env steps/s (every run's 100 episodes at once), CPU s per
1,000 steps, peak memory and start-up, plus the bare environments'
speed, and each training speed's target with whether it is met. Then, in the
same window, the floor table: for one PPDAC, IAC and SEAC coin2 run, and for
15 stacked PPDAC runs over two processes, `benchmarks/floor.py`'s float32
floor (two processes at once, 8 and 7 runs, for the last), the training speed
`ppdac bench` measures on the plain path (PPDAC_COMPILE=off) and compiled, as a
run of the paper's budget trains, and for PPDAC compiled with bfloat16
estimators (`estimator_precision`, an opt-in; only where the CPU multiplies
bfloat16 itself, as AVX-512 BF16 and AMX do), each compiled speed's ratio to
the float32 floor, and the better one against the least ratio asked for; for
PPDAC also the floor of the bfloat16 path (`floor.py --products bfloat16`) and
that path's ratio to it, the ceiling that path cannot pass. Each case runs
`--repeats` rounds of its floor and its speeds one after another, and each
ratio is the median of the rounds' own. For one process, floor.py times the
compiled loop (and PPDAC's bfloat16 one) beside each of its floors, five pairs
a round, and the better path's median over all pairs is the verdict: this
machine switches between two speeds every few seconds, and only a pair is sure
to see one speed on both sides (`verdict_ratio`).

With `--sweep-against DIR` (a checkout of the code a sweep's time is held to),
the same window then times the λ sweep end to end, this checkout's bfloat16
path (float32 where bfloat16 would be emulated) against DIR's code, in turn (`benchmarks/sweep_time.py --against`), and
prints that table too: each measurement's projection to the sweep's 10^7 steps
with its training and evaluation shares, the median of the pairs' ratios, and
the most it may be; and last, whether seeded runs still give DIR's numbers: a
PPDAC and an IAC coin2 run of 10^5 steps (ten evaluations) trained by each code,
this one on its plain path and compiled, their evaluations compared.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path

import sweep_time

from ppdac_core.config import load_experiments
from ppdac_core.running.bench import bench
from ppdac_core.running.resources import cpu_flags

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


FLOOR_CASES = [("ppdac", 1, 1, 0.5), ("iac", 1, 1, 0.5), ("seac", 1, 1, 0.5), ("ppdac", 15, 2, 0.7)]
"""algo, stacked coin2 runs, processes they are split over, least measured/floor ratio asked for."""


def floor_steps_per_second(
    algo: str, runs: int, processes: int, products: str = "float32"
) -> tuple[float, tuple[float, ...]]:
    """`benchmarks/floor.py`'s floor in env steps/s, its processes run at once, the runs split as a sweep does;
    and for one process its rounds' paired ratios (`Floor.paired`), its loop compiled as a run's is."""
    shares = [runs // processes + (p < runs % processes) for p in range(processes)]
    script = Path(__file__).with_name("floor.py")
    compiled = ["--compiled"] if processes == 1 else []
    children = [subprocess.Popen([sys.executable, str(script), "--algo", algo, "--runs", str(share), "--repeats", "5",
                                  "--products", products, *compiled, "--json"], stdout=subprocess.PIPE, text=True)
                for share in shares]
    total, paired = 0.0, ()
    for child in children:
        out, _ = child.communicate()
        if child.returncode != 0:
            raise SystemExit(f"floor.py --algo {algo} failed")
        result = json.loads(out.strip().splitlines()[-1])
        floor_ms = result["products_ms"] + result["rest_ms"] + result["env_ms"]
        total += result["env_steps"] / floor_ms * 1e3
        paired = tuple(result["paired"])
    return total, paired if processes == 1 else ()


def native_bfloat16() -> bool:
    """Whether this CPU multiplies bfloat16 itself (or may: its flags are unknown); elsewhere the opt-in is
    emulated, some 20 times slower than float32, and timing it would only lengthen the window."""
    flags = cpu_flags()
    return flags is None or bool(flags & {"avx512_bf16", "amx_bf16"})


EMULATED = ("This CPU has no bfloat16 products of its own (no avx512_bf16 or amx_bf16 in /proc/cpuinfo): the "
            "bfloat16 opt-in would be emulated, some 20 times slower than float32, so it is not measured here.")


def floor_round(algo: str, runs: int, processes: int, steps: int) -> tuple[dict[str, float], dict[str, list[float]]]:
    """One round of a key case: its floor and every path's training speed, measured one right after another;
    and for one process each compiled path's paired ratios to the float32 floor (`Floor.paired`)."""
    found, pairs = {}, {}
    found["floor"], pairs["compiled"] = floor_steps_per_second(algo, runs, processes)
    found["plain"], found["compiled"] = (bench_with(mode, algo, runs, steps, 1, processes) for mode in ("off", "auto"))
    if algo == "ppdac" and native_bfloat16():
        found["bfloat16"] = bench_with("auto", algo, runs, steps, 1, processes, {"estimator_precision": "bfloat16"})
        found["bfloat16 floor"], pairs["bfloat16"] = floor_steps_per_second(algo, runs, processes, "bfloat16")
    return found, {key: list(v) for key, v in pairs.items() if v}


def round_ratios(rounds: list[dict[str, float]], speed: str, floor: str) -> list[float]:
    """Each round's `speed` over its own `floor`."""
    return [r[speed] / r[floor] for r in rounds]


def spread(ratios: list[float]) -> str:
    """The median of `ratios` with their range."""
    extent = f" ({min(ratios):.0%}-{max(ratios):.0%})" if len(ratios) > 1 else ""
    return f"{statistics.median(ratios):.0%}{extent}"


def median_ratio(rounds: list[dict[str, float]], speed: str, floor: str) -> str:
    """The median over rounds of each round's `speed` over its own `floor`, with their range."""
    return spread(round_ratios(rounds, speed, floor))


def verdict_ratio(rounds: list[dict[str, float]], pairs: dict[str, list[float]]) -> float:
    """The ratio a key case is judged by: the better compiled path's.

    With paired ratios (one process), the median of all rounds' pairs, floor
    and loop timed in the same seconds. This machine switches between two
    speeds some 1.5 times apart every few seconds (the bare env's 25 steps take
    0.95 or 1.5 ms, and a training cycle moves with them), so a round's best
    floor and its one bench can come from different speeds; a pair cannot.
    Without them (two processes), the median over rounds of the path's bench
    over the round's floor.
    """
    if pairs:
        return max(statistics.median(v) for v in pairs.values())
    return max(statistics.median(round_ratios(rounds, key, "floor")) for key in ("compiled", "bfloat16")
               if key in rounds[0])


def pooled(found: list[tuple[dict[str, float], dict[str, list[float]]]]) -> dict[str, list[float]]:
    """Every round's pairs of each path, together."""
    pairs: dict[str, list[float]] = {}
    for _, round_pairs in found:
        for key, ratios in round_pairs.items():
            pairs.setdefault(key, []).extend(ratios)
    return pairs


def floor_table(repeats: int, steps: int) -> list[str]:
    """The floor table's markdown lines, each printed as soon as it is measured.

    A case's floor and its speeds are measured in `repeats` rounds, each a floor
    and one bench of every path one after another, and a ratio is the median of
    its rounds' ratios: this machine's speed drifts by half within an hour, and a
    floor measured at the window's start and a speed at its end would be two
    machines' numbers. For one process, floor.py also times the compiled loop
    beside each of its floors (`verdict_ratio`), and those pairs judge the case.
    """
    lines = [f"Speeds are medians of {repeats} rounds; a ratio is the median of the rounds' own ratios (their range). "
             "In the same seconds: floor.py's compiled loop against the float32 floor timed right after it, five "
             "pairs a round, the median of all pairs (their range); for one process it is the verdict.",
             "", "| algo | coin2 runs | processes | floor env steps/s | plain path env steps/s | compiled env steps/s "
             "| compiled / floor | compiled, bfloat16 estimators | that / floor | bfloat16 floor | that / bfloat16 floor "
             "| in the same seconds: loop / floor | asked |", "|---" * 13 + "|"]
    print(*lines, sep="\n")
    for algo, runs, processes, least in FLOOR_CASES:
        length = steps if runs == 1 else max(steps // 4, 5000)
        found = [floor_round(algo, runs, processes, length) for _ in range(repeats)]
        rounds, pairs = [speeds for speeds, _ in found], pooled(found)
        speed = {key: statistics.median(r[key] for r in rounds) for key in rounds[0]}
        cells = [*(f"{speed[key]:,.0f}" for key in ("floor", "plain", "compiled")),
                 median_ratio(rounds, "compiled", "floor"), *("—",) * 4,
                 ", ".join(f"{key} {spread(v)}" for key, v in pairs.items()) or "—"]
        if "bfloat16" in speed:
            cells[4:8] = [f"{speed['bfloat16']:,.0f}", median_ratio(rounds, "bfloat16", "floor"),
                          f"{speed['bfloat16 floor']:,.0f}", median_ratio(rounds, "bfloat16", "bfloat16 floor")]
        best = verdict_ratio(rounds, pairs)
        lines.append(f"| {algo} | {runs} | {processes} | {' | '.join(cells)} | {least:.0%} {'✓' if best >= least else '✗'} |")
        print(lines[-1], flush=True)
    if not native_bfloat16():
        lines += ["", EMULATED]
        print(*lines[-2:], sep="\n", flush=True)
    return lines


SWEEP_RATIO = 0.5
"""Most a sweep's projected end-to-end time may be of the reference code's, both measured in one window."""


def bfloat16_config(folder: Path) -> Path:
    """This checkout's experiments.toml with PPDAC's estimators in bfloat16, written into `folder` and loaded once
    so that a key gone wrong fails here, not an hour into the window."""
    text = Path("experiments.toml").read_text()
    section = "[algos.ppdac]\n"
    if section not in text:
        raise SystemExit(f"experiments.toml has no {section.strip()} section to set estimator_precision in")
    path = folder / "experiments.toml"
    path.write_text(text.replace(section, section + 'estimator_precision = "bfloat16"\n', 1))
    load_experiments(path)
    return path


def sweep_table(against: Path, steps: int, pairs: int) -> list[str]:
    """The λ sweep end to end, this checkout's fastest path (bfloat16 estimators where the CPU has them, else
    float32) and `against`'s code in turn, as markdown lines."""
    job = sweep_time.job_from("sweep", "lambda", steps, None, None, None)
    native = native_bfloat16()
    with tempfile.TemporaryDirectory() as tmp:
        config = bfloat16_config(Path(tmp)) if native else None
        found = sweep_time.interleaved(job, Path.cwd(), config, against, pairs)

    def cell(m: sweep_time.Measurement) -> str:
        return f"{m.minutes:.0f} ({m.training:.0f}, {m.evaluation:.0f})"

    ratios = sweep_time.pair_ratios(found)
    median = statistics.median(ratios)
    return [
        f"`sweep lambda`, 15 runs, measured at {steps:,} steps and projected to {job.configured:,} "
        f"(PPDAC_COMPILE={job.mode}), minutes: all (training, evaluation); measured in turn, reference first in odd "
        "pairs, this code first in even ones:",
        "",
        f"| pair | reference code | this code, {'bfloat16 estimators' if native else 'float32'} | ratio |",
        "|---|---|---|---|",
        *(f"| {k + 1} | {cell(theirs)} | {cell(ours)} | {ratio:.2f} |"
          for k, ((theirs, ours), ratio) in enumerate(zip(found, ratios, strict=True))),
        f"| median | {statistics.median(t.minutes for t, _ in found):.0f} | "
        f"{statistics.median(o.minutes for _, o in found):.0f} | {median:.2f} (at most {SWEEP_RATIO}) "
        f"{'✓' if median <= SWEEP_RATIO else '✗'} |",
    ]


AGREEMENT_RUNS = (("ppdac", 3), ("iac", 3))
"""The seeded coin2 runs whose evaluations must equal the reference code's, to float rounding."""
AGREEMENT_STEPS = 100_000


def evaluations(code: Path, algo: str, seed: int, mode: str, folder: Path) -> list[tuple[int, float]]:
    """(step, mean return) of every evaluation of a seeded coin2 run that `code` trains under PPDAC_COMPILE=`mode`."""
    db, table = (folder / f"{code.name}-{algo}-{mode}{suffix}" for suffix in (".db", ".csv"))
    env = os.environ | {"PYTHONPATH": str(code.resolve()), "PPDAC_COMPILE": mode,
                        "TORCHINDUCTOR_CACHE_DIR": str(folder / "inductor")}
    for command in (
        ["ppdac", "run", "--algo", algo, "--env", "coin2", "--seed", str(seed), "--steps", str(AGREEMENT_STEPS)],
        ["ppdac", "export", "--out", str(table)],
    ):
        done = subprocess.run([*command, "--db", f"sqlite:///{db}"], cwd=code, env=env, capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(f"{' '.join(command)} in {code} failed:\n{done.stdout[-1500:]}{done.stderr[-1500:]}")
    with table.open(newline="") as f:
        return [(int(row["step"]), float(row["mean"])) for row in csv.DictReader(f)]


def agreement(ours: list[tuple[int, float]], theirs: list[tuple[int, float]]) -> str:
    """"identical", else where the two runs' evaluations first part and by how much at most."""
    if ours == theirs:
        return f"identical ({len(ours)} evaluations)"
    if [step for step, _ in ours] != [step for step, _ in theirs]:
        return f"evaluated at other steps: {[s for s, _ in ours]} against {[s for s, _ in theirs]}"
    parted = next(k for k, (a, b) in enumerate(zip(ours, theirs, strict=True)) if a != b)
    largest = max(abs(a - b) for (_, a), (_, b) in zip(ours, theirs, strict=True))
    return (f"first {parted} of {len(ours)} identical; from step {ours[parted][0]:,} they differ by up to "
            f"{largest:.3g} (e.g. {ours[parted][1]:.4g} against {theirs[parted][1]:.4g})")


def agreement_table(against: Path) -> list[str]:
    """Seeded runs of this code, plain and compiled, against the same runs of `against`, as markdown lines."""
    lines = [f"Seeded coin2 runs of {AGREEMENT_STEPS:,} steps, their evaluations' mean returns against the "
             "reference code's:", "", "| algo | seed | plain path | compiled |", "|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        for algo, seed in AGREEMENT_RUNS:
            theirs = evaluations(against, algo, seed, "off", Path(tmp))
            cells = [agreement(evaluations(Path.cwd(), algo, seed, mode, Path(tmp)), theirs) for mode in ("off", "on")]
            lines.append(f"| {algo} | {seed} | {' | '.join(cells)} |")
    return lines


README_MARKS = (
    "<!-- performance table: python benchmarks/perf_table.py --floors-only --sweep-against DIR --readme -->",
    "<!-- end of performance table -->",
)


def cpu_name() -> str:
    """The processor's model name as Linux reports it, else its architecture."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.machine()


def readme_marks(readme: Path) -> tuple[str, int, int]:
    """README's text and where its block starts and ends, or exit naming what is missing: checked before an
    hour of measuring, not after it."""
    text = readme.read_text() if readme.is_file() else ""
    missing = [mark for mark in README_MARKS if mark not in text]
    if missing:
        sys.exit(f"--readme: {readme.resolve()} has no line {missing[0]!r}; allowed: a README holding both "
                 "marks of the performance block (run from the repository's root)")
    start, end = (text.index(mark) for mark in README_MARKS)
    return text, start, end


def write_readme(lines: list[str], readme: Path = Path("README.md")) -> None:
    """Put the tables, dated, between README's two marks."""
    text, start, end = readme_marks(readme)
    when = f"Measured {datetime.date.today():%d %b %Y} on {cpu_name()}, {os.cpu_count()} cores:"
    block = "\n".join([README_MARKS[0], when, "", *lines, ""])
    readme.write_text(text[:start] + block + text[end:])


def bench_with(
    mode: str, algo: str, runs: int, steps: int, repeats: int, processes: int, overrides: dict | None = None
) -> float:
    """`ppdac bench`'s training env steps/s on coin2 with PPDAC_COMPILE=`mode` (`auto` must compile) and
    `overrides` over Table 1's settings."""
    before = os.environ.get("PPDAC_COMPILE")
    os.environ["PPDAC_COMPILE"] = mode
    try:
        result = bench(algo, "coin2", runs, steps, repeats, processes=processes, overrides=overrides or {})
    finally:
        os.environ.pop("PPDAC_COMPILE")
        if before is not None:
            os.environ["PPDAC_COMPILE"] = before
    if result.compiled != (mode != "off"):
        raise SystemExit(f"PPDAC_COMPILE={mode} {'did not compile' if mode != 'off' else 'compiled'}: no C++ compiler?")
    return result.steps_per_second


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--floors-only", action="store_true", help="only the floor table")
    parser.add_argument("--readme", action="store_true", help="also write the tables into README.md")
    parser.add_argument("--sweep-against", type=Path, default=None,
                        help="a checkout of the reference code: also time the λ sweep end to end against it")
    parser.add_argument("--sweep-steps", type=int, default=500_000, help="steps per run to time the sweep at")
    parser.add_argument("--sweep-pairs", type=int, default=3, help="measurements of each code (default: 3)")
    args = parser.parse_args()
    for flag in ("repeats", "steps", "sweep_steps", "sweep_pairs"):
        if getattr(args, flag) < 1:
            raise SystemExit(f"--{flag.replace('_', '-')} {getattr(args, flag)}; allowed: 1 or more")
    if args.readme:
        readme_marks(Path("README.md"))
    if args.sweep_against is not None:
        sweep_time.checkout(args.sweep_against, "--sweep-against")
        sweep_time.checkout(Path.cwd(), "--sweep-against times the code in the current folder, and")
    if args.floors_only:
        finish(floor_table(args.repeats, args.steps), args)
        return
    rows = []
    print(
        "| algo | env | runs | processes | env steps/s | eval env steps/s | CPU s / 1k steps | peak MB | first rollout s "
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
    print()
    finish(floor_table(args.repeats, args.steps), args)


def finish(lines: list[str], args: argparse.Namespace) -> None:
    """The sweep table after the floor table, where asked, and both into README."""
    if args.sweep_against is not None:
        sweep = sweep_table(args.sweep_against, args.sweep_steps, args.sweep_pairs)
        print("", *sweep, sep="\n", flush=True)
        agreed = agreement_table(args.sweep_against)
        print("", *agreed, sep="\n", flush=True)
        lines = [*lines, "", *sweep, "", *agreed]
    if args.readme:
        write_readme(lines)


if __name__ == "__main__":
    main()
