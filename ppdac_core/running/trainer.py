"""The one training loop every algorithm runs: collect, update, evaluate, record.

A `Trainer` trains a group of R runs that differ only in their seeds (and, for
PPDAC, in λ, ρ or ζ) as one batched computation: their networks are stacked
along the member dimension and their environment copies step together. A
single run is a group of one. Every random number a run sees (initial weights,
environment, action noise, server draws, answer noise) comes from its own
seed, so a run gives the same evaluations stacked or alone.

Steps count environment transitions of one run over its parallel copies (4
copies x 25 steps = 100 per update). Evaluations happen at every multiple of
`eval_every` and once more at the end if the budget is not a multiple; each is
committed to the database at once.
"""

from __future__ import annotations

import ctypes
import io
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from sqlalchemy import select

from envs import VecEnv, make_vec_env
from ppdac_core.maths import rng
from ppdac_core.algos import ALGORITHMS
from ppdac_core.algos.base import ActorCritic, Metrics, gumbel
from ppdac_core.config import ConfigError, RunConfig, TrainConfig, group_key
from ppdac_core.maths.rollout import Rollout, RolloutBuffer
from ppdac_core.records.storage import CheckpointError, Database, EvalResult, EvaluationRow, NewRun, Run
from ppdac_core.records.tensorboard import TensorBoardLog, run_name

ACTION_NOISE = 1
"""Purpose id of the action-noise streams (the environment's own are purpose 0)."""


@dataclass
class Progress:
    """What the loop reports after every update, for progress bars."""

    steps: int
    total_steps: int
    steps_per_second: float
    """Environment steps per second of all runs of the group together."""
    last_eval: tuple[int, EvalResult] | None
    """The first run's latest evaluation."""


@dataclass
class TrainResult:
    run_id: int
    status: str
    steps: int
    wall_time: float
    error: str | None = None
    evaluations: list[tuple[int, EvalResult]] = field(default_factory=list)

    @property
    def steps_per_second(self) -> float:
        return self.steps / self.wall_time if self.wall_time > 0 else 0.0


class Interrupted(Exception):
    """Training stopped because the user asked (Ctrl-C, SIGTERM); `run_ids` are the runs it stopped."""

    def __init__(self, run_ids: Sequence[int]) -> None:
        super().__init__(f"runs {', '.join(map(str, run_ids))} interrupted")
        self.run_ids = list(run_ids)


CHECKPOINT_FORMAT = 3
"""Version of the checkpoint layout; a checkpoint carries it with the identity of what it belongs to."""
POLICY_FORMAT = 1


def save_checkpoint(path: Path, state: dict) -> None:
    """Write atomically: a crash mid-write leaves the previous checkpoint intact.

    A write that fails (a full disk, a file size limit) removes its temporary
    file, so it does not keep the disk full, and is a CheckpointError: the
    previous file stays in force.
    """
    tmp = path.with_name(path.name + ".tmp")
    data = io.BytesIO()
    torch.save(state, data)  # in memory first: torch's own file writer words a full disk as an internal assertion
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            f.write(data.getbuffer())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        reason = err.strerror or str(err)
        raise CheckpointError(f"cannot write {path} ({reason}); the previous file stays in force, and the run "
                              "resumes from it once the disk has room (ppdac resume)") from None


def load_checkpoint(path: Path) -> dict:
    """Read a checkpoint without unpickling arbitrary objects (tensors and plain values only).

    Whatever is wrong with the file (missing, empty, truncated, not a torch
    file, holding something other than tensors and plain values) is one
    CheckpointError line.
    """
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:  # torch and pickle raise many kinds for a damaged file; each means the same here
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"checkpoint {path} cannot be read: {first[:200]}") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} is not a ppdac checkpoint (it holds a {type(state).__name__})")
    return state


def check_identity(state: dict, path: Path, db_id: str, run_ids: Sequence[int], configs: Sequence[str]) -> None:
    """Refuse a checkpoint that is not this group's of this database, in this layout."""
    if state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"checkpoint {path} has layout {state.get('format', 'unknown')!r}, not {CHECKPOINT_FORMAT}: written by "
            f"another ppdac version, it cannot be checked to belong to these runs"
        )
    if state.get("db_id") != db_id:
        raise CheckpointError(f"checkpoint {path} belongs to another database, not to this one")
    if list(state.get("run_ids", [])) != list(run_ids):
        raise CheckpointError(f"checkpoint {path} is of runs {state.get('run_ids')}, not of runs {list(run_ids)}")
    if list(state.get("configs", [])) != list(configs):
        raise CheckpointError(f"checkpoint {path} was written for other configurations than runs {list(run_ids)}")


def crosses_evaluation(train: TrainConfig, steps: int) -> bool:
    """Whether the update that ends at `steps` is the first to reach a multiple of eval_every (the loop evaluates)."""
    return steps // train.eval_every > (steps - train.batch_steps) // train.eval_every


def evaluation_steps(train: TrainConfig, steps: int) -> list[int]:
    """The steps, up to `steps`, at which the loop evaluates on its grid (the last update's extra one aside)."""
    batch = train.batch_steps
    return [k * batch for k in range(1, steps // batch + 1) if crosses_evaluation(train, k * batch)]


def check_counters(state: object, path: Path, train: TrainConfig, runs: Sequence[Run]) -> None:
    """Refuse a checkpoint whose step and evaluation counters the database does not bear out, before anything is
    written: a count off the update grid, beyond the budget, or past evaluations the runs never recorded would
    finish a run with evaluations missing, delete recorded ones, or shift the rest off the grid."""
    steps = state.get("steps") if isinstance(state, dict) else None
    evals = state.get("evals_done") if isinstance(state, dict) else None
    if type(steps) is not int or type(evals) is not int:
        raise CheckpointError(f"checkpoint {path} has no whole step and evaluation counts; it is not used")
    if not 0 <= steps <= train.steps or steps % train.batch_steps:
        raise CheckpointError(
            f"checkpoint {path} says {steps} steps; allowed: a multiple of {train.batch_steps} from 0 to "
            f"{train.steps}, the runs' budget; it is not used"
        )
    grid = evaluation_steps(train, steps)
    if evals != len(grid):
        raise CheckpointError(f"checkpoint {path} counts {evals} evaluations at step {steps}, where the runs make "
                              f"{len(grid)}; it is not used")
    for run in runs:
        recorded = [e.step for e in run.evaluations if e.step <= steps]
        whole = recorded == grid or (run.status == "failed" and recorded == grid[:len(recorded)])
        if not whole:
            raise CheckpointError(
                f"checkpoint {path} is at step {steps}, but run {run.id} recorded evaluations at "
                f"{_steps_list(recorded)} up to there, not at {_steps_list(grid)}; it is not used"
            )


def _steps_list(steps: Sequence[int]) -> str:
    shown = ", ".join(map(str, steps[:3])) + (f", ... {steps[-1]}" if len(steps) > 3 else "")
    return f"[{shown}]" if steps else "no step"


def eval_seed(seed: int, index: int) -> int:
    """Independent, reproducible seed for the index-th evaluation of a run."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


class RunLayout:
    """Maps environment arrays (R*B, N, ...) to member-major arrays (B, R*N, ...) and back."""

    def __init__(self, runs: int, copies: int, agents: int) -> None:
        self.runs, self.copies, self.agents = runs, copies, agents

    def to_members(self, x: np.ndarray) -> np.ndarray:
        rest = x.shape[2:]
        grouped = x.reshape(self.runs, self.copies, self.agents, *rest).swapaxes(0, 1)
        return grouped.reshape(self.copies, self.runs * self.agents, *rest)

    def to_env(self, x: np.ndarray) -> np.ndarray:
        rest = x.shape[2:]
        grouped = x.reshape(self.copies, self.runs, self.agents, *rest).swapaxes(0, 1)
        return grouped.reshape(self.runs * self.copies, self.agents, *rest)

    def flags(self, x: np.ndarray) -> np.ndarray:
        """Per-copy flags (R*B,) as per-member flags (B, R*N)."""
        return np.repeat(x.reshape(self.runs, self.copies).T, self.agents, axis=1)


def resolve_device(name: str) -> torch.device:
    """`--device` as a torch device this machine has: cpu, or cuda / cuda:N where torch sees CUDA."""
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        device = None
    if device is None or device.type not in ("cpu", "cuda"):
        raise ConfigError(f"--device {name!r}; allowed: cpu, cuda, cuda:N")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"--device {name!r}: torch {torch.__version__} sees no CUDA device here; allowed: cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(f"--device {name!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device


def keep_freed_memory() -> None:
    """Have glibc keep freed blocks for reuse rather than hand them back to the OS.

    An update allocates and frees megabytes of activations (8 MB per layer for 8
    stacked PPDAC runs' estimators). By default glibc serves such blocks with
    fresh mmaps or trims them off the heap, and the page faults of touching new
    memory then cost a quarter of the update. Peak memory is unchanged; elsewhere
    than glibc this does nothing.
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    m_trim_threshold, m_mmap_threshold = -1, -3
    libc.mallopt(m_mmap_threshold, 32 * 2**20)
    libc.mallopt(m_trim_threshold, 2**30)


def build_algorithm(
    configs: Sequence[RunConfig],
    obs_dim: int,
    num_actions: int,
    num_agents: int,
    threads: int = 1,
    device: torch.device | str = "cpu",
) -> ActorCritic:
    """Build the group's algorithm with each run's networks initialised from its own seed.

    One intra-op thread by default: a single run's matrices are tiny and more
    threads only add overhead; a large stacked group may gain from more.
    Networks are initialised on the CPU (the same weights on every device),
    then the learner moves to `device`.
    """
    torch.set_num_threads(threads)
    keep_freed_memory()
    cls = ALGORITHMS[configs[0].algo]
    singles = []
    for config in configs:
        torch.manual_seed(config.train.seed)
        singles.append(cls([config], obs_dim, num_actions, num_agents))
    if len(singles) == 1:
        group = singles[0]
    else:
        group = cls(configs, obs_dim, num_actions, num_agents)
        with torch.no_grad():
            modules = zip(group.stacked_modules(), *(s.stacked_modules() for s in singles), strict=True)
            for stacked, *parts in modules:
                for target, *sources in zip(stacked.parameters(), *(p.parameters() for p in parts), strict=True):
                    target.copy_(torch.cat(sources))
    group.to(device)
    return group


class Trainer:
    """Owns the environments, the algorithm and the random streams of a group of runs."""

    def __init__(self, configs: Sequence[RunConfig], threads: int = 1, device: torch.device | str = "cpu") -> None:
        if len({group_key(c) for c in configs}) != 1:
            raise ConfigError("runs trained together must differ only in seed, lam, rho or zeta")
        first = configs[0]
        train = first.train
        self.configs = list(configs)
        self.seeds = [c.train.seed for c in configs]
        runs = len(configs)
        self.env: VecEnv = make_vec_env(first.env, runs * train.num_envs)
        self.eval_env: VecEnv = make_vec_env(first.env, runs * train.eval_episodes)
        n = self.env.num_agents
        self.layout = RunLayout(runs, train.num_envs, n)
        self.eval_layout = RunLayout(runs, train.eval_episodes, n)
        self.algo = build_algorithm(configs, self.env.obs_dim, self.env.num_actions, n, threads, device)
        self.noise_keys = rng.stream_keys(self.seeds, train.num_envs, ACTION_NOISE)
        self.buffer = RolloutBuffer(train.n_steps, train.num_envs, runs * n, self.env.obs_dim)
        self.obs, _ = self.env.reset(seed=self.seeds)
        self.steps = 0
        """Environment steps of each run so far."""
        self.evals_done = 0

    def state_dict(self) -> dict:
        """Everything needed to continue exactly: counters, observations, env and algorithm state."""
        return {
            "steps": self.steps,
            "evals_done": self.evals_done,
            "obs": torch.from_numpy(self.obs.copy()),
            "env": self.env.state_dict(),
            "algo": self.algo.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.steps, self.evals_done = state["steps"], state["evals_done"]
        self.obs = state["obs"].numpy().copy()
        self.env.load_state_dict(state["env"])
        self.algo.load_state_dict(state["algo"])

    def rollout(self) -> Rollout:
        """The collected rollout, on the learner's device."""
        return self.buffer.rollout().to(self.algo.device)

    def collect(self) -> None:
        """Fill the rollout buffer with n_steps steps of every copy of every run."""
        buf, layout, copies = self.buffer, self.layout, self.layout.copies
        steps = self.configs[0].train.n_steps
        noise = action_noise(self.noise_keys, self.steps // copies, steps, (layout.agents, self.env.num_actions))
        for t in range(steps):
            step_index = self.steps // copies + t
            actions = act(self.algo, layout, self.obs, noise[t])
            buf.obs[t] = layout.to_members(self.obs)
            obs, rewards, terminated, truncated, infos = self.env.step(actions)
            buf.actions[t] = layout.to_members(actions)
            buf.rewards[t] = layout.to_members(rewards)
            buf.terminated[t] = layout.flags(terminated)
            buf.truncated[t] = layout.flags(truncated)
            final = obs
            if "final_obs" in infos:
                final = np.where(infos["_final_obs"][:, None, None], infos["final_obs"], obs)
            buf.next_obs[t] = layout.to_members(final)
            buf.ids[t] = np.arange(copies) + step_index * copies
            self.obs = obs
        self.steps += self.configs[0].train.batch_steps

    def evaluate(self, alive: Callable[[], None] | None = None) -> list[EvalResult]:
        """One episode in each evaluation copy; every run's result depends only on its seed and policy.

        `alive()` is called before every step: an evaluation of many long episodes can outlast a heartbeat.
        """
        seeds = [eval_seed(seed, self.evals_done) for seed in self.seeds]
        self.evals_done += 1
        layout, env = self.eval_layout, self.eval_env
        before_step = (lambda _t, _running, _totals: alive()) if alive is not None else None
        per_run = play_episodes(self.algo, env, layout, seeds, before_step).reshape(
            layout.runs, layout.copies, env.num_agents)
        return [
            EvalResult(
                episodes=layout.copies,
                mean_return=float(run.sum(1).mean()),
                std_return=float(run.sum(1).std()),
                agent_returns=[float(x) for x in run.mean(0)],
            )
            for run in per_run
        ]


def action_noise(keys: np.ndarray, first: int, steps: int, shape: tuple[int, int]) -> np.ndarray:
    """Gumbel noise (steps, len(keys), N, A) of steps first .. first + steps - 1, in one draw.

    The same numbers as drawing each step's on its own: a draw depends only on
    its stream's key and counter.
    """
    counters = np.repeat(np.arange(first, first + steps, dtype=np.uint64), len(keys))
    uniform = rng.uniform(np.tile(keys, steps), counters, site=0, shape=shape)
    return gumbel(uniform).reshape(steps, len(keys), *shape)


def act(algo: ActorCritic, layout: RunLayout, obs: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """Every run's sampled actions (R*B, N) for observations (R*B, N, D) and Gumbel noise (R*B, N, A)."""
    return layout.to_env(algo.act_gumbel(layout.to_members(obs), layout.to_members(noise)))


def play_episodes(
    algo: ActorCritic,
    env: VecEnv,
    layout: RunLayout,
    seeds: Sequence[int],
    before_step: Callable[[int, np.ndarray, np.ndarray], None] | None = None,
) -> np.ndarray:
    """One episode in every copy of `env`, each run's copies seeded by its seed: per-agent totals (R*B, N).

    `before_step(t, running, totals)` sees the environment before each step
    (for drawing episodes); a copy's episode ends at its first termination or
    truncation.
    """
    keys = rng.stream_keys(seeds, layout.copies, ACTION_NOISE)
    obs, _ = env.reset(seed=list(seeds))
    totals = np.zeros((env.num_envs, env.num_agents))
    running = np.ones(env.num_envs, bool)
    t = 0
    while running.any():
        if before_step is not None:
            before_step(t, running, totals)
        noise = action_noise(keys, t, 1, (layout.agents, env.num_actions))[0]
        obs, rewards, terminated, truncated, _ = env.step(act(algo, layout, obs, noise))
        totals += rewards * running[:, None]
        running &= ~(terminated | truncated)
        t += 1
    return totals


def _per_run(metrics: dict[str, torch.Tensor], runs: int) -> list[dict[str, float]]:
    means = {key: value.view(runs, -1).mean(1).tolist() for key, value in metrics.items()}
    return [{key: values[r] for key, values in means.items()} for r in range(runs)]


HEARTBEAT_EVERY_S = 30.0


class Heartbeat:
    """Tells the database, at most every HEARTBEAT_EVERY_S, that the group's unfinished runs are alive."""

    def __init__(self, db: Database, results: Sequence[TrainResult]) -> None:
        self.db, self.results, self.last = db, results, time.perf_counter()

    def __call__(self) -> None:
        if time.perf_counter() - self.last > HEARTBEAT_EVERY_S:
            self.db.heartbeat([r.run_id for r in self.results if r.status == "running"])
            self.last = time.perf_counter()
CHECKPOINT_EVERY_S = 60.0
"""Least time between two checkpoints taken at evaluations: 8 stacked PPDAC coin2 runs evaluating every 10
updates spent about 4% of their time writing one at each; a run killed outright loses this much work, plus
at most one evaluation interval."""


def train_group(
    configs: Sequence[RunConfig],
    db: Database,
    progress: Callable[[Progress], None] | None = None,
    sweep: tuple[int, Sequence[float]] | None = None,
    checkpoints: bool = False,
    stop: Callable[[], bool] | None = None,
    resume: Sequence[int] | None = None,
    device: torch.device | str = "cpu",
    tensorboard: Path | None = None,
    exclusive: bool = False,
) -> list[TrainResult]:
    """Train a group of runs to their step budget, recording each in `db`.

    `sweep` is (sweep id, each run's swept value) for runs of a sweep. With
    `checkpoints`, the group is checkpointed in the database's checkpoint folder
    at its first evaluation, then at the first evaluation CHECKPOINT_EVERY_S
    after the last checkpoint, and when `stop()` turns true (checked after every
    update), which ends training with `Interrupted`. `resume` gives the run ids
    of a checkpointed group to continue exactly where its checkpoint left off;
    a checkpoint that is unreadable or not this group's is a CheckpointError
    and changes nothing. The learner runs on `device`; environments and acting
    stay on the CPU. Every run that finishes keeps its final policy. With
    `tensorboard`, every evaluation is also logged live under that folder.
    With `exclusive` (the jobs of a plan), runs that another process trains or
    has finished are not started again: RunsTaken, and nothing is written.
    Resuming is always exclusive.

    A run whose loss turns NaN or infinite is marked failed at that step and
    recorded no further; the others go on (their members never mix). Ctrl-C or
    `stop` marks every unfinished run interrupted and re-raises; any other
    error marks them failed with the reason and re-raises.
    """
    train_cfg = configs[0].train
    trainer = Trainer(configs, device=device)
    state = None
    if resume is not None:
        run_ids = list(resume)
        state = _resume_state(trainer, db, run_ids, configs)
    else:
        if checkpoints:
            _check_writable(db.checkpoint_dir)
        _check_writable(db.policy_dir)
        run_ids = db.start_runs([
            NewRun(
                c.algo, c.env_name, c.train.seed, c.to_json(), c.train.steps,
                sweep_id=sweep[0] if sweep else None, sweep_value=sweep[1][r] if sweep else None,
            )
            for r, c in enumerate(configs)
        ], exclusive=exclusive)
    path = db.checkpoint_dir / f"{db.file_stem(run_ids[0])}.pt" if checkpoints or resume is not None else None
    results = [TrainResult(run_id=i, status="running", steps=trainer.steps, wall_time=0.0) for i in run_ids]
    start = time.perf_counter()
    sums: dict[str, torch.Tensor] = {}
    count = 0
    if state is not None:
        sums = {key: value.to(trainer.algo.device) for key, value in state["sums"].items()}
        count, start = state["count"], start - state["wall_time"]
        db.reopen(run_ids, trainer.steps)
    elif path is not None:
        db.set_checkpoint(run_ids, path.name)
    log = None
    if tensorboard is not None:
        log = TensorBoardLog(tensorboard, [
            run_name(i, c, (sweep[0], sweep[1][r]) if sweep else _stored_sweep(db, i))
            for r, (i, c) in enumerate(zip(run_ids, configs, strict=True))
        ])
    identity = {"format": CHECKPOINT_FORMAT, "db_id": db.db_id, "run_ids": run_ids, "configs": _stored_configs(db, run_ids)}

    saved = -math.inf

    def checkpoint() -> None:
        nonlocal saved
        if path is not None:
            save_checkpoint(path, identity | {
                "trainer": trainer.state_dict(), "sums": sums, "count": count,
                "wall_time": time.perf_counter() - start,
            })
            saved = time.perf_counter()

    try:
        runs = len(configs)
        updates = math.ceil(train_cfg.steps / train_cfg.batch_steps)
        beat = Heartbeat(db, results)
        for update in range(trainer.steps // train_cfg.batch_steps, updates):
            trainer.collect()
            rollout = trainer.rollout()
            trainer.algo.observe(rollout)
            if trainer.steps >= train_cfg.warmup_steps:
                metrics = trainer.algo.update(rollout)
                _fail_non_finite(metrics, results, trainer.steps, runs, db, start)
                for key, value in metrics.items():
                    sums[key] = sums.get(key, 0) + value
                count += 1
            if crosses_evaluation(train_cfg, trainer.steps) or update == updates - 1:
                evaluations = trainer.evaluate(beat)
                diagnostics = _per_run({k: v / count for k, v in sums.items()}, runs) if count else [{}] * runs
                accounts = trainer.algo.accounting()
                sums, count = {}, 0
                live = [r for r, result in enumerate(results) if result.status == "running"]
                db.add_evaluations(trainer.steps, time.perf_counter() - start, [
                    EvaluationRow(results[r].run_id, evaluations[r], diagnostics[r], accounts[r]) for r in live
                ])
                for r in live:
                    results[r].evaluations.append((trainer.steps, evaluations[r]))
                    if log is not None:
                        log.log(r, trainer.steps, evaluations[r], diagnostics[r], accounts[r])
                if update < updates - 1 and time.perf_counter() - saved >= CHECKPOINT_EVERY_S:
                    checkpoint()
            for result in results:
                if result.status == "running":
                    result.steps = trainer.steps
            if all(r.status != "running" for r in results):
                break
            beat()
            if stop is not None and stop() and update < updates - 1:
                checkpoint()
                raise Interrupted(run_ids)
            if progress is not None:
                elapsed = time.perf_counter() - start
                progress(
                    Progress(
                        steps=trainer.steps,
                        total_steps=updates * train_cfg.batch_steps,
                        steps_per_second=runs * trainer.steps / elapsed if elapsed > 0 else 0.0,
                        last_eval=results[0].evaluations[-1] if results[0].evaluations else None,
                    )
                )
        for r, result in enumerate(results):
            if result.status == "running":
                _save_policy(trainer, db, r, result.run_id, identity["configs"][r])
    except (KeyboardInterrupt, Interrupted):
        _close(results, "interrupted", None, db, start)
        raise Interrupted(run_ids) from None
    except CheckpointError as err:  # resumable from the last checkpoint written
        _close(results, "interrupted", str(err), db, start)
        raise
    except Exception as err:
        _close(results, "failed", f"{type(err).__name__}: {err}", db, start)
        raise
    finally:
        if log is not None:
            log.close()
    _close(results, "finished", None, db, start)
    if path is not None:
        path.unlink(missing_ok=True)
    return results


def verify_checkpoint(db: Database, run_ids: Sequence[int], configs: Sequence[RunConfig]) -> tuple[Path, dict]:
    """The group's checkpoint and its contents, checked to be this group's, of this database, with counters the
    database bears out; CheckpointError otherwise, with nothing written."""
    with db.session() as session:
        first = session.get(Run, run_ids[0])
        path = db.checkpoint_path(first) if first is not None else None
    if path is None:
        raise CheckpointError(f"run {run_ids[0]} has no checkpoint")
    state = load_checkpoint(path)
    check_identity(state, path, db.db_id, run_ids, _stored_configs(db, run_ids))
    check_counters(state.get("trainer"), path, configs[0].train, db.runs(ids=run_ids))
    return path, state


def _resume_state(trainer: Trainer, db: Database, run_ids: list[int], configs: Sequence[RunConfig]) -> dict:
    """The group's checkpoint, verified and loaded into `trainer`; CheckpointError otherwise."""
    path, state = verify_checkpoint(db, run_ids, configs)
    try:
        trainer.load_state_dict(state["trainer"])
        if not isinstance(state["sums"], dict) or not isinstance(state["count"], int):
            raise TypeError("sums and count have the wrong types")
        float(state["wall_time"])
    except Exception as err:  # a wrong key, shape or type anywhere in the file means the same
        raise CheckpointError(
            f"checkpoint {path} does not fit runs {run_ids}: {type(err).__name__}: {str(err).splitlines()[0][:200]}"
        ) from None
    return state


def _stored_sweep(db: Database, run_id: int) -> tuple[int, float] | None:
    """A resumed run's sweep and swept value, for its TensorBoard name."""
    with db.session() as session:
        run = session.get(Run, run_id)
        if run is None or run.sweep_id is None or run.sweep_value is None:
            return None
        return run.sweep_id, run.sweep_value


def _stored_configs(db: Database, run_ids: Sequence[int]) -> list[str]:
    """The runs' configurations as the database holds them: a checkpoint's claim to be theirs."""
    with db.session() as session:
        texts = dict(session.execute(select(Run.id, Run.config).where(Run.id.in_(run_ids))).all())
    return [texts.get(i, "") for i in run_ids]


def _check_writable(folder: Path) -> None:
    """Fail before training, not at the first evaluation, when files cannot be written in `folder`."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise CheckpointError(f"cannot write in {folder} ({err.strerror or err}); choose a --db in a writable folder") from None


def _save_policy(trainer: Trainer, db: Database, r: int, run_id: int, config: str) -> None:
    """Keep run r's final actor and critic (its members' slices), loadable with weights_only=True.

    `config` is the run's configuration as the database holds it, which a policy is checked against when loaded
    (a resumed run's re-serialised config can differ from it in keys added since).
    """
    n = trainer.algo.num_agents
    members = slice(r * n, (r + 1) * n)

    def part(module: torch.nn.Module) -> dict[str, torch.Tensor]:
        return {key: value[members].detach().cpu().clone() for key, value in module.state_dict().items()}

    name = f"{db.file_stem(run_id)}-policy.pt"
    save_checkpoint(db.policy_dir / name, {
        "format": POLICY_FORMAT, "db_id": db.db_id, "run_id": run_id, "config": config,
        "steps": trainer.steps, "actor": part(trainer.algo.actor), "critic": part(trainer.algo.critic),
    })
    db.set_policy(run_id, name)


def _fail_non_finite(
    metrics: Metrics, results: list[TrainResult], steps: int, runs: int, db: Database, start: float
) -> None:
    """Mark failed every still-running run whose diagnostics are no longer finite."""
    for key, value in metrics.items():
        bad = ~torch.isfinite(value.view(runs, -1)).all(1)
        for r in torch.nonzero(bad).flatten().tolist():
            result = results[r]
            if result.status == "running":
                result.status = "failed"
                result.error = f"NumericalError: {key} became non-finite at step {steps}"
                result.wall_time = time.perf_counter() - start
                db.finish_run(result.run_id, "failed", result.steps, result.wall_time, result.error)


def _close(results: list[TrainResult], status: str, error: str | None, db: Database, start: float) -> None:
    """Close the group's unfinished runs with `status`, then fold the database's log into its main file."""
    for result in results:
        if result.status == "running":
            result.status, result.error = status, error
            result.wall_time = time.perf_counter() - start
            db.finish_run(result.run_id, status, result.steps, result.wall_time, error)
    db.release()


def train(
    config: RunConfig, db: Database, progress: Callable[[Progress], None] | None = None
) -> TrainResult:
    """Train one run (a group of one) and record it in `db`."""
    return train_group([config], db, progress)[0]
