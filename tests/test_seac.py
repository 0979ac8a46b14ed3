"""SEAC's shared-experience terms."""

import torch

from ppdac_core.config import Experiments
from ppdac_core.running.trainer import Trainer


def test_importance_weight_is_one_when_behaviour_equals_learner(experiments: Experiments) -> None:
    trainer = Trainer([experiments.resolve("seac", "coin2", {"seed": 0})])
    with torch.no_grad():
        for p in trainer.algo.actor.parameters():
            p[1:] = p[0]
    trainer.collect()
    rollout = trainer.buffer.rollout()
    _, metrics = trainer.algo.loss(rollout)
    assert torch.equal(metrics["importance_weight"], torch.ones(2))


def test_seac_without_sharing_is_iac(experiments: Experiments) -> None:
    seac = Trainer([experiments.resolve("seac", "coin2", {"seed": 2, "shared_coef": 0.0})])
    iac = Trainer([experiments.resolve("iac", "coin2", {"seed": 2})])
    seac.collect()
    iac.collect()
    seac_loss, _ = seac.algo.loss(seac.buffer.rollout())
    iac_loss, _ = iac.algo.loss(iac.buffer.rollout())
    assert torch.allclose(seac_loss, iac_loss, atol=1e-5)
