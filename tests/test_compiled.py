"""The losses through torch.compile (ppdac_core/maths/compiled.py) against the plain path they stand in for."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch._dynamo.utils import counters

from ppdac_core.algos import base, ppdac
from ppdac_core.algos.base import ActorCritic
from ppdac_core.algos.ppdac import PPDAC
from ppdac_core.config import ConfigError, Experiments, TrainConfig
from ppdac_core.maths.compiled import compiled_gradient, compiler_available
from ppdac_core.running.trainer import COMPILE_FROM, Trainer, compiles
from tests.conftest import invoke, refused

needs_compiler = pytest.mark.skipif(not compiler_available(), reason="torch.compile finds no C++ compiler here")


def trained(experiments: Experiments, algo: str, seeds: list[int], compile_: bool) -> ActorCritic:
    """coin2 runs of `seeds` stacked, to their third update of every network (PPDAC's estimators first train once
    the server holds trajectories to pair). Compiled: IAC's gradient, or PPDAC's estimators' gradient alone (its
    actor-critic gradient compiles through the same `compiled_gradient` as IAC's). One hidden layer: compiling
    takes time by the graph's operations, and one layer has every kind the chain has."""
    trainer = Trainer([experiments.resolve(algo, "coin2", {"seed": s, "steps": 10_000, "hidden": [16]}) for s in seeds])
    learner = trainer.algo
    if compile_ and isinstance(learner, PPDAC):
        learner.estimator_gradient = compiled_gradient(  # type: ignore[method-assign]
            learner.estimator_objective, learner.estimator_optimizer, learner.train.max_grad_norm)
    elif compile_:
        learner.compile()
    estimator_steps = 0
    while estimator_steps < 3:
        trainer.collect()
        rollout = trainer.rollout()
        learner.observe(rollout)
        metrics = learner.update(rollout)
        estimator_steps += "estimator_loss" in metrics or algo != "ppdac"
    return learner


def parameters(algo: ActorCritic) -> list[torch.Tensor]:
    return [p.detach() for module in algo.stacked_modules() for p in module.parameters()]


@pytest.mark.slow
@needs_compiler
def test_a_compiled_run_learns_what_the_plain_one_does_and_the_same_stacked_or_alone(experiments: Experiments) -> None:
    """To float rounding against the plain path; bit for bit as run 1 of a compiled two-run stack."""
    plain = parameters(trained(experiments, "iac", [1], False))
    graphs = counters["stats"]["unique_graphs"]
    alone = parameters(trained(experiments, "iac", [1], True))
    assert counters["stats"]["unique_graphs"] > graphs  # inductor made the graph: nothing fell back to the plain path
    assert max((a - b).abs().max().item() for a, b in zip(plain, alone, strict=True)) < 1e-5
    stacked = parameters(trained(experiments, "iac", [1, 2], True))
    for a, s in zip(alone, stacked, strict=True):
        assert torch.equal(a, s[: a.shape[0]])


@pytest.mark.slow
@needs_compiler
def test_compiled_estimators_learn_what_the_plain_ones_do_to_float_rounding(experiments: Experiments) -> None:
    plain = trained(experiments, "ppdac", [1], False)
    graphs = counters["stats"]["unique_graphs"]
    fast = trained(experiments, "ppdac", [1], True)
    assert counters["stats"]["unique_graphs"] > graphs
    differences = [(a - b).abs().max().item() for a, b in zip(parameters(plain), parameters(fast), strict=True)]
    assert max(differences) < 1e-5


def test_compiling_a_learner_compiles_every_gradient_it_takes(experiments: Experiments) -> None:
    """Compiling is lazy (inductor compiles at the first call), so this costs nothing; the tests above run them."""
    learner = Trainer([experiments.resolve("ppdac", "coin2", {"steps": 10_000})]).algo
    assert learner.gradient.__func__ is PPDAC.gradient and learner.estimator_gradient.__func__ is PPDAC.estimator_gradient
    learner.compile()
    fast = learner.gradient, learner.estimator_gradient
    assert all(fn.__qualname__ == "compiled_gradient.<locals>.<lambda>" for fn in fast)


def test_compiling_hands_each_gradient_its_own_objective_optimiser_and_clip(
    experiments: Experiments, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The tests above compare the compiled frames with the plain path where the clip seldom binds, and compile
    PPDAC's estimators by hand (its whole learner costs twice the compile time): what `compile` passes is
    checked here, without compiling."""
    handed: list[tuple] = []
    for module in (base, ppdac):
        monkeypatch.setattr(module, "compiled_gradient", lambda *args: handed.append(args))
    learner = Trainer([experiments.resolve("ppdac", "coin2", {"steps": 10_000, "max_grad_norm": 0.3})]).algo
    learner.compile()
    assert handed == [(learner.loss, learner.optimizer, 0.3),
                      (learner.estimator_objective, learner.estimator_optimizer, 0.3)]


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
