"""Real training on small budgets: recording, determinism, learning, failure handling."""

import ctypes
import sqlite3

import pytest
import torch

from ppdac_core.config import Experiments
from ppdac_core.records.storage import Database
from ppdac_core.running.group import train
from ppdac_core.running.trainer import Trainer


def test_run_records_every_evaluation(experiments: Experiments, db_url: str) -> None:
    config = experiments.resolve("iac", "coin2", {"steps": 2500, "eval_every": 1000, "eval_episodes": 10})
    db = Database(db_url)
    result = train(config, db)
    assert result.status == "finished"
    assert [step for step, _ in result.evaluations] == [1000, 2000, 2500]
    run = db.run(result.run_id)
    assert run.status == "finished" and run.steps_done == 2500 and run.steps_per_second > 0
    assert [(e.step, e.episodes) for e in run.evaluations] == [(1000, 10), (2000, 10), (2500, 10)]
    assert len(run.evaluations[0].agent_returns) == 2
    assert sum(run.evaluations[-1].agent_returns) == pytest.approx(run.evaluations[-1].mean_return)
    assert set(run.evaluations[-1].diagnostics) == {"value_loss", "entropy"}


def test_same_seed_gives_identical_evaluations(experiments: Experiments, db_url: str) -> None:
    config = experiments.resolve("iac", "coin2", {"steps": 3000, "eval_every": 1500, "seed": 3})
    db = Database(db_url)
    first = [e.mean_return for _, e in train(config, db).evaluations]
    second = [e.mean_return for _, e in train(config, db).evaluations]
    config = experiments.resolve("iac", "coin2", {"steps": 3000, "eval_every": 1500, "seed": 4})
    other = [e.mean_return for _, e in train(config, db).evaluations]
    assert first == second
    assert first != other


def test_iac_learns_to_pull_its_own_coin_lever(experiments: Experiments, db_url: str) -> None:
    config = experiments.resolve("iac", "coin1_selfish", {"steps": 30_000, "seed": 0})
    returns = [e.mean_return for _, e in train(config, Database(db_url)).evaluations]
    assert len(returns) == 3
    assert returns[-1] > returns[0] + 1.5, returns


def test_a_crash_marks_the_run_failed_and_keeps_earlier_evaluations(
    experiments: Experiments, db_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from ppdac_core.algos.iac import IAC

    config = experiments.resolve("iac", "coin2", {"steps": 3000, "eval_every": 1000, "warmup_steps": 0})
    calls = {"n": 0}
    original = IAC.update

    def failing_update(self, rollout):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 15:
            raise RuntimeError("disk on fire")
        return original(self, rollout)

    monkeypatch.setattr(IAC, "update", failing_update)
    with pytest.raises(RuntimeError):
        train(config, Database(db_url))
    path = db_url.removeprefix("sqlite:///")
    with sqlite3.connect(path) as raw:
        status, error, steps = raw.execute("select status, error, steps_done from runs").fetchone()
        evals = raw.execute("select step from evaluations order by step").fetchall()
    assert status == "failed" and "disk on fire" in error and steps == 1400
    assert evals == [(1000,)]


def numpy_blas_threads() -> int | None:
    """How many threads the OpenBLAS that numpy loaded runs, asked of the library itself; None without one."""
    with open("/proc/self/maps") as maps:
        paths = sorted({line.split()[-1] for line in maps if "openblas" in line.lower()})
    for path in paths:
        library = ctypes.CDLL(path)
        for name in ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads", "openblas_get_num_threads"):
            getter = getattr(library, name, None)
            if getter is not None:
                return int(getter())
    return None


def test_numpy_blas_runs_as_many_threads_as_the_trainer_asks_of_torch(
    experiments: Experiments, monkeypatch: pytest.MonkeyPatch
) -> None:
    """numpy's BLAS left at a thread per core made a stacked coin3 evaluation 2-5x slower beside other workers."""
    if numpy_blas_threads() is None:
        pytest.skip("this numpy loaded no OpenBLAS to ask")
    for name in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        monkeypatch.delenv(name, raising=False)
    config = experiments.resolve("iac", "coin2", {"seed": 1})
    try:
        for threads in (2, 1):
            Trainer([config], threads=threads)
            assert numpy_blas_threads() == threads
    finally:
        torch.set_num_threads(1)


def test_a_blas_thread_count_the_user_set_stands(experiments: Experiments, monkeypatch: pytest.MonkeyPatch) -> None:
    if numpy_blas_threads() is None:
        pytest.skip("this numpy loaded no OpenBLAS to ask")
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    config = experiments.resolve("iac", "coin2", {"seed": 1})
    try:
        monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
        Trainer([config], threads=2)
        monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")
        Trainer([config], threads=1)
        assert numpy_blas_threads() == 2
    finally:
        monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
        Trainer([config], threads=1)
    assert numpy_blas_threads() == 1
