"""The learner registry: a plain dict from an algorithm's name to its learner class."""

from __future__ import annotations

from ppdac_core.algos.base import ActorCritic
from ppdac_core.algos.iac import IAC
from ppdac_core.algos.ppdac import PPDAC
from ppdac_core.algos.seac import SEAC
from ppdac_core.config import ALGO_CONFIGS, AlgoSettings

ALGORITHMS: dict[str, type[ActorCritic]] = {cls.name: cls for cls in (IAC, SEAC, PPDAC)}
assert set(ALGORITHMS) == set(ALGO_CONFIGS), "every algorithm of the configuration has a learner, and no other"


def register(learner: type[ActorCritic], values: type[AlgoSettings]) -> None:
    """Make `learner` an algorithm under its `name`, with `values` (a frozen dataclass of AlgoSettings) as its settings.

    Call it before experiments.toml is loaded: loading gives every registered
    algorithm its defaults and an `[algos.NAME]` table (docs/development.md).
    """
    if learner.name in ALGO_CONFIGS:
        raise ValueError(f"an algorithm named {learner.name!r} exists already")
    ALGO_CONFIGS[learner.name] = values
    ALGORITHMS[learner.name] = learner
