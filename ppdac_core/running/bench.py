"""Speed and memory measurements behind `ppdac bench` (never timed unit tests).

Each repeat trains in a fresh child process (`python -m ppdac_core.running.bench`),
so start-up is measured as a user sees it: from launching the process to its
first environment step. Training speed is counted from the end of a warm-up
(past the configured warm-up steps, then one update of every network, which
compiles the losses where they are compiled) to the last step, with evaluation
switched off, in the paper's configuration (4 copies, 25-step rollouts, the
same update schedule); several processes start their timed training together.
A child computes its losses through torch.compile when a run of the
configured budget would (`PPDAC_COMPILE`, ppdac_core/maths/compiled.py). The
evaluation path (every run's 100 episodes played at once, as at each
evaluation) is timed on its own after training. The bare environment is
measured with random actions in this process.
"""

from __future__ import annotations

import contextlib
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import types
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ppdac_core.config import PAPER, EnvConfig

if TYPE_CHECKING:
    from ppdac_core.running.trainer import Trainer


@dataclass(frozen=True)
class TrainSample:
    """One child process's measurements."""

    first_step_s: float
    """Seconds from launching the process to the end of its first rollout (every copy's first n_steps steps)."""
    steps_per_second: float
    """Environment steps per second of all runs together, first step to last."""
    cpu_s_per_1000: float
    """CPU seconds (user + system) per 1,000 environment steps, after start-up."""
    peak_rss_mb: float
    """Peak resident memory of the process."""
    eval_steps_per_second: float
    """Episode steps per second played by evaluations of all runs together (3 evaluations, after training)."""
    warm_up_s: float = 0.0
    """Seconds of the warm-up before the timed training (`warm_up`), compiling included."""
    updates: int = 0
    """Learning updates made: the named settings can change how many steps each takes."""
    compiled: bool = False
    """Whether the losses went through torch.compile."""


DEFAULT_STEPS = 20_000
"""Training steps per run and repeat that `ppdac bench` measures unless told otherwise."""


@dataclass(frozen=True)
class BenchResult:
    algo: str
    env: str
    runs: int
    processes: int
    threads: int
    device: str
    steps: int
    repeats: int
    settings: str
    overrides: dict[str, Any]
    """The values set over `settings` (`ppdac bench --set`), as the runs were resolved with them."""
    first_step_s: float
    steps_per_second: float
    cpu_s_per_1000: float
    peak_rss_mb: float
    eval_steps_per_second: float
    warm_up_s: float
    """The training steps before the timed ones: to `warmup_steps`, then one update of every network."""
    updates: int
    """Learning updates each process made (the same in every repeat)."""
    compiled: bool
    """Whether the losses went through torch.compile, as in a run of the configured budget."""
    bare_env_steps_per_second: float
    """The bare vectorised env with `num_envs` copies (random actions)."""
    bare_env_1024_steps_per_second: float | None
    """The bare env with 1,024 copies; None for a game whose copies are stepped in a loop (kind "pettingzoo"),
    where 1,024 instances show nothing that the training copies do not, at a cost of minutes."""
    samples: list[dict]

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)


def bare_env_speed(game: EnvConfig, copies: int, steps: int) -> float:
    """Random-action steps per second of `copies` copies of the bare env (median of 3), as the runs play it."""
    from envs import make_vec_env

    env = make_vec_env(game, copies)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = [rng.integers(0, env.num_actions, (copies, env.num_agents)) for _ in range(64)]
    times = []
    for _ in range(3):
        start = time.perf_counter()
        for i in range(steps):
            env.step(actions[i % 64])
        times.append(time.perf_counter() - start)
    return steps * copies / statistics.median(times)


def child(
    algo: str, env: str, runs: int, steps: int, launched: float, threads: int = 1, device: str = "cpu",
    config: Path | None = None, settings: str = PAPER, ready: Callable[[], None] = lambda: None,
    overrides: Mapping[str, Any] = types.MappingProxyType({}),
) -> TrainSample:
    """Train `runs` stacked seeds for `steps` steps each without evaluation, as `config` (experiments.toml),
    the named `settings` and `overrides` set them; measure it. `ready()` is called when start-up is over,
    just before the timed training."""
    from ppdac_core.config import load_experiments
    from ppdac_core.running.group import accumulate, non_finite
    from ppdac_core.running.trainer import Trainer, compiles, eval_seed, play_episodes

    experiments = load_experiments(config)
    configs = [
        experiments.resolve(algo, env, {**overrides, "seed": seed, "steps": steps, "eval_every": 10 * steps}, settings)
        for seed in range(1, runs + 1)
    ]
    trainer = Trainer(configs, threads, device)
    compiled = compiles(experiments.resolve(algo, env, dict(overrides), settings).train, trainer.algo.device)
    if compiled:
        trainer.algo.compile()
    first_step = 0.0

    def collected() -> None:
        nonlocal first_step
        first_step = first_step or time.time() - launched

    warm_up_start = time.perf_counter()
    first = warm_up(trainer, collected)
    warm_up_s = time.perf_counter() - warm_up_start
    ready()
    cpu0, wall0 = _cpu(), time.perf_counter()
    updates, sums = 0, {}
    while trainer.steps - first < steps:  # a run's loop (`GroupRun.collect_and_update`), its diagnostics included
        trainer.collect()
        rollout = trainer.rollout()
        trainer.algo.observe(rollout)
        metrics = trainer.algo.update(rollout)
        non_finite(metrics, runs)
        accumulate(sums, metrics)
        updates += 1
    wall, cpu = time.perf_counter() - wall0, _cpu() - cpu0
    total = runs * (trainer.steps - first)
    played = 0

    def count(t: int, running: np.ndarray, totals: np.ndarray) -> None:
        nonlocal played
        played += int(running.sum())

    eval0 = time.perf_counter()
    for index in range(3):
        seeds = [eval_seed(seed, index) for seed in trainer.seeds]
        play_episodes(trainer.algo, trainer.eval_env, trainer.eval_layout, seeds, count)
    eval_wall = time.perf_counter() - eval0
    return TrainSample(
        eval_steps_per_second=played / eval_wall,
        first_step_s=first_step,
        warm_up_s=warm_up_s,
        steps_per_second=total / wall,
        cpu_s_per_1000=1000 * cpu / total,
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        updates=updates,
        compiled=compiled,
    )


def warm_up(trainer: Trainer, collected: Callable[[], None] = lambda: None) -> int:
    """Train past the warm-up steps until every network has been updated once (PPDAC's estimators wait for
    pairs to rank); the steps taken. `collected()` is called after every rollout.

    The timed training after it is the steady state: every rollout updates, no
    first update builds a compiled gradient, and the allocator's caches are full.
    The env is stepped only by the training itself, so that its episodes end
    where a run's do (with coin's, at a rollout's end).
    """
    from ppdac_core.algos.ppdac import PPDAC

    warmup_steps = trainer.configs[0].train.warmup_steps
    metrics: dict = {}
    while not metrics or (isinstance(trainer.algo, PPDAC) and "estimator_loss" not in metrics):
        trainer.collect()
        collected()
        rollout = trainer.rollout()
        trainer.algo.observe(rollout)
        if trainer.steps >= warmup_steps:
            metrics = trainer.algo.update(rollout)
    return trainer.steps


def _cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def bench(
    algo: str,
    env: str,
    runs: int = 1,
    steps: int = DEFAULT_STEPS,
    repeats: int = 3,
    threads: int = 1,
    processes: int = 1,
    device: str = "cpu",
    config: Path | None = None,
    settings: str = PAPER,
    overrides: Mapping[str, Any] = types.MappingProxyType({}),
) -> BenchResult:
    """Medians over `repeats` fresh measurements, plus the bare env's speed, all under `config`, `settings`
    and `overrides` (values over them, as `ppdac run --set` gives).

    With `processes` > 1 the runs are split over that many concurrent processes
    (as `ppdac sweep --workers` does): speeds add up, CPU time and memory are
    per process.
    """
    samples = []
    for _ in range(repeats):
        launched = time.time()
        shares = [share for p in range(processes) if (share := runs // processes + (p < runs % processes)) > 0]
        errors = [tempfile.TemporaryFile("w+") for _ in shares]
        children = [
            subprocess.Popen(
                [sys.executable, "-m", "ppdac_core.running.bench", algo, env, str(share), str(steps), repr(launched), str(threads),
                 device, str(config.resolve()) if config is not None else "", settings, json.dumps(dict(overrides))],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, text=True,
            )
            for share, err in zip(shares, errors, strict=True)
        ]
        for child_process in children:  # every child's start-up ends before any is timed
            child_process.stdout.readline()  # type: ignore[union-attr]
        for child_process in children:
            with contextlib.suppress(BrokenPipeError):  # a child that failed before it was ready
                child_process.stdin.write("go\n")  # type: ignore[union-attr]
                child_process.stdin.flush()  # type: ignore[union-attr]
        parts = []
        for child_process, err in zip(children, errors, strict=True):
            out, _ = child_process.communicate()
            with err:
                err.seek(0)
                last = (err.read().strip().splitlines() or ["no output"])[-1]
            if child_process.returncode != 0:
                raise RuntimeError(f"benchmark process failed: {last}")
            parts.append(TrainSample(**json.loads(out.strip().splitlines()[-1])))
        samples.append(
            TrainSample(
                first_step_s=max(p.first_step_s for p in parts),
                steps_per_second=sum(p.steps_per_second for p in parts),
                cpu_s_per_1000=statistics.mean(p.cpu_s_per_1000 for p in parts),
                peak_rss_mb=max(p.peak_rss_mb for p in parts),
                eval_steps_per_second=sum(p.eval_steps_per_second for p in parts),
                warm_up_s=max(p.warm_up_s for p in parts),
                updates=max(p.updates for p in parts),
                compiled=all(p.compiled for p in parts),
            )
        )
    from ppdac_core.config import load_experiments
    from ppdac_core.running.threads import match_blas_threads

    match_blas_threads(threads)
    resolved = load_experiments(config).resolve(algo, env, dict(overrides), settings)
    copies, looped = resolved.train.num_envs, resolved.env.kind == "pettingzoo"
    share = min(1.0, steps / DEFAULT_STEPS)  # a bench shorter than the default times the bare env shorter too

    def median(field: str) -> float:
        return statistics.median(getattr(s, field) for s in samples)

    return BenchResult(
        algo=algo, env=env, runs=runs, processes=processes, threads=threads, device=device, steps=steps, repeats=repeats,
        settings=settings, overrides=dict(overrides), updates=samples[0].updates, compiled=samples[0].compiled,
        first_step_s=median("first_step_s"), steps_per_second=median("steps_per_second"),
        cpu_s_per_1000=median("cpu_s_per_1000"), peak_rss_mb=median("peak_rss_mb"),
        eval_steps_per_second=median("eval_steps_per_second"), warm_up_s=median("warm_up_s"),
        bare_env_steps_per_second=bare_env_speed(resolved.env, copies, max(100, round(5000 * share))),
        bare_env_1024_steps_per_second=None if looped else bare_env_speed(resolved.env, 1024, max(20, round(200 * share))),
        samples=[asdict(s) for s in samples],
    )


def wait_for_the_others() -> None:
    """Say this process is ready and wait for the parent's word, given once every process is: then all the
    processes' timed windows overlap, as a sweep's workers' do, however long each one's start-up took."""
    print("ready", flush=True)
    sys.stdin.readline()


if __name__ == "__main__":
    algo_, env_, runs_, steps_, launched_, threads_, device_, config_, settings_, overrides_ = sys.argv[1:11]
    sample = child(algo_, env_, int(runs_), int(steps_), float(launched_), int(threads_), device_,
                   Path(config_) if config_ else None, settings_, wait_for_the_others, json.loads(overrides_))
    print(json.dumps(asdict(sample)))
