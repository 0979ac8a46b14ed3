"""A group of stacked runs trained to their budget and recorded, in named phases.

`GroupRun` is one training of a group: set up (claim the runs, or resume them
from their checkpoint), then collect and update, evaluate and checkpoint until
the budget is spent, then close every run with its status. What it produces goes
to its recorders (`ppdac_core.running.recorders`: the database, TensorBoard, a
progress bar); the runs' claims, ends and kept policies go through the run
repository. `train_group` and `train` are the entry points the commands call.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ppdac_core.algos.base import Metrics
from ppdac_core.config import RunConfig
from ppdac_core.records.storage import CheckpointError, Database, EvalResult, EvaluationRow, TakenOver, new_runs
from ppdac_core.records.engine import seconds_setting
from ppdac_core.records.tensorboard import run_name
import ppdac_core.running.checkpoints as checkpoint_io
from ppdac_core.running.checkpoints import CHECKPOINT_FORMAT, POLICY_FORMAT, check_counters, check_identity
from ppdac_core.running.recorders import DatabaseRecorder, Progress, ProgressRecorder, Recorder, TensorBoardRecorder
from ppdac_core.records.report import LAST_EVALUATIONS
from ppdac_core.running.trainer import Trainer, crosses_evaluation, skipped_evaluations

CHECKPOINT_EVERY_S = 60.0
"""Least time between two checkpoints taken at evaluations ($PPDAC_CHECKPOINT_EVERY_S overrides it): 8 stacked
PPDAC coin2 runs evaluating every 10 updates spent about 4% of their time writing one at each; a run killed
outright, or on a lost node, loses this much work, plus at most one evaluation interval."""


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


class GroupRun:
    """One training of a stacked group, from its set-up (in the constructor) to `close`.

    With `checkpoints`, the group is checkpointed in the database's checkpoint
    folder at its first evaluation, then at the first evaluation
    CHECKPOINT_EVERY_S after the last one, and when asked to stop. `resume`
    gives the run ids of a checkpointed group to continue exactly where its
    checkpoint left off; a checkpoint that is unreadable or not this group's is
    a CheckpointError and changes nothing. With `exclusive` (the jobs of a
    plan), runs that another process trains or has finished are not started
    again: RunsTaken, and nothing is written. Resuming is always exclusive.

    With `keep_every`, new runs make only the evaluations that `ppdac thin --every keep_every` would keep
    (`skipped_evaluations`), and are recorded as thinned so from the start; a resumed group keeps the
    schedule its runs were recorded with.
    """

    def __init__(
        self,
        configs: Sequence[RunConfig],
        db: Database,
        recorders: Sequence[Recorder] = (),
        sweep: tuple[int, Sequence[float]] | None = None,
        checkpoints: bool = False,
        resume: Sequence[int] | None = None,
        device: torch.device | str = "cpu",
        tensorboard: Path | None = None,
        exclusive: bool = False,
        keep_every: int = 0,
    ) -> None:
        self.configs, self.db, self.train = configs, db, configs[0].train
        self.checkpoint_every_s = seconds_setting("PPDAC_CHECKPOINT_EVERY_S", CHECKPOINT_EVERY_S)
        self.trainer = Trainer(configs, device=device)
        state = None
        if resume is not None:
            self.run_ids = list(resume)
            state = _resume_state(self.trainer, db, self.run_ids, configs)
            [first] = db.runs(evaluations=False, ids=self.run_ids[:1])
            self.skipped = skipped_evaluations(self.train, first.thinned_every or 0, first.thinned_last or 0)
        else:
            if checkpoints:
                _check_writable(db.checkpoint_dir)
            _check_writable(db.policy_dir)
            self.skipped = skipped_evaluations(self.train, keep_every, LAST_EVALUATIONS)
            thinned = (keep_every, LAST_EVALUATIONS) if self.skipped else None
            self.run_ids = db.start_runs(new_runs(configs, sweep, thinned), exclusive=exclusive)
        self.path = db.checkpoint_dir / f"{db.file_stem(self.run_ids[0])}.pt" if checkpoints or resume is not None else None
        self.results = [TrainResult(run_id=i, status="running", steps=self.trainer.steps, wall_time=0.0)
                        for i in self.run_ids]
        self.start = time.perf_counter()
        self.sums: dict[str, torch.Tensor] = {}
        self.count = 0
        if state is not None:
            self.sums = {key: value.to(self.trainer.algo.device) for key, value in state["sums"].items()}
            self.count, self.start = state["count"], self.start - state["wall_time"]
            db.reopen(self.run_ids, self.trainer.steps)
        elif self.path is not None:
            db.set_checkpoint(self.run_ids, self.path.name)
        running = {r.run_id: r for r in self.results}
        self.recorders = [DatabaseRecorder(db, self.run_ids, lambda i: running[i].status == "running"), *recorders]
        if tensorboard is not None:
            names = [run_name(i, c, (sweep[0], sweep[1][r]) if sweep else db.sweep_of(i))
                     for r, (i, c) in enumerate(zip(self.run_ids, configs, strict=True))]
            self.recorders.append(TensorBoardRecorder(tensorboard, self.run_ids, names))
        self.stored = db.stored_configs(self.run_ids)
        self.saved = -math.inf
        self.updates = math.ceil(self.train.steps / self.train.batch_steps)

    def collect_and_update(self) -> None:
        """One rollout of every copy, then (past the warm-up) one update; a run whose loss turned non-finite fails."""
        trainer = self.trainer
        trainer.collect()
        rollout = trainer.rollout()
        trainer.algo.observe(rollout)
        if trainer.steps >= self.train.warmup_steps:
            metrics = trainer.algo.update(rollout)
            self._fail_non_finite(metrics)
            accumulate(self.sums, metrics)
            self.count += 1

    def evaluate(self) -> None:
        """Evaluate every run still training and hand the rows, with the diagnostics since the last one, to the
        recorders."""
        runs = len(self.configs)
        evaluations = self.trainer.evaluate(self._alive)
        diagnostics = _per_run({k: v / self.count for k, v in self.sums.items()}, runs) if self.count else [{}] * runs
        accounts = self.trainer.algo.accounting()
        self.sums, self.count = {}, 0
        live = [r for r, result in enumerate(self.results) if result.status == "running"]
        rows = [EvaluationRow(self.results[r].run_id, evaluations[r], diagnostics[r], accounts[r]) for r in live]
        for recorder in self.recorders:
            recorder.evaluated(self.trainer.steps, time.perf_counter() - self.start, rows)
        for r in live:
            self.results[r].evaluations.append((self.trainer.steps, evaluations[r]))

    def checkpoint(self) -> None:
        """Write the group's whole state (with the checkpoint's identity) atomically, if it keeps checkpoints."""
        if self.path is not None:
            checkpoint_io.save_checkpoint(self.path, {
                "format": CHECKPOINT_FORMAT, "db_id": self.db.db_id, "run_ids": self.run_ids, "configs": self.stored,
                "trainer": self.trainer.state_dict(), "sums": self.sums, "count": self.count,
                "wall_time": time.perf_counter() - self.start,
            })
            self.saved = time.perf_counter()

    def close(self, status: str, error: str | None = None) -> None:
        """Close every unfinished run with `status`, then fold the database's log into its main file."""
        for result in self.results:
            if result.status == "running":
                result.status, result.error = status, error
                result.wall_time = time.perf_counter() - self.start
                self.db.finish_run(result.run_id, status, result.steps, result.wall_time, error)
        self.db.release()

    def run(self, stop: Callable[[], bool] | None = None) -> list[TrainResult]:
        """Train to the budget (or until `stop()` turns true, checked after every update: Interrupted), keep
        every finished run's policy, and close.

        A run whose loss turns NaN or infinite is marked failed at that step and
        recorded no further; the others go on (their members never mix). Ctrl-C or
        `stop` marks every unfinished run interrupted and re-raises; any other
        error marks them failed with the reason and re-raises.
        """
        trainer, updates = self.trainer, self.updates
        try:
            for update in range(trainer.steps // self.train.batch_steps, updates):
                self.collect_and_update()
                if trainer.steps in self.skipped:
                    trainer.skip_evaluation()
                    self.sums, self.count = {}, 0  # the diagnostics of a thinned evaluation go with it
                elif crosses_evaluation(self.train, trainer.steps) or update == updates - 1:
                    self.evaluate()
                    if update < updates - 1 and time.perf_counter() - self.saved >= self.checkpoint_every_s:
                        self.checkpoint()
                for result in self.results:
                    if result.status == "running":
                        result.steps = trainer.steps
                if all(r.status != "running" for r in self.results):
                    break
                progress = self._progress()
                for recorder in self.recorders:
                    recorder.updated(progress)
                if stop is not None and stop() and update < updates - 1:
                    self.checkpoint()
                    raise Interrupted(self.run_ids)
            for r, result in enumerate(self.results):
                if result.status == "running":
                    _save_policy(trainer, self.db, r, result.run_id, self.stored[r])
        except (KeyboardInterrupt, Interrupted):
            self.close("interrupted")
            raise Interrupted(self.run_ids) from None
        except (CheckpointError, TakenOver) as err:  # resumable from the last checkpoint written, or another's now
            self.close("interrupted", str(err))
            raise
        except Exception as err:
            self.close("failed", f"{type(err).__name__}: {err}")
            raise
        finally:
            for recorder in self.recorders:
                recorder.close()
        self.close("finished")
        if self.path is not None:
            self.path.unlink(missing_ok=True)
        return self.results

    def _alive(self) -> None:
        for recorder in self.recorders:
            recorder.alive()

    def _progress(self) -> Progress:
        elapsed = time.perf_counter() - self.start
        first = self.results[0].evaluations
        return Progress(
            steps=self.trainer.steps,
            total_steps=self.updates * self.train.batch_steps,
            steps_per_second=len(self.configs) * self.trainer.steps / elapsed if elapsed > 0 else 0.0,
            last_eval=first[-1] if first else None,
        )

    def _fail_non_finite(self, metrics: Metrics) -> None:
        """Mark failed every still-running run whose diagnostics are no longer finite."""
        for key, r in non_finite(metrics, len(self.configs)):
            result = self.results[r]
            if result.status == "running":
                result.status = "failed"
                result.error = f"NumericalError: {key} became non-finite at step {self.trainer.steps}"
                result.wall_time = time.perf_counter() - self.start
                self.db.finish_run(result.run_id, "failed", result.steps, result.wall_time, result.error)


def non_finite(metrics: Metrics, runs: int) -> list[tuple[str, int]]:
    """(diagnostic, run) of every run's diagnostic of an update that is not finite.

    They nearly always all are: one check of them stacked together answers
    that (3 operators, against 5 for each diagnostic), and only a failed check
    looks for which.
    """
    if not metrics or bool(torch.isfinite(torch.stack(list(metrics.values()))).all()):
        return []
    return [(key, r) for key, value in metrics.items()
            for r in torch.nonzero(~torch.isfinite(value.view(runs, -1)).all(1)).flatten().tolist()]


def accumulate(sums: dict[str, torch.Tensor], metrics: Metrics) -> None:
    """Add an update's diagnostics to their sums since the last evaluation: in one call where the update has the
    same diagnostics as the sums (every update but the first, and PPDAC's before its first ranking)."""
    if sums and sums.keys() == metrics.keys():
        torch._foreach_add_([sums[key] for key in metrics], list(metrics.values()))
        return
    for key, value in metrics.items():
        sums[key] = sums[key] + value if key in sums else value.clone()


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
    keep_every: int = 0,
) -> list[TrainResult]:
    """Train a group of runs to their step budget, recording each in `db` (`GroupRun` says how).

    `sweep` is (sweep id, each run's swept value) for runs of a sweep; `progress`
    is shown after every update. The learner runs on `device`; environments and
    acting stay on the CPU. Every run that finishes keeps its final policy. With
    `tensorboard`, every evaluation is also logged live under that folder.
    """
    recorders = [ProgressRecorder(progress)] if progress is not None else []
    group = GroupRun(configs, db, recorders, sweep=sweep, checkpoints=checkpoints, resume=resume, device=device,
                     tensorboard=tensorboard, exclusive=exclusive, keep_every=keep_every)
    return group.run(stop)


def train(
    config: RunConfig, db: Database, progress: Callable[[Progress], None] | None = None
) -> TrainResult:
    """Train one run (a group of one) and record it in `db`."""
    return train_group([config], db, progress)[0]


def verify_checkpoint(db: Database, run_ids: Sequence[int], configs: Sequence[RunConfig]) -> tuple[Path, dict]:
    """The group's checkpoint and its contents, checked to be this group's, of this database, with counters the
    database bears out; CheckpointError otherwise, with nothing written."""
    path = db.checkpoint_of(run_ids[0])
    if path is None:
        raise CheckpointError(f"run {run_ids[0]} has no checkpoint")
    state = checkpoint_io.load_checkpoint(path)
    check_identity(state, path, db.db_id, run_ids, db.stored_configs(run_ids))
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
    checkpoint_io.save_checkpoint(db.policy_dir / name, {
        "format": POLICY_FORMAT, "db_id": db.db_id, "run_id": run_id, "config": config,
        "steps": trainer.steps, "actor": part(trainer.algo.actor), "critic": part(trainer.algo.critic),
    })
    db.set_policy(run_id, name)


def _per_run(metrics: dict[str, torch.Tensor], runs: int) -> list[dict[str, float]]:
    means = {key: value.view(runs, -1).mean(1).tolist() for key, value in metrics.items()}
    return [{key: values[r] for key, values in means.items()} for r in range(runs)]

