"""Checkpoints and kept policies: written atomically, read back without unpickling, and checked before use.

A checkpoint names what it belongs to (its layout, the database's id, the runs
and their stored configurations) and carries counters that the database must
bear out; one that fails any check is a CheckpointError and nothing is written.
"""

from __future__ import annotations

import io
import os
from collections.abc import Sequence
from pathlib import Path

import torch

from ppdac_core.config import TrainConfig
from ppdac_core.records.storage import CheckpointError, Run
from ppdac_core.running.trainer import evaluation_steps, skipped_evaluations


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


def is_policy_of(state: dict, db_id: str, run: Run) -> bool:
    """Whether a kept policy's file names run `run` of the database `db_id`, in this layout, as its own."""
    return (state.get("format"), state.get("db_id"), state.get("run_id"), state.get("config")) == (
        POLICY_FORMAT, db_id, run.id, run.config
    )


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
        skipped = skipped_evaluations(train, run.thinned_every or 0, run.thinned_last or 0)
        made = [step for step in grid if step not in skipped]
        recorded = [e.step for e in run.evaluations if e.step <= steps]
        whole = recorded == made or (run.status == "failed" and recorded == made[:len(recorded)])
        if not whole:
            raise CheckpointError(
                f"checkpoint {path} is at step {steps}, but run {run.id} recorded evaluations at "
                f"{_steps_list(recorded)} up to there, not at {_steps_list(made)}; it is not used"
            )


def _steps_list(steps: Sequence[int]) -> str:
    shown = ", ".join(map(str, steps[:3])) + (f", ... {steps[-1]}" if len(steps) > 3 else "")
    return f"[{shown}]" if steps else "no step"
