"""The losses through torch.compile (ppdac_core/maths/compiled.py) against the plain path they stand in for."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch._dynamo.utils import counters

from ppdac_core.algos.base import ActorCritic
from ppdac_core.config import ConfigError, Experiments, TrainConfig
from ppdac_core.maths.compiled import compiler_available
from ppdac_core.running.trainer import COMPILE_FROM, Trainer, compiles
from tests.conftest import invoke, refused

needs_compiler = pytest.mark.skipif(not compiler_available(), reason="torch.compile finds no C++ compiler here")


def trained(experiments: Experiments, algo: str, seeds: list[int], compile_: bool) -> ActorCritic:
    """coin2 runs of `seeds` stacked, their losses compiled or not, to their third update of every network
    (PPDAC's estimators first train once the server holds trajectories to pair)."""
    trainer = Trainer([experiments.resolve(algo, "coin2", {"seed": s, "steps": 10_000}) for s in seeds])
    if compile_:
        trainer.algo.compile()
    estimator_steps = 0
    while estimator_steps < 3:
        trainer.collect()
        rollout = trainer.rollout()
        trainer.algo.observe(rollout)
        metrics = trainer.algo.update(rollout)
        estimator_steps += "estimator_loss" in metrics or algo != "ppdac"
    return trainer.algo


def parameters(algo: ActorCritic) -> list[torch.Tensor]:
    return [p.detach() for module in algo.stacked_modules() for p in module.parameters()]


@pytest.mark.slow
@needs_compiler
def test_a_compiled_ppdac_run_learns_what_the_plain_one_does_to_float_rounding(experiments: Experiments) -> None:
    """Both compiled losses (the estimators' and the actor-critic's) over three updates, every parameter."""
    plain = trained(experiments, "ppdac", [1], False)
    graphs = counters["stats"]["unique_graphs"]
    fast = trained(experiments, "ppdac", [1], True)
    assert counters["stats"]["unique_graphs"] >= graphs + 2  # inductor made both, nothing fell back to the plain path
    differences = [(a - b).abs().max().item() for a, b in zip(parameters(plain), parameters(fast), strict=True)]
    assert max(differences) < 1e-5


@pytest.mark.slow
@needs_compiler
def test_a_compiled_run_learns_the_same_numbers_stacked_or_alone(experiments: Experiments) -> None:
    """Run 1 of a compiled two-run stack ends bit for bit where run 1 compiled alone does."""
    alone = parameters(trained(experiments, "iac", [1], True))
    stacked = parameters(trained(experiments, "iac", [1, 2], True))
    for a, s in zip(alone, stacked, strict=True):
        assert torch.equal(a, s[: a.shape[0]])


@pytest.mark.parametrize(
    ("mode", "steps", "device", "expected"),
    [
        ("auto", COMPILE_FROM, "cpu", True),
        ("auto", COMPILE_FROM - 1, "cpu", False),
        ("", COMPILE_FROM, "cpu", True),
        ("auto", COMPILE_FROM, "meta", False),
        ("on", 1, "cpu", True),
        ("on", 1, "meta", True),
        ("off", 10**9, "cpu", False),
    ],
)
def test_which_runs_compile(monkeypatch: pytest.MonkeyPatch, mode: str, steps: int, device: str, expected: bool) -> None:
    monkeypatch.setenv("PPDAC_COMPILE", mode)
    monkeypatch.setattr("ppdac_core.running.trainer.compiler_available", lambda: True)
    assert compiles(TrainConfig(steps=steps), torch.device(device)) is expected


def test_without_a_compiler_auto_trains_plainly_and_on_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("ppdac_core.running.trainer.compiler_available", lambda: False)
    monkeypatch.setenv("PPDAC_COMPILE", "auto")
    assert not compiles(TrainConfig(steps=10**8), torch.device("cpu"))
    monkeypatch.setenv("PPDAC_COMPILE", "on")
    with pytest.raises(ConfigError, match="finds no C\\+\\+ compiler"):
        compiles(TrainConfig(), torch.device("cpu"))


def test_an_unknown_mode_is_refused_by_name(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PPDAC_COMPILE", "yes")
    with pytest.raises(ConfigError, match="PPDAC_COMPILE='yes'; allowed: auto, on, off"):
        compiles(TrainConfig(), torch.device("cpu"))


@pytest.mark.parametrize("command", [
    ["run", "--algo", "iac", "--env", "coin2", "--steps", "200"],
    ["sweep", "lambda", "--steps", "2000", "--seeds", "1"],
    ["reproduce", "fig3a", "--steps", "2000", "--seeds", "1"],
    ["bench", "--steps", "2000", "--repeats", "1"],
])
def test_a_bad_compile_setting_is_refused_before_any_database_is_made(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, command: list[str]
) -> None:
    monkeypatch.setenv("PPDAC_COMPILE", "yes")
    db = tmp_path / "results.db"
    refused(invoke(*command, "--db", f"sqlite:///{db}") if command[0] != "bench" else invoke(*command),
            "PPDAC_COMPILE='yes'; allowed: auto, on, off")
    assert not db.exists()
    monkeypatch.setenv("PPDAC_COMPILE", "on")
    monkeypatch.setattr("ppdac_core.running.trainer.compiler_available", lambda: False)
    refused(invoke("run", "--algo", "iac", "--env", "coin2", "--steps", "200", "--db", f"sqlite:///{db}"),
            "finds no C++ compiler")
    assert not db.exists()
