"""Live TensorBoard logs: one TensorBoard run per ppdac run, every evaluation and training diagnostic.

Names group the way a user browses: `<env>/<algo>/seed-S-run-N` for single
runs, `sweep-K/value-V/seed-S-run-N` for a sweep's, so TensorBoard's run
filter can pick an environment, an algorithm, a sweep or one of its values.
The `tensorboard` package is an extra; asking for logs without it is a
one-line error before anything runs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ppdac_core.config import ConfigError, RunConfig
from ppdac_core.records.storage import EvalResult, Run

INSTALL = 'pip install -c constraints.txt -e ".[tensorboard]"'


def run_name(run_id: int, config: RunConfig, sweep: tuple[int, float] | None = None) -> str:
    """The TensorBoard run a ppdac run logs to."""
    tail = f"seed-{config.train.seed}-run-{run_id}"
    if sweep is not None:
        return f"sweep-{sweep[0]}/value-{sweep[1]:g}/{tail}"
    return f"{config.env_name}/{config.algo}/{tail}"


def require_tensorboard() -> None:
    """Fail early, in one line, when the tensorboard package is missing."""
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        raise ConfigError(f"--tensorboard needs the tensorboard package: {INSTALL}") from None


class TensorBoardLog:
    """Writers for a group of runs, one each, under `folder`."""

    def __init__(self, folder: Path, names: Sequence[str]) -> None:
        require_tensorboard()
        from torch.utils.tensorboard import SummaryWriter

        self.writers = [SummaryWriter(log_dir=str(folder / name)) for name in names]

    def log(
        self,
        member: int,
        step: int,
        result: EvalResult,
        diagnostics: Mapping[str, float],
        accounts: Sequence[Mapping[str, Any]] = (),
    ) -> None:
        """One evaluation of run `member`: returns, the diagnostics since the last one, the privacy spent."""
        writer = self.writers[member]
        writer.add_scalar("eval/mean_return", result.mean_return, step)
        writer.add_scalar("eval/std_return", result.std_return, step)
        for i, value in enumerate(result.agent_returns):
            writer.add_scalar(f"eval/agent_{i}_return", value, step)
        for key, value in diagnostics.items():
            writer.add_scalar(f"train/{key}", value, step)
        for row in accounts:
            for key in ("rankings", "most_ranked", "composed_epsilon"):
                value = row.get(key)
                if isinstance(value, (int, float)) and math.isfinite(value):
                    writer.add_scalar(f"privacy/agent_{row['agent']}_{key}", value, step)
        writer.flush()

    def close(self) -> None:
        for writer in self.writers:
            writer.close()


def export_runs(runs: Sequence[Run], folder: Path) -> None:
    """Write recorded runs' evaluations and diagnostics (and their latest privacy account) as TensorBoard logs."""
    names = [run_name(run.id, RunConfig.from_json(run.config),
                      (run.sweep_id, run.sweep_value) if run.sweep_id is not None and run.sweep_value is not None
                      else None)
             for run in runs]
    log = TensorBoardLog(folder, names)
    try:
        for r, run in enumerate(runs):
            last = run.evaluations[-1].step if run.evaluations else None
            accounts = [{"agent": p.agent, "rankings": p.rankings, "most_ranked": p.most_ranked,
                         "composed_epsilon": p.composed_epsilon} for p in run.privacy]
            for ev in run.evaluations:
                result = EvalResult(ev.episodes, ev.mean_return, ev.std_return, list(ev.agent_returns))
                log.log(r, ev.step, result, ev.diagnostics or {}, accounts if ev.step == last else ())
    finally:
        log.close()
