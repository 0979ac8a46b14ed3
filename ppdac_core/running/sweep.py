"""Sweeps: one PPDAC value over several values and seeds, resumable, run in parallel.

A sweep is a row in the database and each (value, seed) run belongs to it.
Planning the same sweep again finds that row and leaves out the runs already
finished, so an interrupted sweep resumes where it stopped. Pending runs are
packed into stacked groups (runs that differ only in seed, λ, ρ or ζ train as
one batched computation) and the groups are spread over workers: local
processes, or Ray tasks on a cluster.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import multiprocessing
import os
import signal
import socket
import threading
import uuid
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING


from ppdac_core.config import MOST_STACK, ConfigError, Experiments, LBFEnvConfig, RunConfig, SweepConfig, group_key
from ppdac_core.running.signals import STOP_SIGNALS, StopRequest, stop_on_signals, stop_when_orphaned
from ppdac_core.records.engine import FILES_ENV, anywhere_url, sqlite_file
from ppdac_core.records.storage import HOST, CheckpointError, Database, DatabaseError, RunsTaken, Sweep, TakenOver

if TYPE_CHECKING:
    from ppdac_core.running.group import TrainResult


@dataclass(frozen=True)
class Job:
    """One stacked group of runs, ready to send to a worker: new runs, or a checkpointed group to resume."""

    configs: tuple[str, ...]
    """Each run's RunConfig as JSON (plain strings travel to any worker)."""
    values: tuple[float, ...]
    """Each run's swept value."""
    resume: tuple[int, ...] = ()
    """Run ids of the checkpointed group this job continues; empty for new runs."""
    steps_done: int = 0
    """Steps per run the resumed group had recorded (its checkpoint is at most a minute behind); 0 for new runs."""
    keep_every: int = 0
    """New runs evaluate only what `ppdac thin --every keep_every` keeps (a sweep's `keep_every`); 0: every time."""


@dataclass(frozen=True)
class Plan:
    sweep_id: int | None
    """The sweep the jobs belong to; None for runs that belong to no sweep."""
    total: int
    """Runs the plan has in all."""
    done: int
    """Runs already finished, skipped now."""
    jobs: tuple[Job, ...]
    elsewhere: int = 0
    """Runs another live process is training now, left to it."""

    @property
    def resumed(self) -> int:
        """Runs the jobs continue from checkpoints."""
        return sum(len(job.resume) for job in self.jobs)


def sweep_configs(experiments: Experiments, sweep: SweepConfig) -> list[tuple[float, RunConfig]]:
    """Every (value, seed) run of the sweep, fully resolved; bad values fail here, before anything is written."""
    if sweep.keep_every % sweep.eval_every:
        raise ConfigError(f"keep_every = {sweep.keep_every} is not a multiple of eval_every = {sweep.eval_every}; "
                          "allowed: 0 (every evaluation) or a multiple of eval_every")
    return [
        (float(value), experiments.resolve(
            "ppdac", sweep.env, {"seed": seed, "steps": sweep.steps, "eval_every": sweep.eval_every, sweep.key: value},
            sweep.settings,
        ))
        for value in sweep.values
        for seed in range(1, sweep.seeds + 1)
    ]


def fingerprint(config: RunConfig, key: str) -> str:
    """Digest of a sweep run's configuration without its seed and swept value: what all its runs share."""
    data = json.loads(config.to_json())
    data["train"].pop("seed")
    data["params"].pop(key)
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def find_or_create_sweep(db: Database, sweep: SweepConfig, digest: str, algo: str = "ppdac") -> int:
    """The id of the sweep with exactly these settings and shared configuration, created if there is none yet."""
    return db.sweep_id(Sweep(
        param=sweep.param, key=sweep.key, algo=algo, env=sweep.env, values=list(sweep.values),
        seeds=list(range(1, sweep.seeds + 1)), steps=sweep.steps, fingerprint=digest,
    ))


def plan_sweep(
    experiments: Experiments, db: Database, sweep: SweepConfig, workers: int, stack: bool = True
) -> Plan:
    """Find or create the sweep and plan its unfinished runs for `workers` workers."""
    wanted = sweep_configs(experiments, sweep)
    sweep_id = find_or_create_sweep(db, sweep, fingerprint(wanted[0][1], sweep.key))
    plan = plan_runs(db, wanted, sweep_id, workers, stack)
    return replace(plan, jobs=tuple(replace(job, keep_every=sweep.keep_every) for job in plan.jobs))


def plan_runs(
    db: Database, wanted: Sequence[tuple[float, RunConfig]], sweep_id: int | None, workers: int, stack: bool = True
) -> Plan:
    """Jobs for the wanted (value, config) runs that have not finished, resuming checkpointed attempts.

    A run counts as done only when a run of exactly its configuration (and,
    for a sweep, of that sweep) finished. Attempts whose process died are
    closed as interrupted; a checkpointed group of them is resumed whole
    rather than started again, so a killed sweep never leaves a second copy
    of a seed. Runs a live process is training are left to it.
    """
    wanted_texts = [config.to_json() for _, config in wanted]
    resumes, finished, live, _ = resumable(db, set(wanted_texts), sweep_id)
    covered = finished | live | {text for job in resumes for text in job.configs}
    pending = [item for item, text in zip(wanted, wanted_texts, strict=True) if text not in covered]
    jobs = sorted((*resumes, *pack(pending, workers, stack)), key=job_cost, reverse=True)
    done = sum(1 for text in wanted_texts if text in finished)
    elsewhere = sum(1 for text in wanted_texts if text in live)
    return Plan(sweep_id=sweep_id, total=len(wanted), done=done, jobs=tuple(jobs), elsewhere=elsewhere)


def resumable(
    db: Database, texts: set[str], sweep_id: int | None
) -> tuple[list[Job], set[str], set[str], list[int]]:
    """Jobs resuming the checkpointed groups of attempts at these configurations whose process died (closed as
    interrupted first); the configurations that finished and that a live process trains; and the stopped runs
    whose checkpoint file is not in this process's checkpoint folder (on another node's disk, say)."""
    db.close_dead_runs()
    db.release_orphaned_tasks()
    attempts = db.attempts(texts, sweep_id)
    finished = {r.config for r in attempts if r.status == "finished"}
    live = {r.config for r in attempts if r.status == "running"}
    covered = finished | live
    resumes: list[Job] = []
    missing: list[int] = []
    for name in dict.fromkeys(r.checkpoint for r in attempts if r.checkpoint and r.config not in covered):
        group = db.checkpoint_group(name)
        if any(r.config not in texts or r.config in covered or r.status in ("running", "finished") for r in group):
            continue
        if not (db.checkpoint_dir / name).exists():
            missing += [r.id for r in group]
            continue
        resumes.append(Job(
            configs=tuple(r.config for r in group), values=tuple(r.sweep_value or 0.0 for r in group),
            resume=tuple(r.id for r in group), steps_done=min(r.steps_done for r in group),
        ))
        covered |= {r.config for r in group}
    return resumes, finished, live, missing


SPEED = {("coin", "iac"): 100_000, ("coin", "seac"): 90_000, ("coin", "ppdac"): 48_000,
         ("lbf", "iac"): 70_000, ("lbf", "seac"): 65_000, ("lbf", "ppdac"): 60_000,
         ("lbforaging", "iac"): 22_000, ("lbforaging", "seac"): 20_000, ("lbforaging", "ppdac"): 18_000,
         **{("pettingzoo", algo): 4_600 for algo in ("iac", "seac", "ppdac")},
         **{("vmas", algo): 4_800 for algo in ("iac", "seac", "ppdac")}}
"""Agent steps/s (env steps times agents: each agent is a member of every network) of a figure's runs over
both cores of the development machine, evaluations included, as `ppdac reproduce` ran them in stacks of 3
to 6 runs (fig3a on coin2, fig3b on coin3, fig3c on lbf2 natively); "lbforaging" is LBF on the package
backend; a PettingZoo game, stepped copy by copy in Python, is costed as rware_tiny2 ran (IAC alone and a
stack of 6 PPDAC runs each about 2,300 agent steps/s a process, the `warehouse` study). VMAS's
navigation (`ppdac bench`: about 1,200 env steps/s of 2 agents a process) is bound by the simulator's own cost
per call, about 3 ms whatever the batch. One speed per kind: PPDAC on the larger LBF settings (lbf3, lbf3_4,
lbf2_coop) trained 1.5-2 times slower per agent step than on lbf2, so their estimates are low by as much
(REPRODUCTION.md, "What is still to run")."""
SPEED_CORES = 2
"""The cores SPEED was measured over, both busy: one process alone trains at SPEED / SPEED_CORES."""
BALANCE_SLACK = 1.25
"""A job may cost this much more than an even share of the work before it is split further."""


SPEED_BATCH_STEPS = 100
"""Env steps per update of the runs SPEED was measured on (Table 1's 25 steps of 4 copies)."""
UPDATE_SHARE = 0.265
"""The share of a run's time its updates take at SPEED_BATCH_STEPS steps per update. Measured: SEAC on coin2
trains at 7,870 env steps/s updating every 100 steps and at 3,820 every 20 (`ppdac bench --settings`,
docs/settings.md); five times the updates cost 2.06 times the time, so updates are 0.265 of it."""


def run_cost(config: RunConfig) -> float:
    """Rough seconds a run takes on the 2-core machine, from SPEED, scaled for runs that update more or less
    often than those SPEED was measured on (the authors' SEAC updates five times as often)."""
    env = config.env
    kind = "lbforaging" if isinstance(env, LBFEnvConfig) and env.backend == "lbforaging" else env.kind
    updates = SPEED_BATCH_STEPS / config.train.batch_steps
    return config.train.steps * env.agents / SPEED[(kind, config.algo)] * (1 + UPDATE_SHARE * (updates - 1))


def job_cost(job: Job) -> float:
    """Rough seconds a job has left: a resumed job only the steps it has still to train."""
    configs = [RunConfig.from_json(text) for text in job.configs]
    return sum(run_cost(c) * max(0.0, 1 - job.steps_done / c.train.steps) for c in configs)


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
    jobs = [part for job in jobs for part in _at_most(job, MOST_STACK)]
    jobs.sort(key=cost, reverse=True)
    return tuple(Job(configs=tuple(c.to_json() for _, c in job), values=tuple(v for v, _ in job)) for job in jobs)


def _at_most(job: list[tuple[float, RunConfig]], size: int) -> list[list[tuple[float, RunConfig]]]:
    """`job` in near-equal consecutive parts of at most `size` runs."""
    parts = math.ceil(len(job) / size)
    return [job[len(job) * i // parts:len(job) * (i + 1) // parts] for i in range(parts)]


NO_RAY_SIGNAL_HANDLER = "RAY_DISABLE_FAILURE_SIGNAL_HANDLER"
"""Set in a Ray driver's environment unless the user set it (a local instance's processes inherit it): Ray's C++
failure handler takes SIGTERM before the driver's own handler and arms a 3 s alarm that aborts the process (a
core dump, no last table) when its tasks take longer to reach their safe point, as one mid-evaluation does. The
driver stops its tasks itself (`run_ray`)."""

LOST_TASK_RETRIES = 3
"""How many times a job whose cluster worker or node is lost is sent again (Ray's own default for tasks)."""

WORKER_STOP = StopRequest()
"""A worker process's stop request: set by SIGINT, SIGTERM, SIGHUP or its parent's death."""
WORKER_BUSY = threading.Lock()
"""Held while a worker trains, so an orphaned worker exits only once its runs are closed."""


def init_worker(parent: int, environ: dict[str, str]) -> None:
    """Make this worker process stop cleanly (checkpoint, close its runs) when signalled, and exit when orphaned
    from `parent`, the process that started it; `environ` is that process's environment as the pool started."""
    os.environ.clear()
    os.environ.update(environ)
    for sig in STOP_SIGNALS:
        signal.signal(sig, WORKER_STOP._handle)
    stop_when_orphaned(WORKER_STOP, then=_exit_when_idle, parent=parent)


def _exit_when_idle() -> None:
    with WORKER_BUSY:
        os._exit(0)


class NodeCannotRecord(RuntimeError):
    """A worker that cannot open the results database: the driver, which can, records the job's runs as failed
    with this reason."""


def run_job(
    job: Job, db_url: str, sweep_id: int | None, device: str = "cpu", tensorboard: str | None = None,
    task: tuple[str, str] | None = None,
) -> list[str]:
    """Train (or resume) one job's stacked group into the database at `db_url`, with checkpoints.

    Returns the runs' statuses, "taken" for a run that another process
    started (or finished) after this job was planned: it is left to that
    process, and the rest of the group trains without it. A group whose
    checkpoint turns out unusable is started again as new runs (the old
    attempt stays as it was).

    A job of new runs first looks again for an attempt of its own group whose process died since the plan was
    made: a task that Ray retries after losing its node finds the first try's runs, checkpointed, and resumes
    them rather than starting a second copy of each seed. A cluster `task` (its token, and the mark PID:HOST of
    the driver that sent it) marks itself in the database, so that its driver can close the runs it trains
    should its node be lost (`Database.release_task`), and a later driver should the driver be killed.
    """
    try:
        db = Database(db_url, create=False)  # the driver created it: a worker that cannot see it must not make one
        if task is not None:
            db.mark_task(*task)
    except DatabaseError as err:
        raise NodeCannotRecord(f"its worker on {HOST} could not open the database: {err}") from None
    if task is None:
        return _train_job(job, db, sweep_id, device, tensorboard, WORKER_STOP)
    try:
        # A cluster task is asked to stop by its driver's ray.cancel, which Ray delivers as SIGINT: from here on that
        # is a stop at the next safe point (checkpoint, runs closed), not a KeyboardInterrupt mid-update.
        with stop_on_signals(StopRequest(), (signal.SIGINT,)) as stop:
            return _train_job(job, db, sweep_id, device, tensorboard, stop)
    finally:
        db.release_task(task[0])


def _train_job(
    job: Job, db: Database, sweep_id: int | None, device: str, tensorboard: str | None, stop: StopRequest
) -> list[str]:
    """`run_job` once its database is open."""
    from ppdac_core.running.group import Interrupted, train_group  # here, not above: planning and listing need no torch

    if not job.resume:
        again, _, _, missing = resumable(db, set(job.configs), sweep_id)
        if len(again) == 1 and again[0].configs == job.configs:
            job = replace(again[0], keep_every=job.keep_every)
        elif missing:
            db.note_not_resumed(missing, f"its checkpoint is not in {db.checkpoint_dir.resolve()} on {HOST}, where "
                                         "its runs were started again as new runs (a cluster's nodes must share "
                                         f"that folder: {FILES_ENV})")
    options = {"checkpoints": True, "stop": stop, "device": device,
               "tensorboard": Path(tensorboard) if tensorboard else None, "exclusive": True}

    def train(keep: list[int], resume: tuple[int, ...] | None = None) -> list[TrainResult]:
        sweep = (sweep_id, [job.values[i] for i in keep]) if sweep_id is not None else None
        return train_group([RunConfig.from_json(job.configs[i]) for i in keep], db, sweep=sweep, resume=resume,
                           keep_every=job.keep_every, **options)

    keep = list(range(len(job.configs)))
    with WORKER_BUSY:
        if stop():
            return ["interrupted"] * len(keep)
        try:
            results = None
            if job.resume:
                try:
                    results = train(keep, job.resume)
                except CheckpointError as err:
                    db.note_not_resumed(job.resume, f"{err}; its runs were started again as new runs")
            while results is None and keep:
                try:
                    results = train(keep)
                except RunsTaken as taken:
                    keep = [i for i in keep if job.configs[i] not in taken.configs]
        except (RunsTaken, TakenOver):
            return ["taken"] * len(job.configs)
        except Interrupted:
            return ["interrupted"] * len(job.configs)
        statuses = dict(zip(keep, (r.status for r in results or []), strict=True))
        return [statuses.get(i, "taken") for i in range(len(job.configs))]


def run_local(
    plan: Plan,
    db_url: str,
    workers: int,
    on_done: Callable[[Job, list[str]], None],
    device: str = "cpu",
    stop: Callable[[], bool] | None = None,
    tensorboard: str | None = None,
) -> None:
    """Run the plan's jobs in `workers` fresh processes; when `stop()` turns true, stop them cleanly.

    Workers fork from multiprocessing's server process, never from this one:
    a fork of this threaded process could inherit a lock (SQLite's, the
    allocator's) held by another thread and hang forever. The server
    (`pool_server`) has imported the trainer (and torch) once, so each worker
    starts in milliseconds rather than seconds, and ignores a stop signal sent
    to the whole process group; a worker is handed this process's environment,
    which the server would otherwise have frozen when it started. Stopping
    cancels the jobs not yet started and asks the running ones to checkpoint
    and close their runs; it returns when they have.
    """
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["ppdac_core.running.pool_server"])
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=init_worker,
                               initargs=(os.getpid(), dict(os.environ)))
    futures = {pool.submit(run_job, job, db_url, plan.sweep_id, device, tensorboard): job for job in plan.jobs}
    pending = set(futures)

    def stop_workers() -> None:
        for future in pending:
            future.cancel()
        for child in multiprocessing.active_children():
            child.terminate()

    try:
        while pending:
            finished, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            for future in finished:
                if not future.cancelled():
                    on_done(futures[future], future.result())
            if stop is not None and stop():
                stop_workers()
                stop = None
    except BaseException:
        stop_workers()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


CLUSTER_ADDRESS = "allowed: the host:port of a running Ray cluster's head, as `ray start --head` prints it, or auto"


def check_cluster_address(address: str) -> None:
    """Refuse at once an address where no Ray head answers: Ray itself retries for many minutes.

    "auto" is Ray's own: the cluster `ray start` left on this machine, or RAY_ADDRESS's.
    """
    if address == "auto":
        return
    host, colon, port = address.removeprefix("ray://").rpartition(":")
    if not colon or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--address {address!r}; {CLUSTER_ADDRESS}")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=5).close()
    except OSError as err:
        raise ConfigError(f"--address {address!r}: no Ray head answers there ({err.strerror or err}); "
                          f"{CLUSTER_ADDRESS}") from None


TASK_SETTINGS = ("PPDAC_COMPILE", "PPDAC_CHECKPOINT_EVERY_S", "PPDAC_DB_TIMEOUT")
"""The driver's environment settings its Ray tasks get too: a cluster's workers do not inherit its environment."""


def task_environment(db_url: str, db: Database) -> dict | None:
    """Ray's runtime_env for the tasks: the settings of TASK_SETTINGS the driver has, and for a server database
    where checkpoints go (a SQLite file's folder says it already); None when there is nothing to pass."""
    env_vars = {name: os.environ[name] for name in TASK_SETTINGS if os.environ.get(name)}
    if not sqlite_file(db_url):
        env_vars[FILES_ENV] = str(db.checkpoint_dir.parent.resolve())
    return {"env_vars": env_vars} if env_vars else None


def run_ray(
    plan: Plan,
    db_url: str,
    address: str | None,
    on_done: Callable[[Job, list[str]], None],
    device: str = "cpu",
    tensorboard: str | None = None,
    workers: int = 1,
    stop: Callable[[], bool] | None = None,
) -> None:
    """Run each job as a Ray task on the cluster at `address` (None: a local Ray instance of `workers` CPUs);
    when `stop()` turns true, stop them cleanly.

    A local instance gets exactly `workers` CPUs and no dashboard, as the local pool would: Ray's default
    (every core, one idle worker process each) only adds processes competing with the jobs.
    With a CUDA `device` each task asks Ray for a GPU, so the cluster places it on a node with one.

    Ray does not retry a task itself: a retry of its own would find the lost task's runs still `running` under
    a process on another host, which no one can see die. The driver closes the lost task's runs (by the process
    the task marked in the database) and sends the job again, which resumes them from their checkpoints on
    another node. A task whose node cannot open the database fails, and the driver records its runs as
    failed with the reason. Stopping cancels every task: one still queued never starts, and a running one
    checkpoints and closes its runs (`run_job`). The driver disconnects at the end (a local instance it started
    stops with it).
    """
    os.environ.setdefault(NO_RAY_SIGNAL_HANDLER, "1")  # read once, when Ray is first imported
    import ray
    from ray.exceptions import RayError, RayTaskError

    db_url = anywhere_url(db_url)
    db = Database(db_url)
    # address "local" starts an instance of our own: None would join any cluster `ray start` left on this machine
    local = {"address": "local", "num_cpus": workers, "include_dashboard": False} if address is None else {"address": address}
    # Ray's own INFO and WARNING lines say nothing a user can act on here ("SIGTERM handler is not set": this
    # driver handles the stop signals itself); its errors still print, and ppdac reports every outcome.
    ray.init(ignore_reinit_error=True, log_to_driver=False, runtime_env=task_environment(db_url, db),
             logging_level=logging.ERROR, **local)
    try:
        remote = ray.remote(num_cpus=1, num_gpus=1 if device.startswith("cuda") else 0, max_retries=0)(run_job)
        pending: dict[object, tuple[Job, str, int]] = {}
        driver = f"{os.getpid()}:{HOST}"

        def send(job: Job, losses: int) -> None:
            task = uuid.uuid4().hex
            pending[remote.remote(job, db_url, plan.sweep_id, device, tensorboard, (task, driver))] = (job, task, losses)

        for job in plan.jobs:
            send(job, 0)
        stopping = False
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            if not stopping and stop is not None and stop():
                stopping = True
                for ref in pending:
                    ray.cancel(ref)
            for ref in ready:
                job, task, losses = pending.pop(ref)
                try:
                    on_done(job, ray.get(ref))
                except RayTaskError as err:
                    if not isinstance(err.cause, NodeCannotRecord):
                        raise
                    sweep = (plan.sweep_id, job.values) if plan.sweep_id is not None else None
                    db.record_failed(job.configs, sweep, str(err.cause))
                    on_done(job, ["failed"] * len(job.configs))
                except RayError as err:  # its node lost, or (stopping) cancelled before it could take the stop
                    lost = "its sweep was stopped" if stopping else f"its cluster worker was lost ({type(err).__name__})"
                    db.release_task(task, f"{lost}; resumable from its checkpoint on any node")
                    if losses < LOST_TASK_RETRIES and not stopping:
                        send(job, losses + 1)
                    else:
                        on_done(job, ["interrupted"] * len(job.configs))
    finally:
        ray.shutdown()
