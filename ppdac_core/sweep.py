"""Sweeps: one PPDAC value over several values and seeds, resumable, run in parallel.

A sweep is a row in the database and each (value, seed) run belongs to it.
Planning the same sweep again finds that row and leaves out the runs already
finished, so an interrupted sweep resumes where it stopped. Pending runs are
packed into stacked groups (runs that differ only in seed, λ, ρ or ζ train as
one batched computation) and the groups are spread over workers: local
processes, or Ray tasks on a cluster.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass

from sqlalchemy import select

from ppdac_core.config import Experiments, RunConfig, SweepConfig
from ppdac_core.storage import Database, Run, Sweep
from ppdac_core.trainer import group_key, train_group


@dataclass(frozen=True)
class Job:
    """One stacked group of a sweep's runs, ready to send to a worker."""

    configs: tuple[str, ...]
    """Each run's RunConfig as JSON (plain strings travel to any worker)."""
    values: tuple[float, ...]
    """Each run's swept value."""


@dataclass(frozen=True)
class Plan:
    sweep_id: int | None
    """The sweep the jobs belong to; None for runs that belong to no sweep."""
    total: int
    """Runs the sweep has in all."""
    done: int
    """Runs already finished, skipped now."""
    jobs: tuple[Job, ...]


def find_or_create_sweep(db: Database, sweep: SweepConfig, algo: str = "ppdac") -> int:
    """The id of the sweep with exactly these settings, created if there is none yet."""
    with db.session() as session:
        query = select(Sweep).where(
            Sweep.param == sweep.param, Sweep.algo == algo, Sweep.env == sweep.env, Sweep.steps == sweep.steps
        )
        for row in session.scalars(query):
            if list(row.values) == list(sweep.values) and list(row.seeds) == list(range(1, sweep.seeds + 1)):
                return row.id
        row = Sweep(
            param=sweep.param, key=sweep.key, algo=algo, env=sweep.env, values=list(sweep.values),
            seeds=list(range(1, sweep.seeds + 1)), steps=sweep.steps,
        )
        session.add(row)
        session.commit()
        return row.id


def finished_runs(db: Database, sweep_id: int) -> set[tuple[float, int]]:
    """(value, seed) of the sweep's runs that finished."""
    with db.session() as session:
        rows = session.execute(
            select(Run.sweep_value, Run.seed).where(Run.sweep_id == sweep_id, Run.status == "finished")
        )
        return {(float(value), int(seed)) for value, seed in rows}


def plan_sweep(
    experiments: Experiments, db: Database, sweep: SweepConfig, workers: int, stack: bool = True
) -> Plan:
    """Find or create the sweep and pack its unfinished runs into jobs for `workers` workers."""
    sweep_id = find_or_create_sweep(db, sweep)
    done = finished_runs(db, sweep_id)
    pending: list[tuple[float, RunConfig]] = []
    for value in sweep.values:
        for seed in range(1, sweep.seeds + 1):
            if (float(value), seed) in done:
                continue
            overrides = {"seed": seed, "steps": sweep.steps, "eval_every": sweep.eval_every, sweep.key: value}
            pending.append((float(value), experiments.resolve("ppdac", sweep.env, overrides)))
    total = len(sweep.values) * sweep.seeds
    return Plan(sweep_id=sweep_id, total=total, done=total - len(pending), jobs=pack(pending, workers, stack))


SPEED = {("coin", "iac"): 30_000, ("coin", "seac"): 28_000, ("coin", "ppdac"): 24_000,
         ("lbf", "iac"): 11_000, ("lbf", "seac"): 10_000, ("lbf", "ppdac"): 9_000}
"""Env steps/s of a figure's runs over both cores of the development machine, evaluations included, as
`ppdac reproduce fig3a` ran them (stacks of 3 to 6 runs; `ppdac bench` on 15 stacked runs is faster)."""
BALANCE_SLACK = 1.25
"""A job may cost this much more than an even share of the work before it is split further."""


def run_cost(config: RunConfig) -> float:
    """Rough seconds a run takes on the 2-core machine, from SPEED."""
    return config.train.steps / SPEED[(config.env.kind, config.algo)]


def pack(pending: Sequence[tuple[float, RunConfig]], workers: int, stack: bool = True) -> tuple[Job, ...]:
    """Group (value, config) pairs that can be stacked, split the groups so `workers` share the work evenly.

    The costliest job is halved until none costs much more than an even share
    (12 PPDAC runs beside 3 of IAC become two jobs of 6, not one that keeps a
    single worker busy for hours); jobs are handed out costliest first.
    """
    groups: dict[str, list[tuple[float, RunConfig]]] = {}
    for index, (value, config) in enumerate(pending):
        groups.setdefault(group_key(config) if stack else str(index), []).append((value, config))
    jobs = list(groups.values())

    def cost(job: list[tuple[float, RunConfig]]) -> float:
        return sum(run_cost(c) for _, c in job)

    share = sum(cost(job) for job in jobs) / workers
    while jobs:
        largest = max(jobs, key=cost)
        if len(largest) == 1 or (len(jobs) >= workers and cost(largest) <= BALANCE_SLACK * share):
            break
        jobs.remove(largest)
        half = (len(largest) + 1) // 2
        jobs += [largest[:half], largest[half:]]
    jobs.sort(key=cost, reverse=True)
    return tuple(Job(configs=tuple(c.to_json() for _, c in job), values=tuple(v for v, _ in job)) for job in jobs)


def run_job(job: Job, db_url: str, sweep_id: int | None, device: str = "cpu") -> list[str]:
    """Train one job's stacked group into the database at `db_url`; returns the runs' statuses."""
    configs = [RunConfig.from_json(text) for text in job.configs]
    sweep = (sweep_id, job.values) if sweep_id is not None else None
    results = train_group(configs, Database(db_url), sweep=sweep, device=device)
    return [r.status for r in results]


def run_local(
    plan: Plan, db_url: str, workers: int, on_done: Callable[[Job, list[str]], None], device: str = "cpu"
) -> None:
    """Run the plan's jobs in a process pool of `workers` processes."""
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(run_job, job, db_url, plan.sweep_id, device): job for job in plan.jobs}
        for future in as_completed(futures):
            on_done(futures[future], future.result())


def run_ray(
    plan: Plan, db_url: str, address: str | None, on_done: Callable[[Job, list[str]], None], device: str = "cpu"
) -> None:
    """Run each job as a Ray task on the cluster at `address` (None: a local Ray instance).

    With a CUDA `device` each task asks Ray for a GPU, so the cluster places it on a node with one.
    The driver disconnects at the end (a local instance it started stops with it).
    """
    import ray

    ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1, num_gpus=1 if device.startswith("cuda") else 0)(run_job)
        pending = {remote.remote(job, db_url, plan.sweep_id, device): job for job in plan.jobs}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                on_done(pending.pop(ref), ray.get(ref))
    finally:
        ray.shutdown()


def sweep_progress(db: Database, sweep_id: int) -> Sequence[Run]:
    """The sweep's runs, newest attempt last, for progress displays."""
    with db.session() as session:
        return session.scalars(select(Run).where(Run.sweep_id == sweep_id).order_by(Run.id)).all()
