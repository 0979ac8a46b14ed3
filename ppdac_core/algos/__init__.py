"""The algorithm registry: a plain dict from name to class."""

from __future__ import annotations

from ppdac_core.algos.base import ActorCritic
from ppdac_core.config import ALGO_CONFIGS
from ppdac_core.algos.iac import IAC
from ppdac_core.algos.ppdac import PPDAC
from ppdac_core.algos.seac import SEAC

ALGORITHMS: dict[str, type[ActorCritic]] = {cls.name: cls for cls in (IAC, SEAC, PPDAC)}
assert set(ALGORITHMS) == set(ALGO_CONFIGS), "every algorithm of the configuration has a learner, and no other"
