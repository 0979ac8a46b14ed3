"""A group's reports go to recorders: a sink of one's own is one subclass, and it sees what the database keeps."""

from collections.abc import Sequence

import pytest

from ppdac_core.config import Experiments
from ppdac_core.records.storage import Database, EvaluationRow
from ppdac_core.running.group import GroupRun, Interrupted
from ppdac_core.running.recorders import Progress, Recorder


class Collecting(Recorder):
    def __init__(self) -> None:
        self.updates: list[int] = []
        self.evaluations: list[tuple[int, list[int], list[float]]] = []
        self.closed = 0

    def updated(self, progress: Progress) -> None:
        self.updates.append(progress.steps)

    def evaluated(self, steps: int, wall_time: float, rows: Sequence[EvaluationRow]) -> None:
        self.evaluations.append((steps, [row.run_id for row in rows], [row.result.mean_return for row in rows]))

    def close(self) -> None:
        self.closed += 1


def test_a_recorder_of_ones_own_sees_every_update_and_evaluation_the_database_keeps(
    experiments: Experiments, db_url: str
) -> None:
    configs = [experiments.resolve("iac", "coin2", {"seed": s, "steps": 1000, "eval_every": 400}) for s in (1, 2)]
    sink = Collecting()
    results = GroupRun(configs, Database(db_url), [sink]).run()
    assert [r.status for r in results] == ["finished", "finished"]
    assert sink.updates == list(range(100, 1001, 100))
    assert [(steps, ids) for steps, ids, _ in sink.evaluations] == [(400, [1, 2]), (800, [1, 2]), (1000, [1, 2])]
    stored = {run.id: [e.mean_return for e in run.evaluations] for run in Database(db_url).runs()}
    assert [returns[0] for _, _, returns in sink.evaluations] == stored[1]
    assert [returns[1] for _, _, returns in sink.evaluations] == stored[2]
    assert sink.closed == 1


def test_recorders_are_closed_when_the_group_is_stopped(experiments: Experiments, db_url: str) -> None:
    config = experiments.resolve("iac", "coin2", {"seed": 1, "steps": 1000, "eval_every": 200})
    sink = Collecting()
    updates = iter(range(100))
    with pytest.raises(Interrupted):
        GroupRun([config], Database(db_url), [sink], checkpoints=True).run(stop=lambda: next(updates) == 2)
    assert sink.updates == [100, 200, 300] and sink.closed == 1
    assert [steps for steps, _, _ in sink.evaluations] == [200]
    assert Database(db_url).run(1).status == "interrupted"
