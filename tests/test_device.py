"""The learner's device path (`--device cuda`), checked on a machine without a GPU.

Torch refuses to mix tensors of two devices in one operation. The meta device
holds no data but keeps that rule, so a loss that builds a stray CPU tensor
fails on meta exactly as it would on a GPU.
"""

import copy

import numpy as np
import pytest
import torch

from ppdac_cli.main import app
from tests.conftest import runner
from ppdac_core.config import ConfigError, Experiments
from ppdac_core.running.trainer import Trainer, resolve_device


def _trainer(experiments: Experiments, algo: str, **overrides: object) -> Trainer:
    """A coin3 trainer that has collected enough rollouts for its server to draw pairs."""
    trainer = Trainer([experiments.resolve(algo, "coin3", {"seed": 1, **overrides})])
    for _ in range(8):
        trainer.collect()
        trainer.algo.observe(trainer.rollout())
    return trainer


@pytest.mark.parametrize("algo", ["iac", "seac", "ppdac"])
def test_a_whole_update_stays_on_the_learners_device(algo: str, experiments: Experiments) -> None:
    trainer = _trainer(experiments, algo)
    algo_ = trainer.algo
    rollout = trainer.rollout()
    algo_.to("meta")
    assert algo_.acting_actor is not algo_.actor
    assert next(algo_.acting_actor.parameters()).device.type == "cpu"
    loss, metrics = algo_.loss(rollout.to(algo_.device))
    assert loss.device.type == "meta" and all(v.device.type == "meta" for v in metrics.values())
    loss.backward()
    algo_.optimizer.clip_per_member(0.5)
    algo_.optimizer.step()
    assert all(p.device.type == "meta" for p in algo_.actor.parameters())


def test_ppdac_ranks_and_trains_its_estimators_on_the_learners_device(experiments: Experiments) -> None:
    trainer = _trainer(experiments, "ppdac", zeta=0.4)
    algo = trainer.algo
    pairs = torch.from_numpy(np.stack([s.draw_pairs() for s in algo.servers])).repeat_interleave(algo.num_agents, 0)
    algo.to("meta")
    answers, truthful = algo.rank(pairs.to("meta"))
    assert answers.device.type == truthful.device.type == "meta"
    losses = algo.train_estimators(pairs.to("meta"), torch.full(answers.shape, 0.5, device="meta"))
    assert losses.device.type == "meta" and losses.shape == (algo.members,)


def test_a_separate_acting_copy_follows_every_update(experiments: Experiments) -> None:
    config = experiments.resolve("ppdac", "coin2", {"seed": 4})
    plain, mirrored = Trainer([config]), Trainer([config])
    mirrored.algo.acting_actor = copy.deepcopy(mirrored.algo.actor)
    for _ in range(6):
        for trainer in (plain, mirrored):
            trainer.collect()
            rollout = trainer.rollout()
            trainer.algo.observe(rollout)
            trainer.algo.update(rollout)
        assert np.array_equal(plain.buffer.actions, mirrored.buffer.actions)
    assert mirrored.algo.acting_actor is not mirrored.algo.actor


def test_the_device_is_checked_before_anything_is_written(tmp_path) -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ConfigError, match="allowed: cpu, cuda, cuda:N"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="sees no CUDA device"):
            resolve_device("cuda")
        db = tmp_path / "r.db"
        result = runner.invoke(app, ["run", "--algo", "iac", "--env", "coin2", "--device", "cuda", "--db", f"sqlite:///{db}"])
        assert result.exit_code == 2
        assert "sees no CUDA device" in result.output and len(result.output.strip().splitlines()) == 1
        assert not db.exists()
